"""Camera: properties (hypothesis), image operations against torch image ops, shapes, errors, no mutation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.geometry.camera import Camera, angle_between, intrinsic_matrix, rq
from fluorotwin.geometry.carm import LOOP_X, CArmPose
from tests.strategies import cameras, points, rigid_transforms, rotations

F64 = torch.float64
POSE = CArmPose(alpha=25.0, beta=-10.0, sid=600.0, sdd=1000.0, detector_size=(300.0, 400.0), pixels=(30, 40))
FAST = settings(max_examples=40, deadline=None)


def normalized(p: torch.Tensor) -> torch.Tensor:
    """A projection matrix scaled to unit Frobenius norm (P is defined up to a positive scale)."""
    return p / torch.linalg.matrix_norm(p)[..., None, None]


# ---------------------------------------------------------------------------------------- properties
@FAST
@given(cameras(skew=True))
def test_from_projection_matrix_recovers_k_r_and_center(cam: Camera) -> None:
    scale = 3.7  # any positive scale of P gives the same camera
    back = Camera.from_projection_matrix(scale * cam.projection_matrix, cam.image_size)
    torch.testing.assert_close(back.intrinsic, cam.intrinsic, rtol=1e-9, atol=1e-7)
    torch.testing.assert_close(back.rotation, cam.rotation, rtol=0, atol=1e-9)
    torch.testing.assert_close(back.center, cam.center, rtol=0, atol=1e-6)


@FAST
@given(cameras(batch_shape=(3,), mirrored=True, skew=True))
def test_from_projection_matrix_reproduces_any_valid_p(cam: Camera) -> None:
    back = Camera.from_projection_matrix(cam.projection_matrix, cam.image_size)
    torch.testing.assert_close(normalized(back.projection_matrix), normalized(cam.projection_matrix),
                               rtol=0, atol=1e-12)
    assert bool((back.intrinsic[..., 1, 1] > 0).all())
    assert torch.equal(back.intrinsic[..., 0, 0] < 0, torch.linalg.det(cam.intrinsic) < 0)


@FAST
@given(cameras(mirrored=True, skew=True), st.data())
def test_rays_then_project_round_trip(cam: Camera, data: st.DataObject) -> None:
    h, w = cam.image_size
    uv = torch.tensor(data.draw(st.lists(st.tuples(st.floats(0, w - 1e-3), st.floats(0, h - 1e-3)),
                                         min_size=1, max_size=8)), dtype=F64)
    distance = torch.tensor(data.draw(st.floats(50.0, 2000.0)), dtype=F64)
    origins, directions = cam.rays(uv)
    torch.testing.assert_close(torch.linalg.norm(directions, dim=-1), torch.ones(len(uv), dtype=F64))
    back, depth = cam.project(origins + distance * directions)
    torch.testing.assert_close(back, uv, rtol=0, atol=1e-8)
    assert bool((depth > 0).all())


@FAST
@given(cameras(skew=True), points((5,)))
def test_project_then_unproject_round_trip(cam: Camera, x: torch.Tensor) -> None:
    uv, depth = cam.project(x)
    torch.testing.assert_close(cam.unproject(uv, depth), x, rtol=0, atol=1e-7)
    # The ray through a point's pixel passes through the point.
    origins, directions = cam.rays(uv)
    along = x - origins
    torch.testing.assert_close(along / torch.linalg.norm(along, dim=-1, keepdim=True), directions,
                               rtol=0, atol=1e-9)


@FAST
@given(cameras(mirrored=True), rigid_transforms(), points((6,)))
def test_pixels_invariant_under_common_rigid_motion(cam: Camera, new_from_world: torch.Tensor,
                                                    x: torch.Tensor) -> None:
    moved = new_from_world[:3, :3] @ x.T
    moved = moved.T + new_from_world[:3, 3]
    uv, depth = cam.project(x)
    uv2, depth2 = cam.in_frame(new_from_world).project(moved)
    torch.testing.assert_close(uv2, uv, rtol=0, atol=1e-8)
    torch.testing.assert_close(depth2, depth, rtol=0, atol=1e-8)
    torch.testing.assert_close(cam.in_frame(new_from_world).center,
                               new_from_world[:3, :3] @ cam.center + new_from_world[:3, 3])


# ------------------------------------------------------------------------- image operations (sampling)
def sample(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear value of an (H, W) image at pixels uv (N, 2), our convention (u_norm = 2u/W - 1)."""
    h, w = image.shape
    grid = torch.stack([2 * uv[:, 0] / w - 1, 2 * uv[:, 1] / h - 1], dim=-1).reshape(1, 1, -1, 2)
    return F.grid_sample(image[None, None], grid, align_corners=False, padding_mode="border").reshape(-1)


def points_in_view(cam: Camera, data: st.DataObject, margin: float = 0.0, n: int = 16) -> torch.Tensor:
    """World points whose pixels lie in [margin, W - margin) x [margin, H - margin), at random depths."""
    h, w = cam.image_size
    uv = torch.tensor(data.draw(st.lists(st.tuples(st.floats(margin, w - margin - 1e-6),
                                                   st.floats(margin, h - margin - 1e-6)),
                                         min_size=n, max_size=n)), dtype=F64)
    depth = torch.tensor(data.draw(st.lists(st.floats(100.0, 1500.0), min_size=n, max_size=n)), dtype=F64)
    return cam.unproject(uv, depth)


@pytest.mark.parametrize(
    ("method", "image_op"),
    [
        ("flip_u", lambda im: im.flip(-1)),
        ("flip_v", lambda im: im.flip(-2)),
        ("rot90_1", lambda im: torch.rot90(im, 1, dims=(-2, -1))),
        ("rot90_2", lambda im: torch.rot90(im, 2, dims=(-2, -1))),
        ("rot90_3", lambda im: torch.rot90(im, 3, dims=(-2, -1))),
        ("rot90_-1", lambda im: torch.rot90(im, -1, dims=(-2, -1))),
    ],
)
@settings(max_examples=15, deadline=None)
@given(cam=cameras(mirrored=True, skew=True), data=st.data())
def test_flips_and_rotations_match_image_ops(method: str, image_op, cam: Camera, data: st.DataObject) -> None:
    generator = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1)))
    image = torch.rand(cam.image_size, dtype=F64, generator=generator)
    if method.startswith("rot90"):
        new_cam = cam.rot90(int(method.split("_")[1]))
    else:
        new_cam = getattr(cam, method)()
    new_image = image_op(image)
    assert new_cam.image_size == tuple(new_image.shape)
    x = points_in_view(cam, data)
    torch.testing.assert_close(sample(new_image, new_cam.project(x)[0]), sample(image, cam.project(x)[0]),
                               rtol=0, atol=1e-9)
    # Camera axes stay along the new image's u and v: R stays a rotation and K upper triangular.
    assert float(new_cam.intrinsic[1, 0]) == 0.0


@settings(max_examples=20, deadline=None)
@given(cam=cameras(skew=True), data=st.data())
def test_cropped_matches_slicing(cam: Camera, data: st.DataObject) -> None:
    h, w = cam.image_size
    top, left = data.draw(st.integers(0, h // 2)), data.draw(st.integers(0, w // 2))
    height, width = data.draw(st.integers(2, h - top)), data.draw(st.integers(2, w - left))
    image = torch.rand(cam.image_size, dtype=F64, generator=torch.Generator().manual_seed(1))
    crop = image[top:top + height, left:left + width]
    new_cam = cam.cropped(top, left, height, width)
    assert new_cam.image_size == tuple(crop.shape)
    # Between the outermost pixel centres of the crop, bilinear sampling reads only the crop's pixels.
    x = points_in_view(new_cam, data, margin=0.5)
    torch.testing.assert_close(sample(crop, new_cam.project(x)[0]), sample(image, cam.project(x)[0]),
                               rtol=0, atol=1e-9)


@settings(max_examples=20, deadline=None)
@given(cam=cameras(skew=True, image_size=(48, 64)), size=st.tuples(st.integers(6, 96), st.integers(6, 96)),
       data=st.data())
def test_resized_matches_interpolate(cam: Camera, size: tuple[int, int], data: st.DataObject) -> None:
    # Bilinear resampling reproduces a linear ramp exactly away from the border, so a camera that is
    # right must sample the same ramp value at every world point.
    a, b, c = (data.draw(st.floats(-1.0, 1.0)) for _ in range(3))
    rows, cols = torch.meshgrid(torch.arange(48, dtype=F64) + 0.5, torch.arange(64, dtype=F64) + 0.5,
                                indexing="ij")
    image = a * cols + b * rows + c
    resized = F.interpolate(image[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
    new_cam = cam.resized(size)
    # Stay 1.5 output pixels (and 1.5 input pixels) inside the border, where both interpolations are exact.
    margin = 1.5 * max(1.0, 64 / size[1], 48 / size[0])
    uv = data.draw(st.lists(st.tuples(st.floats(margin, 64 - margin), st.floats(margin, 48 - margin)),
                            min_size=8, max_size=8))
    x = cam.unproject(torch.tensor(uv, dtype=F64), torch.full((8,), 800.0, dtype=F64))
    torch.testing.assert_close(sample(resized, new_cam.project(x)[0]), sample(image, cam.project(x)[0]),
                               rtol=0, atol=1e-9)


def test_scaled_keeps_rays_through_the_same_detector_points() -> None:
    cam = LOOP_X.binned(2).replace(alpha=30.0, detector_offset=(20.0, -10.0)).camera()
    assert cam.image_size == (1440, 1440)
    small = cam.scaled(256 / 1440)
    assert small.image_size == (256, 256)
    # Detector point at mm (x, y) from the corner is pixel (x / 0.3) in the full image and x / (432/256)
    # in the small one: both rays must coincide.
    mm = torch.tensor([[0.0, 0.0], [216.0, 216.0], [100.3, 401.7], [432.0, 432.0]], dtype=F64)
    _, d_full = cam.rays(mm / 0.3)
    _, d_small = small.rays(mm / (432.0 / 256))
    torch.testing.assert_close(d_small, d_full, rtol=0, atol=1e-12)


# -------------------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_batch_shapes(batch: tuple[int, ...]) -> None:
    n = math.prod(batch)
    poses = [POSE.replace(alpha=10.0 * i) for i in range(n)]
    if batch:
        stacked = Camera.stack([p.camera() for p in poses])
        cam = Camera(stacked.intrinsic.reshape(*batch, 3, 3), stacked.camera_from_world.reshape(*batch, 4, 4),
                     stacked.image_size)
    else:
        cam = poses[0].camera()
    assert cam.batch_shape == batch
    assert cam.projection_matrix.shape == (*batch, 3, 4)
    assert cam.center.shape == (*batch, 3)
    assert cam.principal_axis.shape == (*batch, 3)
    assert cam.viewing_direction().shape == (*batch, 3)
    assert cam.world_from_camera.shape == (*batch, 4, 4)
    uv, depth = cam.project(torch.zeros(3, dtype=F64))
    assert uv.shape == (*batch, 2) and depth.shape == batch
    uv, depth = cam.project(torch.zeros(5, *[1] * len(batch), 3, dtype=F64))  # points broadcast in front
    assert uv.shape == (5, *batch, 2) and depth.shape == (5, *batch)
    origins, directions = cam.rays(torch.tensor([20.0, 15.0], dtype=F64))
    assert origins.shape == directions.shape == (*batch, 3)
    back = Camera.from_projection_matrix(cam.projection_matrix, cam.image_size)
    assert back.batch_shape == batch and back.allclose(cam, rtol=1e-9, atol=1e-6)
    for method in ("flip_u", "flip_v", "rot90"):
        assert getattr(cam, method)().batch_shape == batch
    assert cam.scaled(0.5).batch_shape == batch
    assert angle_between(cam, cam).shape == batch
    if batch:
        assert len(cam) == batch[0] and cam[0].batch_shape == batch[1:]
        assert len(list(cam)) == batch[0]


def test_to_changes_dtype_and_keeps_geometry() -> None:
    cam = POSE.camera()
    low = cam.to(dtype=torch.float32)
    assert low.dtype == torch.float32 and low.device == cam.device
    torch.testing.assert_close(low.projection_matrix.to(F64), cam.projection_matrix, rtol=1e-6, atol=1e-3)
    assert POSE.camera(dtype=torch.float32).dtype == torch.float32
    with pytest.raises(TypeError, match="dtype"):
        cam.to(dtype=torch.int64)  # would round K and R, then come back as float64


def test_to_returns_the_camera_itself_when_nothing_changes() -> None:
    # Like torch.Tensor.to: hot paths call .to(float64, "cpu") per prompt on cameras already there.
    cam = POSE.camera()
    assert cam.to(dtype=cam.dtype, device="cpu") is cam and cam.to() is cam
    low = cam.to(dtype=torch.float32)
    assert low is not cam and low.to(dtype=torch.float32) is low
    assert low.to(dtype=F64) is not low and low.to(dtype=F64).dtype == F64


def test_integer_and_numpy_inputs_become_float64() -> None:
    cam = Camera(np.array([[100, 0, 4], [0, 100, 4], [0, 0, 1]]), torch.eye(4, dtype=torch.int64), [8, 8])
    assert cam.dtype == F64 and cam.image_size == (8, 8)


# ----------------------------------------------------------------------------------- hand-derived values
def test_look_at_hand_derived() -> None:
    cam = Camera.look_at((0.0, 0.0, -1000.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), image_size=(20, 30),
                         sdd=1000.0, pixel_spacing=2.0)
    # Looking along +z with +y up: v runs along -y, and u = v x z along -x (world +x appears on the left).
    torch.testing.assert_close(cam.principal_axis, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    torch.testing.assert_close(cam.rotation[1], torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    torch.testing.assert_close(cam.rotation[0], torch.tensor([-1.0, 0.0, 0.0], dtype=F64))
    uv, depth = cam.project(torch.tensor([10.0, 20.0, 0.0], dtype=F64))
    # In the plane at 1000 mm (= SDD) 10 mm are 10 mm on the detector: 5 pixels of 2 mm left of the
    # centre (15, 10); 20 mm up are 10 pixels up.
    torch.testing.assert_close(uv, torch.tensor([15.0 - 5.0, 10.0 - 10.0], dtype=F64))
    assert float(depth) == pytest.approx(1000.0)


def test_intrinsic_matrix_hand_derived() -> None:
    k = intrinsic_matrix(1000.0, (0.5, 0.25), (30, 40), principal_point=(19.0, 16.0))
    torch.testing.assert_close(k, torch.tensor([[4000.0, 0, 19.0], [0, 2000.0, 16.0], [0, 0, 1]], dtype=F64))
    torch.testing.assert_close(intrinsic_matrix(1000.0, 0.5, (30, 40))[:2, 2], torch.tensor([20.0, 15.0],
                                                                                             dtype=F64))


@FAST
@given(rotations(), st.floats(0.5, 3.0), st.floats(0.5, 3.0), st.floats(-1.0, 1.0))
def test_rq_factors_upper_times_rotation(rotation: torch.Tensor, a: float, b: float, s: float) -> None:
    upper = torch.tensor([[a, s, 0.3], [0.0, b, -0.2], [0.0, 0.0, 1.0]], dtype=F64)
    for sign in (1.0, -1.0):  # a mirrored K (negative determinant) keeps the mirror in upper[0, 0]
        m = torch.diag(torch.tensor([sign, 1.0, 1.0], dtype=F64)) @ upper @ rotation
        r, q = rq(m)
        torch.testing.assert_close(r @ q, m)
        torch.testing.assert_close(q @ q.T, torch.eye(3, dtype=F64))
        assert float(torch.linalg.det(q)) == pytest.approx(1.0)
        assert float(r[1, 1]) > 0 and float(r[2, 2]) > 0 and math.copysign(1, float(r[0, 0])) == sign
        assert float(r[1, 0]) == pytest.approx(0, abs=1e-12) and float(r[2, 1]) == pytest.approx(0, abs=1e-12)


@FAST
@given(cameras(batch_shape=(2,)))
def test_angle_between_is_symmetric_and_acute(cam: Camera) -> None:
    a, b = cam[0], cam[1]
    angle = angle_between(a, b)
    assert 0.0 <= float(angle) <= 90.0
    torch.testing.assert_close(angle, angle_between(b, a))
    d = a.viewing_direction() @ b.viewing_direction()
    assert float(angle) == pytest.approx(math.degrees(math.acos(min(1.0, abs(float(d))))), abs=1e-5)


# ---------------------------------------------------------------------------------------- bad input
K = torch.tensor([[1000.0, 0.0, 20.0], [0.0, 1000.0, 15.0], [0.0, 0.0, 1.0]], dtype=F64)
E = POSE.camera().camera_from_world


@pytest.mark.parametrize(
    ("intrinsic", "extrinsic", "size", "error", "match"),
    [
        (K.clone().fill_(float("nan")), E, (30, 40), ValueError, "intrinsic"),
        (torch.where(K == 1000.0, torch.inf, K), E, (30, 40), ValueError, "intrinsic"),
        (K * torch.tensor([0.0, 1.0, 1.0], dtype=F64), E, (30, 40), ValueError, "intrinsic: singular"),
        (K + 0.1 * torch.eye(3, dtype=F64).flip(0), E, (30, 40), ValueError, "last row"),
        (K + 5.0 * torch.eye(3, dtype=F64)[[1, 0, 2]] * torch.tensor([[0.0], [1.0], [0.0]], dtype=F64), E,
         (30, 40), ValueError, "upper"),
        (K[:2], E, (30, 40), ValueError, "intrinsic: expected shape"),
        (K, E[:3], (30, 40), ValueError, "camera_from_world: expected shape"),
        (K, E * 2, (30, 40), ValueError, "camera_from_world: expected a rotation"),
        (K, torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64)), (30, 40), ValueError, "reflection"),
        (K, E.clone().fill_(float("nan")), (30, 40), ValueError, "camera_from_world: expected finite"),
        (K, E, (0, 40), ValueError, "image_size"),
        (K, E, (30,), ValueError, "image_size"),
        (K, E, (30.5, 40), ValueError, "image_size"),
        (K, E, "ab", TypeError, "image_size"),
        (K, E, 30, TypeError, "image_size"),
        ("K", E, (30, 40), TypeError, "intrinsic"),
        (torch.ones(3, 3, dtype=torch.bool), E, (30, 40), TypeError, "intrinsic"),
        (K.expand(2, 3, 3), E.expand(3, 4, 4), (30, 40), ValueError, "do not broadcast"),
    ],
)
def test_camera_rejects_bad_input(intrinsic, extrinsic, size, error, match) -> None:
    with pytest.raises(error, match=match):
        Camera(intrinsic, extrinsic, size)


def test_methods_reject_bad_input() -> None:
    cam = POSE.camera()
    with pytest.raises(ValueError, match="points"):
        cam.project(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="uv"):
        cam.rays(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="uv: expected finite"):
        cam.rays(torch.tensor([float("nan"), 1.0]))
    with pytest.raises(ValueError, match="projection: expected a full-rank"):
        Camera.from_projection_matrix(torch.zeros(3, 4), (30, 40))
    with pytest.raises(ValueError, match="projection: expected shape"):
        Camera.from_projection_matrix(torch.zeros(4, 4), (30, 40))
    with pytest.raises(ValueError, match="projection: expected finite"):
        Camera.from_projection_matrix(torch.full((3, 4), float("inf")), (30, 40))
    with pytest.raises(ValueError, match="new_from_world"):
        cam.in_frame(2 * torch.eye(4))
    with pytest.raises(ValueError, match="factor"):
        cam.scaled(0.0)
    with pytest.raises(TypeError, match="k:"):
        cam.rot90(1.5)
    with pytest.raises(TypeError, match="top"):
        cam.cropped(1.0, 0, 4, 4)
    with pytest.raises(ValueError, match="direction"):
        cam.viewing_direction("sideways")
    with pytest.raises(ValueError, match="up"):
        Camera.look_at((0, 0, 0), (0, 0, 10), (0, 0, 1), image_size=(8, 8), sdd=1000, pixel_spacing=1)
    with pytest.raises(ValueError, match="target"):
        Camera.look_at((0, 0, 0), (0, 0, 0), image_size=(8, 8), sdd=1000, pixel_spacing=1)
    with pytest.raises(ValueError, match="intrinsic: give"):
        Camera.look_at((0, 0, -10), (0, 0, 0), (0, 1, 0), image_size=(8, 8))
    with pytest.raises(ValueError, match="sdd"):
        intrinsic_matrix(-1.0, 1.0, (8, 8))
    with pytest.raises(ValueError, match="pixel_spacing"):
        intrinsic_matrix(1000.0, (1.0, 0.0), (8, 8))
    with pytest.raises(TypeError, match="a, b"):
        angle_between(cam, "camera")
    with pytest.raises(ValueError, match="cameras"):
        Camera.stack([])
    with pytest.raises(ValueError, match="image_size"):
        Camera.stack([cam, POSE.replace(pixels=(10, 10)).camera()])
    with pytest.raises(IndexError):
        cam[0]
    with pytest.raises(TypeError):
        len(cam)


def test_inputs_are_never_mutated() -> None:
    k, e = K.clone(), E.clone()
    x = torch.randn(7, 3, dtype=F64) * 50
    uv = torch.rand(7, 2, dtype=F64) * 30
    t = torch.eye(4, dtype=F64)
    t[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    copies = [a.clone() for a in (k, e, x, uv, t)]
    cam = Camera(k, e, (30, 40))
    p = cam.projection_matrix.clone()
    p_copy = p.clone()
    cam.project(x)
    cam.rays(uv)
    cam.unproject(uv, torch.ones(7, dtype=F64))
    cam.in_frame(t)
    Camera.from_projection_matrix(p, (30, 40))
    cam.flip_u(), cam.flip_v(), cam.rot90(), cam.scaled(0.5), cam.cropped(1, 2, 5, 6)
    for original, copy in zip((k, e, x, uv, t), copies):
        assert torch.equal(original, copy)
    assert torch.equal(p, p_copy)
    assert torch.equal(cam.intrinsic, K) and torch.equal(cam.camera_from_world, E)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    cam = POSE.camera()
    gpu = cam.to("cuda")
    assert gpu.device.type == "cuda" and POSE.camera(device="cuda").device.type == "cuda"
    x = torch.randn(100, 3, dtype=F64) * 80
    uv, depth = cam.project(x)
    uv_gpu, depth_gpu = gpu.project(x.cuda())
    torch.testing.assert_close(uv_gpu.cpu(), uv)
    torch.testing.assert_close(depth_gpu.cpu(), depth)
    _, directions = gpu.rays(uv_gpu)
    torch.testing.assert_close(directions.cpu(), cam.rays(uv)[1])
    back = Camera.from_projection_matrix(gpu.projection_matrix, gpu.image_size)
    assert back.device.type == "cuda" and back.to("cpu").allclose(cam, rtol=1e-9, atol=1e-7)
    for other in (gpu.flip_u(), gpu.rot90(), gpu.scaled(0.5), gpu.in_frame(torch.eye(4, device="cuda"))):
        assert other.device.type == "cuda"


# ------------------------------------------------------------------------- review additions (R2)
def _assert_batch_matches_elements(batched: Camera, singles: list[Camera]) -> None:
    flat_k = batched.intrinsic.reshape(-1, 3, 3)
    flat_e = batched.camera_from_world.reshape(-1, 4, 4)
    assert len(singles) == flat_k.shape[0]
    for i, single in enumerate(singles):
        assert single.image_size == batched.image_size
        torch.testing.assert_close(flat_k[i], single.intrinsic, rtol=1e-12, atol=1e-9)
        torch.testing.assert_close(flat_e[i], single.camera_from_world, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_batched_camera_equals_its_elements(batch: tuple[int, ...], data: st.DataObject) -> None:
    # Every batched operation must give, element by element, what the unbatched camera gives.
    cam = data.draw(cameras(batch_shape=batch, mirrored=True, skew=True))
    x = data.draw(points((5,)))
    elements = [cam] if not batch else [cam[idx] for idx in np.ndindex(*batch)]
    uv_b, depth_b = cam.project(x.reshape(5, *[1] * len(batch), 3))
    h, w = cam.image_size
    q = torch.tensor([[0.25 * w, 0.75 * h]], dtype=F64)
    origins_b, directions_b = cam.rays(q.reshape(1, *[1] * len(batch), 2))
    for i, idx in enumerate(np.ndindex(*batch)):
        single = elements[i]
        uv, depth = single.project(x)
        torch.testing.assert_close(uv_b[(slice(None), *idx)], uv, rtol=0, atol=1e-9, equal_nan=True)
        torch.testing.assert_close(depth_b[(slice(None), *idx)], depth, rtol=0, atol=1e-9)
        o, d = single.rays(q)
        torch.testing.assert_close(origins_b[(0, *idx)], o[0], rtol=0, atol=1e-9)
        torch.testing.assert_close(directions_b[(0, *idx)], d[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(angle_between(cam, elements[0])[idx], angle_between(single, elements[0]))
    back = Camera.from_projection_matrix(cam.projection_matrix, cam.image_size)
    _assert_batch_matches_elements(back, [Camera.from_projection_matrix(c.projection_matrix, c.image_size)
                                          for c in elements])
    for op in (lambda c: c.flip_u(), lambda c: c.flip_v(), lambda c: c.rot90(1), lambda c: c.rot90(3),
               lambda c: c.resized((h + 3, w - 2)), lambda c: c.cropped(1, 2, h - 2, w - 3)):
        _assert_batch_matches_elements(op(cam), [op(c) for c in elements])


@FAST
@given(cameras(mirrored=True, skew=True), points((6,)))
def test_float32_camera_is_float32_and_accurate(cam: Camera, x: torch.Tensor) -> None:
    low = cam.to(dtype=torch.float32)
    assert low.dtype == torch.float32 and low.projection_matrix.dtype == torch.float32
    uv32, depth32 = low.project(x.float())
    assert uv32.dtype == depth32.dtype == torch.float32
    uv, depth = cam.project(x)
    # float32 carries ~7 digits: pixels of a ~1000 mm camera to ~1e-3 px, depths to ~1e-4 mm.
    torch.testing.assert_close(uv32.double(), uv, rtol=0, atol=5e-3)
    torch.testing.assert_close(depth32.double(), depth, rtol=1e-5, atol=1e-3)
    _, directions = low.rays(uv32)
    assert directions.dtype == torch.float32
    back = Camera.from_projection_matrix(low.projection_matrix, cam.image_size, dtype=torch.float32)
    assert back.dtype == torch.float32
    torch.testing.assert_close(back.center.double(), cam.center, rtol=0, atol=0.05)
    # Round trip through float32 and back keeps the geometry to float32 precision.
    assert low.to(dtype=F64).allclose(cam, rtol=1e-5, atol=1e-3)


def test_positive_scale_of_p_is_the_same_camera_and_negation_is_documented() -> None:
    cam = POSE.camera()
    p = cam.projection_matrix
    assert Camera.from_projection_matrix(1e-6 * p, cam.image_size).allclose(cam, rtol=1e-9, atol=1e-7)
    iso = torch.zeros(3, dtype=F64)
    assert float(cam.project(iso)[1]) == pytest.approx(600.0)
    # -P is read as a mirrored camera facing away: same matrix up to a positive scale, the mirror in
    # K[0, 0], and the isocentre (in front of the real source) now behind it, so it projects to NaN.
    negated = Camera.from_projection_matrix(-p, cam.image_size)
    torch.testing.assert_close(normalized(negated.projection_matrix), -normalized(p), rtol=0, atol=1e-12)
    assert float(negated.intrinsic[0, 0]) < 0
    uv, depth = negated.project(iso)
    assert float(depth) == pytest.approx(-600.0) and bool(torch.isnan(uv).all())
    # The documented fix: the sign of w at a point known to be in front.
    w = (-p)[:, :3] @ iso + (-p)[:, 3]
    fixed = Camera.from_projection_matrix(torch.sign(w[2]) * -p, cam.image_size)
    assert fixed.allclose(cam, rtol=1e-9, atol=1e-7)


def test_nearly_degenerate_projection_error_names_projection() -> None:
    p = POSE.camera().projection_matrix.clone()
    # Row 0 of the left block almost parallel to row 2: full rank by the determinant test's standard,
    # but a focal length ~1e-9 of the other one.
    p[0, :3] = p[2, :3] * 20.0 + 1e-9 * p[0, :3]
    with pytest.raises(ValueError, match="projection: does not decompose"):
        Camera.from_projection_matrix(p, (30, 40))


@pytest.mark.parametrize("degrees", [1e-7, 1e-3, 45.0, 90.0 - 1e-3, 90.0 - 1e-7, 90.0])
def test_angle_between_is_accurate_near_0_and_90_degrees(degrees: float) -> None:
    # acos of a dot product loses about half the digits near 0° (1e-7° would read as 0) and is
    # first-order accurate near 90°; the angle between views at alpha and alpha + d is d exactly.
    a = POSE.replace(alpha=0.0, beta=0.0).camera()
    b = POSE.replace(alpha=degrees, beta=0.0).camera()
    for direction in ("principal", "center"):
        angle = float(angle_between(a, b, direction))
        assert angle == pytest.approx(degrees, rel=1e-9, abs=1e-13)


def test_cropped_refuses_a_crop_outside_the_image() -> None:
    cam = Camera(torch.tensor([[100.0, 0.0, 16.0], [0.0, 100.0, 12.0], [0.0, 0.0, 1.0]], dtype=F64),
                 torch.eye(4, dtype=F64), (24, 32))
    assert cam.cropped(0, 0, 24, 32).image_size == (24, 32)
    for crop in ((-1, 0, 4, 4), (0, -20, 4, 4), (21, 0, 4, 4), (0, 29, 4, 4)):
        with pytest.raises(ValueError, match=r"expected a crop inside the 24 x 32 image"):
            cam.cropped(*crop)


def test_a_bad_camera_in_a_large_batch_is_named_by_its_index() -> None:
    k = torch.eye(3, dtype=F64).repeat(1000, 1, 1) * torch.tensor([1000.0, 1000.0, 1.0], dtype=F64)[:, None]
    k[5, 0, 0] = 0.0
    message = r"diagonal \[0.0, 1000.0\] at batch index \(5,\) \(1 of 1000 cameras\)"
    with pytest.raises(ValueError, match=message) as info:
        Camera(k, torch.eye(4, dtype=F64), (32, 32))
    assert len(str(info.value)) < 200


def test_unproject_checks_depth_and_finiteness() -> None:
    cam = Camera(torch.tensor([[100.0, 0.0, 16.0], [0.0, 100.0, 12.0], [0.0, 0.0, 1.0]], dtype=F64),
                 torch.eye(4, dtype=F64), (24, 32))
    uv = torch.zeros(3, 2, dtype=F64)
    assert cam.unproject(uv, torch.ones(3, dtype=F64)).shape == (3, 3)
    assert cam.unproject(uv[0], torch.ones(5, dtype=F64)).shape == (5, 3)
    with pytest.raises(ValueError, match=r"depth: expected a shape that broadcasts against uv's \(3,\)"):
        cam.unproject(uv, torch.ones(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="uv: expected finite"):
        cam.unproject(torch.tensor([math.nan, 0.0]), 10.0)
    with pytest.raises(ValueError, match="depth: expected finite"):
        cam.unproject(uv, math.inf)

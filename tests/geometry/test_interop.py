"""Peer conventions: each converter against a tiny reference written from the peer's documented layout."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fluorotwin.geometry import interop
from fluorotwin.geometry.camera import Camera, intrinsic_matrix
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM, CArmPose, detector_direction
from tests.strategies import cameras, carm_poses, points

F64 = torch.float64
REFERENCE = json.loads((Path(__file__).parents[1] / "data" / "geometry_reference.json").read_text())
POSE = CArmPose(alpha=35.0, beta=-15.0, isocenter=(10.0, -20.0, 30.0), sid=600.0, sdd=1000.0,
                detector_size=(300.0, 400.0), pixels=(30, 40), detector_offset=(12.0, -8.0))
FAST = settings(max_examples=30, deadline=None)


def same_projection(a: Camera, b: Camera) -> None:
    pa, pb = a.projection_matrix, b.projection_matrix
    pa = pa / torch.linalg.matrix_norm(pa)[..., None, None]
    pb = pb / torch.linalg.matrix_norm(pb)[..., None, None]
    torch.testing.assert_close(pa, pb, rtol=0, atol=1e-12)
    assert a.image_size == b.image_size


def pixel_centers(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return rows.reshape(-1), cols.reshape(-1)


# --------------------------------------------------------------------------------------------- OpenCV
def opencv_project(k: np.ndarray, r: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """cv2.projectPoints without distortion: integer-centred pixel coordinates."""
    cam = x @ r.T + t
    image = cam @ k.T
    return image[:, :2] / image[:, 2:]


@FAST
@given(cameras(skew=True, mirrored=True), points((5,)))
def test_opencv_is_ours_minus_half_a_pixel(cam: Camera, x: torch.Tensor) -> None:
    k, r, t = interop.to_opencv(cam)
    uv, _ = cam.project(x)
    np.testing.assert_allclose(opencv_project(k, r, t, x.numpy()), uv.numpy() - 0.5, rtol=0, atol=1e-8)
    same_projection(interop.from_opencv(k, r, t.reshape(3, 1), cam.image_size), cam)


def test_opencv_principal_point_of_a_centred_detector() -> None:
    k, _, _ = interop.to_opencv(MOBILE_CARM.camera())
    # DeepFluoro (integer centres) stores cx = cy = 767.5 = (1536 - 1) / 2 for this detector.
    assert k[0, 2] == pytest.approx(767.5) and k[1, 2] == pytest.approx(767.5)
    assert k[0, 0] == pytest.approx(1020.0 / 0.194)


# ------------------------------------------------------------------------------- projection matrices
def test_projection_in_detector_mm_hand_derived() -> None:
    cam = LOOP_X.camera()
    iso = torch.zeros(4, dtype=F64)
    iso[3] = 1.0
    for centers, expected in (("half", 216.0), ("integer", 216.0 - 0.075)):
        p = interop.to_projection(cam, units="mm", pixel_spacing=0.15, pixel_centers=centers)
        image = p @ iso.numpy()
        np.testing.assert_allclose(image[:2] / image[2], [expected, expected], rtol=0, atol=1e-9)
    p = interop.to_projection(cam, pixel_centers="integer")
    image = p @ iso.numpy()
    np.testing.assert_allclose(image[:2] / image[2], [1439.5, 1439.5], rtol=0, atol=1e-9)


@pytest.mark.parametrize("centers", ["half", "integer"])
def test_loop_x_4x4_in_detector_mm_round_trip(centers: str) -> None:
    pose = LOOP_X.binned(2).replace(alpha=-40.0, beta=25.0, detector_offset=(60.0, -35.0))
    cam = pose.camera()
    p_mm = interop.to_projection(cam, units="mm", pixel_spacing=0.3, pixel_centers=centers)
    # Loop-X stores a 4x4 whose rows 0, 1, 3 are the 3x4 (row 2 carries depth): any row 2 must be ignored.
    stored = np.vstack([p_mm[:2], [0.3, -0.2, 0.9, 17.0], p_mm[2:]]) * 2.5
    same_projection(interop.from_projection(stored, cam.image_size, units="mm", pixel_spacing=0.3,
                                            pixel_centers=centers), cam)


@FAST
@given(cameras(skew=True, mirrored=True), st.sampled_from(["half", "integer"]), st.floats(0.1, 2.0))
def test_projection_round_trip(cam: Camera, centers: str, spacing: float) -> None:
    for units in ("pixels", "mm"):
        spacings = (spacing, 1.3 * spacing)
        p = interop.to_projection(cam, units=units, pixel_spacing=spacings, pixel_centers=centers)
        back = interop.from_projection(p, cam.image_size, units=units, pixel_spacing=spacings,
                                       pixel_centers=centers)
        same_projection(back, cam)


# ------------------------------------------------------------------------------- killeengeo / DeepDRR
def killeengeo_from_sizes(sensor_size: tuple[int, int], pixel_size: tuple[float, float], sdd: float):
    """killeengeo's documented `from_sizes`: (width, height) sensor and pixel sizes, centre (W/2, H/2)."""
    (w, h), (pw, ph) = sensor_size, pixel_size
    return np.array([[sdd / pw, 0.0, w / 2], [0.0, sdd / ph, h / 2], [0.0, 0.0, 1.0]])


def test_deepdrr_intrinsic_matches_from_sizes() -> None:
    pose = CArmPose(sid=530.0, sdd=1020.0, detector_size=(30 * 0.6, 40 * 0.5), pixels=(30, 40))
    out = interop.to_deepdrr(pose.camera())
    assert out["sensor_size"] == (40, 30)
    expected = killeengeo_from_sizes((40, 30), (0.5, 0.6), 1020.0)
    np.testing.assert_allclose(out["intrinsic"], expected, rtol=1e-12)
    np.testing.assert_allclose(out["index_from_world"], out["intrinsic"] @ out["extrinsic"][:3], rtol=1e-12)
    back = interop.from_deepdrr(out["intrinsic"], out["extrinsic"], out["sensor_size"])
    same_projection(back, pose.camera())


@pytest.mark.parametrize("case", REFERENCE["killeengeo"], ids=lambda c: f"sensor{c['sensor_size'][0]}")
def test_deepdrr_matches_frozen_killeengeo_projection(case: dict) -> None:
    (w, h), (pw, ph) = case["sensor_size"], case["pixel_size"]
    k = intrinsic_matrix(case["sdd"], (ph, pw), (h, w))
    cam = interop.from_deepdrr(k, case["extrinsic"], (w, h))
    np.testing.assert_allclose(interop.to_deepdrr(cam)["index_from_world"], case["index_from_world"],
                               rtol=2e-6, atol=1e-3)  # killeengeo computes in float32


def _killeengeo_projection(kg, out):
    intrinsic = kg.CameraIntrinsicTransform(out["intrinsic"], sensor_height=out["sensor_height"],
                                            sensor_width=out["sensor_width"])
    return kg.CameraProjection(intrinsic, kg.frame_transform(out["extrinsic"]))


def test_deepdrr_cross_check_with_killeengeo() -> None:
    kg = pytest.importorskip("killeengeo")
    cam = POSE.camera()
    out = interop.to_deepdrr(cam)
    projection = _killeengeo_projection(kg, out)
    np.testing.assert_allclose(np.asarray(projection), out["index_from_world"], rtol=2e-6, atol=1e-3)
    x = np.array([15.0, -5.0, 40.0])
    uv, _ = cam.project(torch.tensor(x, dtype=F64))
    np.testing.assert_allclose(np.asarray(projection @ kg.point(*x)), uv.numpy(), rtol=0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(projection.center_in_world)[:3], cam.center.numpy(), atol=1e-3)


@pytest.mark.parametrize("which", ["slid detector", "crop"])
def test_deepdrr_sensor_size_survives_an_off_centre_principal_point(which) -> None:
    """killeengeo guesses a sensor of twice the principal point when none is given: `to_deepdrr` gives
    the size, and a killeengeo camera built with it comes back with our image size."""
    kg = pytest.importorskip("killeengeo")
    from fluorotwin.geometry.carm import LOOP_X

    cam = (LOOP_X.binned(2).replace(detector_offset=(60.0, -40.0)).camera() if which == "slid detector"
           else LOOP_X.binned(2).camera().cropped(100, 0, 1000, 1200))
    out = interop.to_deepdrr(cam)
    projection = _killeengeo_projection(kg, out)
    assert (projection.intrinsic.sensor_width, projection.intrinsic.sensor_height) == cam.image_size[::-1]
    back = interop.from_deepdrr(np.asarray(projection.intrinsic), np.asarray(projection.extrinsic),
                                projection.intrinsic.sensor_size)
    assert back.image_size == cam.image_size
    assert torch.allclose(back.projection_matrix, cam.projection_matrix, atol=1e-6)


# --------------------------------------------------------------------------------- DeepDRR MobileCArm
def deepdrr_ray_in_lps(alpha: float, beta: float) -> np.ndarray:
    """Principal ray of DeepDRR's arm, Rotation.from_euler('xy', [alpha, beta]) @ z, mapped to LPS by the
    device axes its docs imply: x toward the feet, y toward the patient's left, z anterior."""
    device = Rotation.from_euler("xy", [alpha, beta], degrees=True).apply([0.0, 0.0, 1.0])
    x_dev, y_dev, z_dev = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    return device[0] * x_dev + device[1] * y_dev + device[2] * z_dev


def test_deepdrr_angles_have_opposite_signs_for_single_axis_moves() -> None:
    assert interop.to_deepdrr_angles(30.0, 0.0) == pytest.approx((-30.0, 0.0))  # LAO 30 = DeepDRR RAO -30
    assert interop.to_deepdrr_angles(-45.0, 0.0) == pytest.approx((45.0, 0.0))
    assert interop.to_deepdrr_angles(0.0, 20.0) == pytest.approx((0.0, -20.0), abs=1e-12)  # CRA = -CAU
    assert interop.from_deepdrr_angles(0.0, 25.0) == pytest.approx((0.0, -25.0), abs=1e-12)


def test_deepdrr_angles_differ_from_negation_when_both_move() -> None:
    a, b = interop.to_deepdrr_angles(30.0, 40.0)
    assert (a, b) != pytest.approx((-30.0, -40.0), abs=0.5)  # DeepDRR's Euler order differs from DICOM's
    np.testing.assert_allclose(deepdrr_ray_in_lps(a, b), detector_direction(30.0, 40.0), rtol=0, atol=1e-12)


@FAST
@given(st.floats(-85.0, 85.0), st.floats(-85.0, 85.0))
def test_deepdrr_angles_round_trip_along_the_principal_ray(alpha: float, beta: float) -> None:
    a, b = interop.to_deepdrr_angles(alpha, beta)
    np.testing.assert_allclose(deepdrr_ray_in_lps(a, b), detector_direction(alpha, beta), rtol=0, atol=1e-12)
    assert interop.from_deepdrr_angles(a, b) == pytest.approx((alpha, beta), abs=1e-9)


# ------------------------------------------------------------------------------------------- DiffDRR
def diffdrr_targets(sdd, height, width, delx, dely, x0, y0, reverse_x_axis, world_from_camera) -> np.ndarray:
    """DiffDRR's documented detector: rows along camera +x (delx), columns along +y (dely, negated when
    reverse_x_axis), centred for odd and even sizes, shifted by (-x0, -y0); flattened row-major."""
    h_off = 1.0 if height % 2 else 0.5
    w_off = 1.0 if width % 2 else 0.5
    t = (np.arange(-height // 2, height // 2) + h_off) * delx  # -H // 2 floors: odd sizes start lower
    s = (np.arange(-width // 2, width // 2) + w_off) * dely
    if reverse_x_axis:
        s = -s
    tt, ss = np.meshgrid(t, s, indexing="ij")
    local = np.stack([tt.reshape(-1) - x0, ss.reshape(-1) - y0, np.full(tt.size, float(sdd))], axis=-1)
    return local @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]


@pytest.mark.parametrize("reverse", [True, False])
@pytest.mark.parametrize(("height", "width"), [(6, 8), (5, 7)])
def test_diffdrr_detector_pixels_project_to_their_centres(reverse: bool, height: int, width: int) -> None:
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    world_from_camera[:3, 3] = [20.0, 500.0, -30.0]
    args = {"sdd": 1020.0, "height": height, "width": width, "delx": 2.0, "dely": 2.5, "x0": 3.0, "y0": -4.0,
            "reverse_x_axis": reverse, "world_from_camera": world_from_camera}
    cam = interop.from_diffdrr(**args)
    uv, depth = cam.project(torch.tensor(diffdrr_targets(**args), dtype=F64))
    rows, cols = pixel_centers(height, width)
    np.testing.assert_allclose(uv.numpy(), np.stack([cols + 0.5, rows + 0.5], -1), rtol=0, atol=1e-9)
    np.testing.assert_allclose(depth.numpy(), 1020.0, rtol=1e-12)
    assert (float(cam.intrinsic[0, 0]) > 0) == reverse  # without the x reversal the image is mirrored


@FAST
@given(cameras(mirrored=True), st.floats(500.0, 1500.0))
def test_diffdrr_round_trip(cam: Camera, sdd: float) -> None:
    out = interop.to_diffdrr(cam, sdd=sdd)
    assert out["sdd"] == sdd and (out["height"], out["width"]) == cam.image_size
    same_projection(interop.from_diffdrr(**out), cam)


# --------------------------------------------------------------------------------------------- ASTRA
def astra_pixel_centers(vectors: np.ndarray, h: int, w: int) -> np.ndarray:
    """ASTRA cone_vec: pixel (r, c) centre = d + (c - W/2 + 1/2) u + (r - H/2 + 1/2) v."""
    d, u, v = vectors[3:6], vectors[6:9], vectors[9:12]
    rows, cols = pixel_centers(h, w)
    return d + (cols[:, None] - w / 2 + 0.5) * u + (rows[:, None] - h / 2 + 0.5) * v


def test_astra_hand_built_vectors() -> None:
    # Source 1000 mm behind the origin on -y, detector 500 mm beyond, u = +2 mm x, v = -2 mm z.
    vectors = np.array([0.0, -1000.0, 0.0, 0.0, 500.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, -2.0])
    cam = interop.from_astra_vectors(vectors, (4, 6))
    uv, depth = cam.project(torch.tensor(astra_pixel_centers(vectors, 4, 6), dtype=F64))
    rows, cols = pixel_centers(4, 6)
    np.testing.assert_allclose(uv.numpy(), np.stack([cols + 0.5, rows + 0.5], -1), rtol=0, atol=1e-9)
    np.testing.assert_allclose(depth.numpy(), 1500.0)
    torch.testing.assert_close(cam.center, torch.tensor([0.0, -1000.0, 0.0], dtype=F64))
    assert float(cam.intrinsic[0, 0]) == pytest.approx(1500.0 / 2.0)


def test_astra_vectors_of_a_carm_pose() -> None:
    rows = interop.to_astra_vectors(POSE.camera(), sdd=POSE.sdd)
    cam = POSE.camera()
    np.testing.assert_allclose(rows[:3], cam.center.numpy(), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(rows[6:9]), 10.0)  # du = 400 / 40
    np.testing.assert_allclose(np.linalg.norm(rows[9:12]), 10.0)
    h, w = cam.image_size
    uv, _ = cam.project(torch.tensor(astra_pixel_centers(rows, h, w), dtype=F64))
    r, c = pixel_centers(h, w)
    np.testing.assert_allclose(uv.numpy(), np.stack([c + 0.5, r + 0.5], -1), rtol=0, atol=1e-9)


@FAST
@given(cameras(batch_shape=(3,), skew=True, mirrored=True), st.floats(0.2, 4.0))
def test_astra_round_trip_with_voxel_units(cam: Camera, voxel: float) -> None:
    astra_from_world = np.diag([1 / voxel, 1 / voxel, 1 / voxel, 1.0])
    astra_from_world[:3, 3] = [3.0, -2.0, 1.0]
    rows = interop.to_astra_vectors(cam, sdd=1000.0, astra_from_world=astra_from_world)
    assert rows.shape == (3, 12)
    same_projection(interop.from_astra_vectors(rows, cam.image_size, astra_from_world=astra_from_world), cam)


# --------------------------------------------------------------------------------------------- TIGRE
def zyz(angles: np.ndarray) -> np.ndarray:
    """TIGRE's eulerZYZ: Rz(a) Ry(t) Rz(p)."""
    return Rotation.from_euler("ZYZ", angles).as_matrix()


def tigre_pixel_centers(geo: dict, view: int) -> tuple[np.ndarray, np.ndarray]:
    """TIGRE's projector layout: source (DSO, 0, 0), pixel (v index i, u index j) at
    (DSO - DSD, dU (j - nU/2 + 1/2) + offU, dV (nV/2 - 1/2 - i) + offV), rotated, then minus offOrigin.
    Python TIGRE stores the detector fields as (v, u) and offOrigin as (z, y, x)."""
    nv, nu = geo["nDetector"]
    dv, du = geo["dDetector"]
    off_v, off_u = geo["offDetector"][view]
    off_origin = geo["offOrigin"][view][::-1]
    rows, cols = pixel_centers(nv, nu)
    local = np.stack([np.full(rows.size, geo["DSO"][view] - geo["DSD"][view]),
                      du * (cols - nu / 2 + 0.5) + off_u, dv * (nv / 2 - 0.5 - rows) + off_v], -1)
    r = zyz(geo["angles"][view])
    source = r @ np.array([geo["DSO"][view], 0.0, 0.0]) - off_origin
    return local @ r.T - off_origin, source


def test_tigre_pixels_project_to_their_centres() -> None:
    geo = {"DSD": np.array([1500.0, 1400.0]), "DSO": np.array([1000.0, 900.0]), "nDetector": np.array([6, 8]),
           "dDetector": np.array([2.0, 1.5]), "offDetector": np.array([[3.0, -4.0], [0.0, 5.0]]),
           "offOrigin": np.array([[10.0, -20.0, 5.0], [0.0, 0.0, 0.0]]),
           "angles": np.array([[0.4, 0.0, 0.0], [1.2, 0.5, -0.3]])}
    cam = interop.from_tigre(geo)
    assert cam.batch_shape == (2,)
    for view in range(2):
        world, source = tigre_pixel_centers(geo, view)
        uv, _ = cam[view].project(torch.tensor(world, dtype=F64))
        rows, cols = pixel_centers(6, 8)
        np.testing.assert_allclose(uv.numpy(), np.stack([cols + 0.5, rows + 0.5], -1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(cam[view].center.numpy(), source, atol=1e-9)


def test_tigre_circular_scan_with_plain_angles() -> None:
    angles = np.linspace(0, 2 * math.pi, 5, endpoint=False)
    geo = {"DSD": 1536.0, "DSO": 1000.0, "nDetector": np.array([16, 16]), "dDetector": np.array([3.2, 3.2]),
           "angles": angles}
    cam = interop.from_tigre(geo)
    # At angle 0 the source is on +x; angles turn it counter-clockwise about +z.
    np.testing.assert_allclose(cam.center[0].numpy(), [1000.0, 0.0, 0.0], atol=1e-9)
    expected = [1000 * math.cos(angles[1]), 1000 * math.sin(angles[1]), 0.0]
    np.testing.assert_allclose(cam.center[1].numpy(), expected, atol=1e-9)
    uv, _ = cam.project(torch.zeros(3, dtype=F64))
    np.testing.assert_allclose(uv.numpy(), 8.0, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.lists(carm_poses(offset=True), min_size=1, max_size=4))
def test_tigre_round_trip_of_carm_views(poses: list[CArmPose]) -> None:
    base = poses[0]
    views = [p.replace(pixels=base.pixels, detector_size=base.detector_size) for p in poses]
    cam = Camera.stack([v.camera() for v in views])
    geo = interop.to_tigre(cam, pixel_spacing=base.pixel_spacing)
    np.testing.assert_allclose(geo["DSD"], [v.sdd for v in views])
    assert tuple(geo["nDetector"]) == base.pixels
    same_projection(interop.from_tigre(geo), cam)


def test_tigre_angles_of_a_carm_orbit_hand_derived() -> None:
    # With TIGRE's frame = LPS and the isocentre at its origin, a C-arm orbit turns about z: the source
    # of AP sits on +y (TIGRE angle 90°), of LAO 90° on -x (180°), of RAO 45° at 45°.
    orbit = POSE.replace(beta=0.0, isocenter=(0.0, 0.0, 0.0), detector_offset=(0.0, 0.0))
    cam = Camera.stack([orbit.replace(alpha=a).camera() for a in (0.0, 90.0, -45.0)])
    geo = interop.to_tigre(cam, pixel_spacing=POSE.pixel_spacing)
    expected = np.radians([90.0, 180.0, 45.0])
    np.testing.assert_allclose(np.cos(geo["angles"][:, 0]), np.cos(expected), atol=1e-12)
    np.testing.assert_allclose(np.sin(geo["angles"][:, 0]), np.sin(expected), atol=1e-12)
    np.testing.assert_allclose(geo["angles"][:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(geo["DSO"], POSE.sid)
    np.testing.assert_allclose(geo["offOrigin"], 0.0, atol=1e-9)


@pytest.mark.parametrize("alpha", [0.0, 180.0, 33.0])
@pytest.mark.parametrize("beta", [0.0, 1e-7, -1e-7, 89.9999999])
def test_tigre_round_trip_at_the_gimbal_lock(alpha: float, beta: float) -> None:
    # A plain orbit (beta = 0) is TIGRE's ZYZ gimbal lock; hypothesis found the precision loss next to it.
    cam = POSE.replace(alpha=alpha, beta=beta).camera()
    same_projection(interop.from_tigre(interop.to_tigre(cam, pixel_spacing=POSE.pixel_spacing)),
                    Camera.stack([cam]))


def test_tigre_frame_round_trip() -> None:
    tigre_from_world = np.eye(4)
    tigre_from_world[:3, :3] = Rotation.from_rotvec([0.2, 0.1, -0.5]).as_matrix()
    tigre_from_world[:3, 3] = [-5.0, 7.0, 3.0]
    cam = Camera.stack([POSE.camera(), POSE.replace(alpha=120.0).camera()])
    geo = interop.to_tigre(cam, pixel_spacing=POSE.pixel_spacing, tigre_from_world=tigre_from_world)
    same_projection(interop.from_tigre(geo, tigre_from_world=tigre_from_world), cam)


# ---------------------------------------------------------------------------------------- bad input
def test_converters_reject_bad_input() -> None:
    cam = POSE.camera()
    with pytest.raises(TypeError, match="camera"):
        interop.to_opencv("camera")
    with pytest.raises(ValueError, match="R: expected shape"):
        interop.from_opencv(np.eye(3), np.eye(2), np.zeros(3), (30, 40))
    # Errors name the caller's argument (R, extrinsic), not Camera's internal camera_from_world.
    with pytest.raises(ValueError, match="R: expected a rotation"):
        interop.from_opencv(np.eye(3), 2 * np.eye(3), np.zeros(3), (30, 40))
    with pytest.raises(ValueError, match="R: expected a proper rotation"):
        interop.from_opencv(np.eye(3), -np.eye(3), np.zeros(3), (30, 40))
    with pytest.raises(ValueError, match="R, t: expected finite"):
        interop.from_opencv(np.eye(3), np.eye(3), [0.0, float("nan"), 0.0], (30, 40))
    with pytest.raises(ValueError, match="K: expected finite"):
        interop.from_opencv(np.full((3, 3), np.inf), np.eye(3), np.zeros(3), (30, 40))
    # ... and K, not Camera's intrinsic, for a matrix that is no camera matrix.
    for k, expected in ((np.diag([1.0, 1.0, 2.0]), r"K: expected last row \(0, 0, 1\)"),
                        (np.array([[1.0, 0, 0], [0.5, 1, 0], [0, 0, 1]]), "K: expected an upper-triangular"),
                        (np.diag([0.0, 1.0, 1.0]), "K: singular K")):
        with pytest.raises(ValueError, match=expected):
            interop.from_opencv(k, np.eye(3), np.zeros(3), (30, 40))
    with pytest.raises(ValueError, match="extrinsic: expected a rotation"):
        interop.from_deepdrr(np.eye(3), 2 * np.eye(4), (10, 10))
    with pytest.raises(ValueError, match="extrinsic: expected shape"):
        interop.from_deepdrr(np.eye(3), np.eye(3), (10, 10))
    with pytest.raises(ValueError, match="pixel_spacing"):
        interop.to_projection(cam, units="mm")
    with pytest.raises(ValueError, match="units"):
        interop.to_projection(cam, units="inches")
    with pytest.raises(ValueError, match="pixel_centers"):
        interop.from_projection(np.zeros((3, 4)), (30, 40), pixel_centers="corner")
    with pytest.raises(ValueError, match="projection: expected shape"):
        interop.from_projection(np.zeros((2, 4)), (30, 40))
    with pytest.raises(ValueError, match="pixel_spacing"):
        interop.from_projection(cam.projection_matrix, (30, 40), units="mm", pixel_spacing=(0.1, -1.0))
    with pytest.raises(ValueError, match="sensor_size"):
        interop.from_deepdrr(np.eye(3), np.eye(4), (0, 10))
    with pytest.raises(ValueError, match="alpha"):
        interop.to_deepdrr_angles(float("nan"), 0.0)
    with pytest.raises(ValueError, match="sdd"):
        interop.to_diffdrr(cam, sdd=-1.0)
    skewed = Camera(cam.intrinsic + torch.tensor([[0, 50.0, 0], [0, 0, 0], [0, 0, 0]], dtype=F64),
                    cam.camera_from_world, cam.image_size)
    with pytest.raises(ValueError, match="skew"):
        interop.to_diffdrr(skewed, sdd=1000.0)
    with pytest.raises(ValueError, match="camera: expected an unbatched"):
        interop.to_diffdrr(Camera.stack([cam, cam]), sdd=1000.0)
    with pytest.raises(ValueError, match="world_from_camera"):
        interop.from_diffdrr(sdd=1000.0, height=4, width=4, delx=1.0, dely=1.0, world_from_camera=np.eye(3))
    with pytest.raises(ValueError, match="delx"):
        interop.from_diffdrr(sdd=1000.0, height=4, width=4, delx=0.0, dely=1.0, world_from_camera=np.eye(4))
    with pytest.raises(ValueError, match="vectors: expected shape"):
        interop.from_astra_vectors(np.zeros(11), (4, 4))
    with pytest.raises(ValueError, match="vectors: expected a source off"):
        interop.from_astra_vectors(np.zeros(12), (4, 4))
    with pytest.raises(ValueError, match="astra_from_world"):
        interop.to_astra_vectors(cam, sdd=1000.0, astra_from_world=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="mirrored"):
        interop.to_tigre(cam.flip_u(), pixel_spacing=10.0)
    with pytest.raises(ValueError, match="pixel_spacing"):
        interop.to_tigre(cam, pixel_spacing=(10.0, 5.0))
    with pytest.raises(ValueError, match="tigre_from_world"):
        interop.to_tigre(cam, pixel_spacing=10.0, tigre_from_world=2 * np.eye(4))
    geo = {"DSD": 1500.0, "DSO": 1000.0, "nDetector": [4, 4], "dDetector": [1.0, 1.0], "angles": [0.0]}
    with pytest.raises(ValueError, match="rotDetector"):
        interop.from_tigre({**geo, "rotDetector": [0.1, 0.0, 0.0]})
    with pytest.raises(ValueError, match="DSD, DSO"):
        interop.from_tigre({**geo, "DSO": 2000.0})
    with pytest.raises(ValueError, match="missing field 'DSD'"):
        interop.from_tigre({k: v for k, v in geo.items() if k != "DSD"})
    with pytest.raises(ValueError, match="angles"):
        interop.from_tigre({**geo, "angles": np.zeros((2, 2))})


def test_converters_never_mutate_inputs() -> None:
    k, r, t = interop.to_opencv(POSE.camera())
    copies = (k.copy(), r.copy(), t.copy())
    interop.from_opencv(k, r, t, (30, 40))
    assert all(np.array_equal(a, b) for a, b in zip((k, r, t), copies))
    geo = interop.to_tigre(POSE.camera(), pixel_spacing=10.0)
    frozen = {key: np.copy(value) for key, value in geo.items() if isinstance(value, np.ndarray)}
    interop.from_tigre(geo)
    assert all(np.array_equal(geo[key], value) for key, value in frozen.items())
    rows = interop.to_astra_vectors(POSE.camera(), sdd=1000.0)
    rows_copy = rows.copy()
    interop.from_astra_vectors(rows, (30, 40))
    assert np.array_equal(rows, rows_copy)


def test_skew_free_converters_take_float32_cameras_and_drop_only_rounding():
    """A float32 camera (or a rotation accurate to 1e-7) leaves K[0, 1] of about f 1e-7 after the RQ split,
    which moves no pixel by 1e-3: TIGRE and DiffDRR take it and agree with the float64 camera; a real skew
    of 0.05 px across the image is refused."""
    cam = POSE.camera()
    single = POSE.camera(dtype=torch.float32)
    diffdrr32, diffdrr64 = interop.to_diffdrr(single, sdd=POSE.sdd), interop.to_diffdrr(cam, sdd=POSE.sdd)
    for key in ("delx", "dely"):
        assert diffdrr32[key] == pytest.approx(diffdrr64[key], rel=1e-6)
    geo32 = interop.to_tigre(single, pixel_spacing=POSE.pixel_spacing)
    geo64 = interop.to_tigre(cam, pixel_spacing=POSE.pixel_spacing)
    assert np.allclose(geo32["DSD"], geo64["DSD"], rtol=1e-6)
    h, _ = cam.image_size
    skew = 0.05 * float(cam.intrinsic[1, 1]) / h  # 0.05 px over the image
    skewed = Camera(cam.intrinsic + torch.tensor([[0, skew, 0], [0, 0, 0], [0, 0, 0]], dtype=F64),
                    cam.camera_from_world, cam.image_size)
    with pytest.raises(ValueError, match="DiffDRR has no skew"):
        interop.to_diffdrr(skewed, sdd=POSE.sdd)
    with pytest.raises(ValueError, match="TIGRE has no skew"):
        interop.to_tigre(skewed, pixel_spacing=POSE.pixel_spacing)

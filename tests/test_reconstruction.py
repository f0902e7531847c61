"""Rect, Box3D (projection against brute force), Reconstruction (sparse storage, centroid, bbox,
components) and the 2D fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.optimize import linprog

from fluorotwin.boxes import Box3D, Rect
from fluorotwin.fallback import localize_2d
from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import CArmPose
from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import EmptyReconstructionError, Reconstruction

_finite = {"allow_nan": False, "allow_infinity": False}
F64 = torch.float64


# ============================================================================================ Rect
def test_rect_measures():
    r = Rect(1, 2, 4, 8)
    assert (r.width, r.height, r.area, r.center) == (3.0, 6.0, 18.0, (2.5, 5.0))
    assert not r.is_empty
    assert Rect(1, 2, 1, 8).is_empty and Rect.empty().is_empty
    assert r.as_tuple() == (1.0, 2.0, 4.0, 8.0)


def test_rect_validation():
    with pytest.raises(ValueError, match="u1: expected u1 >= u0"):
        Rect(2, 0, 1, 1)
    with pytest.raises(ValueError, match="v1: expected v1 >= v0"):
        Rect(0, 2, 1, 1)
    with pytest.raises(ValueError, match="u0: expected a finite number"):
        Rect(float("nan"), 0, 1, 1)
    with pytest.raises(TypeError, match="v1: expected a real number"):
        Rect(0, 0, 1, "1")


def test_rect_contains_is_half_open():
    r = Rect(0, 0, 2, 3)
    uv = torch.tensor([[0.0, 0.0], [1.999, 2.999], [2.0, 1.0], [1.0, 3.0], [-0.001, 1.0], [math.nan, 1.0]])
    assert r.contains(uv).tolist() == [True, True, False, False, False, False]


def test_rect_intersection_and_iou_by_hand():
    a, b = Rect(0, 0, 2, 2), Rect(1, 1, 3, 3)
    assert a.intersection(b) == Rect(1, 1, 2, 2)
    assert a.iou(b) == pytest.approx(1 / 7)
    assert a.iou(a) == 1.0
    assert a.intersection(Rect(2, 0, 3, 1)) == Rect.empty()  # touching edges share no area
    assert a.iou(Rect(5, 5, 6, 6)) == 0.0
    assert Rect.empty().iou(Rect.empty()) == 0.0


def test_rect_expand_and_clip():
    r = Rect(2, 3, 4, 7)
    assert r.expand(1) == Rect(1, 2, 5, 8)
    assert r.expand(-0.5) == Rect(2.5, 3.5, 3.5, 6.5)
    assert r.expand(-1) == Rect.empty()  # width 2 shrunk by 2
    assert Rect.empty().expand(5) == Rect.empty()
    assert Rect(-3, -1, 10, 4).clip((3, 8)) == Rect(0, 0, 8, 3)
    assert Rect(9, 0, 12, 2).clip((3, 8)) == Rect.empty()


@pytest.mark.parametrize(
    "rect",
    [Rect(0.5, 1.2, 2.0, 3.7), Rect(1, 1, 3, 3), Rect(-2.5, -0.5, 1.5, 0.25), Rect(3.9, 4.1, 9.5, 9.0)],
)
def test_rect_to_slices_against_pixel_overlap(rect):
    h, w = 6, 7
    rows, cols = rect.to_slices((h, w))
    covered = torch.zeros(h, w, dtype=torch.bool)
    covered[rows, cols] = True
    # Reference: pixel (r, c) overlaps the rectangle with positive area.
    expected = torch.zeros(h, w, dtype=torch.bool)
    for r in range(h):
        for c in range(w):
            du = min(c + 1, rect.u1) - max(c, rect.u0)
            dv = min(r + 1, rect.v1) - max(r, rect.v0)
            expected[r, c] = du > 0 and dv > 0
    assert torch.equal(covered, expected)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.sampled_from([-3.0, -0.5, 0.0, 0.25, 1.0, 2.5, 3.0, 5.75, 6.0, 7.0, 9.5]), min_size=4,
                max_size=4), st.booleans())
def test_rect_to_slices_and_clip_cover_exactly_the_overlapping_pixels(edges, with_size):
    # Edges on and between pixel boundaries, inside and outside a 6 x 7 image.
    u0, u1 = sorted(edges[:2])
    v0, v1 = sorted(edges[2:])
    rect, (h, w) = Rect(u0, v0, u1, v1), (6, 7)
    rows, cols = rect.to_slices((h, w) if with_size else None)
    covered = torch.zeros(h + 10, w + 10, dtype=torch.bool)  # room for slices past the image
    covered[rows, cols] = True
    expected = torch.zeros_like(covered)
    for r in range(h + 10):
        for c in range(w + 10):
            # Pixel (r, c) covers [c, c + 1) x [r, r + 1): it overlaps the rectangle with positive area.
            inside_image = r < h and c < w
            if (min(c + 1, u1) - max(c, u0)) > 0 and (min(r + 1, v1) - max(r, v0)) > 0:
                expected[r, c] = inside_image or not with_size
    assert torch.equal(covered, expected)
    clipped = rect.clip((h, w))
    reference = (max(u0, 0.0), max(v0, 0.0), min(u1, float(w)), min(v1, float(h)))
    if reference[2] > reference[0] and reference[3] > reference[1]:
        assert clipped.as_tuple() == reference
    else:
        assert clipped == Rect.empty()


def test_rect_to_slices_without_image_size_and_empty():
    assert Rect(-1.5, 2.2, 3.0, 4.0).to_slices() == (slice(2, 4), slice(0, 3))
    assert Rect.empty().to_slices() == (slice(0, 0), slice(0, 0))


def test_rect_from_mask():
    mask = torch.zeros(5, 6, dtype=torch.bool)
    mask[1, 2] = mask[3, 4] = True
    assert Rect.from_mask(mask) == Rect(2, 1, 5, 4)
    assert Rect.from_mask(torch.zeros(3, 3, dtype=torch.bool)) == Rect.empty()
    with pytest.raises(TypeError, match="mask: expected a"):
        Rect.from_mask(torch.zeros(3, 3))


# ============================================================================================ Box3D
def test_box_measures_and_corners():
    box = Box3D([0, 1, 2], [2, 4, 3])
    assert box.size.tolist() == [2, 3, 1]
    assert box.center.tolist() == [1, 2.5, 2.5]
    assert box.volume == 6.0
    corners = box.corners()
    assert corners.shape == (8, 3) and corners.dtype == F64
    assert corners[0].tolist() == [0, 1, 2] and corners[7].tolist() == [2, 4, 3]
    assert corners[4].tolist() == [2, 1, 2] and corners[2].tolist() == [0, 4, 2]
    assert corners[1].tolist() == [0, 1, 3]
    assert len({tuple(c) for c in corners.tolist()}) == 8
    assert Box3D([0, 0, 0], [1, 0, 1]).is_empty and not box.is_empty


def test_box_validation():
    with pytest.raises(ValueError, match="hi: expected every coordinate >= lo"):
        Box3D([0, 0, 0], [1, -1, 1])
    with pytest.raises(ValueError, match=r"lo: expected shape \(3,\)"):
        Box3D([0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="hi: expected finite values"):
        Box3D([0, 0, 0], [1, float("inf"), 1])


def test_box_contains_is_closed():
    box = Box3D([0, 0, 0], [1, 2, 3])
    pts = torch.tensor([[0, 0, 0], [1, 2, 3], [0.5, 1, 1.5], [1.0001, 1, 1], [0.5, -0.1, 1]], dtype=F64)
    assert box.contains(pts).tolist() == [True, True, True, False, False]
    assert box.contains(pts.float().reshape(5, 1, 3)).shape == (5, 1)


def test_box_algebra_by_hand():
    a, b = Box3D([0, 0, 0], [2, 2, 2]), Box3D([1, 1, 1], [3, 3, 3])
    inter = a.intersection(b)
    assert inter.lo.tolist() == [1, 1, 1] and inter.hi.tolist() == [2, 2, 2]
    assert a.iou(b) == pytest.approx(1 / 15)
    far = Box3D([5, 0, 0], [6, 1, 1])
    assert a.intersection(far).is_empty and a.iou(far) == 0.0
    grown = a.expand(1)
    assert grown.lo.tolist() == [-1, -1, -1] and grown.hi.tolist() == [3, 3, 3]
    per_axis = a.expand([1, 0, -0.5])
    assert per_axis.lo.tolist() == [-1, 0, 0.5] and per_axis.hi.tolist() == [3, 2, 1.5]
    collapsed = a.expand([0, 0, -3])
    assert collapsed.is_empty and collapsed.lo.tolist() == [0, 0, 1] and collapsed.hi.tolist() == [2, 2, 1]
    assert Box3D.from_points([[1, 5, 0], [2, -1, 3]]).lo.tolist() == [1, -1, 0]


POSE = CArmPose(sid=500.0, sdd=1000.0, detector_size=(320.0, 320.0), pixels=(64, 64))


def test_project_cube_at_isocentre_by_hand():
    # AP view, source at (0, 500, 0) looking along -y: the face nearest the source, at depth 500 - 50,
    # bounds the image: half-width = f/du * 50 / 450 pixels with f/du = 1000 mm / 5 mm = 200.
    camera = POSE.camera()
    box = Box3D([-50, -50, -50], [50, 50, 50])
    half = 200.0 * 50.0 / 450.0
    rect = box.project(camera)
    assert rect.as_tuple() == pytest.approx((32 - half, 32 - half, 32 + half, 32 + half), abs=1e-9)


def test_project_offset_box_by_hand():
    # AP view: source at (0, 500, 0) (posterior), camera z = (0, -1, 0), x = (-1, 0, 0), y = (0, 0, -1);
    # so depth = 500 - y, u = 32 - 200 x / depth, v = 32 - 200 z / depth. A box with x in [10, 30],
    # y in [-20, 0], z in [20, 40] has depths in [500, 520].
    camera = POSE.camera()
    box = Box3D([10, -20, 20], [30, 0, 40])
    # u is least for the largest x / depth (30 / 500) and greatest for the smallest (10 / 520); v alike.
    u0 = 32 + 200 * (-30) / 500
    u1 = 32 + 200 * (-10) / 520
    v0 = 32 + 200 * (-40) / 500
    v1 = 32 + 200 * (-20) / 520
    assert box.project(camera).as_tuple() == pytest.approx((u0, v0, u1, v1), abs=1e-9)


def test_project_special_cases():
    camera = POSE.camera()  # source at (0, 500, 0), looking along -y
    assert Box3D([-10, 600, -10], [10, 700, 10]).project(camera) == Rect.empty()  # behind the source
    assert Box3D([-10, 490, -10], [10, 510, 10]).project(camera) == Rect(0, 0, 64, 64)  # source inside
    assert Box3D([2000, -10, -10], [2100, 10, 10]).project(camera) == Rect.empty()  # off the detector
    assert Box3D([0, 0, 0], [10, 10, 0]).project(camera) == Rect.empty()  # empty box
    # Straddling the source plane on one side: x in [5, 50] (the u < 32 half) from y = 400 to 600.
    rect = Box3D([5, 400, -10], [50, 600, 10]).project(camera)
    assert rect.u0 == 0.0 and rect.u1 == pytest.approx(32 - 200 * 5 / 100)
    assert rect.v0 == 0.0 and rect.v1 == 64.0
    # Straddling, with the corners in front (y = -300, depth 800) projecting inside the image to
    # u in [19.5, 30.75], v in [29.5, 34.5]: the part just in front of the source reaches the borders.
    rect = Box3D([5, -300, -10], [50, 600, 10]).project(camera)
    assert rect.as_tuple() == pytest.approx((0.0, 0.0, 32 - 200 * 5 / 800, 64.0))


def test_project_mirrored_camera_mirrors_the_rect():
    camera = POSE.replace(alpha=20, beta=-10).camera()
    box = Box3D([-40, -30, 10], [20, 60, 90])
    rect, mirrored = box.project(camera), box.project(camera.flip_u())
    assert mirrored.as_tuple() == pytest.approx((64 - rect.u1, rect.v0, 64 - rect.u0, rect.v1), abs=1e-9)


def test_project_validation():
    with pytest.raises(TypeError, match="camera: expected a Camera"):
        Box3D([0, 0, 0], [1, 1, 1]).project("AP")
    batch = Camera.stack([POSE.camera(), POSE.camera()])
    with pytest.raises(ValueError, match="camera: expected an unbatched Camera"):
        Box3D([0, 0, 0], [1, 1, 1]).project(batch)


def visible_rect_lp(box: Box3D, camera: Camera, min_depth: float = 1e-3) -> Rect:
    """Reference, written independently of `Box3D.project`: the extremes of u and v over the points x of
    the box with depth >= `min_depth` (mm) whose pixel lies in [0, W] x [0, H], as four linear programs.

    With x' = x - source, (u, v) = (h0 / h2, h1 / h2) for h = K R x' is linear-fractional; the
    Charnes-Cooper substitution y = x' s, s = 1 / h2 makes it linear: minimize ±(K R y)_0 (or _1) subject
    to (K R y)_2 = 1, s (lo - source) <= y <= s (hi - source), 0 <= (K R y)_0 <= W, 0 <= (K R y)_1 <= H,
    0 <= s <= 1 / min_depth. (The kernel's near plane is at 1 µm; the LP is better conditioned at 1e-3
    mm, which moves nothing on the image unless a ray meets the box only within 1e-3 mm of the source.)
    """
    h, w = camera.image_size
    m = (camera.intrinsic.to(F64) @ camera.rotation.to(F64)).numpy()
    source = camera.center.to(F64).numpy()
    lo, hi = box.lo.numpy() - source, box.hi.numpy() - source
    a_ub, b_ub = [], []
    for d in range(3):
        a_ub.append(np.eye(4)[d] - hi[d] * np.eye(4)[3])  # y_d <= s hi_d
        a_ub.append(lo[d] * np.eye(4)[3] - np.eye(4)[d])  # s lo_d <= y_d
        b_ub += [0.0, 0.0]
    rows = np.concatenate([m, np.zeros((3, 1))], 1)  # z = (y, s) -> h
    for axis, size in ((0, w), (1, h)):
        a_ub += [-rows[axis], rows[axis]]
        b_ub += [0.0, float(size)]
    bounds = [(None, None)] * 3 + [(0.0, 1.0 / min_depth)]
    extremes = []
    for axis, sign in ((0, 1.0), (1, 1.0), (0, -1.0), (1, -1.0)):
        for method in ("highs", "highs-ipm", "highs-ds"):
            res = linprog(sign * rows[axis], A_ub=np.array(a_ub), b_ub=b_ub, A_eq=rows[2:3], b_eq=[1.0],
                          bounds=bounds, method=method)
            if res.status != 4:  # 4: numerical difficulties (seen with the source on a face): try another
                break
        if res.status == 2:  # infeasible: nothing of the box is visible
            return Rect.empty()
        # No solver settling a degenerate case (the source on a face, a visible part of no area) says
        # nothing about the kernel: let hypothesis draw another scene.
        if res.status != 0:
            assume(False)
        extremes.append(sign * res.fun)
    u0, v0, u1, v1 = extremes
    return Rect(u0, v0, max(u0, u1), max(v0, v1))


def ray_hits(box: Box3D, camera: Camera, uv: np.ndarray) -> np.ndarray:
    """(n,) bool: the ray from the source through each pixel position meets the box at a depth of at least
    1 µm, the rule `Box3D.project` documents (slab method, in numpy from K and camera_from_world alone; the
    directions have camera depth 1 per unit of t, so t is the depth)."""
    k = camera.intrinsic.to(F64).numpy()
    e = camera.camera_from_world.to(F64).numpy()
    rotation, translation = e[:3, :3], e[:3, 3]
    source = -rotation.T @ translation
    directions = np.linalg.solve(k, np.concatenate([uv, np.ones((len(uv), 1))], 1).T).T @ rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (box.lo.numpy() - source) / directions
        t2 = (box.hi.numpy() - source) / directions
    inside_slab = (source >= box.lo.numpy()) & (source <= box.hi.numpy())
    # A direction parallel to a slab: all t if the source is within it, none otherwise.
    t_min = np.where(directions == 0, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    t_max = np.where(directions == 0, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    near, far = t_min.max(1), t_max.min(1)
    # A source on the box's surface touches it at depth 0 along every ray: only depths >= 1 µm count.
    return far >= np.maximum(near, 1e-3)


@st.composite
def box_and_camera(draw):
    """Random pinhole cameras (non-square images, anisotropic pixels, off-centre principal points, skew,
    mirrored u and/or v) and boxes in front of, around, across and behind the source."""
    h, w = draw(st.integers(8, 40)), draw(st.integers(8, 40))
    source = np.array(draw(st.lists(st.floats(-300, 300, **_finite), min_size=3, max_size=3)))
    target = np.array(draw(st.lists(st.floats(-50, 50, **_finite), min_size=3, max_size=3)))
    if np.linalg.norm(target - source) < 50:
        target = source + np.array([0.0, -100.0, 0.0])
    up = np.array(draw(st.sampled_from([(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.3, -0.5, 0.8)])))
    direction = (target - source) / np.linalg.norm(target - source)
    if abs(direction @ up) / np.linalg.norm(up) > 0.95:
        up = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    fu, fv = draw(st.floats(60, 250)), draw(st.floats(60, 250))
    fu *= draw(st.sampled_from([1.0, -1.0]))
    fv *= draw(st.sampled_from([1.0, -1.0]))
    cu, cv = draw(st.floats(-0.3, 1.3)) * w, draw(st.floats(-0.3, 1.3)) * h
    skew = draw(st.sampled_from([0.0, 0.0, 7.5]))
    k = [[fu, skew, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]]
    camera = Camera.look_at(source, target, up, image_size=(h, w), intrinsic=k)
    center = source + np.array(draw(st.lists(st.floats(-250, 250, **_finite), min_size=3, max_size=3)))
    size = np.array(draw(st.lists(st.floats(5, 400, **_finite), min_size=3, max_size=3)))
    return Box3D(center - size / 2, center + size / 2), camera


@settings(max_examples=70, deadline=None)
@given(box_and_camera())
def test_project_against_linear_programs_and_ray_casting(scene):
    box, camera = scene
    rect = box.project(camera)
    expected = visible_rect_lp(box, camera)
    if expected.is_empty:
        assert rect.is_empty
    elif rect.is_empty:
        # Only a visible part of no area (a face touching the frustum) may give an empty rectangle.
        assert expected.area < 1e-6
    else:
        assert rect.as_tuple() == pytest.approx(expected.as_tuple(), abs=1e-5)
    # Dense ray casting through the image (4 x 4 rays a pixel): every ray that meets the box passes
    # through the rectangle, and the rays that meet it reach the rectangle's edges to within a sample.
    h, w = camera.image_size
    step = 0.25
    u, v = np.meshgrid(np.arange(0.125, w, step), np.arange(0.125, h, step), indexing="xy")
    uv = np.stack([u.ravel(), v.ravel()], 1)
    hits = uv[ray_hits(box, camera, uv)]
    if hits.shape[0]:
        assert not rect.is_empty
        assert bool(rect.expand(1e-6).contains(torch.from_numpy(hits)).all())


def test_project_oblique_band_that_misses_the_image():
    # AP camera rolled by 45°: at the isocentre plane the image is the diamond |x| + |z| < 80 √2 ≈ 113 mm.
    # A long thin box along x at z ~ 120 mm projects to a diagonal band beside the diamond's top corner:
    # the band's own bounding rectangle overlaps the image, but no ray of the image meets the box.
    camera = Camera.look_at((0.0, 500.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 1.0), image_size=(64, 64),
                            sdd=1000.0, pixel_spacing=5.0)
    u, v = np.meshgrid(np.arange(0.125, 64, 0.25), np.arange(0.125, 64, 0.25))
    rays = np.stack([u.ravel(), v.ravel()], 1)
    box = Box3D([-300.0, -2.0, 118.0], [300.0, 2.0, 122.0])
    uv, _ = camera.project(box.corners())
    lo, hi = uv.min(0).values, uv.max(0).values
    assert Rect(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])).clip((64, 64)).area > 100
    assert not ray_hits(box, camera, rays).any()
    assert box.project(camera) == Rect.empty()
    # Lowered to cross the corner, its visible part is a small triangle there.
    box = Box3D([-300.0, -2.0, 104.0], [300.0, 2.0, 108.0])
    rect = box.project(camera)
    hits = rays[ray_hits(box, camera, rays)]
    assert hits.shape[0] > 0 and 0 < rect.area < 0.05 * 64 * 64
    assert bool(rect.contains(torch.from_numpy(hits)).all())
    assert rect.as_tuple() == pytest.approx(visible_rect_lp(box, camera).as_tuple(), abs=1e-6)


def test_project_straddling_box_reaches_the_border_by_its_clipped_edges():
    # Lateral view (source at x = -500, looking along +x). The box's corners in front (depth 800) project
    # inside the image, so its reach to the borders comes from the part just in front of the source.
    camera = POSE.replace(alpha=90).camera()
    box = Box3D([-600.0, 5.0, -10.0], [300.0, 50.0, 25.0])
    uv, depth = camera.project(box.corners())
    assert bool((depth < 0).any()) and bool(camera.contains(uv[depth > 0]).all())
    rect = box.project(camera)
    assert rect.as_tuple() == pytest.approx(visible_rect_lp(box, camera).as_tuple(), abs=1e-6)
    assert 0.0 in rect.as_tuple() or 64.0 in rect.as_tuple()


# ============================================================================================ Reconstruction
def small_grid() -> VoxelGrid:
    affine = torch.eye(4, dtype=F64)
    affine[:3, :3] = torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    affine[:3, 3] = torch.tensor([10.0, 20.0, 30.0], dtype=F64)
    return VoxelGrid((4, 5, 6), affine)


def flat(grid: VoxelGrid, ijk: list[tuple[int, int, int]]) -> torch.Tensor:
    _, nj, nk = grid.shape
    return torch.tensor(sorted(i * nj * nk + j * nk + k for i, j, k in ijk), dtype=torch.int64)


def test_reconstruction_basics_by_hand():
    grid = small_grid()
    voxels = flat(grid, [(0, 0, 0), (2, 1, 0), (3, 4, 5)])
    values = torch.tensor([0.6, 0.9, 0.75], dtype=torch.float32)
    rec = Reconstruction(grid, voxels, values, prompt="liver", view_ids=[3, 1])
    assert rec.count == 3 and not rec.is_empty and rec.view_ids == (3, 1)
    assert "mask" not in rec.__dict__  # dense volumes are built lazily
    assert rec.indices.tolist() == [[0, 0, 0], [2, 1, 0], [3, 4, 5]]
    assert rec.points.tolist() == [[10, 20, 30], [12, 22, 30], [13, 28, 45]]
    mask = rec.mask
    assert mask.shape == (4, 5, 6) and mask.dtype == torch.bool and int(mask.sum()) == 3
    assert bool(mask[2, 1, 0]) and bool(mask[3, 4, 5]) and not bool(mask[1, 1, 1])
    score = rec.score
    assert score.dtype == torch.float32 and float(score[2, 1, 0]) == pytest.approx(0.9)
    assert float(score.sum()) == pytest.approx(2.25)
    assert rec.centroid.tolist() == pytest.approx([35 / 3, 70 / 3, 35])
    weights = [0.6, 0.9, 0.75]
    expected = [
        sum(w * p for w, p in zip(weights, axis)) / sum(weights)
        for axis in ([10, 12, 13], [20, 22, 28], [30, 30, 45])
    ]
    assert rec.weighted_centroid.tolist() == pytest.approx(expected, rel=1e-6)
    box = rec.bbox
    assert box.lo.tolist() == [9.5, 19.0, 28.5] and box.hi.tolist() == [13.5, 29.0, 46.5]
    assert rec.to("cpu").voxels.equal(rec.voxels) and rec.device.type == "cpu"


def test_empty_reconstruction():
    grid = small_grid()
    rec = Reconstruction(grid, torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.float32))
    assert rec.count == 0 and rec.is_empty and not bool(rec.mask.any())
    assert rec.points.shape == (0, 3)
    for name in ("centroid", "weighted_centroid", "bbox"):
        with pytest.raises(EmptyReconstructionError, match=f"{name}: the reconstruction holds no voxel"):
            getattr(rec, name)
    assert issubclass(EmptyReconstructionError, ValueError)
    assert rec.components() == [] and rec.largest_component().is_empty


@pytest.mark.parametrize(
    ("voxels", "values", "match"),
    [
        (torch.tensor([1, 2], dtype=torch.int32), torch.ones(2), "voxels: expected a .N,. torch.int64"),
        (torch.tensor([[1, 2]]), torch.ones(2), "voxels: expected a .N,. torch.int64"),
        (torch.tensor([1, 2]), torch.ones(2, dtype=F64), "values: expected a .N,. torch.float32"),
        (torch.tensor([1, 2]), torch.ones(3), r"values: expected shape \(2,\) to match voxels"),
        (torch.tensor([2, 1]), torch.ones(2), "voxels: expected strictly increasing"),
        (torch.tensor([1, 1]), torch.ones(2), "voxels: expected strictly increasing"),
        (torch.tensor([-1, 3]), torch.ones(2), r"voxels: expected indices in \[0, 120\)"),
        (torch.tensor([3, 120]), torch.ones(2), r"voxels: expected indices in \[0, 120\)"),
        (torch.tensor([3, 4]), torch.tensor([0.5, 1.5]), r"values: expected scores in \[0, 1\]"),
        (torch.tensor([3, 4]), torch.tensor([0.5, float("nan")]), r"values: expected scores in \[0, 1\]"),
    ],
)
def test_reconstruction_validation(voxels, values, match):
    with pytest.raises(ValueError, match=match):
        Reconstruction(small_grid(), voxels, values)


def test_reconstruction_validation_types():
    with pytest.raises(TypeError, match="grid: expected a VoxelGrid"):
        Reconstruction((4, 5, 6), torch.tensor([1]), torch.ones(1))
    with pytest.raises(TypeError, match="prompt: expected a str"):
        Reconstruction(small_grid(), torch.tensor([1]), torch.ones(1), prompt=3)
    with pytest.raises(TypeError):
        Reconstruction(small_grid(), torch.tensor([1]), torch.ones(1), "liver")  # prompt is keyword-only


def test_bbox_on_an_oblique_grid_against_voxel_corners():
    angle = math.radians(30)
    affine = torch.eye(4, dtype=F64)
    rotation = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                             [0, 0, 1]], dtype=F64)
    affine[:3, :3] = rotation @ torch.diag(torch.tensor([2.0, 1.0, 3.0], dtype=F64))
    affine[:3, 3] = torch.tensor([5.0, -7.0, 1.0])
    grid = VoxelGrid((6, 7, 5), affine)
    rng = np.random.default_rng(0)
    voxels = torch.from_numpy(np.sort(rng.choice(grid.num_voxels, 9, replace=False)))
    rec = Reconstruction(grid, voxels, torch.ones(9))
    half = (-0.5, 0.5)
    offsets = torch.tensor([[a, b, c] for a in half for b in half for c in half], dtype=F64)
    corners = grid.index_to_world(rec.indices.to(F64)[:, None, :] + offsets).reshape(-1, 3)
    assert rec.bbox.lo.tolist() == pytest.approx(corners.min(0).values.tolist(), abs=1e-9)
    assert rec.bbox.hi.tolist() == pytest.approx(corners.max(0).values.tolist(), abs=1e-9)


def test_components_against_scipy_on_the_full_grid():
    grid = VoxelGrid((12, 10, 9), torch.eye(4, dtype=F64))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[1:4, 1:4, 1:4] = True  # 27 voxels
    mask[4, 4, 4] = True  # touches the cube only at a corner
    mask[8:11, 6:8, 2:7] = True  # 30 voxels
    mask[6, 0, 8] = True  # isolated
    rec = Reconstruction.from_mask(grid, mask, prompt="p")
    for connectivity, rank in ((6, 1), (18, 2), (26, 3)):
        labels, n = ndimage.label(mask.numpy(), structure=ndimage.generate_binary_structure(3, rank))
        expected = sorted(np.bincount(labels.ravel())[1:].tolist(), reverse=True)
        parts = rec.components(connectivity)
        assert [p.count for p in parts] == expected and len(parts) == n
        union = torch.zeros(grid.shape, dtype=torch.bool)
        for p in parts:
            assert not bool((union & p.mask).any())
            union |= p.mask
            assert p.prompt == "p"
            assert len(np.unique(labels[p.mask.numpy()])) == 1  # each part is one scipy component
        assert torch.equal(union, mask)
    assert rec.largest_component(6).count == 30
    assert rec.largest_component(26).count == 30
    assert [p.count for p in rec.components(26)] == [30, 28, 1]


def test_largest_component_tie_takes_the_first_voxel():
    grid = VoxelGrid((6, 3, 3), torch.eye(4, dtype=F64))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[4:6, 0, 0] = True
    mask[0:2, 2, 2] = True
    rec = Reconstruction.from_mask(grid, mask)
    assert rec.largest_component().indices.tolist() == [[0, 2, 2], [1, 2, 2]]
    with pytest.raises(ValueError, match="connectivity: expected 6, 18 or 26"):
        rec.components(8)
    with pytest.raises(ValueError, match="connectivity: expected 6, 18 or 26"):
        rec.largest_component(True)


def test_components_keep_values():
    grid = VoxelGrid((5, 1, 1), torch.eye(4, dtype=F64))
    rec = Reconstruction(grid, torch.tensor([0, 1, 3]), torch.tensor([0.6, 0.7, 0.8]))
    big, small = rec.components()
    assert big.values.tolist() == pytest.approx([0.6, 0.7]) and small.values.tolist() == pytest.approx([0.8])


def test_filter_forms():
    grid = small_grid()
    rec = Reconstruction(grid, flat(grid, [(0, 0, 0), (2, 1, 0), (3, 4, 5)]), torch.tensor([0.6, 0.9, 0.75]))
    region = torch.zeros(grid.shape, dtype=torch.bool)
    region[2:] = True
    assert rec.filter(region).indices.tolist() == [[2, 1, 0], [3, 4, 5]]
    assert rec.filter(torch.tensor([True, False, True])).values.tolist() == pytest.approx([0.6, 0.75])
    keep = torch.tensor([int(rec.voxels[2]), 7, int(rec.voxels[2])])
    assert rec.filter(keep).voxels.tolist() == [int(rec.voxels[2])]
    with pytest.raises(ValueError, match="selection: expected a bool tensor of grid shape"):
        rec.filter(torch.tensor([True, False]))
    with pytest.raises(TypeError, match="selection: expected a bool or int64 tensor"):
        rec.filter([0, 1])


def test_from_mask_round_trip():
    grid = small_grid()
    generator = torch.Generator().manual_seed(0)
    mask = torch.rand(grid.shape, generator=generator) > 0.7
    score = torch.rand(grid.shape, generator=generator, dtype=F64)
    rec = Reconstruction.from_mask(grid, mask, score)
    assert torch.equal(rec.mask, mask)
    assert torch.allclose(rec.score, torch.where(mask, score, 0).float())
    assert rec.centroid.tolist() == pytest.approx(grid.centers(dtype=F64)[mask].mean(0).tolist())
    with pytest.raises(ValueError, match="mask: expected a bool tensor of grid shape"):
        Reconstruction.from_mask(grid, mask[:2])


# ============================================================================================ localize_2d
def test_localize_2d_by_hand():
    pose = POSE.replace(isocenter=(10.0, 20.0, 30.0))
    camera = pose.camera()
    logits = torch.full((64, 64), -3.0)
    logits[10:14, 40:42] = 2.0  # rows 10-13, columns 40-41
    logits[20, 30] = 0.5
    out = localize_2d(logits, camera, pose.isocenter)
    assert out.count == 9 and not out.is_empty
    assert out.rect == Rect(30, 10, 42, 21)
    # The library's one 2D centroid: positive pixels weighted by their probability (fluorotwin.pixels).
    a, b = 1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(-0.5))
    expected_uv = [(8 * a * 41.0 + b * 30.5) / (8 * a + b),
                   (2 * a * (10.5 + 11.5 + 12.5 + 13.5) + b * 20.5) / (8 * a + b)]
    assert out.centroid_uv.tolist() == pytest.approx(expected_uv, abs=1e-12)
    point = out.point
    # On the plane through the isocentre parallel to the detector, and on the centroid's ray.
    assert float((point - torch.tensor(pose.isocenter, dtype=F64)) @ camera.principal_axis) == pytest.approx(
        0, abs=1e-9
    )
    uv, _ = camera.project(point)
    assert uv.tolist() == pytest.approx(expected_uv, abs=1e-9)
    # AP view: the isocentre plane is y = 20, and pixel offsets scale by SID / (f/du) = 500 / 200 mm.
    assert point.tolist() == pytest.approx(
        [10 - (expected_uv[0] - 32) * 2.5, 20.0, 30 - (expected_uv[1] - 32) * 2.5], abs=1e-9
    )


def test_localize_2d_empty_mask():
    camera = POSE.camera()
    out = localize_2d(torch.zeros(64, 64), camera, (0.0, 0.0, 0.0))  # logit 0 is not positive
    assert out.count == 0 and out.is_empty and out.rect == Rect.empty()
    with pytest.raises(EmptyReconstructionError, match="centroid_uv: the mask has no positive pixel"):
        _ = out.centroid_uv
    with pytest.raises(EmptyReconstructionError, match="point: the mask has no positive pixel"):
        _ = out.point
    # Built by hand, an empty result cannot carry a point, nor a non-empty one lack it.
    from fluorotwin.reconstruction import Fallback2D

    point, uv = torch.zeros(3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    for count, centroid, at in ((0, uv, point), (0, None, point), (5, None, None), (5, uv, None)):
        with pytest.raises(ValueError, match=f"count: {count} positive pixels needs centroid_uv and point"):
            Fallback2D(Rect.empty(), count, centroid, at, camera, out.isocenter)
    for count in (-1, True, 2.0):
        with pytest.raises(ValueError, match="count: expected an int >= 0"):
            Fallback2D(Rect.empty(), count, None, None, camera, out.isocenter)


def test_localize_2d_validation():
    camera = POSE.camera()
    with pytest.raises(ValueError, match=r"logits: expected shape \(H, W\) = \(64, 64\)"):
        localize_2d(torch.zeros(32, 32), camera, (0, 0, 0))
    bad = torch.zeros(64, 64)
    bad[3, 3] = float("nan")
    with pytest.raises(ValueError, match="logits: expected finite values"):
        localize_2d(bad, camera, (0, 0, 0))
    with pytest.raises(ValueError, match="isocenter: expected a point in front of the source"):
        localize_2d(torch.zeros(64, 64), camera, (0, 900, 0))
    with pytest.raises(ValueError, match=r"isocenter: expected shape \(3,\)"):
        localize_2d(torch.zeros(64, 64), camera, (0, 0))
    with pytest.raises(ValueError, match=r"logits: expected a \(H, W\) floating tensor"):
        localize_2d(torch.zeros(64, 64, dtype=torch.int64), camera, (0, 0, 0))


# ============================================================================================ CUDA
@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_reconstruction_on_cuda_matches_cpu():
    grid = VoxelGrid((12, 10, 9), torch.eye(4, dtype=F64))
    generator = torch.Generator().manual_seed(1)
    mask = torch.rand(grid.shape, generator=generator) > 0.8
    score = torch.rand(grid.shape, generator=generator)
    cpu = Reconstruction.from_mask(grid, mask, score)
    gpu = cpu.to("cuda")
    assert gpu.device.type == "cuda" and gpu.mask.device.type == "cuda"
    assert torch.equal(gpu.mask.cpu(), cpu.mask) and torch.equal(gpu.score.cpu(), cpu.score)
    assert torch.allclose(gpu.points.cpu(), cpu.points) and torch.allclose(gpu.centroid.cpu(), cpu.centroid)
    assert torch.allclose(gpu.bbox.lo.cpu(), cpu.bbox.lo) and torch.allclose(gpu.bbox.hi.cpu(), cpu.bbox.hi)
    assert [c.count for c in gpu.components()] == [c.count for c in cpu.components()]
    assert torch.equal(gpu.largest_component().voxels.cpu(), cpu.largest_component().voxels)
    logits = torch.randn(64, 64, generator=generator)
    out_cpu = localize_2d(logits, POSE.camera(), (0.0, 0.0, 0.0))
    out_gpu = localize_2d(logits.cuda(), POSE.camera(device="cuda"), (0.0, 0.0, 0.0))
    assert out_gpu.rect == out_cpu.rect and torch.allclose(out_gpu.point.cpu(), out_cpu.point)
    box = Box3D([-40.0, -30.0, 10.0], [20.0, 60.0, 90.0])
    camera = POSE.replace(alpha=20, beta=-10).camera()
    assert box.to("cuda").project(camera.to("cuda")) == box.project(camera)


@settings(max_examples=40, deadline=None)
@given(box_and_camera(), st.integers(0, 2**32 - 1), st.floats(100, 900), st.floats(-0.9, 0.9))
def test_localize_2d_against_a_linear_solve(scene, seed, distance, spread):
    # Reference written differently from `localize_2d` (no rays): the 3D point X solves the three linear
    # equations (u P_2 - P_0) (X, 1) = 0, (v P_2 - P_1) (X, 1) = 0 (it projects to the centroid) and
    # n . X = n . isocentre (it lies on the plane parallel to the detector, n the principal axis).
    _, camera = scene
    h, w = camera.image_size
    rng = np.random.default_rng(seed)
    logits = torch.from_numpy(rng.normal(size=(h, w)) - 1.5 * (1 - spread))
    before = logits.clone()
    source = camera.center.numpy()
    normal = camera.principal_axis.numpy()
    isocenter = source + distance * normal + rng.normal(size=3) * 50.0
    assume(float(normal @ (isocenter - source)) > 1.0)
    out = localize_2d(logits, camera, isocenter)
    assert torch.equal(logits, before)
    rows, cols = np.nonzero(logits.numpy() > 0)
    assert out.count == rows.size
    if rows.size == 0:
        assert out.rect == Rect.empty()
        return
    assert out.rect == Rect(cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
    weight = 1 / (1 + np.exp(-logits.numpy()[rows, cols]))  # positive pixels weighted by probability
    u, v = np.average(cols + 0.5, weights=weight), np.average(rows + 0.5, weights=weight)
    assert out.centroid_uv.tolist() == pytest.approx([u, v], abs=1e-9)
    p = camera.projection_matrix.numpy()
    a = np.stack([u * p[2, :3] - p[0, :3], v * p[2, :3] - p[1, :3], normal])
    b = np.array([p[0, 3] - u * p[2, 3], p[1, 3] - v * p[2, 3], normal @ isocenter])
    expected = np.linalg.solve(a, b)
    assert out.point.tolist() == pytest.approx(expected.tolist(), abs=1e-6 * max(1.0, np.abs(expected).max()))
    assert float(normal @ (expected - source)) > 0  # in front of the source, not its mirror image


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_components_on_random_masks_match_scipy_on_the_whole_grid(seed):
    # Sparse random voxels, with many at the grid's faces, edges and corners so that the bounding
    # sub-volume the labelling runs on is cut right at kept voxels; the reference labels the whole grid.
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((7, 9, 8), torch.eye(4, dtype=F64))
    dense = rng.random(grid.shape) < 0.12
    dense[0, rng.integers(9), rng.integers(8)] = dense[-1, rng.integers(9), rng.integers(8)] = True
    dense[rng.integers(7), 0, 0] = dense[rng.integers(7), -1, -1] = True
    rec = Reconstruction.from_mask(grid, torch.from_numpy(dense))
    flat_index = np.arange(grid.num_voxels).reshape(grid.shape)
    for connectivity, rank in ((6, 1), (18, 2), (26, 3)):
        labels, n = ndimage.label(dense, structure=ndimage.generate_binary_structure(3, rank))
        expected = [np.sort(flat_index[labels == c]) for c in range(1, n + 1)]
        # Largest first; equal sizes by their first voxel (the smallest flat index).
        expected.sort(key=lambda members: (-members.size, members[0]))
        parts = rec.components(connectivity)
        assert [p.voxels.tolist() for p in parts] == [e.tolist() for e in expected]
        assert rec.largest_component(connectivity).voxels.tolist() == expected[0].tolist()


def test_largest_component_of_one_component_is_itself():
    grid = VoxelGrid((4, 4, 4), torch.eye(4, dtype=F64))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[1, 1, 1] = mask[2, 2, 2] = True  # corner neighbours: one component at 26, two at 6
    rec = Reconstruction.from_mask(grid, mask)
    assert rec.largest_component(26) is rec
    assert rec.largest_component(6).count == 1


def test_centroid_is_exact_for_a_large_symmetric_set():
    # 1.2 M voxels symmetric about the index (50.5, 40, 60.5) on a grid with a spacing float64 cannot
    # represent (0.1 mm): their mean is that index's world point, to rounding of the last bits.
    affine = torch.eye(4, dtype=F64)
    affine[:3, :3] = torch.diag(torch.tensor([0.1, 0.3, 0.7], dtype=F64))
    affine[:3, 3] = torch.tensor([-123.4, 56.7, 890.1], dtype=F64)
    grid = VoxelGrid((120, 90, 130), affine)
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[1:101, 0:81, 1:121] = True
    rec = Reconstruction.from_mask(grid, mask)
    expected = [-123.4 + 0.1 * 50.5, 56.7 + 0.3 * 40, 890.1 + 0.7 * 60.5]
    assert rec.centroid.tolist() == pytest.approx(expected, rel=1e-14, abs=1e-12)


def test_inputs_are_not_modified_and_not_aliased():
    lo, hi = torch.tensor([0.0, 1.0, 2.0], dtype=F64), torch.tensor([3.0, 4.0, 5.0], dtype=F64)
    box = Box3D(lo, hi)
    lo += 100.0  # a caller reusing its tensor must not move the (immutable) box
    assert box.lo.tolist() == [0.0, 1.0, 2.0] and hi.tolist() == [3.0, 4.0, 5.0]
    grid = small_grid()
    mask = torch.rand(grid.shape, generator=torch.Generator().manual_seed(3)) > 0.5
    score = torch.rand(grid.shape, generator=torch.Generator().manual_seed(4))
    mask_before, score_before = mask.clone(), score.clone()
    rec = Reconstruction.from_mask(grid, mask, score)
    rec.largest_component(6), rec.components(), rec.bbox, rec.centroid, rec.filter(mask)
    assert torch.equal(mask, mask_before) and torch.equal(score, score_before)
    camera = POSE.camera()
    logits = torch.randn(64, 64, generator=torch.Generator().manual_seed(5))
    logits_before = logits.clone()
    Box3D([-50, -50, -50], [50, 50, 50]).project(camera)
    localize_2d(logits, camera, (0.0, 0.0, 0.0))
    assert torch.equal(logits, logits_before)


def test_from_mask_validates_score():
    grid = small_grid()
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[0, 0, 0] = True
    score = torch.zeros(grid.shape)
    score[0, 0, 0] = 1.5
    with pytest.raises(ValueError, match=r"score: expected values in \[0, 1\]"):
        Reconstruction.from_mask(grid, mask, score)
    score[0, 0, 0] = 0.25
    score[1, 1, 1] = 7.0  # outside the mask: not kept, not checked
    assert Reconstruction.from_mask(grid, mask, score).values.tolist() == [0.25]
    with pytest.raises(ValueError, match=r"mask: expected shape \(H, W\)"):
        Rect.from_mask(torch.zeros(2, 3, 4, dtype=torch.bool))


def test_largest_component_with_more_components_than_16_bit_labels():
    # 67,600 isolated voxels (every other one along j and k): labels no longer fit in 16 bits.
    grid = VoxelGrid((1, 520, 520), torch.eye(4, dtype=F64))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[0, ::2, ::2] = True
    mask[0, 10, 11] = True  # joins (0, 10, 10) and (0, 10, 12): the one component of 3 voxels
    rec = Reconstruction.from_mask(grid, mask)
    assert rec.largest_component(6).indices.tolist() == [[0, 10, 10], [0, 10, 11], [0, 10, 12]]

"""Tests of the DRR renderer and the ground-truth mask projection against independent computations."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch

from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.phantom.render import MU_WATER, display, drr, hu_to_mu, project_mask

# A 1536^2 Cios-like detector binned 12x: 128^2 pixels of 2.33 mm, about 1.2 mm at the isocentre.
POSE = MOBILE_CARM.binned(12)

HAS_NUMBA = importlib.util.find_spec("numba") is not None
# Every CPU test of the slices sampler and of project_mask runs on both backends.
BACKENDS = [pytest.param("numba", marks=pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")), "torch"]


def rotation(axis, degrees) -> np.ndarray:
    """Rodrigues' rotation matrix, written out (independent of the library's geometry code)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    a = math.radians(degrees)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def oblique_grid(shape, spacing, center, rot) -> VoxelGrid:
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag(spacing)
    affine[:3, 3] = np.asarray(center) - affine[:3, :3] @ ((np.asarray(shape) - 1) / 2)
    return VoxelGrid(shape, torch.tensor(affine))


def pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Source (3,) and unit directions (H, W, 3) through pixel centres, from K, R, t in numpy."""
    k = camera.intrinsic.numpy()
    r = camera.camera_from_world[:3, :3].numpy()
    t = camera.camera_from_world[:3, 3].numpy()
    h, w = camera.image_size
    vv, uu = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    d = pix @ np.linalg.inv(k).T @ r  # rows: R^T K^-1 (u, v, 1)
    return -r.T @ t, d / np.linalg.norm(d, axis=-1, keepdims=True)


def chord_through_box(source, directions, world_from_box, lo, hi) -> np.ndarray:
    """Length (mm) of each ray inside the box [lo, hi] given in a frame mapped to world by a rigid 4x4."""
    box_from_world = np.linalg.inv(world_from_box)
    s = box_from_world[:3, :3] @ source + box_from_world[:3, 3]
    d = directions @ box_from_world[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - s) / d, (hi - s) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.clip(t_far - np.maximum(t_near, 0), 0, None)


# ---------------------------------------------------------------------------------------------- DRR
@pytest.mark.parametrize("oblique", [False, True])
@pytest.mark.parametrize("method", ["slices", "march"])
def test_uniform_box_line_integral_equals_analytic_path_length(oblique, method):
    spacing = np.array([2.0, 1.5, 2.5])
    shape = (40, 48, 30)
    rot = rotation((1, 2, 3), 35) if oblique else np.eye(3)
    center = np.array([5.0, -10.0, 20.0])
    grid = oblique_grid(shape, spacing, center, rot)
    mu = 0.02
    vol = torch.zeros(shape)
    box = (slice(3, 37), slice(12, 36), slice(3, 27))
    vol[box] = mu
    # Seen through the box's j faces, 20 degrees off the grid's j axis.
    direction = rot @ np.array([0.3, 1.0, 0.2])
    direction /= np.linalg.norm(direction)
    camera = Camera.look_at(center - 530 * direction, center, rot @ np.array([0.0, 0.0, 1.0]),
                            image_size=(128, 128), sdd=1020.0, pixel_spacing=2.33)
    # In the grid's rotated frame (index x spacing) the box's voxels cover [start - 1/2, stop - 1/2]; the
    # zero-padded trilinear interpolant lies between the indicator of the voxel centres' hull
    # [start, stop - 1] and that of [start - 1, stop].
    world_from_frame = np.eye(4)
    world_from_frame[:3, :3] = rot
    world_from_frame[:3, 3] = grid.world_from_index[:3, 3].numpy()
    start = np.array([b.start for b in box], dtype=np.float64)
    stop = np.array([b.stop for b in box], dtype=np.float64)
    source, dirs = pixel_rays(camera)

    def chord(lo, hi):
        return chord_through_box(source, dirs, world_from_frame, lo * spacing, hi * spacing)

    expected = mu * chord(start - 0.5, stop - 0.5)
    inner, outer = mu * chord(start, stop - 1), mu * chord(start - 1, stop)
    got = drr(vol, grid, camera, method=method).double().numpy()
    # Discretization slack of the samplers: a fraction of one voxel's worth of attenuation.
    slack = 0.1 * mu * spacing.max()
    assert np.all(got >= inner - slack) and np.all(got <= outer + slack)
    assert np.all(got[outer == 0] == 0)  # rays that miss the interpolant's support integrate exactly 0
    # Rays that cross the j faces at least 2 voxels away from the other faces: there the interpolant's
    # blur of the faces cancels, and the integral is the exact path length.
    big = 1e6
    margin = np.array([2.0, 0.0, 2.0])
    slab = chord(np.array([-big, start[1] - 1, -big]), np.array([big, stop[1], big]))
    core = chord(start - 1 + margin, stop - margin)
    transversal = np.isclose(core, slab, rtol=0, atol=1e-9) & (slab > 0)
    assert transversal.sum() > 1000
    rel = np.abs(got[transversal] - expected[transversal]) / expected[transversal]
    assert rel.max() < 0.01


def test_axis_aligned_ray_is_exact_to_float32():
    # A ray along the dominant i axis through voxel centres samples every voxel value once.
    grid = VoxelGrid((20, 5, 5), torch.diag(torch.tensor([1.5, 1.0, 1.0, 1.0], dtype=torch.float64)))
    vol = torch.zeros(20, 5, 5)
    values = torch.linspace(0.01, 0.2, 20)
    vol[:, 2, 2] = values
    # Source on the i axis through (j, k) = (2, 2); the centre pixel's ray goes along +i.
    camera = Camera.look_at((-500.0, 2.0, 2.0), (0.0, 2.0, 2.0), (0, 0, 1), image_size=(1, 1),
                            sdd=1000.0, pixel_spacing=0.1)
    got = drr(vol, grid, camera)
    assert got.item() == pytest.approx(float(values.sum()) * 1.5, rel=1e-5)


def dense_line_integrals(vol: np.ndarray, grid: VoxelGrid, camera: Camera, step: float = 0.05) -> np.ndarray:
    """Independent reference: midpoint sums of the zero-padded trilinear interpolant every `step` voxel.

    Rays from numpy's K, R, t (`pixel_rays`); the interpolant from scipy.ndimage.map_coordinates
    (order 1, mode "grid-constant": zero padding, interpolated across the volume's edge).
    """
    from scipy import ndimage

    source, dirs = pixel_rays(camera)
    index_from_world = np.linalg.inv(grid.world_from_index.numpy())
    s = index_from_world[:3, :3] @ source + index_from_world[:3, 3]
    d = dirs.reshape(-1, 3) @ index_from_world[:3, :3].T  # index units per mm
    n = np.array(vol.shape, dtype=np.float64)
    with np.errstate(divide="ignore"):
        t1, t2 = (-1.0 - s) / d, (n - s) / d
    t_near = np.maximum(np.minimum(t1, t2).max(-1), 0.0)
    t_far = np.maximum(t1, t2).min(-1)
    out = np.zeros(len(d))
    for ray in np.flatnonzero(t_far > t_near):
        mm_per_sample = step / np.abs(d[ray]).max()
        count = max(1, math.ceil((t_far[ray] - t_near[ray]) / mm_per_sample))
        h = (t_far[ray] - t_near[ray]) / count
        t = t_near[ray] + h * (np.arange(count) + 0.5)
        points = s[:, None] + d[ray][:, None] * t[None]
        out[ray] = ndimage.map_coordinates(vol, points, order=1, mode="grid-constant", cval=0.0).sum() * h
    return out.reshape(camera.image_size)


@pytest.mark.parametrize("backend", BACKENDS)
def test_drr_rank_correlation_with_a_dense_independent_line_integral(backend):
    from scipy.stats import spearmanr

    gen = torch.Generator().manual_seed(4)
    shape = (30, 26, 18)
    grid = oblique_grid(shape, np.array([2.0, 2.4, 3.0]), (4.0, -3.0, 2.0), rotation((1, -2, 1), 25))
    coarse = torch.rand((1, 1, 6, 5, 4), generator=gen, dtype=torch.float64)
    blobs = torch.nn.functional.interpolate(coarse, size=shape, mode="trilinear", align_corners=False)[0, 0]
    vol = (0.02 * blobs + 0.03 * (blobs > 0.6)).float()  # soft tissue with sharp "bone" edges
    camera = POSE.replace(alpha=35, beta=-15, isocenter=(4.0, -3.0, 2.0), pixels=(40, 40),
                          detector_size=(40 * 3.0, 40 * 3.0)).camera()
    got = drr(vol, grid, camera, backend=backend).double().numpy()
    reference = dense_line_integrals(vol.double().numpy(), grid, camera)
    hit = reference > 0
    assert hit.sum() > 800
    assert spearmanr(got[hit], reference[hit]).statistic >= 0.99
    # Joseph's sampler is the same integral at one sample per plane: within a few percent per ray.
    inner = reference > 0.2 * reference.max()
    assert np.median(np.abs(got[inner] - reference[inner]) / reference[inner]) < 0.02
    assert np.all(got[~hit] == 0)


def test_numba_and_torch_backends_agree():
    if not HAS_NUMBA:
        pytest.skip("needs numba")
    gen = torch.Generator().manual_seed(7)
    shape = (26, 22, 20)
    grid = oblique_grid(shape, np.array([1.5, 2.0, 2.5]), (0.0, 0.0, 0.0), rotation((2, 1, -1), 40))
    vol = torch.rand(shape, generator=gen) * 0.02
    for alpha, beta in ((0, 0), (90, 0), (-35, 25)):
        camera = POSE.replace(alpha=alpha, beta=beta, pixels=(48, 40),
                              detector_size=(48 * 3.0, 40 * 3.0)).camera()
        for supersample in (1, 2):  # tiles traced plane by plane (1) and ray by ray (2)
            a = drr(vol, grid, camera, backend="numba", supersample=supersample)
            b = drr(vol, grid, camera, backend="torch", supersample=supersample)
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
        mask = vol > 0.018
        assert torch.equal(project_mask(mask, grid, camera, backend="numba"),
                           project_mask(mask, grid, camera, backend="torch"))


def sparse_volume(shape, seed) -> torch.Tensor:
    """Attenuation that is exactly zero in most 8^3 blocks: a few cubes in air, some straddling block
    boundaries, one touching the volume's faces, two along a common line of sight with air between."""
    gen = torch.Generator().manual_seed(seed)
    vol = torch.zeros(shape)
    for lo in ((3, 5, 7), (7, 15, 9), (20, 15, 9), (shape[0] - 4, 0, shape[2] - 3), (15, 26, 2)):
        sl = tuple(slice(s, min(n, s + 4)) for s, n in zip(lo, shape))
        vol[sl] = 0.01 + 0.02 * torch.rand(vol[sl].shape, generator=gen)
    return vol


@pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")
@pytest.mark.parametrize("alpha, beta", [(0, 0), (90, 0), (48, 0), (-35, 25)])
def test_empty_space_skipping_changes_no_ray(alpha, beta):
    # The numba kernels skip blocks of planes whose voxels are all zero (numba) and step over blocks
    # holding no mask voxel; torch samples every plane and slab. At 48 degrees the dominant axis changes
    # inside tiles, where the DRR's per-tile skipping is off.
    shape = (30, 34, 28)
    grid = oblique_grid(shape, np.array([2.0, 1.5, 2.5]), (0.0, 0.0, 0.0), rotation((1, 2, -1), 10))
    vol = sparse_volume(shape, seed=11)
    camera = POSE.replace(alpha=alpha, beta=beta, pixels=(56, 64),
                          detector_size=(56 * 2.0, 64 * 2.0)).camera()
    got = drr(vol, grid, camera, backend="numba")
    expected = drr(vol, grid, camera, backend="torch")
    assert (expected > 0).sum() > 200 and (expected == 0).sum() > 200
    # A skipped block that held attenuation would cost a ray a voxel's worth or more; the cubes' sharp
    # edges leave the torch path's float32 sample positions (~1e-6 voxel) a few 1e-5 of relative error.
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-7)
    assert torch.equal(got == 0, expected == 0)  # rays through air only stay exactly 0
    mask = vol > 0.02
    assert np.array_equal(project_mask(mask, grid, camera, backend="numba").numpy(),
                          brute_force_mask(mask.numpy(), grid, camera))


@pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")
def test_empty_space_skipping_still_sees_a_lone_nan():
    shape = (30, 34, 28)
    grid = oblique_grid(shape, np.array([2.0, 1.5, 2.5]), (0.0, 0.0, 0.0), np.eye(3))
    vol = sparse_volume(shape, seed=3)
    vol[26, 30, 20] = float("nan")  # in a block that holds nothing else
    with pytest.raises(ValueError, match="attenuation: expected finite"):
        drr(vol, grid, POSE.camera(), backend="numba")


@pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")
def test_numba_results_do_not_depend_on_the_thread_count():
    shape = (30, 34, 28)
    grid = oblique_grid(shape, np.array([2.0, 1.5, 2.5]), (0.0, 0.0, 0.0), rotation((1, 2, -1), 10))
    vol = sparse_volume(shape, seed=5)
    camera = POSE.replace(alpha=30, beta=-10, pixels=(70, 50), detector_size=(70 * 2.0, 50 * 2.0)).camera()
    before = torch.get_num_threads()
    images, masks = [], []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            images.append([drr(vol, grid, camera, backend="numba", supersample=s) for s in (1, 2)])
            masks.append(project_mask(vol > 0.015, grid, camera, backend="numba"))
    finally:
        torch.set_num_threads(before)
    for other in images[1:]:
        assert all(torch.equal(a, b) for a, b in zip(images[0], other))
    assert all(torch.equal(masks[0], m) for m in masks[1:])
    assert masks[0].any() and (images[0][0] > 0).any()


def _drr_kernel_inputs(vol, grid, camera):
    """What `drr` hands the numba kernel: the flat volume, the camera's index-space matrices, the window."""
    from fluorotwin.phantom import render

    shape = torch.tensor(grid.shape, dtype=torch.float64)
    rows, cols = render._pixel_window(grid, camera, torch.full((3,), -1.0, dtype=torch.float64), shape)
    return render._flat(vol), render._pixel_matrices(camera, grid), rows, cols


@pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")
@pytest.mark.parametrize("supersample", [1, 2])
def test_numba_drr_does_not_depend_on_the_tile_shape(supersample):
    from fluorotwin.phantom import _render_numba as kernels

    shape = (30, 34, 28)
    grid = oblique_grid(shape, np.array([2.0, 1.5, 2.5]), (0.0, 0.0, 0.0), rotation((1, 2, -1), 10))
    vol = sparse_volume(shape, seed=7) + 0.001 * (torch.arange(math.prod(shape)).reshape(shape) % 5)
    camera = POSE.replace(alpha=-35, beta=25, pixels=(56, 64), detector_size=(56 * 2.0, 64 * 2.0)).camera()
    (flat, shp, strides), (source, ip, wp), rows, cols = _drr_kernel_inputs(vol, grid, camera)
    images = []
    for tile in ((16, 16), (256, 4), (4, 256), (1, 1024), (7, 3)):
        out = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=np.float32)
        occupancy = np.zeros(kernels.n_blocks(shp), dtype=np.uint8)
        for first in range(2):  # two calls, as two threads make them
            kernels.drr_slices(flat, shp, strides, occupancy, source, ip, wp, rows.start, cols.start, out,
                               supersample, *tile, first, 2)
        images.append(out)
    assert (images[0] > 0).mean() > 0.5
    assert all(np.array_equal(images[0], other) for other in images[1:])
    # And `drr` (its own tile shape) gives the same pixels.
    full = drr(vol, grid, camera, backend="numba", supersample=supersample).numpy()
    assert np.array_equal(full[rows, cols], images[0])


def _lines_per_ray(tile, flat_strides, shape, source, ip, rows, cols) -> float:
    """Distinct 64-byte lines of float32 voxels that the bilinear taps of a tile's rays read on the middle
    plane of their dominant axis, per ray: the tile of this shape at the centre of the window."""
    r0 = rows.start + (rows.stop - rows.start - min(tile[0], rows.stop - rows.start)) // 2
    c0 = cols.start + (cols.stop - cols.start - min(tile[1], cols.stop - cols.start)) // 2
    r = np.arange(r0, min(r0 + tile[0], rows.stop)) + 0.5
    c = np.arange(c0, min(c0 + tile[1], cols.stop)) + 0.5
    uv1 = np.stack([*np.meshgrid(c, r), np.ones((len(r), len(c)))], -1).reshape(-1, 3)
    vel = uv1 @ ip.T
    d = int(np.argmax(np.abs(vel).mean(0)))
    crossing = source + (0.5 * (shape[d] - 1) - source[d]) * vel / vel[:, d : d + 1]
    base = np.floor(crossing).astype(np.int64)
    lines = set()
    for step in np.ndindex(2, 2, 2):
        offset = np.array(step) * (np.arange(3) != d)
        lines.update(((base + offset) @ flat_strides * 4 // 64).tolist())
    return len(lines) / len(uv1)


@pytest.mark.skipif(not HAS_NUMBA, reason="needs numba")
@pytest.mark.parametrize("alpha, beta, order, tall", [(0, 0, (0, 1, 2), True), (90, 0, (0, 1, 2), True),
                                                      (0, 0, (2, 1, 0), False), (30, 20, (0, 1, 2), None)])
def test_drr_tiles_are_shaped_to_share_cache_lines(alpha, beta, order, tall):
    # A CT of 2.5 mm slices along the patient's z (world axis 2), stored with its slice axis last (the
    # usual order: memory runs along the image's columns of an AP view, head to feet) or first (memory
    # runs along the world x axis, the image's rows); an oblique view has no expected orientation.
    from fluorotwin.phantom import _render_numba as kernels

    world_shape = np.array([160, 150, 133])
    shape = tuple(int(n) for n in world_shape[list(order)])
    # Index axis n runs along world axis order[n], voxel centres centred on the isocentre.
    world_from_index = np.eye(4)
    world_from_index[:3, :3] = np.eye(3)[:, list(order)] * np.array([0.7, 0.7, 2.5])[list(order)]
    world_from_index[:3, 3] = -world_from_index[:3, :3] @ ((np.array(shape) - 1) / 2)
    grid = VoxelGrid(shape, torch.tensor(world_from_index))
    camera = MOBILE_CARM.replace(alpha=alpha, beta=beta, pixels=(256, 256)).camera()
    (_, shp, strides), (source, ip, _), rows, cols = _drr_kernel_inputs(torch.zeros(shape), grid, camera)
    chosen = kernels.tile_shape(shp, strides, source, ip, rows, cols)
    assert chosen[0] * chosen[1] == kernels.TILE_PIXELS
    if tall is not None:
        assert (chosen[0] > chosen[1]) == tall
    candidates = [(2**k, kernels.TILE_PIXELS // 2**k) for k in range(11)]
    counted = {t: _lines_per_ray(t, strides, shp, source, ip, rows, cols) for t in candidates}
    assert counted[chosen] <= 1.25 * min(counted.values())
    # Against the square tiles of before: well under the lines per ray.
    assert counted[chosen] < 0.6 * _lines_per_ray((16, 16), strides, shp, source, ip, rows, cols)


@pytest.mark.parametrize("oblique", [False, True])
def test_bead_appears_where_camera_projects_it(oblique):
    spacing = np.array([2.0, 2.0, 2.5])
    shape = (50, 40, 40)
    rot = rotation((0.3, -1, 0.5), 40) if oblique else np.eye(3)
    grid = oblique_grid(shape, spacing, (0.0, 0.0, 0.0), rot)
    centers = grid.centers(dtype=torch.float64)
    camera = POSE.replace(alpha=-35, beta=20).camera()
    for bead in ([12.3, -7.1, 9.4], [-20.0, 15.5, -11.2]):
        d2 = ((centers - torch.tensor(bead, dtype=torch.float64)) ** 2).sum(-1)
        vol = torch.exp(-d2 / (2 * 3.0**2)).float()
        image = drr(vol, grid, camera).double()
        rr, cc = torch.meshgrid(torch.arange(128) + 0.5, torch.arange(128) + 0.5, indexing="ij")
        total = image.sum()
        centroid = torch.stack([(image * cc).sum() / total, (image * rr).sum() / total])
        uv, _ = camera.project(torch.tensor(bead, dtype=torch.float64))
        assert torch.linalg.norm(centroid - uv) < 0.1


def test_permuted_and_flipped_axes_give_the_same_drr():
    # The same voxels stored with axes permuted and flipped, and the affine that keeps their world centres.
    gen = torch.Generator().manual_seed(1)
    shape = (24, 30, 18)
    grid = oblique_grid(shape, np.array([1.8, 1.2, 2.4]), (3.0, -4.0, 6.0), rotation((1, 1, 0), 20))
    vol = torch.rand(shape, generator=gen) * 0.03
    moved = vol.permute(2, 0, 1).flip(1)  # new[a, b, c] = vol[I-1-b, c, a]
    i_n = shape[0] - 1
    old_from_new = torch.tensor([[0, -1, 0, i_n], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]],
                                dtype=torch.float64)
    grid2 = VoxelGrid(tuple(moved.shape), grid.world_from_index @ old_from_new)
    assert torch.allclose(grid2.centers().permute(1, 2, 0, 3).flip(0), grid.centers(), atol=1e-4)
    for alpha, beta in ((0, 0), (90, 0), (40, 25), (-60, -30)):
        camera = POSE.replace(alpha=alpha, beta=beta, isocenter=(3.0, -4.0, 6.0)).camera()
        a = drr(vol, grid, camera)
        b = drr(moved, grid2, camera)
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_slices_and_march_agree_on_smooth_volume():
    shape = (40, 40, 30)
    grid = oblique_grid(shape, np.array([2.0, 2.0, 3.0]), (0.0, 0.0, 0.0), rotation((0, 0, 1), 15))
    c = grid.centers(dtype=torch.float64)
    vol = (0.02 * torch.exp(-(c**2).sum(-1) / (2 * 25.0**2))).float()
    camera = POSE.replace(alpha=50, beta=10).camera()
    a = drr(vol, grid, camera)
    b = drr(vol, grid, camera, step_mm=0.2)
    inner = b > 0.1 * b.max()
    assert ((a - b).abs()[inner] / b[inner]).max() < 5e-3


def test_march_steps_per_ray_whatever_the_chunking():
    # Each ray's step is the largest <= step_mm dividing its own chord: one ray per chunk is the reference,
    # and any chunking must give it to float32 rounding (a step per chunk was off by ~0.6%).
    shape = (20, 24, 16)
    grid = VoxelGrid(shape, torch.diag(torch.tensor([3.0, 2.0, 4.0, 1.0], dtype=torch.float64)))
    vol = torch.rand(shape, generator=torch.Generator().manual_seed(0)) * 0.02
    camera = POSE.replace(alpha=30, beta=10, pixels=(16, 16), detector_size=(150.0, 150.0),
                          isocenter=(30.0, 24.0, 30.0)).camera()
    reference = drr(vol, grid, camera, method="march", step_mm=1.0, chunk_rays=1)
    assert (reference > 0).sum() > 150
    for chunk_rays in (None, 7, 100):
        got = drr(vol, grid, camera, method="march", step_mm=1.0, chunk_rays=chunk_rays)
        torch.testing.assert_close(got, reference, rtol=1e-6, atol=1e-6)


def test_supersample_averages_the_rays_of_the_finer_image():
    shape = (30, 30, 30)
    grid = oblique_grid(shape, np.array([2.0, 2.0, 2.0]), (0.0, 0.0, 0.0), np.eye(3))
    vol = torch.rand(shape, generator=torch.Generator().manual_seed(3)) * 0.02
    camera = POSE.replace(alpha=10, pixels=(32, 40), detector_size=(32 * 4.0, 40 * 4.0)).camera()
    coarse = drr(vol, grid, camera, supersample=2)
    fine = drr(vol, grid, camera.scaled(2))
    pooled = torch.nn.functional.avg_pool2d(fine[None, None], 2)[0, 0]
    assert coarse.shape == (32, 40)
    assert torch.allclose(coarse, pooled, rtol=1e-5, atol=1e-7)


def test_drr_is_deterministic_and_does_not_modify_input():
    shape = (20, 22, 24)
    grid = oblique_grid(shape, np.array([2.0, 2.0, 2.0]), (0.0, 0.0, 0.0), rotation((1, 0, 1), 30))
    vol = torch.rand(shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    before = vol.clone()
    camera = POSE.replace(alpha=20).camera()
    a = drr(vol, grid, camera, chunk_rays=1000)
    b = drr(vol, grid, camera, chunk_rays=1000)
    c = drr(vol.numpy(), grid, camera)
    assert a.dtype == torch.float32 and a.shape == (128, 128)
    assert torch.equal(a, b)
    assert torch.allclose(a, c, rtol=1e-5, atol=1e-7)  # chunking only regroups rays
    assert torch.equal(vol, before)


def test_source_inside_volume_integrates_only_ahead():
    # A uniform volume surrounding the source: each ray integrates from the source to the far face.
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 100.0, 2.0)
    vol = torch.full(grid.shape, 0.01)
    camera = Camera.look_at((0.0, 0.0, 10.0), (0.0, 0.0, 60.0), (0, 1, 0), image_size=(1, 1),
                            sdd=1000.0, pixel_spacing=1.0)
    # Along +z from z = 10 to the voxels' face at 50 (the ramp from the last centre at 49 to 51 integrates
    # to the 1 mm from 49 to the face).
    assert drr(vol, grid, camera).item() == pytest.approx(0.01 * 40.0, rel=2e-3)


def test_volume_outside_the_view_renders_zero():
    grid = VoxelGrid.around((1000.0, 0.0, 0.0), 40.0, 2.0)  # beside the cone of rays
    image = drr(torch.ones(grid.shape), grid, POSE.camera())
    assert image.shape == (128, 128) and not image.any()


def test_drr_bad_input():
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 20.0, 2.0)
    vol = torch.zeros(grid.shape)
    camera = POSE.camera()
    with pytest.raises(ValueError, match=r"attenuation: expected shape \(I, J, K\) = \(10, 10, 10\)"):
        drr(torch.zeros(10, 10, 9), grid, camera)
    with pytest.raises(ValueError, match="attenuation: expected finite"):
        drr(torch.full(grid.shape, float("nan")), grid, camera)
    with pytest.raises(TypeError, match="attenuation: expected a real floating"):
        drr(vol > 0, grid, camera)
    with pytest.raises(TypeError, match=r"attenuation: expected a torch\.Tensor"):
        drr([[[0.0]]], grid, camera)
    with pytest.raises(TypeError, match="grid: expected a VoxelGrid"):
        drr(vol, None, camera)
    with pytest.raises(TypeError, match="camera: expected a Camera"):
        drr(vol, grid, POSE)
    with pytest.raises(ValueError, match="camera: expected an unbatched"):
        drr(vol, grid, Camera.stack([camera, camera]))
    with pytest.raises(ValueError, match="step_mm: expected a positive"):
        drr(vol, grid, camera, step_mm=0.0)
    with pytest.raises(ValueError, match="supersample: expected a positive integer"):
        drr(vol, grid, camera, supersample=0)
    with pytest.raises(ValueError, match="method: expected"):
        drr(vol, grid, camera, method="siddon")
    with pytest.raises(ValueError, match="backend: expected 'auto', 'numba' or 'torch'"):
        drr(vol, grid, camera, backend="cuda")
    with pytest.raises(ValueError, match="backend: numba runs on CPU only"):
        drr(vol, grid, camera, device="cuda", backend="numba")
    with pytest.raises(ValueError, match="backend: expected"):
        project_mask(vol > 0, grid, camera, backend="jax")


def test_drr_of_a_volume_that_requires_grad_is_differentiable_with_the_default_backend():
    # The DRR is linear in the volume, J x: the gradient of <w, J x> is J^T w, so <J^T w, y> must equal
    # <w, J y> with J y from the other backend (numba, no autograd) for any volume y.
    grid = oblique_grid((9, 10, 8), (4.0, 3.0, 5.0), (0.0, 0.0, 0.0), rotation((1, 2, 3), 20))
    camera = POSE.replace(pixels=(24, 24)).camera()
    generator = torch.Generator().manual_seed(0)
    x = torch.rand(grid.shape, generator=generator).mul(0.02).requires_grad_()
    y = torch.rand(grid.shape, generator=generator).mul(0.02)
    weights = torch.rand(24, 24, generator=generator)
    for method in ("slices", "march"):
        image = drr(x, grid, camera, method=method)
        assert image.requires_grad
        (gradient,) = torch.autograd.grad((weights * image).sum(), x)
        other = "numba" if HAS_NUMBA and method == "slices" else "torch"
        expected = (weights * drr(y, grid, camera, method=method, backend=other)).sum()
        assert float((gradient * y).sum()) == pytest.approx(float(expected), rel=1e-5)
    if HAS_NUMBA:
        with pytest.raises(ValueError, match="attenuation: requires grad, which backend='numba'"):
            drr(x, grid, camera, backend="numba")
        drr(x, grid, camera, method="march", backend="numba")  # "march" always runs on torch


def test_images_beyond_max_bytes_are_refused_before_allocation():
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 60.0, 6.0)
    vol = torch.full(grid.shape, 0.01)
    camera = POSE.replace(pixels=(16, 16)).camera()
    assert drr(vol, grid, camera, max_bytes=16 * 16 * 8).shape == (16, 16)
    with pytest.raises(ValueError, match=r"camera.image_size: \(16, 16\) needs .* above max_bytes"):
        drr(vol, grid, camera, max_bytes=16 * 16 * 8 - 1)
    assert project_mask(vol > 0, grid, camera, max_bytes=16 * 16 * 2).any()
    with pytest.raises(ValueError, match=r"camera.image_size: \(16, 16\)"):
        project_mask(vol > 0, grid, camera, max_bytes=16 * 16 * 2 - 1)
    with pytest.raises(ValueError, match="max_bytes: expected a positive integer"):
        drr(vol, grid, camera, max_bytes=0)
    # The default (4 GiB): a 60000^2 detector would need 26.8 GiB for a DRR, 6.7 GiB for a mask.
    huge = POSE.replace(pixels=(60000, 60000)).camera()
    with pytest.raises(ValueError, match=r"camera.image_size: \(60000, 60000\) needs 26.8 GiB"):
        drr(vol, grid, huge)
    with pytest.raises(ValueError, match=r"camera.image_size: \(60000, 60000\) needs 6.71 GiB"):
        project_mask(vol > 0, grid, huge)


def test_hu_to_mu_and_display():
    hu = torch.tensor([-1000.0, -2000.0, 0.0, 1000.0])
    assert torch.allclose(hu_to_mu(hu), torch.tensor([0.0, 0.0, MU_WATER, 2 * MU_WATER]))
    li = torch.tensor([[0.0, 1.0], [2.0, 4.0]])
    assert torch.allclose(display(li, "intensity"), torch.exp(-li))
    shown = display(li, "neglog", percentiles=(0, 100))
    assert torch.allclose(shown, li / 4)
    assert torch.equal(display(torch.ones(3, 4), "neglog"), torch.zeros(3, 4))
    with pytest.raises(ValueError, match="mode: expected"):
        display(li, "log")
    with pytest.raises(ValueError, match="line_integrals: expected finite"):
        display(torch.full((2, 2), float("inf")))


# ---------------------------------------------------------------------------------------------- masks
def brute_force_mask(mask: np.ndarray, grid: VoxelGrid, camera: Camera) -> np.ndarray:
    """Pixels whose ray meets any mask voxel's box, one slab test per (ray, voxel) in float64."""
    source, dirs = pixel_rays(camera)
    index_from_world = np.linalg.inv(grid.world_from_index.numpy())
    s = index_from_world[:3, :3] @ source + index_from_world[:3, 3]
    d = dirs.reshape(-1, 3) @ index_from_world[:3, :3].T
    voxels = np.argwhere(mask).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (voxels[None] - 0.5 - s) / d[:, None]
        t2 = (voxels[None] + 0.5 - s) / d[:, None]
    t_near = np.maximum(np.minimum(t1, t2).max(-1), 0)
    t_far = np.maximum(t1, t2).min(-1)
    return (t_far > t_near).any(-1).reshape(camera.image_size)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("alpha, beta", [(0, 0), (90, 0), (33, -21), (-55, 28)])
def test_project_mask_matches_brute_force_voxel_intersection(alpha, beta, backend):
    gen = np.random.default_rng(5)
    shape = (14, 12, 10)
    grid = oblique_grid(shape, np.array([3.0, 2.0, 4.0]), (2.0, 1.0, -3.0), rotation((2, -1, 1), 25))
    mask = gen.random(shape) < 0.04
    camera = POSE.replace(alpha=alpha, beta=beta, isocenter=(2.0, 1.0, -3.0), pixels=(48, 48),
                          detector_size=(48 * 2.5, 48 * 2.5)).camera()
    got = project_mask(torch.from_numpy(mask), grid, camera, backend=backend)
    expected = brute_force_mask(mask, grid, camera)
    assert got.dtype == torch.bool and got.shape == (48, 48)
    assert expected.sum() > 100
    assert np.array_equal(got.numpy(), expected)


def test_project_mask_of_sphere_matches_the_analytic_cone():
    spacing = 2.0
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 80.0, spacing)
    center = np.array([4.3, -6.1, 2.2])
    radius = 25.0
    c = grid.centers(dtype=torch.float64).numpy()
    mask = np.linalg.norm(c - center, axis=-1) <= radius
    camera = POSE.replace(alpha=30, beta=20).camera()
    got = project_mask(torch.from_numpy(mask), grid, camera).numpy()
    source, dirs = pixel_rays(camera)
    # Distance from the sphere's centre to each ray: the exact projection is the ellipse dist < radius.
    offset = center - source
    dist = np.linalg.norm(np.cross(offset, dirs), axis=-1)
    half_diagonal = math.sqrt(3) / 2 * spacing  # voxel boxes lie within this of the ball's surface
    assert np.all(got[dist < radius - half_diagonal])
    assert not np.any(got[dist > radius + half_diagonal])
    # The ellipse covers ~1100 pixels; mismatches only in the thin band at its boundary.
    assert np.sum(got != (dist < radius)) < 0.15 * np.sum(dist < radius)


def test_project_mask_empty_outside_and_bad_input():
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 40.0, 2.0)
    camera = POSE.camera()
    empty = torch.zeros(grid.shape, dtype=torch.bool)
    assert not project_mask(empty, grid, camera).any()
    far = VoxelGrid.around((1000.0, 0.0, 0.0), 40.0, 2.0)  # beside the cone of rays
    assert not project_mask(~empty, far, camera).any()
    mask = empty.clone()
    mask[3, 4, 5] = True
    before = mask.clone()
    project_mask(mask, grid, camera)
    assert torch.equal(mask, before)
    with pytest.raises(TypeError, match="mask: expected a bool mask"):
        project_mask(mask.float(), grid, camera)
    with pytest.raises(ValueError, match="mask: expected shape"):
        project_mask(mask[:-1], grid, camera)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    shape = (40, 36, 30)
    grid = oblique_grid(shape, np.array([2.0, 2.0, 2.5]), (0.0, 0.0, 0.0), rotation((1, 1, 1), 20))
    vol = torch.rand(shape, generator=torch.Generator().manual_seed(2)) * 0.02
    camera = POSE.replace(alpha=40, beta=-10).camera()
    for method in ("slices", "march"):
        cpu = drr(vol, grid, camera, method=method)
        gpu = drr(vol, grid, camera, method=method, device="cuda")
        assert gpu.device.type == "cuda"
        assert torch.allclose(cpu, gpu.cpu(), rtol=1e-4, atol=1e-6)
    mask = vol > 0.018
    on_gpu = project_mask(mask, grid, camera, device="cuda")
    assert torch.equal(project_mask(mask, grid, camera), on_gpu.cpu())

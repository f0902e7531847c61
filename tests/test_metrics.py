"""Metrics on hand-computed cases: DICE, centroid errors, both bounding-box definitions, field of view."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fluorotwin import metrics
from fluorotwin.boxes import Box3D
from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import CArmPose
from fluorotwin.grid import VoxelGrid
from fluorotwin.metrics import (
    PrecisionRecall,
    bbox_precision_recall,
    centroid_error,
    dice,
    mask_centroid,
    mask_centroid_error,
    restrict_to_view,
    voxels_in_view,
)
from fluorotwin.reconstruction import EmptyReconstructionError

F64 = torch.float64


def identity_grid(n: int = 10) -> VoxelGrid:
    """Voxel centres at the integer points 0..n-1 (mm) on each axis."""
    return VoxelGrid((n, n, n), torch.eye(4, dtype=F64))


def gt_cube() -> torch.Tensor:
    """Centres 2..5 on every axis: 64 voxels, bounding box [1.5, 5.5]^3."""
    t = torch.zeros(10, 10, 10, dtype=torch.bool)
    t[2:6, 2:6, 2:6] = True
    return t


# ============================================================================================ dice
def test_dice_by_hand():
    pred = torch.tensor([[True, True], [True, False]])
    target = torch.tensor([[True, False], [True, False]])
    assert dice(pred, target) == pytest.approx(2 * 2 / (3 + 2))
    assert dice(target, target) == 1.0
    empty = torch.zeros(2, 2, dtype=torch.bool)
    assert dice(empty, empty) == 1.0
    assert dice(pred, empty) == 0.0 and dice(empty, pred) == 0.0
    assert dice(gt_cube(), gt_cube()[:, :, [1, 2, 3, 4, 5, 6, 7, 8, 9, 0]]) == pytest.approx(2 * 48 / 128)


def test_dice_validation():
    with pytest.raises(TypeError, match=r"pred: expected a bool tensor, got dtype torch\.float32"):
        dice(torch.zeros(2, 2), torch.zeros(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"target: expected shape \(2, 2\) to match pred"):
        dice(torch.zeros(2, 2, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.bool))


# ============================================================================================ centroids
def test_centroid_error_by_hand():
    assert centroid_error([0.0, 0.0, 0.0], [3.0, 4.0, 0.0]) == 5.0
    assert centroid_error(torch.tensor([1.0, 1.0]), torch.tensor([4.0, 5.0])) == 5.0
    with pytest.raises(ValueError, match=r"target_centroid: expected shape \(3,\)"):
        centroid_error([0.0, 0.0, 0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"pred_centroid: expected shape \(2,\) or \(3,\)"):
        centroid_error([0.0], [1.0])
    with pytest.raises(ValueError, match="target_centroid: expected finite values"):
        centroid_error([0.0, 0.0], [math.nan, 1.0])


def test_mask_centroid_2d_uses_pixel_centres():
    mask = torch.zeros(5, 6, dtype=torch.bool)
    mask[1, 2] = mask[3, 4] = True
    assert mask_centroid(mask).tolist() == [3.5, 2.5]
    with pytest.raises(EmptyReconstructionError, match="mask: expected at least one True pixel"):
        mask_centroid(torch.zeros(3, 3, dtype=torch.bool))


def test_mask_centroid_3d_in_world_mm():
    affine = torch.eye(4, dtype=F64)
    affine[:3, :3] *= 2.0
    affine[:3, 3] = torch.tensor([10.0, 0.0, -4.0])
    grid = VoxelGrid((3, 3, 3), affine)
    mask = torch.zeros(3, 3, 3, dtype=torch.bool)
    mask[0, 0, 0] = mask[1, 0, 2] = True
    assert mask_centroid(mask, grid).tolist() == [11.0, 0.0, -2.0]
    with pytest.raises(ValueError, match="grid: expected a VoxelGrid for a 3D mask"):
        mask_centroid(mask)


def test_mask_centroid_error():
    a = torch.zeros(4, 4, dtype=torch.bool)
    b = torch.zeros(4, 4, dtype=torch.bool)
    a[0, 0] = True
    b[3, 4 - 1] = True
    assert mask_centroid_error(a, b) == pytest.approx(3 * math.sqrt(2))
    grid = identity_grid()
    moved = torch.roll(gt_cube(), shifts=3, dims=0)
    assert mask_centroid_error(gt_cube(), moved, grid) == pytest.approx(3.0)


# ============================================================================================ boxes
def test_voxel_wise_by_hand():
    # Box centres i in {4..7}, j in {4, 5}, k in {4..9}: 48 voxels; GT among them: 2 x 2 x 2 = 8.
    box = Box3D([3.5, 3.5, 3.5], [7.2, 5.0, 9.0])
    result = bbox_precision_recall(box, gt_cube(), identity_grid(), definition="voxel")
    assert isinstance(result, PrecisionRecall)
    assert result.precision == pytest.approx(8 / 48) and result.recall == pytest.approx(8 / 64)


def test_box_to_box_by_hand():
    # GT box [1.5, 5.5]^3 (64 mm^3); the box is 3.7 x 1.5 x 5.5 = 30.525 mm^3; overlap 2 x 1.5 x 2 = 6.
    box = Box3D([3.5, 3.5, 3.5], [7.2, 5.0, 9.0])
    precision, recall = bbox_precision_recall(box, gt_cube(), identity_grid(), definition="box")
    assert precision == pytest.approx(6 / 30.525) and recall == pytest.approx(6 / 64)


def test_box_to_box_differs_from_voxel_wise_for_a_hollow_target():
    # A hollow shell: its bounding box is full, its voxels are not — box-to-box precision is higher.
    shell = gt_cube().clone()
    shell[3:5, 3:5, 3:5] = False  # 64 - 8 = 56 voxels
    box = Box3D([1.5, 1.5, 1.5], [5.5, 5.5, 5.5])
    assert bbox_precision_recall(box, shell, identity_grid(), definition="box") == (1.0, 1.0)
    voxel = bbox_precision_recall(box, shell, identity_grid(), definition="voxel")
    assert voxel == (pytest.approx(56 / 64), 1.0)


def test_voxel_wise_box_outside_the_grid_counts_only_grid_voxels():
    # Only centres with i = 0 fall in the box: 1 x 10 x 10 voxels of the grid, none of them GT.
    box = Box3D([-5.0, -5.0, -5.0], [0.0, 20.0, 20.0])
    assert bbox_precision_recall(box, gt_cube(), identity_grid(), definition="voxel") == (0.0, 0.0)
    box = Box3D([-5.0, -5.0, -5.0], [2.0, 20.0, 20.0])  # i in {0, 1, 2}: 300 voxels, 16 GT
    assert bbox_precision_recall(box, gt_cube(), identity_grid(), definition="voxel") == (
        pytest.approx(16 / 300),
        pytest.approx(16 / 64),
    )


def test_zero_division():
    empty = torch.zeros(10, 10, 10, dtype=torch.bool)
    box = Box3D([0.0, 0.0, 0.0], [3.0, 3.0, 3.0])
    for definition in ("box", "voxel"):
        precision, recall = bbox_precision_recall(box, empty, identity_grid(), definition=definition)
        assert precision == 0.0 and math.isnan(recall)
        precision, recall = bbox_precision_recall(None, gt_cube(), identity_grid(), definition=definition)
        assert math.isnan(precision) and recall == 0.0
        flat = Box3D([0.0, 0.0, 0.0], [3.0, 3.0, 0.0])
        assert bbox_precision_recall(flat, gt_cube(), identity_grid(), definition=definition,
                                     zero_division=-1.0) == (-1.0, 0.0)


def test_count_in_box_on_an_oblique_grid_against_brute_force(monkeypatch):
    angle = math.radians(25)
    affine = torch.eye(4, dtype=F64)
    rotation = torch.tensor([[1, 0, 0], [0, math.cos(angle), -math.sin(angle)],
                             [0, math.sin(angle), math.cos(angle)]], dtype=F64)
    affine[:3, :3] = rotation @ torch.diag(torch.tensor([1.5, 2.0, 1.0], dtype=F64))
    affine[:3, 3] = torch.tensor([-3.0, 2.0, 1.0])
    grid = VoxelGrid((9, 11, 13), affine)
    everything = torch.ones(grid.shape, dtype=torch.bool)
    box = Box3D([0.0, -4.0, 2.0], [7.0, 9.0, 10.5])
    # Brute force in numpy over every voxel centre of the grid.
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    centres = ijk @ affine[:3, :3].numpy().T + affine[:3, 3].numpy()
    inside = int(((centres >= [0.0, -4.0, 2.0]) & (centres <= [7.0, 9.0, 10.5])).all(1).sum())
    assert 0 < inside < grid.num_voxels
    monkeypatch.setattr(metrics, "_CHUNK_VOXELS", 50)  # several slabs along i
    precision, recall = bbox_precision_recall(box, everything, grid, definition="voxel")
    assert precision == 1.0 and recall == pytest.approx(inside / grid.num_voxels)


@pytest.mark.parametrize("flip", [1.0, -1.0])
def test_count_in_box_on_an_axis_aligned_grid_against_brute_force(flip):
    # Anisotropic spacing, a flipped axis (as LPS grids read from RAS files), box faces exactly on centres.
    affine = torch.diag(torch.tensor([0.5, 2.0 * flip, 1.25, 1.0], dtype=F64))
    affine[:3, 3] = torch.tensor([-3.0, 10.0, 0.25], dtype=F64)
    grid = VoxelGrid((17, 12, 9), affine)
    box = Box3D([-1.0, 4.0, 1.5], [2.5, 14.0, 30.0])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    centres = ijk @ affine[:3, :3].numpy().T + affine[:3, 3].numpy()
    inside = int(((centres >= [-1.0, 4.0, 1.5]) & (centres <= [2.5, 14.0, 30.0])).all(1).sum())
    assert 0 < inside < grid.num_voxels
    everything = torch.ones(grid.shape, dtype=torch.bool)
    precision, recall = bbox_precision_recall(box, everything, grid, definition="voxel")
    assert precision == 1.0 and recall == pytest.approx(inside / grid.num_voxels)
    # A box beside the grid holds none of its voxels: no prediction to score.
    far = Box3D([100.0, 100.0, 100.0], [101.0, 101.0, 101.0])
    assert math.isnan(bbox_precision_recall(far, everything, grid, definition="voxel").precision)


def test_validation():
    grid = identity_grid()
    box = Box3D([0.0, 0.0, 0.0], [3.0, 3.0, 3.0])
    with pytest.raises(ValueError, match="definition: expected 'box' or 'voxel'"):
        bbox_precision_recall(box, gt_cube(), grid, definition="iou")
    with pytest.raises(ValueError, match=r"target: expected shape \(10, 10, 10\)"):
        bbox_precision_recall(box, gt_cube()[:5], grid)
    with pytest.raises(TypeError, match="box: expected a Box3D or None"):
        bbox_precision_recall((0, 0, 0, 1, 1, 1), gt_cube(), grid)
    with pytest.raises(TypeError, match="grid: expected a VoxelGrid"):
        bbox_precision_recall(box, gt_cube(), None)
    with pytest.raises(TypeError, match="camera: expected a Camera"):
        bbox_precision_recall(box, gt_cube(), grid, camera="AP")


# ============================================================================================ field of view
POSE = CArmPose(sid=500.0, sdd=1000.0, detector_size=(320.0, 320.0), pixels=(64, 64))


def fov_scene():
    """AP camera (source at y = +500): the image covers |x|, |z| < 80 mm at the isocentre plane."""
    grid = VoxelGrid.around((0.0, 0.0, 0.0), (500.0, 1500.0, 500.0), 10.0)  # centres at ±5, ±15, ...
    target = torch.zeros(grid.shape, dtype=torch.bool)
    index = grid.world_to_index(torch.tensor([[-5.0, -5.0, -5.0], [195.0, -5.0, -5.0], [-5.0, 695.0, -5.0]]))
    seen, aside, behind = index.round().long().tolist()
    target[seen[0]: seen[0] + 2, seen[1]: seen[1] + 2, seen[2]: seen[2] + 2] = True  # x, y, z in {-5, 5}
    target[aside[0]: aside[0] + 2, aside[1]: aside[1] + 2, aside[2]: aside[2] + 2] = True  # x in {195, 205}
    # Behind the source (y = 695, 705): wrapped through the pinhole it would land mid-image.
    target[behind[0]: behind[0] + 2, behind[1]: behind[1] + 2, behind[2]: behind[2] + 2] = True
    return grid, target, POSE.camera()


def test_restrict_to_view_keeps_only_what_the_image_shows():
    grid, target, camera = fov_scene()
    before = target.clone()
    seen = restrict_to_view(target, grid, camera)
    assert torch.equal(target, before)  # input untouched
    assert int(seen.sum()) == 8
    assert mask_centroid(seen, grid).tolist() == pytest.approx([0.0, 0.0, 0.0])


def test_voxels_in_view_is_the_test_restrict_to_view_applies():
    grid, target, camera = fov_scene()
    ijk = torch.cartesian_prod(*[torch.arange(n) for n in grid.shape])
    inside = voxels_in_view(ijk, grid, camera)
    # Written out: project every centre, keep those in [0, W) x [0, H) in front of the source.
    uv, depth = camera.project(grid.index_to_world(ijk.to(F64)))
    h, w = camera.image_size
    expected = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    assert torch.equal(inside, expected) and 0 < int(inside.sum()) < ijk.shape[0]
    seen = restrict_to_view(target, grid, camera)
    assert torch.equal(seen.reshape(-1), target.reshape(-1) & inside)
    with pytest.raises(ValueError, match="ijk"):
        voxels_in_view(ijk.to(F64), grid, camera)
    with pytest.raises(ValueError, match="ijk"):
        voxels_in_view(ijk[:, :2], grid, camera)
    with pytest.raises(TypeError, match="camera"):
        voxels_in_view(ijk, grid, "AP")
    with pytest.raises(TypeError, match="grid"):
        voxels_in_view(ijk, grid.shape, camera)


def test_metrics_relative_to_the_current_image():
    grid, target, camera = fov_scene()
    box = Box3D([-10.0, -10.0, -10.0], [10.0, 10.0, 10.0])  # exactly the seen blob's voxels
    assert bbox_precision_recall(box, target, grid, definition="box", camera=camera) == (1.0, 1.0)
    assert bbox_precision_recall(box, target, grid, definition="voxel", camera=camera) == (1.0, 1.0)
    # Without the restriction the other blobs count: voxel recall 8 / 24; the GT box spans x in
    # [-10, 210], y in [-10, 710], z in [-10, 10].
    assert bbox_precision_recall(box, target, grid, definition="voxel") == (1.0, pytest.approx(8 / 24))
    precision, recall = bbox_precision_recall(box, target, grid, definition="box")
    assert precision == 1.0 and recall == pytest.approx(20**3 / (220 * 720 * 20))
    pred = torch.zeros_like(target)
    pred[restrict_to_view(target, grid, camera)] = True
    assert mask_centroid_error(pred, target, grid, camera=camera) == pytest.approx(0.0, abs=1e-9)
    assert mask_centroid_error(pred, target, grid) == pytest.approx(math.hypot(200.0, 700.0) / 3)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_metrics_on_cuda_match_cpu():
    grid, target, camera = fov_scene()
    box = Box3D([-10.0, -10.0, -10.0], [10.0, 10.0, 10.0])
    for definition in ("box", "voxel"):
        expected = bbox_precision_recall(box, target, grid, definition=definition, camera=camera)
        got = bbox_precision_recall(box.to("cuda"), target.cuda(), grid, definition=definition,
                                    camera=camera.to("cuda"))
        assert got == pytest.approx(expected)
    assert dice(target.cuda(), target.cuda()) == 1.0


def test_field_of_view_uses_the_half_open_image_area():
    # Camera at the origin looking along +z (world = camera frame shifted by 500 mm): u = 200 x / (z + 500)
    # + 32 and v = 200 y / (z + 500) + 32, exactly. Centres at x, y in {-80, 0, 80} project to u, v in
    # {0, 32, 64}: 0 is inside the image area [0, 64), 64 is not, like `Camera.contains` and the
    # back-projection's "sees". Centres at z = -1000 are behind the source (depth -500): never kept.
    k = torch.tensor([[200.0, 0.0, 32.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]], dtype=F64)
    camera_from_world = torch.eye(4, dtype=F64)
    camera_from_world[2, 3] = 500.0
    camera = Camera(k, camera_from_world, (64, 64))
    affine = torch.diag(torch.tensor([80.0, 80.0, 1000.0, 1.0], dtype=F64))
    affine[:3, 3] = torch.tensor([-80.0, -80.0, -1000.0], dtype=F64)
    grid = VoxelGrid((3, 3, 2), affine)
    target = torch.ones(grid.shape, dtype=torch.bool)
    seen = restrict_to_view(target, grid, camera)
    expected = torch.zeros(grid.shape, dtype=torch.bool)
    expected[0:2, 0:2, 1] = True  # x, y in {-80, 0}, z = 0
    assert torch.equal(seen, expected)
    assert bbox_precision_recall(Box3D([-80.0, -80.0, 0.0], [0.0, 0.0, 0.0]).expand(0.5), target, grid,
                                 definition="voxel", camera=camera) == (1.0, 1.0)

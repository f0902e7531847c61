"""Evaluation metrics: DICE, 2D/3D centroid error, and 3D bounding-box precision and recall.

Definitions (docs/method.md, "Metrics"):

* ``dice(pred, target) = 2 |P ∩ T| / (|P| + |T|)``, 1 when both masks are empty.
* ``centroid_error``: Euclidean distance between two centroids (mm in 3D world, pixels in 2D).
* ``bbox_precision_recall(box, target, grid, definition=...)``, ground truth T a bool volume on `grid`:
  - ``"voxel"``: precision = |T ∩ box| / |box|, recall = |T ∩ box| / |T|, counted in voxels of `grid`
    (a voxel is in the box when its centre is);
  - ``"box"``: the same with T's own bounding box B(T) (its voxels' faces) in place of T, in mm^3:
    precision = vol(box ∩ B(T)) / vol(box), recall = vol(box ∩ B(T)) / vol(B(T)).
  With ``camera=`` the ground truth is first restricted to the voxels whose centres project inside that
  camera's image area (the paper evaluates "relative to its overlap with the current image").
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch

from ._checks import as_tensor, check_finite, describe
from .boxes import Box3D
from .geometry.camera import Camera
from .grid import VoxelGrid
from .reconstruction import EmptyReconstructionError, Reconstruction

BoxDefinition = Literal["box", "voxel"]

# Box-voxel counting evaluates voxel centres in slabs of about this many voxels (bounded memory: a box
# over a 1 mm CT may cover tens of millions of voxels).
_CHUNK_VOXELS = 1 << 21


class PrecisionRecall(NamedTuple):
    """Bounding-box precision and recall, each in [0, 1] (or the `zero_division` value)."""

    precision: float
    recall: float


def _check_bool(mask: object, name: str) -> torch.Tensor:
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        got = f"dtype {mask.dtype}" if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise TypeError(f"{name}: expected a bool tensor, got {got}")
    return mask


def _check_volume(target: object, grid: object, name: str = "target") -> torch.Tensor:
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    mask = _check_bool(target, name)
    if tuple(mask.shape) != grid.shape:
        raise ValueError(f"{name}: expected shape {grid.shape} (the grid's), got {tuple(mask.shape)}")
    return mask


def dice(pred: torch.Tensor, target: torch.Tensor) -> float:
    """DICE overlap of two masks: 2 |P ∩ T| / (|P| + |T|), in [0, 1].

    Parameters
    ----------
    pred, target : bool tensors of one shape, e.g. (H, W) or (I, J, K)

    Returns
    -------
    float; 1.0 when both masks are empty (they agree everywhere), 0.0 when exactly one is.
    """
    p, t = _check_bool(pred, "pred"), _check_bool(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"target: expected shape {tuple(p.shape)} to match pred, got {tuple(t.shape)}")
    t = t.to(p.device)
    total = int(p.sum()) + int(t.sum())
    if total == 0:
        return 1.0
    return 2.0 * int((p & t).sum()) / total


def centroid_error(pred_centroid: object, target_centroid: object) -> float:
    """Euclidean distance between two centroids.

    Parameters
    ----------
    pred_centroid, target_centroid : (3,) mm world, or (2,) pixels (column, row)

    Returns
    -------
    float, in the inputs' unit.
    """
    a = as_tensor(pred_centroid, "pred_centroid").to(torch.float64)
    b = as_tensor(target_centroid, "target_centroid").to(device=a.device, dtype=torch.float64)
    if a.shape not in ((2,), (3,)):
        raise ValueError(f"pred_centroid: expected shape (2,) or (3,), got {tuple(a.shape)}")
    if b.shape != a.shape:
        raise ValueError(f"target_centroid: expected shape {tuple(a.shape)} to match pred_centroid, "
                         f"got {tuple(b.shape)}")
    check_finite(a, "pred_centroid")
    check_finite(b, "target_centroid")
    return float(torch.linalg.norm(a - b))


def mask_centroid(mask: torch.Tensor, grid: VoxelGrid | None = None) -> torch.Tensor:
    """Centroid of a mask's True elements.

    Parameters
    ----------
    mask : (H, W) or (I, J, K) bool
    grid : VoxelGrid, required for a 3D mask (of its shape)

    Returns
    -------
    (2,) float64 pixels (u, v), the mean of the pixel centres (c + ½, r + ½); or (3,) float64 mm,
    world, the mean of the voxel centres. Raises EmptyReconstructionError (a ValueError) when the mask
    is empty.
    """
    m = _check_bool(mask, "mask")
    if m.ndim == 2:
        if grid is not None:
            raise ValueError("grid: expected None for a 2D mask (its centroid is in pixels)")
        rc = torch.nonzero(m).to(torch.float64)
        if rc.shape[0] == 0:
            raise EmptyReconstructionError("mask: expected at least one True pixel for a centroid, got none")
        return torch.stack([rc[:, 1].mean(), rc[:, 0].mean()]) + 0.5
    if m.ndim == 3:
        if grid is None:
            raise ValueError("grid: expected a VoxelGrid for a 3D mask (its centroid is in world mm)")
        m = _check_volume(m, grid, "mask")
        ijk = torch.nonzero(m).to(torch.float64)
        if ijk.shape[0] == 0:
            raise EmptyReconstructionError("mask: expected at least one True voxel for a centroid, got none")
        return grid.index_to_world(ijk.mean(0))
    raise ValueError(f"mask: expected shape (H, W) or (I, J, K), got {tuple(m.shape)}")


def mask_centroid_error(
    pred: torch.Tensor,
    target: torch.Tensor,
    grid: VoxelGrid | None = None,
    *,
    camera: Camera | None = None,
) -> float:
    """Distance between the centroids of two masks of one shape: pixels in 2D, mm (world) in 3D.

    With `camera` (3D only) the target is first restricted to the current image's field of view
    (`restrict_to_view`); the prediction is not. Raises EmptyReconstructionError when either mask (after
    the restriction) is empty.
    """
    p, t = _check_bool(pred, "pred"), _check_bool(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"target: expected shape {tuple(p.shape)} to match pred, got {tuple(t.shape)}")
    if camera is not None:
        if grid is None or t.ndim != 3:
            raise ValueError("camera: restricting to the field of view needs a 3D target and its grid")
        t = restrict_to_view(t, grid, camera)
    return centroid_error(mask_centroid(p, grid), mask_centroid(t, grid))


def restrict_to_view(target: torch.Tensor, grid: VoxelGrid, camera: Camera) -> torch.Tensor:
    """The voxels of `target` whose centres project inside `camera`'s image area, in front of the source.

    Parameters
    ----------
    target : (I, J, K) bool on `grid`
    grid : VoxelGrid
    camera : Camera, unbatched

    Returns
    -------
    (I, J, K) bool, a new tensor (the input is not modified). Only the True voxels are projected.
    """
    t = _check_volume(target, grid)
    ijk = torch.nonzero(t)
    kept = ijk[voxels_in_view(ijk, grid, camera).to(t.device)]
    out = torch.zeros_like(t)
    out[kept[:, 0], kept[:, 1], kept[:, 2]] = True
    return out


def voxels_in_view(ijk: torch.Tensor, grid: VoxelGrid, camera: Camera) -> torch.Tensor:
    """Whether each voxel's centre projects inside `camera`'s image area, in front of the source.

    Parameters
    ----------
    ijk : (M, 3) integer voxel indices (i, j, k) of `grid`
    grid : VoxelGrid
    camera : Camera, unbatched

    Returns
    -------
    (M,) bool on the camera's device: the test `restrict_to_view` applies to every True voxel.
    """
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    if camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}")
    if not isinstance(ijk, torch.Tensor) or ijk.ndim != 2 or ijk.shape[1] != 3 or ijk.is_floating_point():
        raise ValueError(f"ijk: expected (M, 3) integer voxel indices, got {describe(ijk)}")
    uv, _ = camera.project(grid.index_to_world(ijk.to(torch.float64)))
    return camera.contains(uv)  # NaN (behind the source) is outside


def bbox_precision_recall(
    box: Box3D | None,
    target: torch.Tensor,
    grid: VoxelGrid,
    *,
    definition: BoxDefinition = "box",
    camera: Camera | None = None,
    zero_division: float = math.nan,
) -> PrecisionRecall:
    """Precision and recall of a predicted world box against a ground-truth volume.

    Parameters
    ----------
    box : Box3D or None
        The predicted box (mm, world); None (no prediction) counts as an empty box.
    target : (I, J, K) bool
        Ground truth on `grid`.
    grid : VoxelGrid
        The ground truth's grid (e.g. the CT's).
    definition : "box" (default) or "voxel"
        "voxel": precision = |T ∩ box| / |box| and recall = |T ∩ box| / |T|, where |·| counts voxels of
        `grid` and a voxel belongs to the box when its centre lies in the (closed) box; the parts of the
        box outside the grid count for nothing (a box holding no centre of the grid has precision
        `zero_division`). "box": precision = vol(box ∩ B) / vol(box) and recall =
        vol(box ∩ B) / vol(B) in mm^3, B the bounding box of T's voxels (their faces, as
        `Reconstruction.bbox`). The paper's 0.26 precision most likely follows "box".
    camera : Camera, optional
        Restrict the ground truth to the voxels whose centres this camera's image shows (the current
        image); the box is not restricted.
    zero_division : float
        The value of a ratio whose denominator is 0 (an empty box for precision, an empty ground truth
        for recall); NaN by default so that averages must skip it explicitly.

    Returns
    -------
    PrecisionRecall(precision, recall), floats in [0, 1] or `zero_division`.
    """
    t = _check_volume(target, grid)
    if box is not None and not isinstance(box, Box3D):
        raise TypeError(f"box: expected a Box3D or None, got {type(box).__name__}")
    if definition not in ("box", "voxel"):
        raise ValueError(f"definition: expected 'box' or 'voxel', got {definition!r}")
    if not isinstance(zero_division, int | float) or isinstance(zero_division, bool):
        raise TypeError(f"zero_division: expected a float, got {type(zero_division).__name__}")
    if camera is not None:
        t = restrict_to_view(t, grid, camera)

    def ratio(numerator: float, denominator: float) -> float:
        return numerator / denominator if denominator > 0 else float(zero_division)

    if definition == "voxel":
        ijk = torch.nonzero(t)
        gt_count = ijk.shape[0]
        if box is None or box.is_empty:
            return PrecisionRecall(ratio(0.0, 0.0), ratio(0.0, gt_count))
        hits = int(box.contains(grid.index_to_world(ijk.to(torch.float64))).sum())
        return PrecisionRecall(ratio(hits, _count_voxels_in_box(box, grid)), ratio(hits, gt_count))

    gt = Reconstruction.from_mask(grid, t)
    gt_box = None if gt.is_empty else gt.bbox
    box_volume = 0.0 if box is None else box.volume
    gt_volume = 0.0 if gt_box is None else gt_box.volume
    overlap = 0.0 if box is None or gt_box is None else box.intersection(gt_box).volume
    return PrecisionRecall(ratio(overlap, box_volume), ratio(overlap, gt_volume))


def _count_voxels_in_box(box: Box3D, grid: VoxelGrid) -> int:
    """Number of voxels of `grid` whose centres lie in the closed `box`."""
    block = grid.world_from_index[:3, :3]
    if bool((block == torch.diag(torch.diagonal(block))).all()):
        # Axis-aligned grid (flips and anisotropy allowed): world axis d depends on index d alone, so the
        # count is the product of three 1D counts (O(I + J + K) instead of one test per voxel).
        count = 1
        for d, n in enumerate(grid.shape):
            x = torch.arange(n, dtype=torch.float64) * block[d, d] + grid.world_from_index[d, 3]
            count *= int(((x >= box.lo[d].cpu()) & (x <= box.hi[d].cpu())).sum())
        return count
    # Oblique grid: the box's corners in index space bound the candidate indices; only that sub-range is
    # tested, in slabs along i. The 1e-9 widening keeps a centre lying on a face a candidate despite
    # rounding in the inverse affine; `box.contains` then decides exactly.
    corners = grid.world_to_index(box.corners().cpu())
    lo = torch.ceil(corners.min(0).values - 1e-9).clamp_min(0).to(torch.int64)
    hi = torch.floor(corners.max(0).values + 1e-9).to(torch.int64)
    hi = torch.minimum(hi, torch.tensor(grid.shape, dtype=torch.int64) - 1)
    if bool((hi < lo).any()):
        return 0
    nj, nk = int(hi[1] - lo[1] + 1), int(hi[2] - lo[2] + 1)
    j, k = torch.meshgrid(
        torch.arange(int(lo[1]), int(hi[1]) + 1), torch.arange(int(lo[2]), int(hi[2]) + 1), indexing="ij"
    )
    jk = torch.stack([j.reshape(-1), k.reshape(-1)], dim=-1).to(torch.float64)
    slab = max(1, _CHUNK_VOXELS // (nj * nk))
    count = 0
    for i0 in range(int(lo[0]), int(hi[0]) + 1, slab):
        i = torch.arange(i0, min(i0 + slab, int(hi[0]) + 1), dtype=torch.float64)
        ijk = torch.cat([i.repeat_interleave(jk.shape[0])[:, None], jk.repeat(i.shape[0], 1)], dim=-1)
        count += int(box.contains(grid.index_to_world(ijk)).sum())
    return count

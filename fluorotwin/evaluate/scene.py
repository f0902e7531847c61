"""What the per-primary tasks of the paper's protocol share: a phantom's segmented session, and the subsets.

`build_scene` segments every view of a session for every prompt once (at the oracle's reduced resolution)
and packs the ground truth; `draw_subsets` draws the random view subsets per primary (current) view.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..geometry.camera import Camera
from ..grid import VoxelGrid
from ..pixels import pixel_centroid
from ..views import View

if TYPE_CHECKING:
    from ..segment.oracle import OracleSegmenter


@dataclass
class Scene:
    """Everything the per-primary tasks need for one phantom (picklable, a few tens of MB).

    Attributes
    ----------
    name : str
    grid : VoxelGrid
        The evaluation grid = the ground truth's grid (axis-aligned, positive spacing).
    cameras : list of Camera
        Per view, the camera of its logits (float64, CPU).
    view_ids : list
    prompts : tuple of str
    logits : (V, P, h, w) float16 numpy
        Oracle logits per view and prompt.
    gt : (P, ceil(I J K / 8)) uint8
        Ground-truth masks on `grid`, bit-packed (C order).
    centroids_2d : (V, P, 2) float64, pixels (u, v) of the logits
        The library's 2D centroid of each view's logits (`fluorotwin.pixels.pixel_centroid`: the
        probability-weighted mean of the positive pixel centres; NaN when none is positive).
    isocenters : (V, 3) float64, mm, world
        Each view's `pose.isocenter` (NaN for a view without a pose): the depth prior of
        `FusionConfig(centroid="pairwise")`.
    """

    name: str
    grid: VoxelGrid
    cameras: list[Camera]
    view_ids: list
    prompts: tuple[str, ...]
    logits: np.ndarray
    gt: np.ndarray
    centroids_2d: np.ndarray
    isocenters: np.ndarray

    def isocenter(self, view: int) -> torch.Tensor | None:
        """(3,) float64 mm of view `view`'s isocentre, or None when it has no pose."""
        point = self.isocenters[view]
        return torch.from_numpy(point.copy()) if np.isfinite(point).all() else None

    def gt_mask(self, p: int) -> torch.Tensor:
        """(I, J, K) bool: the ground truth of prompt p on `grid`."""
        flat = np.unpackbits(self.gt[p], count=self.grid.num_voxels).astype(bool)
        return torch.from_numpy(flat.reshape(self.grid.shape))


def _axis_aligned(grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), spacing (3,)) mm of an axis-aligned grid with positive spacing; ValueError otherwise.

    The evaluation's voxel-wise box counts index the grid along the world axes.
    """
    a = grid.world_from_index.numpy()
    block = a[:3, :3]
    if not np.allclose(block, np.diag(np.diag(block))) or not bool((np.diag(block) > 0).all()):
        raise ValueError("grid: the evaluation needs an axis-aligned grid with positive spacing (LPS axes), "
                         f"got world_from_index[:3, :3] = {np.round(block, 6).tolist()}")
    return a[:3, 3].copy(), np.diag(block).copy()


def build_scene(
    phantom: Any,
    views: Sequence[View],
    prompts: Sequence[str],
    segmenter: OracleSegmenter,
    *,
    name: str = "phantom",
) -> Scene:
    """Segment every view for every prompt once and pack the ground truth (see `Scene`).

    Parameters
    ----------
    phantom : Phantom
        `phantom.grid` is the evaluation grid (axis-aligned) and `phantom.mask(prompt)` a bool volume on it.
    views : sequence of View
        The session.
    prompts : sequence of str
    segmenter : OracleSegmenter
        Any segmenter works here; the protocol's single-image scores need the oracle's `ground_truth`.
    name : str

    Returns
    -------
    Scene
    """
    from ..segment.protocol import check_prompts

    prompts = check_prompts(prompts)
    grid = phantom.grid
    _axis_aligned(grid)
    maps, cameras = [], []
    for view in views:
        lg = segmenter(view, list(prompts))
        maps.append(lg.cpu().numpy().astype(np.float16))
        size = tuple(lg.shape[-2:])
        cameras.append((view.camera if size == view.camera.image_size else view.camera.resized(size))
                       .to(dtype=torch.float64, device="cpu"))
    logits = np.stack(maps)
    gt = []
    for prompt in prompts:
        mask = phantom.mask(prompt)
        mask = mask.cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
        if mask.shape != grid.shape:
            raise ValueError(f"phantom.mask({prompt!r}): expected the grid's shape {grid.shape}, "
                             f"got {mask.shape}")
        gt.append(np.packbits(mask.astype(bool).reshape(-1)))
    isocenters = np.array([v.pose.isocenter if v.pose is not None else (np.nan,) * 3 for v in views],
                          dtype=np.float64)
    # The centroids of the stored (float16) logits, read as float32 as the fusion reads them.
    centroids = pixel_centroid(torch.from_numpy(logits.astype(np.float32))).numpy()
    return Scene(name, grid, cameras, [v.view_id for v in views], prompts, logits, np.stack(gt), centroids,
                 isocenters)


def draw_subsets(
    n_views: int, total: int = 2000, n_range: tuple[int, int] = (2, 5), seed: int = 0
) -> list[list[tuple[int, ...]]]:
    """Random view subsets per primary view: `result[i]` lists tuples (i, j1, ..., j_{n-1}).

    About `total` subsets in all, spread evenly over primaries and over n in `n_range` (inclusive);
    additional views are drawn without replacement and subsets are unique (as sets) per primary.

    Parameters
    ----------
    n_views : int
        Views in the session.
    total : int
        Subsets in all (fewer where a (primary, n) cell has fewer distinct subsets than its share).
    n_range : (lo, hi)
        Views per subset, the primary included: 2 <= lo <= hi <= n_views.
    seed : int

    Returns
    -------
    list over primaries of lists of tuples of view indices, the primary first, the others ascending.
    """
    lo, hi = n_range
    if not 2 <= lo <= hi or hi > n_views:
        raise ValueError(f"n_range: expected 2 <= lo <= hi <= n_views = {n_views}, got {n_range}")
    if total < 1:
        raise ValueError(f"total: expected a positive number of subsets, got {total}")
    rng = np.random.default_rng(seed)
    cells = [(i, n) for i in range(n_views) for n in range(lo, hi + 1)]
    per_cell = np.full(len(cells), total // len(cells))
    per_cell[rng.permutation(len(cells))[: total % len(cells)]] += 1
    out: list[list[tuple[int, ...]]] = [[] for _ in range(n_views)]
    for (i, n), k in zip(cells, per_cell):
        others = np.array([j for j in range(n_views) if j != i])
        seen: set[tuple[int, ...]] = set()
        limit = math.comb(len(others), n - 1)
        while len(seen) < min(int(k), limit):
            extra = tuple(sorted(int(j) for j in rng.choice(others, n - 1, replace=False)))
            if extra not in seen:
                seen.add(extra)
                out[i].append((i, *extra))
    return out


__all__ = ["Scene", "build_scene", "draw_subsets"]

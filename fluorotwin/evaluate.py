"""The paper's post-hoc evaluation at scale, and the comparison of fusion configurations.

`paper_protocol(phantoms, prompts)` reproduces the digital-twin experiment of Killeen et al. on phantoms:
per phantom, a session of unique views (46 in the paper); each view in turn is the primary ("current")
view, with randomly drawn additional views for n = 2..5 views in all (1990 subsets in the paper); the
oracle segmenter, calibrated to the paper's per-prompt FluoroSAM DICE (Table 1), segments every view;
prompts whose oracle DICE exceeds 0.3 are evaluated wherever the current image shows them. Per prompt and
fusion configuration it reports the 3D centroid error and the 3D box precision and recall (Table 2), both
box-to-box and voxel-wise (`fluorotwin.metrics`), with the ground truth restricted to the voxels the
current image sees; and the single-image DICE and 2D centroid error (Table 1).

Speed
-----
Every (view, prompt) is segmented once at a reduced resolution (`logits_size`, 128² by default), and the
evaluation measures the twin itself: per subset, one `backproject` call per distinct voxel rule (rule,
quorum, min_views) among the configs fuses all the prompts evaluated on that primary view (the compiled
numba backend when installed settles whole cells of the grid at once and defers the voxel values until a
config reads them), and `estimators.postprocess` (run by `DigitalTwin` too) makes each config's centroid and
box. Per primary view, the ground truth is restricted to the primary view once per prompt (only its voxels
are projected), voxel-wise box counts read a summed-volume table of those voxels (8 look-ups per box), and
each view's float16 logits become float32 tensors once. Workers run torch and numba single-threaded, one
process per core. On the 2-core development machine the full protocol for a 3 mm torso phantom (46
views, 2000 subsets, 31 prompts, `PAPER` and `BEST`, 2 workers) takes 7.9 min, calibration included
(`benchmarks/bench_eval.py --configs paper+best`; docs/evaluation.md).

Parallelism and determinism
---------------------------
One task per (phantom, primary view) runs on any `concurrent.futures.Executor` (a process pool by
default; `dask.distributed.Client(...).get_executor()`; Ray's executor). Subsets are drawn in the caller
from `seed`, tasks are pure functions of their inputs and results are gathered by task index, so the
result is the same for a seed whatever the executor or the number of workers.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .backproject import backproject, numba_available
from .estimators import PAPER, Estimate, FusionConfig, postprocess
from .geometry.camera import Camera
from .grid import VoxelGrid
from .segment.oracle import Calibration, OracleSegmenter, calibrate, dice_2d
from .segment.protocol import check_prompts
from .views import View

_REFERENCE = os.path.join(os.path.dirname(__file__), "data")
_METRICS = ("centroid_error", "precision_box", "recall_box", "precision_voxel", "recall_voxel", "depth_error")

#: The paper's Table 1 (FluoroSAM, single image): prompt -> (DICE mean, DICE std, 2D centroid error mean,
#: std in mm). Killeen et al., supplement.
PAPER_TABLE1: dict[str, tuple[float, float, float, float]] = {
    "Vertebrae": (0.78, 0.15, 21.80, 24.04), "Lumbar vertebrae": (0.72, 0.18, 29.12, 35.00),
    "Lower lumbar vertebrae": (0.68, 0.19, 37.57, 46.94), "Right lung": (0.67, 0.22, 42.18, 35.16),
    "Femurs": (0.66, 0.17, 43.45, 29.83), "Thoracic vertebrae": (0.64, 0.20, 51.16, 43.23),
    "Left femur bone": (0.64, 0.26, 41.39, 57.24), "Lungs": (0.64, 0.16, 45.96, 28.75),
    "Spinal cord": (0.64, 0.24, 35.47, 32.48), "Left lung": (0.57, 0.22, 41.86, 17.36),
    "Ribs": (0.54, 0.12, 50.62, 25.30), "Pelvis": (0.53, 0.16, 67.35, 41.86),
    "Left ribs": (0.53, 0.12, 44.15, 29.74), "Left scapula bone": (0.53, 0.24, 38.03, 40.84),
    "Right femur bone": (0.51, 0.33, 66.77, 77.62), "Left half of the pelvis": (0.51, 0.13, 69.75, 42.68),
    "Right half of the pelvis": (0.50, 0.21, 66.92, 46.42), "Right scapula bone": (0.49, 0.15, 40.72, 22.21),
    "Right ribs": (0.48, 0.21, 54.42, 50.28), "Left autochthon": (0.47, 0.24, 52.93, 40.06),
    "Small bowel": (0.42, 0.20, 71.95, 48.55), "Right autochthon": (0.42, 0.25, 54.40, 36.07),
    "Upper lumbar vertebrae": (0.42, 0.18, 77.13, 35.25), "Right gluteus maximus": (0.40, 0.23, 73.43, 78.34),
    "Left gluteus minimus": (0.38, 0.23, 45.63, 44.00), "Left gluteus maximus": (0.35, 0.21, 72.05, 36.12),
    "Sacrum": (0.35, 0.19, 62.85, 63.14), "Upper thoracic vertebrae": (0.35, 0.22, 141.87, 66.56),
    "Urinary bladder": (0.34, 0.16, 37.76, 30.95), "Heart": (0.33, 0.19, 58.55, 24.90),
    "Left gluteus medius": (0.32, 0.19, 72.97, 61.26),
    "Lower thoracic vertebrae": (0.27, 0.19, 159.99, 63.95),
    "L5 vertebra bone": (0.25, 0.25, 50.71, 48.80), "Right clavicle bone": (0.25, 0.20, 46.99, 59.10),
    "L3 vertebra bone": (0.21, 0.21, 53.86, 41.80), "Right kidney": (0.19, 0.09, 51.06, 23.15),
    "Right gluteus minimus": (0.19, 0.19, 62.42, 41.89), "Left clavicle bone": (0.17, 0.18, 33.27, 24.40),
    "Sternum bone": (0.17, 0.20, 70.62, 38.32), "L4 vertebra bone": (0.16, 0.15, 49.40, 38.92),
    "Kidneys": (0.16, 0.09, 83.09, 30.16),
}

#: The paper's Table 2 (digital twin, 1990 subsets): prompt -> (centroid error mean, std mm, box precision
#: mean, std, box recall mean, std).
PAPER_TABLE2: dict[str, tuple[float, float, float, float, float, float]] = {
    "Right femur bone": (27.50, 28.07, 0.17, 0.22, 0.77, 0.23),
    "Right gluteus medius": (31.83, 8.97, 0.33, 0.39, 0.58, 0.41),
    "Left gluteus minimus": (32.44, 15.87, 0.24, 0.18, 0.51, 0.20),
    "Right gluteus minimus": (32.60, 7.19, 0.12, 0.07, 0.70, 0.27),
    "Lumbar vertebrae": (35.28, 28.23, 0.30, 0.25, 0.84, 0.20),
    "Urinary bladder": (35.29, 19.17, 0.25, 0.24, 0.44, 0.31),
    "Spinal cord": (36.35, 26.84, 0.24, 0.22, 0.74, 0.29),
    "Vertebrae": (37.77, 22.04, 0.32, 0.22, 0.82, 0.18),
    "Left femur bone": (37.97, 30.08, 0.18, 0.17, 0.80, 0.24),
    "Lower lumbar vertebrae": (40.27, 26.86, 0.26, 0.23, 0.81, 0.24),
    "Thoracic vertebrae": (43.25, 30.24, 0.25, 0.25, 0.80, 0.25),
    "Heart": (45.40, 19.16, 0.05, 0.06, 0.81, 0.30),
    "Left gluteus medius": (47.11, 24.19, 0.28, 0.26, 0.68, 0.22),
    "Right gluteus maximus": (49.00, 20.64, 0.20, 0.16, 0.62, 0.23),
    "Sacrum": (49.19, 31.53, 0.25, 0.14, 0.46, 0.17),
    "Right half of the pelvis": (49.53, 29.42, 0.29, 0.30, 0.65, 0.25),
    "Right lung": (51.20, 25.85, 0.34, 0.23, 0.58, 0.22),
    "Small bowel": (53.43, 24.87, 0.26, 0.19, 0.60, 0.22),
    "Upper lumbar vertebrae": (53.67, 28.25, 0.14, 0.18, 0.93, 0.15),
    "Left half of the pelvis": (53.98, 18.94, 0.21, 0.09, 0.73, 0.21),
    "Left autochthon": (54.92, 19.04, 0.17, 0.22, 0.64, 0.27),
    "Lungs": (55.24, 34.91, 0.35, 0.28, 0.54, 0.29),
    "Femurs": (58.49, 33.84, 0.10, 0.08, 0.87, 0.19),
    "Pelvis": (58.82, 34.77, 0.29, 0.19, 0.79, 0.21),
    "Lower thoracic vertebrae": (61.17, 26.53, 0.23, 0.21, 0.57, 0.26),
    "Colon": (62.85, 18.92, 0.33, 0.22, 0.50, 0.18),
    "Upper thoracic vertebrae": (64.14, 16.54, 0.25, 0.04, 0.62, 0.19),
    "Right autochthon": (64.55, 28.27, 0.23, 0.17, 0.57, 0.24),
    "Left lung": (64.90, 28.98, 0.36, 0.26, 0.52, 0.32),
    "Left ribs": (69.80, 33.14, 0.35, 0.26, 0.68, 0.24),
    "Left scapula bone": (70.56, 58.55, 0.41, 0.33, 0.48, 0.29),
    "Right ribs": (71.77, 44.00, 0.32, 0.29, 0.59, 0.25),
    "Ribs": (76.16, 34.18, 0.35, 0.21, 0.73, 0.24),
    "Left gluteus maximus": (78.10, 29.58, 0.14, 0.08, 0.73, 0.17),
    "Liver": (89.05, 18.40, 0.16, 0.14, 0.85, 0.18),
}
#: The paper's averages over Table 2's prompts: (51.68 ± 30.84 mm, precision 0.26 ± 0.22, recall 0.70 ± 0.26).
PAPER_AVERAGE = {"centroid_error": (51.68, 30.84), "precision_box": (0.26, 0.22), "recall_box": (0.70, 0.26)}


# ============================================================================================ scene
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
    centroids_2d : (V, P, 2) float64
        Probability-weighted centroid (u, v) of each view's positive pixels (NaN when none).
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

    def gt_mask(self, p: int) -> np.ndarray:
        """(I J K,) bool: the ground truth of prompt p, flat."""
        return np.unpackbits(self.gt[p], count=self.grid.num_voxels).astype(bool)


def _axis_aligned(grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    a = grid.world_from_index.numpy()
    block = a[:3, :3]
    if not np.allclose(block, np.diag(np.diag(block))) or not bool((np.diag(block) > 0).all()):
        raise ValueError("grid: the evaluation needs an axis-aligned grid with positive spacing (LPS axes)")
    return a[:3, 3].copy(), np.diag(block).copy()


def positive_centroid(logits: np.ndarray) -> np.ndarray:
    """(..., 2) probability-weighted (u, v) pixel centroid of the positive pixels of (..., h, w) logits.

    NaN where a map has no positive pixel.
    """
    h, w = logits.shape[-2:]
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    weight = np.where(logits > 0, p, 0.0)
    total = weight.sum((-2, -1))
    u = (weight * (np.arange(w) + 0.5)).sum((-2, -1))
    v = (weight * (np.arange(h) + 0.5)[:, None]).sum((-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.stack([u / total, v / total], -1)


def build_scene(
    phantom: Any,
    views: Sequence[View],
    prompts: Sequence[str],
    segmenter: OracleSegmenter,
    *,
    name: str = "phantom",
) -> Scene:
    """Segment every view for every prompt once and pack the ground truth (see `Scene`).

    `phantom.mask(prompt)` must be a bool volume on `phantom.grid` (the evaluation grid).
    """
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
    return Scene(name, grid, cameras, [v.view_id for v in views], prompts, logits, np.stack(gt),
                 positive_centroid(logits.astype(np.float32)), isocenters)


# ============================================================================================ subsets
def draw_subsets(
    n_views: int, total: int = 2000, n_range: tuple[int, int] = (2, 5), seed: int = 0
) -> list[list[tuple[int, ...]]]:
    """Random view subsets per primary view: `result[i]` lists tuples (i, j1, ..., j_{n-1}).

    About `total` subsets in all, spread evenly over primaries and over n in `n_range` (inclusive);
    additional views are drawn without replacement and subsets are unique (as sets) per primary.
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


# ============================================================================================ per primary
@dataclass(frozen=True)
class _Truth:
    """One prompt's ground truth restricted to the voxels the primary view sees."""

    centroid: np.ndarray  # (3,) mm, world: the mean of its voxel centres (`metrics.mask_centroid`)
    lo: np.ndarray  # (3,) mm, world: its bounding box over voxel faces (`Reconstruction.bbox`)
    hi: np.ndarray
    count: int  # voxels
    table_origin: np.ndarray  # (3,) int: voxel index of the summed-volume table's first cell
    table: np.ndarray  # zero-padded 3D cumulative counts of its voxels (`_summed_volume`)


def _truths(scene: Scene, primary: int, spacing: np.ndarray, min_voxels: int) -> list[_Truth | None]:
    """Per prompt, its ground truth seen by the primary view (`metrics.restrict_to_view`); None when that
    has fewer than `min_voxels` (and at least 1) voxels: the prompt is not evaluated there."""
    grid = scene.grid
    camera = scene.cameras[primary]
    half = spacing / 2
    out: list[_Truth | None] = []
    for p in range(len(scene.prompts)):
        ijk = np.stack(np.unravel_index(np.flatnonzero(scene.gt_mask(p)), grid.shape), 1)
        if ijk.shape[0]:
            # Only the ground-truth voxels are projected, with Camera.project / contains as the metrics do.
            uv, _ = camera.project(grid.index_to_world(torch.from_numpy(ijk).to(torch.float64)))
            ijk = ijk[camera.contains(uv).numpy()]
        if ijk.shape[0] < max(1, min_voxels):
            out.append(None)
            continue
        centroid = grid.index_to_world(torch.from_numpy(ijk.mean(0))).numpy()
        lo = grid.index_to_world(torch.from_numpy(ijk.min(0)).to(torch.float64)).numpy() - half
        hi = grid.index_to_world(torch.from_numpy(ijk.max(0)).to(torch.float64)).numpy() + half
        origin, table = _summed_volume(ijk)
        out.append(_Truth(centroid, lo, hi, int(ijk.shape[0]), origin, table))
    return out


def _summed_volume(ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(crop origin (3,), zero-padded 3D cumulative counts) of voxel indices (M, 3)."""
    lo = ijk.min(0)
    size = ijk.max(0) - lo + 1
    vol = np.zeros(size, dtype=np.int32)
    vol[tuple((ijk - lo).T)] = 1
    table = np.zeros(size + 1, dtype=np.int64)
    table[1:, 1:, 1:] = vol.cumsum(0).cumsum(1).cumsum(2)
    return lo, table


def _count_in(lo_origin: np.ndarray, table: np.ndarray, a: np.ndarray, b: np.ndarray) -> int:
    """Voxels counted by a summed-volume table within the inclusive index range [a, b]."""
    size = np.array(table.shape) - 1
    a = np.clip(a - lo_origin, 0, size)
    b = np.clip(b - lo_origin + 1, 0, size)
    if bool((b <= a).any()):
        return 0
    t = table
    return int(t[b[0], b[1], b[2]] - t[a[0], b[1], b[2]] - t[b[0], a[1], b[2]] - t[b[0], b[1], a[2]]
               + t[a[0], a[1], b[2]] + t[a[0], b[1], a[2]] + t[b[0], a[1], a[2]] - t[a[0], a[1], a[2]])


def _scores(estimate: Estimate, truth: _Truth, origin: np.ndarray, spacing: np.ndarray,
            shape: tuple[int, int, int], axis: np.ndarray) -> np.ndarray:
    """(6,) the metrics of one non-empty estimate (`_METRICS`), as `fluorotwin.metrics` defines them.

    The last, the centroid error's component along the primary view's principal axis `axis` (unit, (3,)),
    separates depth from the error across the primary's rays.
    """
    lo = estimate.bbox.lo.numpy()
    hi = estimate.bbox.hi.numpy()
    offset = estimate.centroid.numpy() - truth.centroid
    error = float(np.linalg.norm(offset))
    # Box-to-box, in mm^3 (metrics "box"): the box against the ground truth's face box.
    overlap = float(np.prod(np.clip(np.minimum(hi, truth.hi) - np.maximum(lo, truth.lo), 0.0, None)))
    box_volume = float(np.prod(hi - lo))
    truth_volume = float(np.prod(truth.hi - truth.lo))
    # Voxel-wise (metrics "voxel"): the voxels whose centres lie in the closed box; the tolerance keeps a
    # centre that float noise puts a hair outside a face (boxes of whole voxels have faces at half-voxels).
    first = np.clip(np.ceil((lo - origin) / spacing - 1e-9).astype(np.int64), 0, np.array(shape) - 1)
    last = np.clip(np.floor((hi - origin) / spacing + 1e-9).astype(np.int64), 0, np.array(shape) - 1)
    in_box = int(np.prod(np.clip(last - first + 1, 0, None)))
    hits = _count_in(truth.table_origin, truth.table, first, last)
    # A box thinner than a voxel can hold no voxel centre: its voxel-wise precision is undefined (NaN, the
    # `zero_division` default of `metrics.bbox_precision_recall`).
    voxel_precision = hits / in_box if in_box else np.nan
    return np.array([error, overlap / box_volume, overlap / truth_volume, voxel_precision, hits / truth.count,
                     abs(float(offset @ axis))])


def evaluate_primary(scene: Scene, primary: int, subsets: Sequence[tuple[int, ...]],
                     configs: Sequence[FusionConfig], *, min_gt_voxels: int = 10) -> dict[str, np.ndarray]:
    """Evaluate every configuration on the subsets of one primary view, with the twin's own fusion.

    Per subset, one `backproject` call per distinct voxel rule (rule, quorum, min_views) among `configs`
    fuses every evaluated prompt; `estimators.postprocess` (the code `DigitalTwin` runs) turns each prompt's
    reconstruction into a centroid and a box per config; these are scored as `fluorotwin.metrics` does,
    against the ground truth restricted to the voxels the primary view sees.

    Parameters
    ----------
    scene : Scene
    primary : int
        Index of the primary (current) view in the scene.
    subsets : sequence of tuples of view indices
        Each starts with `primary` (`draw_subsets`).
    configs : sequence of FusionConfig
    min_gt_voxels : int
        A prompt is evaluated when its ground truth has at least this many voxels in the primary view.

    Returns
    -------
    dict with
        "metrics": (S, P, C, 6) float64 — centroid error (mm), box-to-box precision, recall, voxel-wise
        precision, recall, and the centroid error's component along the primary's principal axis (depth,
        mm); NaN where the reconstruction is empty or the prompt is not evaluated;
        "evaluated": (P,) bool — the ground truth has >= `min_gt_voxels` (and >= 1) voxels in the
        primary view;
        "empty": (S, P, C) bool — evaluated, but nothing was reconstructed (fewer views than the
        config's `min_views` included); "n_views": (S,) int.
    """
    for subset in subsets:
        if not subset or subset[0] != primary:
            raise ValueError(f"subsets: expected tuples of view indices starting with primary = {primary}, "
                             f"got {subset!r}")
    grid = scene.grid
    shape = grid.shape
    origin, spacing = _axis_aligned(grid)
    truths = _truths(scene, primary, spacing, min_gt_voxels)
    evaluated = np.array([t is not None for t in truths], dtype=bool)
    rows = np.flatnonzero(evaluated)
    axis = scene.cameras[primary].principal_axis.numpy()
    n_prompts, n_cfg = len(scene.prompts), len(configs)
    metrics = np.full((len(subsets), n_prompts, n_cfg, len(_METRICS)), np.nan)
    empty = np.zeros((len(subsets), n_prompts, n_cfg), dtype=bool)
    n_views = np.array([len(s) for s in subsets], dtype=np.int64)
    # Configs that differ only in their post-processing share one fused pass. The quorum matters to "vote"
    # alone.
    passes: dict[tuple[str, float, int], list[int]] = {}
    for c, cfg in enumerate(configs):
        passes.setdefault((cfg.rule, cfg.quorum if cfg.rule == "vote" else 0.5, cfg.min_views), []).append(c)
    # Each view's logits of the evaluated prompts, as float32 tensors, converted once per primary.
    logits_of: dict[int, torch.Tensor] = {}
    for s, subset in enumerate(subsets):
        if not rows.size:
            break
        for j in subset:
            if j not in logits_of:
                logits_of[j] = torch.from_numpy(scene.logits[j, rows].astype(np.float32))
        logits = [logits_of[j] for j in subset]
        cameras = [scene.cameras[j] for j in subset]
        isocenter = scene.isocenter(primary)
        for (rule, quorum, min_views), members in passes.items():
            if len(subset) < min_views:
                empty[s, rows[:, None], members] = True
                continue
            recs = backproject(logits, cameras, grid, min_views=min_views, rule=rule, quorum=quorum)
            for e, (p, rec) in enumerate(zip(rows, recs)):
                for c in members:
                    cfg = configs[c]
                    # The views' logits are sampled again only by the configs that need it.
                    views = [lg[e] for lg in logits] if cfg.needs_view_statistics else []
                    estimate = postprocess(rec, cfg, views, cameras if views else [], isocenter)
                    if estimate.centroid is None:
                        empty[s, p, c] = True
                    else:
                        metrics[s, p, c] = _scores(estimate, truths[p], origin, spacing, shape, axis)
    return {"metrics": metrics, "evaluated": evaluated, "empty": empty, "n_views": n_views}


# ============================================================================================ results
@dataclass
class ProtocolResult:
    """Per-subset results of `paper_protocol`.

    Attributes
    ----------
    prompts : tuple of str
    configs : tuple of FusionConfig
    metrics : (S, P, C, 6) float64 — see `evaluate_primary`; S = all subsets of all phantoms.
    empty : (S, P, C) bool
    n_views : (S,) int
    phantom : (S,) int — index of the phantom of each subset.
    single : dict prompt -> dict with "dice" and "centroid_error_2d" arrays (per view, all phantoms).
    calibration : list of Calibration (per phantom) or empty.
    wall_time_s : float
    workers : int
    """

    prompts: tuple[str, ...]
    configs: tuple[FusionConfig, ...]
    metrics: np.ndarray
    empty: np.ndarray
    n_views: np.ndarray
    phantom: np.ndarray
    single: dict[str, dict[str, np.ndarray]]
    calibration: list[Calibration] = field(default_factory=list)
    wall_time_s: float = 0.0
    workers: int = 1

    def _index(self, config: str | FusionConfig) -> int:
        name = config.name if isinstance(config, FusionConfig) else config
        for c, cfg in enumerate(self.configs):
            if cfg.name == name:
                return c
        raise KeyError(f"config: {name!r} was not evaluated; have {[c.name for c in self.configs]}")

    @property
    def n_subsets(self) -> int:
        return int(self.metrics.shape[0])

    def table(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Per prompt: {metric: (mean, std), "n": evaluations, "empty": fraction} for one config.

        `common`: names of configs whose reconstructions must all be non-empty for a subset to count
        (compare methods on the same subsets); default: the config alone.
        """
        c = self._index(config)
        out = {}
        for p, prompt in enumerate(self.prompts):
            m = self.metrics[:, p, c]
            ok = np.isfinite(m[:, 0])
            if common:
                for other in common:
                    ok &= np.isfinite(self.metrics[:, p, self._index(other), 0])
            tried = np.isfinite(m[:, 0]) | self.empty[:, p, c]
            if not tried.any():
                continue
            row = {name: _finite_stats(m[ok, i]) for i, name in enumerate(_METRICS)}
            row["n"] = int(ok.sum())
            row["empty"] = float(self.empty[tried, p, c].mean())
            out[prompt] = row
        return out

    def summary(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Average over prompts of the per-prompt means (as the paper's "Avg." row), and their std.

        "empty" is likewise the mean over prompts of each prompt's empty fraction, not the fraction pooled
        over evaluations: a prompt evaluated a dozen times weighs as much as one evaluated hundreds of times.
        """
        rows = self.table(config, common=common)
        out = {}
        for name in _METRICS:
            means = np.array([r[name][0] for r in rows.values() if np.isfinite(r[name][0])])
            out[name] = (float(means.mean()), float(means.std())) if means.size else (np.nan, np.nan)
        out["empty"] = float(np.mean([r["empty"] for r in rows.values()])) if rows else np.nan
        out["prompts"] = len(rows)
        return out

    def single_image(self) -> dict[str, tuple[float, float, float, float]]:
        """Per prompt: (DICE mean, std, 2D centroid error mean, std in detector mm), like Table 1."""
        out = {}
        for prompt, d in self.single.items():
            out[prompt] = (*_finite_stats(d["dice"]), *_finite_stats(d["centroid_error_2d"]))
        return out

    def to_dict(self) -> dict:
        """JSON-ready summary: per config the per-prompt table and the average row, and Table 1."""
        names = [c.name for c in self.configs]
        return {
            "prompts": list(self.prompts),
            "configs": {c.name: {k: v for k, v in c.__dict__.items()} for c in self.configs},
            "subsets": self.n_subsets,
            "wall_time_s": self.wall_time_s,
            "workers": self.workers,
            "tables": {n: self.table(n) for n in names},
            "summary": {n: self.summary(n) for n in names},
            "summary_common": {n: self.summary(n, common=names) for n in names},
            "single_image": self.single_image(),
            "calibration": [{"severity": c.severity, "target": c.target, "achieved": c.achieved}
                            for c in self.calibration],
        }

    def save_json(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=1, default=float)


# ============================================================================================ driver
def _task(scene: Scene, primary: int, subsets: list[tuple[int, ...]], configs: tuple[FusionConfig, ...],
          min_gt_voxels: int) -> dict[str, np.ndarray]:
    return evaluate_primary(scene, primary, subsets, configs, min_gt_voxels=min_gt_voxels)


def _single_threaded_worker() -> None:
    # One process per core: torch's and numba's thread pools would oversubscribe the cores (with numba's
    # two threads in each of two workers on two cores, a primary view took 5x longer). numba's default
    # OpenMP layer is avoided: starting it resets OpenMP's thread count behind torch's back (torch would run
    # two threads), and OpenMP teams deadlock in a worker forked from a process whose OpenMP threads ran
    # (torch's, e.g. during calibration). numba's own thread pool ("workqueue") touches no OpenMP state.
    if numba_available():
        import numba

        numba.config.THREADING_LAYER = "workqueue"  # read when numba starts its threads
        numba.set_num_threads(1)
    torch.set_num_threads(1)


def _numba_threads_started() -> bool:
    """True when this process has started numba's thread pool (run a parallel numba kernel)."""
    numba = sys.modules.get("numba")
    if numba is None:
        return False
    try:
        numba.threading_layer()
    except ValueError:  # no parallel numba code has run in this process yet
        return False
    return True


def _process_pool(workers: int) -> ProcessPoolExecutor:
    # numba's thread pools are not fork-safe: with its GNU OpenMP layer a worker forked from a process that
    # has run numba's parallel kernels (e.g. a `backproject` before the protocol) aborts at once. Such a
    # caller gets workers from a fork server, started clean (it imports the caller's main module, so
    # scripts need the __main__ guard).
    context = multiprocessing.get_context("forkserver") if _numba_threads_started() else None
    return ProcessPoolExecutor(max_workers=workers, initializer=_single_threaded_worker, mp_context=context)


def _progress(progress: bool | Callable[[int, int], None], total: int):
    if callable(progress):
        return progress
    if not progress:
        return lambda done, total: None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        state = {"last": -1}

        def report(done: int, total: int) -> None:
            step = int(10 * done / total)
            if step != state["last"]:
                state["last"] = step
                print(f"paper_protocol: {done}/{total} tasks", file=sys.stderr, flush=True)

        return report
    bar = tqdm(total=total, desc="paper_protocol", unit="view")

    def update(done: int, total: int) -> None:
        bar.update(done - bar.n)
        if done == total:
            bar.close()

    return update


def single_image_stats(scene: Scene, segmenter: OracleSegmenter, views: Sequence[View],
                       pixel_mm: Sequence[float]) -> dict[str, dict[str, np.ndarray]]:
    """Per prompt, per view: 2D DICE and 2D centroid error (detector mm) of the scene's logits (Table 1)."""
    out = {}
    for p, prompt in enumerate(scene.prompts):
        dice, err = [], []
        for v, view in enumerate(views):
            truth = segmenter.ground_truth(view, prompt, tuple(scene.logits.shape[-2:]))
            if not truth.any():
                continue
            pred = scene.logits[v, p] > 0
            dice.append(dice_2d(pred, truth))
            c_pred = scene.centroids_2d[v, p]
            rows, cols = np.nonzero(truth)
            c_true = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
            err.append(float(np.linalg.norm(c_pred - c_true) * pixel_mm[v]) if np.isfinite(c_pred).all()
                       else np.nan)
        out[prompt] = {"dice": np.array(dice), "centroid_error_2d": np.array(err)}
    return out


def paper_protocol(
    phantoms: Sequence[Any],
    prompts: Sequence[str] | None = None,
    *,
    views: Sequence[Sequence[View]] | None = None,
    n_views: int = 46,
    total_subsets: int = 2000,
    n_range: tuple[int, int] = (2, 5),
    configs: Sequence[FusionConfig] = (PAPER,),
    severity: str | float | Mapping[str, float] | Sequence[Calibration] = "paper",
    logits_size: int = 128,
    min_dice: float = 0.3,
    min_gt_voxels: int = 10,
    calibration_views: int = 12,
    seed: int = 0,
    executor: Executor | None = None,
    max_workers: int | None = None,
    progress: bool | Callable[[int, int], None] = True,
) -> ProtocolResult:
    """The paper's digital-twin evaluation on phantoms, for one or several fusion configurations.

    Parameters
    ----------
    phantoms : sequence of Phantom
        Each with `.grid` (axis-aligned), `.mask(prompt)` and `.project_mask(prompt, camera)`.
    prompts : sequence of str, optional
        Candidates (default: the prompts of the paper's Table 1 the phantom knows).
    views : per phantom a sequence of View, optional
        The session; default `n_views` realistic poses from `fluorotwin.phantom.random_views`.
    n_views : int
        Views per phantom when `views` is None (46 in the paper).
    total_subsets : int
        Subsets per phantom (about 2000; the paper had 1990).
    n_range : (lo, hi)
        Views per subset, current one included (2..5 in the paper).
    configs : sequence of FusionConfig
        Evaluated on the same subsets.
    severity : "paper" | float | mapping | sequence of Calibration
        The oracle's error: "paper" calibrates per phantom to Table 1's DICE (the prompts' targets,
        0.5 for prompts not in it); a number or mapping is used as is; Calibrations (one per phantom)
        are reused.
    logits_size : int
        Resolution (square) of the oracle's logits.
    min_dice : float
        Prompts whose mean oracle DICE on a phantom is at most this are skipped there (0.3 in the paper).
    min_gt_voxels : int
        A prompt is evaluated on a primary view when that many ground-truth voxels are in its view.
    calibration_views : int
        With severity "paper": per prompt, the first this many views of each session that show it
        calibrate the oracle.
    seed : int
        Subsets, views and the oracle's draws.
    executor : Executor, optional
        Default: a process pool of `max_workers` (default `os.cpu_count()`) single-threaded workers.
    progress : bool or callable (done, total)
        tqdm when installed (the `progress` extra), else lines on stderr; a callable gets the counts.

    Returns
    -------
    ProtocolResult
    """
    t_start = time.perf_counter()
    phantoms = list(phantoms)
    if not phantoms:
        raise ValueError("phantoms: expected at least one phantom, got none")
    configs = tuple(configs)
    if not configs or not all(isinstance(c, FusionConfig) for c in configs):
        raise TypeError(f"configs: expected a non-empty sequence of FusionConfig, got {configs!r}")
    if len({c.name for c in configs}) != len(configs):
        raise ValueError(f"configs: expected unique names, got {[c.name for c in configs]}")
    if views is not None and len(views) != len(phantoms):
        raise ValueError(f"views: expected one sequence of views per phantom ({len(phantoms)}), "
                         f"got {len(views)}")
    candidates = check_prompts(prompts) if prompts is not None else tuple(PAPER_TABLE1)

    scenes, sessions, calibrations, singles = [], [], [], []
    for index, phantom in enumerate(phantoms):
        session = list(views[index]) if views is not None else _default_views(phantom, n_views, seed + index)
        known = tuple(p for p in candidates if _knows(phantom, p))
        oracle, cal = _oracle_for(phantom, known, session, severity, index, seed, logits_size,
                                  calibration_views)
        if cal is not None:
            calibrations.append(cal)
            kept = tuple(p for p in known if np.isfinite(cal.achieved[p]) and cal.achieved[p] > min_dice)
        else:
            kept = tuple(p for p in known if _oracle_dice(oracle, session, p) > min_dice)
        scene = build_scene(phantom, session, kept, oracle, name=f"phantom{index}")
        scenes.append(scene)
        sessions.append(session)
        pixel_mm = [_pixel_mm(v, logits_size) for v in session]
        singles.append(single_image_stats(scene, oracle, session, pixel_mm))

    all_prompts = tuple(dict.fromkeys(p for s in scenes for p in s.prompts))
    jobs = []
    for index, session in enumerate(sessions):
        for primary, subs in enumerate(draw_subsets(len(session), total_subsets, n_range, seed + index)):
            if subs:
                jobs.append((index, primary, subs))

    own = executor is None
    workers = max_workers or os.cpu_count() or 1
    pool = _process_pool(workers) if own else executor
    report = _progress(progress, len(jobs))
    results: list[dict | None] = [None] * len(jobs)
    try:
        futures = {pool.submit(_task, scenes[i], primary, subs, configs, min_gt_voxels): n
                   for n, (i, primary, subs) in enumerate(jobs)}
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            report(done, len(jobs))
    finally:
        if own:
            pool.shutdown()

    blocks_m, blocks_e, blocks_n, blocks_ph = [], [], [], []
    for (index, _, _), res in zip(jobs, results):
        cols = [all_prompts.index(p) for p in scenes[index].prompts]
        s = res["metrics"].shape[0]
        m = np.full((s, len(all_prompts), len(configs), len(_METRICS)), np.nan)
        e = np.zeros((s, len(all_prompts), len(configs)), dtype=bool)
        m[:, cols] = res["metrics"]
        e[:, cols] = res["empty"]
        blocks_m.append(m)
        blocks_e.append(e)
        blocks_n.append(res["n_views"])
        blocks_ph.append(np.full(s, index))
    single = {}
    for p in all_prompts:
        parts = [s[p] for s in singles if p in s]
        single[p] = {k: np.concatenate([d[k] for d in parts]) for k in ("dice", "centroid_error_2d")}
    return ProtocolResult(all_prompts, configs, np.concatenate(blocks_m), np.concatenate(blocks_e),
                          np.concatenate(blocks_n), np.concatenate(blocks_ph), single, calibrations,
                          time.perf_counter() - t_start, workers if own else -1)


def _finite_stats(x: np.ndarray) -> tuple[float, float]:
    """(mean, std) of the finite values of x (NaN, NaN when none): a box without voxel centres has no
    voxel-wise precision, a mask without a positive pixel no 2D centroid error."""
    x = x[np.isfinite(x)]
    return (float(x.mean()), float(x.std())) if x.size else (np.nan, np.nan)


def _knows(phantom: Any, prompt: str) -> bool:
    try:
        return bool(np.asarray(phantom.mask(prompt)).any())
    except (KeyError, ValueError):
        return False


def _oracle_dice(oracle: OracleSegmenter, views: Sequence[View], prompt: str) -> float:
    from .segment.oracle import mean_dice

    return mean_dice(oracle, views, prompt, oracle.severity_of(prompt))


def _oracle_for(phantom, prompts, views, severity, index, seed, logits_size, calibration_views):
    size = (logits_size, logits_size)
    # Ray-sampled ground truth (one ray pass per view for every prompt) when the phantom has labels:
    # the exact per-prompt projection costs about 50x more (oracle.ray_label_bits).
    mode = "sampled" if all(hasattr(phantom, a) for a in ("labels", "grid", "label_ids")) else "exact"
    base = OracleSegmenter(phantom, 0.0, seed + index, output_size=size, ground_truth=mode)
    if isinstance(severity, str):
        if severity != "paper":
            raise ValueError(f"severity: expected 'paper', a number, a mapping or Calibrations, "
                             f"got {severity!r}")
        targets = {p: PAPER_TABLE1.get(p, (0.5,))[0] for p in prompts}
        cal = calibrate(phantom, prompts, views, targets, seed=seed + index, output_size=size, iterations=8,
                        oracle=base, max_views=calibration_views)
        return base.with_severity(cal.severity), cal
    if isinstance(severity, Sequence) and severity and isinstance(severity[0], Calibration):
        cal = severity[index]
        return base.with_severity(cal.severity), cal
    return base.with_severity(severity), None


def _pixel_mm(view: View, logits_size: int) -> float:
    """Detector mm per logits pixel (from the pose; else from the focal length, assuming SDD 1020 mm)."""
    if view.pose is not None:
        return view.pose.detector_size[1] / logits_size
    fx = float(view.camera.intrinsic[0, 0])
    return 1020.0 / fx * view.camera.image_size[1] / logits_size


def _default_views(phantom: Any, n: int, seed: int) -> list[View]:
    """`n` unique viewpoints of a Loop-X session (the paper's device), detector read out at 288²."""
    from .geometry.carm import LOOP_X
    from .phantom.views import random_views

    return list(random_views(phantom, n, preset=LOOP_X, seed=seed, downsample=10, repeat_fraction=0.0))

"""Scores of the paper's protocol: per primary view, the twin's estimates against the ground truth it sees.

Definitions are `fluorotwin.metrics`' (docs/method.md, "Metrics"): the ground truth of a prompt is
restricted to the voxels the primary (current) view sees (`metrics.restrict_to_view`), its centroid is
`metrics.mask_centroid` and its box `Reconstruction.bbox` (voxel faces), computed once per primary view
with those very functions. Each estimate is then scored with `metrics.centroid_error` and the `Box3D`
algebra of `metrics.bbox_precision_recall(definition="box")`. The one re-implementation is the voxel-wise
box count (`metrics.bbox_precision_recall(definition="voxel")`): metrics tests every ground-truth voxel
against the box, which at the protocol's scale (tens of thousands of estimates per phantom, each against
a few thousand voxels) would cost minutes; here a summed-volume table of the ground truth answers each box
with 8 look-ups. `tests/evaluate/test_scoring.py` pins both to give the same numbers, bit for bit, on
random boxes and masks.

Single-image scores (the paper's Table 1): `metrics.dice` of the positive pixels, and the distance between
the 2D centroids of the logits and of the projected ground truth, both by `fluorotwin.pixels.pixel_centroid`
(a mask gives the plain mean of its pixel centres), in detector millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from .. import metrics
from ..backproject import backproject
from ..boxes import Box3D
from ..estimators import Estimate, FusionConfig, postprocess
from ..grid import VoxelGrid
from ..pixels import pixel_centroid
from ..reconstruction import Reconstruction
from ..views import View
from .scene import Scene, _axis_aligned

if TYPE_CHECKING:
    from ..segment.oracle import OracleSegmenter

#: The last axis of the protocol's "metrics" arrays: 3D centroid error (mm), box-to-box precision and
#: recall, voxel-wise precision and recall, and the centroid error's component along the primary view's
#: principal axis (depth, mm).
METRIC_NAMES = ("centroid_error", "precision_box", "recall_box", "precision_voxel", "recall_voxel",
                "depth_error")


@dataclass(frozen=True)
class _Truth:
    """One prompt's ground truth restricted to the voxels the primary view sees."""

    centroid: torch.Tensor  # (3,) float64 mm, world: `metrics.mask_centroid`
    box: Box3D  # its voxels' faces (`Reconstruction.bbox`), as metrics "box" takes it
    count: int  # voxels
    table_origin: np.ndarray  # (3,) int: voxel index of the summed-volume table's first cell
    table: np.ndarray  # zero-padded 3D cumulative counts of its voxels (`_summed_volume`)


def _truth(seen: torch.Tensor, grid: VoxelGrid, ijk: torch.Tensor | None = None) -> _Truth:
    """The `_Truth` of a non-empty (I, J, K) bool ground truth on `grid`, already restricted to a view
    (`ijk`: its True voxels' indices (M, 3), when the caller has them)."""
    ijk = torch.nonzero(seen) if ijk is None else ijk
    origin, table = _summed_volume(ijk.numpy())
    return _Truth(metrics.mask_centroid(seen, grid), Reconstruction.from_mask(grid, seen).bbox,
                  int(ijk.shape[0]), origin, table)


def _truths(scene: Scene, primary: int, min_voxels: int) -> list[_Truth | None]:
    """Per prompt, its ground truth seen by the primary view (`metrics.restrict_to_view`); None when that
    has fewer than `min_voxels` (and at least 1) voxels: the prompt is not evaluated there."""
    camera = scene.cameras[primary]
    out: list[_Truth | None] = []
    for p in range(len(scene.prompts)):
        seen = metrics.restrict_to_view(scene.gt_mask(p), scene.grid, camera)
        ijk = torch.nonzero(seen)
        out.append(_truth(seen, scene.grid, ijk) if ijk.shape[0] >= max(1, min_voxels) else None)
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


def _ratio(numerator: float, denominator: float) -> float:
    """numerator / denominator; NaN for a zero denominator (metrics' `zero_division` default)."""
    return numerator / denominator if denominator > 0 else float("nan")


def _voxel_counts(box: Box3D, truth: _Truth, origin: np.ndarray, spacing: np.ndarray,
                  shape: tuple[int, int, int]) -> tuple[int, int]:
    """(grid voxels whose centres lie in the closed box, those of them in the truth), metrics "voxel".

    The 1e-9 (in voxels) keeps a centre that float noise puts a hair outside a face: boxes of whole
    voxels have their faces at half-voxels, far from it, so this matters only to a face within
    ~1e-9 voxel of a centre, where metrics' exact comparison may decide the other way.
    """
    if box.is_empty:  # metrics: an empty box holds nothing
        return 0, 0
    lo, hi = box.lo.numpy(), box.hi.numpy()
    # Clipped on one side each: a box wholly beyond the grid on an axis keeps last < first there.
    first = np.maximum(np.ceil((lo - origin) / spacing - 1e-9).astype(np.int64), 0)
    last = np.minimum(np.floor((hi - origin) / spacing + 1e-9).astype(np.int64), np.array(shape) - 1)
    in_box = int(np.prod(np.clip(last - first + 1, 0, None)))
    return in_box, (_count_in(truth.table_origin, truth.table, first, last) if in_box else 0)


def _scores(estimate: Estimate, truth: _Truth, origin: np.ndarray, spacing: np.ndarray,
            shape: tuple[int, int, int], axis: torch.Tensor) -> np.ndarray:
    """(6,) the metrics of one non-empty estimate (`METRIC_NAMES`), as `fluorotwin.metrics` defines them.

    The last, the centroid error's component along the primary view's principal axis `axis` ((3,) unit,
    float64), separates depth from the error across the primary's rays. A ratio with a zero denominator
    (a box thinner than a voxel holds no voxel centre) is NaN, as metrics' `zero_division` default.
    """
    box = estimate.bbox
    overlap = box.intersection(truth.box).volume
    in_box, hits = _voxel_counts(box, truth, origin, spacing, shape)
    depth = abs(float((estimate.centroid.to(torch.float64) - truth.centroid) @ axis))
    return np.array([metrics.centroid_error(estimate.centroid, truth.centroid), _ratio(overlap, box.volume),
                     _ratio(overlap, truth.box.volume), _ratio(hits, in_box), _ratio(hits, truth.count),
                     depth])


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
        "metrics": (S, P, C, 6) float64, the `METRIC_NAMES` in order; NaN where the reconstruction is
        empty or the prompt is not evaluated;
        "evaluated": (P,) bool, the ground truth has >= `min_gt_voxels` (and >= 1) voxels in the
        primary view;
        "empty": (S, P, C) bool, evaluated, but nothing was reconstructed (fewer views than the
        config's `min_views` included); "n_views": (S,) int.
    """
    for subset in subsets:
        if not subset or subset[0] != primary:
            raise ValueError(f"subsets: expected tuples of view indices starting with primary = {primary}, "
                             f"got {subset!r}")
    grid = scene.grid
    origin, spacing = _axis_aligned(grid)
    truths = _truths(scene, primary, min_gt_voxels)
    evaluated = np.array([t is not None for t in truths], dtype=bool)
    rows = np.flatnonzero(evaluated)
    axis = scene.cameras[primary].principal_axis.to(torch.float64)
    isocenter = scene.isocenter(primary)
    n_prompts, n_cfg = len(scene.prompts), len(configs)
    scores = np.full((len(subsets), n_prompts, n_cfg, len(METRIC_NAMES)), np.nan)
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
                        scores[s, p, c] = _scores(estimate, truths[p], origin, spacing, grid.shape, axis)
    return {"metrics": scores, "evaluated": evaluated, "empty": empty, "n_views": n_views}


def single_image_stats(scene: Scene, segmenter: OracleSegmenter, views: Sequence[View],
                       pixel_mm: Sequence[float]) -> dict[str, dict[str, np.ndarray]]:
    """Per prompt, per view that shows it: the single-image scores of the scene's logits (Table 1).

    Parameters
    ----------
    scene : Scene
    segmenter : OracleSegmenter
        Its `ground_truth(view, prompt, size)` gives the projected mask at the logits' size.
    views : sequence of View
        The scene's session, in its order.
    pixel_mm : sequence of float
        Per view, detector millimetres per logits pixel.

    Returns
    -------
    dict prompt -> {"dice": (n,) float64, "centroid_error_2d": (n,) float64 detector mm}, over the n views
    whose ground truth is not empty; the centroid error is NaN where no logit is positive.
    """
    size = tuple(scene.logits.shape[-2:])
    out = {}
    for p, prompt in enumerate(scene.prompts):
        dice, err = [], []
        for v, view in enumerate(views):
            truth = torch.from_numpy(np.asarray(segmenter.ground_truth(view, prompt, size), dtype=bool))
            if not truth.any():
                continue
            dice.append(metrics.dice(torch.from_numpy(scene.logits[v, p] > 0), truth))
            predicted = scene.centroids_2d[v, p]
            err.append(metrics.centroid_error(predicted, pixel_centroid(truth)) * pixel_mm[v]
                       if np.isfinite(predicted).all() else np.nan)
        out[prompt] = {"dice": np.array(dice), "centroid_error_2d": np.array(err)}
    return out


__all__ = ["METRIC_NAMES", "evaluate_primary", "single_image_stats"]

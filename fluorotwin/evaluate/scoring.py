"""Scores of the paper's protocol: per primary view, the twin's answers against the ground truth it sees.

`evaluate_primary` asks `DigitalTwin.localize_many` (the twin users call: its view selection, its fusion on
the scene's grid, its post-processing and its 2D fallback) and scores what it returns. Definitions are
`fluorotwin.metrics`' (docs/method.md, "Metrics"): the ground truth of a prompt is restricted to the voxels
the primary (current) view sees (`metrics.restrict_to_view`), its centroid is `metrics.mask_centroid` and
its box `Reconstruction.bbox` (voxel faces), computed once per primary view with those very functions.
Each answer is then scored with `metrics.centroid_error` and the `Box3D` algebra of
`metrics.bbox_precision_recall(definition="box")`. The one re-implementation is the voxel-wise box count
(`metrics.bbox_precision_recall(definition="voxel")`): metrics tests every ground-truth voxel against the
box, which at the protocol's scale (tens of thousands of answers per phantom, each against a few thousand
voxels) would cost minutes; here a summed-volume table of the ground truth answers each box with 8
look-ups. `tests/evaluate/test_scoring.py` pins both to give the same numbers, bit for bit, on random
boxes and masks.

Single-image scores (the paper's Table 1), from the scene: `metrics.dice` of the positive pixels, and the
distance between the 2D centroids of the logits and of the projected ground truth, both by
`fluorotwin.pixels.pixel_centroid` (a mask gives the plain mean of its pixel centres), in detector
millimetres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .. import metrics
from .._checks import clip_text
from ..boxes import Box3D
from ..estimators import FusionConfig
from ..grid import VoxelGrid
from ..reconstruction import Reconstruction
from ..twin import DigitalTwin, Localization
from .scene import Scene, SceneSegmenter, _axis_aligned

#: The last axis of the protocol's "metrics" arrays: 3D centroid error (mm), box-to-box precision and
#: recall, voxel-wise precision and recall, and the centroid error's component along the primary view's
#: principal axis (depth, mm).
METRIC_NAMES = ("centroid_error", "precision_box", "recall_box", "precision_voxel", "recall_voxel",
                "depth_error")

#: What an evaluation's answer was (the protocol's "mode" codes index this): "3d", fused from >= 2 views;
#: "2d", the twin's fallback to the current image alone, with a centroid (no second view >= 30° from the
#: current one, or an empty 3D result: the evaluation's reason says which); "empty", nothing found.
MODES = ("3d", "2d", "empty")


@dataclass(frozen=True)
class _Truth:
    """One prompt's ground truth restricted to the voxels the primary view sees."""

    centroid: torch.Tensor  # (3,) float64 mm, world: `metrics.mask_centroid`
    box: Box3D  # its voxels' faces (`Reconstruction.bbox`), as metrics "box" takes it
    count: int  # voxels
    table_origin: np.ndarray  # (3,) int: voxel index of the summed-volume table's first cell
    table: np.ndarray  # zero-padded 3D cumulative counts of its voxels (`_summed_volume`)


def _truth(voxels: torch.Tensor, grid: VoxelGrid) -> _Truth:
    """The `_Truth` of a non-empty ground truth already restricted to a view: (M,) int64 increasing flat
    voxel indices on `grid`."""
    rec = Reconstruction(grid, voxels, torch.ones(voxels.shape, dtype=torch.float32))
    origin, table = _summed_volume(rec.indices.numpy())
    return _Truth(rec.centroid, rec.bbox, rec.count, origin, table)


def _truths(scene: Scene, primary: int, min_voxels: int) -> list[_Truth | None]:
    """Per prompt, its ground truth seen by the primary view (`metrics.restrict_to_view`); None when that
    has fewer than `min_voxels` (and at least 1) voxels: the prompt is not evaluated there."""
    camera, grid = scene.cameras[primary], scene.grid
    out: list[_Truth | None] = []
    for p in range(len(scene.prompts)):
        voxels = scene.gt_voxels(p)
        seen = voxels[metrics.voxels_in_view(grid.unravel(voxels), grid, camera)]
        out.append(_truth(seen, grid) if seen.shape[0] >= max(1, min_voxels) else None)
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
    # The box's faces in index coordinates; a negative spacing (an index axis against its world axis)
    # swaps which face maps to the lower index.
    a, b = (box.lo.numpy() - origin) / spacing, (box.hi.numpy() - origin) / spacing
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    # Clipped on one side each: a box wholly beyond the grid on an axis keeps last < first there.
    first = np.maximum(np.ceil(lo - 1e-9).astype(np.int64), 0)
    last = np.minimum(np.floor(hi + 1e-9).astype(np.int64), np.array(shape) - 1)
    in_box = int(np.prod(np.clip(last - first + 1, 0, None)))
    return in_box, (_count_in(truth.table_origin, truth.table, first, last) if in_box else 0)


def _scores(centroid: torch.Tensor, box: Box3D | None, truth: _Truth, origin: np.ndarray,
            spacing: np.ndarray, shape: tuple[int, int, int], axis: torch.Tensor) -> np.ndarray:
    """(6,) the metrics of one answer (`METRIC_NAMES`), as `fluorotwin.metrics` defines them.

    `centroid` ((3,) mm, world) is scored always; `box` is None for a 2D answer, whose box metrics are
    NaN (it has no 3D box). The last metric, the centroid error's component along the primary view's
    principal axis `axis` ((3,) unit, float64), separates depth from the error across the primary's rays.
    A ratio with a zero denominator (a box thinner than a voxel holds no voxel centre) is NaN, as
    metrics' `zero_division` default.
    """
    depth = abs(float((centroid.to(torch.float64) - truth.centroid) @ axis))
    error = metrics.centroid_error(centroid, truth.centroid)
    if box is None:
        return np.array([error, np.nan, np.nan, np.nan, np.nan, depth])
    overlap = box.intersection(truth.box).volume
    in_box, hits = _voxel_counts(box, truth, origin, spacing, shape)
    return np.array([error, _ratio(overlap, box.volume), _ratio(overlap, truth.box.volume),
                     _ratio(hits, in_box), _ratio(hits, truth.count), depth])


def _mode(loc: Localization) -> int:
    """The `MODES` code of a localization: 3D, a 2D answer (a centroid from the current image alone), or
    nothing found."""
    if loc.mode == "3d":
        return MODES.index("3d")
    return MODES.index("2d") if loc.centroid is not None else MODES.index("empty")


def evaluate_primary(scene: Scene, primary: int, subsets: Sequence[tuple[int, ...]],
                     configs: Sequence[FusionConfig], *, min_gt_voxels: int = 10, min_pixels: int = 20,
                     twin_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate every configuration on the subsets of one primary view, through `DigitalTwin.localize_many`.

    Per subset and config, a fresh `DigitalTwin(scene.segmenter(), grid=scene.grid, rule=config,
    **twin_options)` is given the subset's views, the other views first in reverse (so the first listed
    after the primary is the most recent) and the primary last (the current view); it selects its views
    (`select_views`: >= 30° apart by default), fuses and post-processes, or falls back to the current image
    alone, and `localize_many` answers every prompt evaluated on the subset in one pass. Each answer is
    scored as `fluorotwin.metrics` does, against the ground truth restricted to the voxels the primary view
    sees. A prompt is evaluated on a subset when every view of it shows the prompt (>= `min_pixels`
    pixels of projected ground truth: the paper's "images with common structures") and the primary view
    sees >= `min_gt_voxels` of its ground-truth voxels.

    Parameters
    ----------
    scene : Scene
    primary : int
        Index of the primary (current) view in the scene.
    subsets : sequence of tuples of view indices
        Each starts with `primary` (`draw_subsets`).
    configs : sequence of FusionConfig
    min_gt_voxels : int
    min_pixels : int
    twin_options : mapping, optional
        More keyword arguments of `DigitalTwin` (e.g. `min_separation`); default its own defaults.

    Returns
    -------
    dict with (S subsets, P = the scene's prompts, C configs)
        "metrics": (S, P, C, 6) float64, the `METRIC_NAMES` in order; NaN where not evaluated or nothing
        was found, and the four box metrics NaN for a 2D answer;
        "mode": (S, P, C) int8, the index in `MODES` ("3d", "2d", "empty"), -1 where not evaluated;
        "reason": (S, P, C) int16, the index in "reasons" of the twin's `Localization.reason` outside 3D
        mode, -1 otherwise; "reasons": list of str;
        "centroid": (S, P, C, 3) float64 mm, world, the twin's centroid (NaN where none);
        "box": (S, P, C, 2, 3) float64 mm, world, its box's lo and hi (NaN outside 3D mode);
        "views_used": (S, P, C) int8, the views the answer used (1 in 2D mode, 0 where not evaluated);
        "empty": (S, P, C) bool, evaluated but nothing found (mode "empty");
        "evaluated": (P,) bool, the ground truth has >= `min_gt_voxels` (and >= 1) voxels in the
        primary view; "n_views": (S,) int, the subsets' sizes.
    """
    for subset in subsets:
        if not subset or subset[0] != primary:
            raise ValueError(f"subsets: expected tuples of view indices starting with primary = {primary}, "
                             f"got {subset!r}")
    options = dict(twin_options or {})
    for key in ("grid", "rule", "segmenter"):
        if key in options:
            raise ValueError(f"twin_options: {key!r} is set by the protocol, got {clip_text(repr(options))}")
    grid = scene.grid
    origin, spacing = _axis_aligned(grid)
    truths = _truths(scene, primary, min_gt_voxels)
    evaluated = np.array([t is not None for t in truths], dtype=bool)
    shows = scene.shows(min_pixels)
    axis = scene.cameras[primary].principal_axis.to(torch.float64)
    segmenter = SceneSegmenter(scene)
    n_prompts, n_cfg = len(scene.prompts), len(configs)
    shape = (len(subsets), n_prompts, n_cfg)
    scores = np.full((*shape, len(METRIC_NAMES)), np.nan)
    mode = np.full(shape, -1, dtype=np.int8)
    reason = np.full(shape, -1, dtype=np.int16)
    centroid = np.full((*shape, 3), np.nan)
    box = np.full((*shape, 2, 3), np.nan)
    views_used = np.zeros(shape, dtype=np.int8)
    reasons: dict[str, int] = {}
    for s, subset in enumerate(subsets):
        rows = np.flatnonzero(evaluated & shows[list(subset)].all(0))
        if not rows.size:
            continue
        names = [scene.prompts[p] for p in rows]
        order = [scene.views[j] for j in (*subset[:0:-1], primary)]
        for c, cfg in enumerate(configs):
            twin = DigitalTwin(segmenter, grid, cfg, **options)
            for view in order:
                twin.add(view)
            for p, loc in zip(rows, twin.localize_many(names)):
                mode[s, p, c] = _mode(loc)
                views_used[s, p, c] = len(loc.views)
                if loc.mode != "3d":
                    reason[s, p, c] = reasons.setdefault(loc.reason, len(reasons))
                if loc.centroid is None:
                    continue
                centroid[s, p, c] = loc.centroid.numpy()
                if loc.bbox is not None:
                    box[s, p, c] = (loc.bbox.lo.numpy(), loc.bbox.hi.numpy())
                scores[s, p, c] = _scores(loc.centroid, loc.bbox, truths[p], origin, spacing, grid.shape,
                                          axis)
    return {"metrics": scores, "mode": mode, "reason": reason, "reasons": list(reasons),
            "centroid": centroid, "box": box, "views_used": views_used, "empty": mode == MODES.index("empty"),
            "evaluated": evaluated, "n_views": np.array([len(s) for s in subsets], dtype=np.int64)}


def single_image_stats(scene: Scene, pixel_mm: Sequence[float]) -> dict[str, dict[str, np.ndarray]]:
    """Per prompt, per view that shows it: the single-image scores of the scene's logits (Table 1).

    Parameters
    ----------
    scene : Scene
        Its `dice`, `centroids_2d` and `truth_centroids_2d` (computed by `build_scene`).
    pixel_mm : sequence of float
        Per view, detector millimetres per logits pixel.

    Returns
    -------
    dict prompt -> {"dice": (n,) float64, "centroid_error_2d": (n,) float64 detector mm}, over the n views
    whose ground truth is not empty; the centroid error is NaN where no logit is positive.
    """
    if len(pixel_mm) != len(scene.views):
        raise ValueError(f"pixel_mm: expected one value per view ({len(scene.views)}), got {len(pixel_mm)}")
    scale = np.asarray(pixel_mm, dtype=np.float64)
    out = {}
    for p, prompt in enumerate(scene.prompts):
        shown = np.flatnonzero(scene.truth_pixels[:, p] > 0)
        offset = scene.centroids_2d[shown, p] - scene.truth_centroids_2d[shown, p]
        # NaN where no logit is positive (the predicted centroid is NaN).
        error = np.linalg.norm(offset, axis=-1) * scale[shown]
        out[prompt] = {"dice": scene.dice[shown, p].copy(), "centroid_error_2d": error}
    return out


__all__ = ["METRIC_NAMES", "MODES", "evaluate_primary", "single_image_stats"]

"""The patient digital twin: image history + segmenter + fusion -> 3D localization, collimation, viewfinding.

`DigitalTwin(segmenter)` keeps the views it is given (`add`), segments them on demand (one segmenter call
per view for all the prompts it needs, cached per (view, prompt)), selects views for fusion as the paper
does (`fluorotwin.views.select_views`: >= 30° apart, the most recent of near-duplicates, at most 5), fuses
their logits on a voxel grid (`fluorotwin.backproject.backproject`) and post-processes the result with a
named `FusionConfig`. Without a second suitable view it falls back to the current image alone, as the
paper does ("2d" mode).

How a `FusionConfig` turns the fused voxels into a centroid and a box
----------------------------------------------------------------------
* `rule`, `quorum`, `min_views`: the voxel rule of `backproject` ("paper", "mean", "vote").
* `component`: "all" voxels, the "largest" 26-connected component, or the "consistent" one: the
  component whose voxels project onto positive pixels in the most views on average (ghost components,
  made where two views' false positives cross, are positive in few views).
* `weight`: per-voxel weights for the centroid and the box: "uniform", "score" (the mean positive
  probability), or "consensus": (k / m) ** gamma with k the views where the voxel is positive and m those
  that see it, so voxels every view agrees on dominate (ghosting in n >= 3 views is positive in 2 of n).
* `trim`: the box spans the (trim, 1 - trim) weighted quantiles of the voxels per world axis instead of
  their full extent (a few stray voxels make a box huge); None keeps the full extent.
* `centroid`: the (weighted) mean of the kept voxels, or "pairwise": the weighted least-squares point of
  the current view's ray through its 2D centroid (weight `current_weight`) and, for every other view j,
  the ray from view j's source through the centroid of the voxels positive in both the current view and
  view j, with a prior pulling the depth along the current principal axis toward the isocentre
  (`prior_weight`). Why: the current image fixes the structure's position across its rays well, and
  only its depth needs other views; a voxel centroid lets a view 20° from the current one (depth error =
  2D error / sin 20°) weigh as much as a lateral one, while least squares on rays weighs each by the
  depth it really constrains, and the prior keeps the estimate where the C-arm is pointed when no view
  constrains depth (the paper's 2D mode puts it at the isocentre).
* `box`: the kept voxels' box, or "window": the current view's positive pixels back-projected between
  two depths along its principal axis: the intersection of the 10-90% depth ranges of the pairwise
  voxel sets of the views at least `wide_deg` from the current one (their depth ranges measure the
  structure's thickness), else the centroid's depth +- `window_mm`. Ghost voxels stretch a box along the
  current view's depth; the current image alone bounds it across. "intersection": the window box cut to
  the kept voxels' box.
The evidence for the default (`BEST`) is in docs/evaluation.md.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from .geometry.camera import Camera, angle_between
from .geometry.carm import LOOP_X, CArmPose
from .grid import VoxelGrid
from .reconstruction import Box3D, EmptyReconstructionError, Fallback2D, Reconstruction, Rect, localize_2d
from .segment.protocol import check_prompts, logits_camera, validate_logits
from .views import View, select_views

Component = Literal["all", "largest", "consistent"]
Weight = Literal["uniform", "score", "consensus"]
Orientation = Literal["ap", "lateral", "current"]


# ============================================================================================ config
@dataclass(frozen=True)
class FusionConfig:
    """A named fusion rule and post-processing (see the module docstring).

    Parameters
    ----------
    name : str
    rule : "paper" | "mean" | "vote"
        Voxel rule of `backproject`.
    quorum : float in (0, 1]
        For "vote": fraction of the seeing views that must be positive.
    min_views : int >= 1
        Positive views a voxel needs.
    component : "all" | "largest" | "consistent"
    weight : "uniform" | "score" | "consensus"
    gamma : float >= 0
        Exponent of the "consensus" weight.
    trim : float in [0, 0.5), optional
        Quantile trimmed from each end of each axis for the box.
    centroid : "voxels" | "pairwise"
        The centroid of the (weighted) voxels, or the least-squares point of the current view's 2D
        centroid ray and the pairwise rays (module docstring; the voxels' centroid when the current view
        has no positive pixel).
    current_weight : float > 0
        Weight of the current view's ray in "pairwise" (the other rays weigh 1).
    prior_weight : float >= 0
        Weight of the isocentre depth prior in "pairwise" (a ray's residual and the prior's are both mm;
        0.2 = a prior sqrt(5) times as uncertain as one ray). Needs `postprocess(isocenter=...)`.
    box : "voxels" | "window" | "intersection"
        The box of the kept voxels, the current view's positive pixels within a depth window, or the
        common part of the two (module docstring).
    wide_deg : float in (0, 90]
        Views at least this far from the current one set the depth window of `box="window"`.
    window_mm : float > 0
        Half-depth of the window around the centroid when no such view has pairwise voxels.
    """

    name: str
    rule: Literal["paper", "mean", "vote"] = "paper"
    quorum: float = 0.5
    min_views: int = 2
    component: Component = "all"
    weight: Weight = "uniform"
    gamma: float = 2.0
    trim: float | None = None
    centroid: Literal["voxels", "pairwise"] = "voxels"
    current_weight: float = 2.0
    prior_weight: float = 0.2
    box: Literal["voxels", "window", "intersection"] = "voxels"
    wide_deg: float = 45.0
    window_mm: float = 80.0

    def __post_init__(self) -> None:
        if self.rule not in ("paper", "mean", "vote"):
            raise ValueError(f"rule: expected 'paper', 'mean' or 'vote', got {self.rule!r}")
        if not (isinstance(self.quorum, int | float) and 0 < self.quorum <= 1):
            raise ValueError(f"quorum: expected a fraction in (0, 1], got {self.quorum!r}")
        if isinstance(self.min_views, bool) or not isinstance(self.min_views, int) or self.min_views < 1:
            raise ValueError(f"min_views: expected an int >= 1, got {self.min_views!r}")
        if self.component not in ("all", "largest", "consistent"):
            raise ValueError(f"component: expected 'all', 'largest' or 'consistent', got {self.component!r}")
        if self.weight not in ("uniform", "score", "consensus"):
            raise ValueError(f"weight: expected 'uniform', 'score' or 'consensus', got {self.weight!r}")
        if not (isinstance(self.gamma, int | float) and math.isfinite(self.gamma) and self.gamma >= 0):
            raise ValueError(f"gamma: expected a finite exponent >= 0, got {self.gamma!r}")
        if self.trim is not None and not (isinstance(self.trim, int | float) and 0 <= self.trim < 0.5):
            raise ValueError(f"trim: expected a quantile in [0, 0.5) or None, got {self.trim!r}")
        if self.centroid not in ("voxels", "pairwise"):
            raise ValueError(f"centroid: expected 'voxels' or 'pairwise', got {self.centroid!r}")
        if self.box not in ("voxels", "window", "intersection"):
            raise ValueError(f"box: expected 'voxels', 'window' or 'intersection', got {self.box!r}")
        for name, low, high in (("current_weight", 0.0, math.inf), ("window_mm", 0.0, math.inf),
                                ("wide_deg", 0.0, 90.0)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and low < value <= high):
                raise ValueError(f"{name}: expected a number in ({low:g}, {high:g}], got {value!r}")
        if not (isinstance(self.prior_weight, int | float) and math.isfinite(self.prior_weight)
                and self.prior_weight >= 0):
            raise ValueError(f"prior_weight: expected a finite weight >= 0, got {self.prior_weight!r}")

    @property
    def needs_view_statistics(self) -> bool:
        """True when the post-processing samples the views again at the kept voxels."""
        return (self.component == "consistent" or self.weight == "consensus" or self.centroid == "pairwise"
                or self.box != "voxels")


#: The paper's reconstruction (Killeen et al., eq. 1): >= 2 positive views, all voxels, plain centroid.
PAPER = FusionConfig("paper")
#: The best configuration of docs/evaluation.md (the twin's default): the "mean" voxel rule, the pairwise
#: least-squares centroid and the depth-window box (simulated segmentations; see that page for the numbers).
BEST = FusionConfig("pairwise", rule="mean", centroid="pairwise", box="window")
#: Named configurations accepted by `DigitalTwin(rule=...)` and `fluorotwin.evaluate`.
CONFIGS: dict[str, FusionConfig] = {c.name: c for c in (PAPER, BEST)}


def config_from(rule: str | FusionConfig) -> FusionConfig:
    """A `FusionConfig` from a config, a name in `CONFIGS`, or a bare backproject rule name."""
    if isinstance(rule, FusionConfig):
        return rule
    if isinstance(rule, str):
        if rule == "best":
            return BEST
        if rule in CONFIGS:
            return CONFIGS[rule]
        if rule in ("mean", "vote"):
            return FusionConfig(rule, rule=rule)
    names = ["best", *sorted(CONFIGS), "mean", "vote"]
    raise ValueError(f"rule: expected a FusionConfig or one of {names}, got {rule!r}")


# ============================================================================================ post-processing
def sample_logits(
    logits: torch.Tensor, camera: Camera, points: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits of one view at world points, and whether the view sees them.

    Parameters
    ----------
    logits : (C, h, w) or (h, w) float
        Covering `camera`'s image (same size).
    camera : Camera, unbatched, image_size (h, w)
    points : (N, 3) float, mm, world

    Returns
    -------
    values : (C, N) float32 (or (N,) for 2D logits): bilinear samples (align_corners=False, edge pixels
        replicated within the border), 0 where unseen.
    seen : (N,) bool: depth > 0 and 0 <= u < w, 0 <= v < h.
    """
    squeeze = logits.ndim == 2
    maps = logits[None] if squeeze else logits
    h, w = camera.image_size
    uv, _ = camera.project(points.to(camera.device))
    uv = uv.to(torch.float32)
    seen = camera.contains(uv)
    grid = torch.stack([2 * uv[:, 0] / w - 1, 2 * uv[:, 1] / h - 1], -1).nan_to_num(0.0)
    values = F.grid_sample(maps[None].to(torch.float32), grid[None, None].to(maps.device), mode="bilinear",
                           padding_mode="border", align_corners=False)[0, :, 0]
    values = torch.where(seen.to(values.device), values, torch.zeros_like(values))
    return (values[0] if squeeze else values), seen


def consensus_weights(probabilities: torch.Tensor, seen: torch.Tensor, gamma: float) -> torch.Tensor:
    """(N,) float64: ((views positive) / (views seeing)) ** gamma from (V, N) probabilities and seen masks."""
    positive = ((probabilities > 0.5) & seen).sum(0).to(torch.float64)
    seeing = seen.sum(0).clamp_min(1).to(torch.float64)
    return (positive / seeing) ** gamma


def weighted_box(
    points: torch.Tensor, weights: torch.Tensor, trim: float | None, half: torch.Tensor
) -> Box3D:
    """Box of weighted points (N, 3) mm: full extent, or the (trim, 1 - trim) weighted quantiles per axis.

    `half` (3,) mm is added on each side (half a voxel: boxes cover voxel faces, not centres).
    """
    keep = weights > 0
    x = points[keep].to(torch.float64)
    w = weights[keep].to(torch.float64)
    if trim is None or trim == 0:
        return Box3D(x.min(0).values - half, x.max(0).values + half)
    lo, hi = [], []
    for d in range(3):
        order = torch.argsort(x[:, d])
        cum = torch.cumsum(w[order], 0) / w.sum()
        lo.append(x[order[int(torch.searchsorted(cum, torch.tensor(trim, dtype=torch.float64)))], d])
        top = int(torch.searchsorted(cum, torch.tensor(1 - trim, dtype=torch.float64)))
        hi.append(x[order[min(top, x.shape[0] - 1)], d])
    return Box3D(torch.stack(lo) - half, torch.stack(hi) + half)


def _component_support(rec: Reconstruction, components: list[Reconstruction],
                       view_stats: tuple[torch.Tensor, torch.Tensor]) -> int:
    """Index of the component whose voxels are positive in the most views on average."""
    probabilities, seen = view_stats
    index = {int(v): n for n, v in enumerate(rec.voxels.tolist())}
    best, best_score = 0, -1.0
    for c, comp in enumerate(components):
        rows = torch.tensor([index[int(v)] for v in comp.voxels.tolist()], dtype=torch.int64)
        positive = ((probabilities[:, rows] > 0.5) & seen[:, rows]).to(torch.float64)
        # Mean over views of the fraction of the component's voxels they support, times log size so that a
        # single fully-supported voxel does not beat the organ.
        score = float(positive.mean(1).mean()) * math.log1p(comp.count)
        if score > best_score:
            best, best_score = c, score
    return best


def triangulate(
    origins: np.ndarray,
    directions: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    prior: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> np.ndarray | None:
    """Weighted least-squares point nearest to rays, optionally with a prior on one coordinate.

    Minimizes sum_r w_r |(I - d_r d_r^T)(x - o_r)|^2 + w_p (a . (x - c))^2.

    Parameters
    ----------
    origins, directions : (R, 3) float, mm, world; directions need not be unit.
    weights : (R,) float >= 0, optional
        Per-ray weights (default 1).
    prior : (point c (3,), axis a (3,), weight w_p), optional
        Pulls the coordinate of x along the unit `axis` toward that of `point` (a depth prior).

    Returns
    -------
    (3,) float64 mm, or None when the rays (and prior) do not fix a point (parallel rays, no prior).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    w = np.ones(len(o)) if weights is None else np.asarray(weights, dtype=np.float64)
    proj = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) * w[:, None, None]
    a = proj.sum(0)
    b = np.einsum("rij,rj->i", proj, o)
    if prior is not None:
        point, axis, weight = prior
        axis = np.asarray(axis, dtype=np.float64)
        outer = weight * np.outer(axis, axis)
        a = a + outer
        b = b + outer @ np.asarray(point, dtype=np.float64)
    if np.linalg.cond(a) > 1e8:
        return None
    return np.linalg.solve(a, b)


def positive_centroid_uv(logits: torch.Tensor) -> torch.Tensor | None:
    """(2,) float64 (u, v): probability-weighted mean pixel centre of the positive pixels; None if none."""
    lg = logits.detach().to(device="cpu", dtype=torch.float64)
    w = torch.where(lg > 0, torch.sigmoid(lg), torch.zeros_like(lg))
    total = float(w.sum())
    if total <= 0:
        return None
    h, wd = lg.shape
    u = float((w * (torch.arange(wd, dtype=torch.float64) + 0.5)).sum()) / total
    v = float((w * (torch.arange(h, dtype=torch.float64) + 0.5)[:, None]).sum()) / total
    return torch.tensor([u, v], dtype=torch.float64)


@dataclass(frozen=True)
class Estimate:
    """Centroid and box of one fused reconstruction after post-processing (empty: both None)."""

    reconstruction: Reconstruction
    centroid: torch.Tensor | None
    bbox: Box3D | None


def postprocess(rec: Reconstruction, config: FusionConfig, logits: Sequence[torch.Tensor] = (),
                cameras: Sequence[Camera] = (), isocenter: torch.Tensor | None = None) -> Estimate:
    """Apply a config's component choice, weights, centroid and box to a reconstruction.

    Parameters
    ----------
    rec : Reconstruction
    config : FusionConfig
    logits, cameras : per-view (h, w) logits and their cameras, current view first
        Needed when `config.needs_view_statistics` (the views are sampled again at the kept voxels).
    isocenter : (3,) float, mm, world, optional
        The current view's isocentre: the depth prior of `centroid="pairwise"` (no prior when None).

    Returns
    -------
    Estimate: the selected voxels, their centroid (3,) mm and their box; None for both when nothing is
    left.
    """
    if isocenter is not None:
        isocenter = torch.as_tensor(isocenter, dtype=torch.float64).cpu()
        if isocenter.shape != (3,) or not bool(torch.isfinite(isocenter).all()):
            raise ValueError(f"isocenter: expected a finite (3,) world point in mm, got shape "
                             f"{tuple(isocenter.shape)}")
    if rec.is_empty:
        return Estimate(rec, None, None)
    stats = None
    if config.needs_view_statistics:
        if len(logits) != len(cameras) or not logits:
            raise ValueError(f"logits: config {config.name!r} needs the views' logits and cameras, "
                             f"got {len(logits)} logits and {len(cameras)} cameras")
        points = rec.points
        sampled = [sample_logits(lg, cam, points) for lg, cam in zip(logits, cameras)]
        stats = (torch.stack([torch.sigmoid(v) for v, _ in sampled]).cpu(),
                 torch.stack([s for _, s in sampled]).cpu())
    if config.component == "largest":
        keep = rec.largest_component()
    elif config.component == "consistent":
        comps = rec.components()
        keep = comps[_component_support(rec, comps, stats)] if len(comps) > 1 else rec
    else:
        keep = rec
    if stats is not None and keep.count != rec.count:
        rows = torch.searchsorted(rec.voxels.cpu(), keep.voxels.cpu())
        stats = (stats[0][:, rows], stats[1][:, rows])
    points = keep.points.cpu().to(torch.float64)
    half = 0.5 * keep.grid.world_from_index[:3, :3].abs().sum(1)
    if config.weight == "uniform" and config.trim is None:
        # The common case, without a weighted copy of every voxel.
        centroid = points.mean(0)
        box = Box3D(points.min(0).values - half, points.max(0).values + half)
    else:
        if config.weight == "score":
            weights = keep.values.to(torch.float64).cpu()
        elif config.weight == "consensus":
            weights = consensus_weights(stats[0], stats[1], config.gamma)
        else:
            weights = torch.ones(keep.count, dtype=torch.float64)
        if float(weights.sum()) <= 0:
            weights = torch.ones(keep.count, dtype=torch.float64)
        centroid = (points * weights[:, None]).sum(0) / weights.sum()
        box = weighted_box(points, weights, config.trim, half)
    if config.centroid == "pairwise" or config.box != "voxels":
        pairs = _pairwise_sets(stats)
        current = cameras[0].to(dtype=torch.float64, device="cpu")
        if config.centroid == "pairwise":
            centroid = _pairwise_centroid(config, points, pairs, logits[0], current, cameras, isocenter,
                                          centroid)
        if config.box != "voxels":
            window = _window_box(config, points, pairs, logits[0], current, cameras, centroid, keep.grid,
                                 half, box)
            both = window.intersection(box)
            box = window if config.box == "window" or both.is_empty else both
    return Estimate(keep, centroid, box)


def _pairwise_sets(stats: tuple[torch.Tensor, torch.Tensor]) -> list[torch.Tensor]:
    """Per other view j: (N,) bool, the kept voxels positive in both the current view and view j."""
    positive = (stats[0] > 0.5) & stats[1]
    return [positive[0] & positive[j] for j in range(1, positive.shape[0])]


# A pairwise set of fewer voxels than this says nothing reliable about depth.
_MIN_PAIRWISE_VOXELS = 3


def _pairwise_centroid(config: FusionConfig, points: torch.Tensor, pairs: list[torch.Tensor],
                       current_logits: torch.Tensor, current: Camera, cameras: Sequence[Camera],
                       isocenter: torch.Tensor | None, fallback: torch.Tensor) -> torch.Tensor:
    uv = positive_centroid_uv(current_logits)
    if uv is None:
        return fallback
    origin, direction = current.rays(uv)
    origins, directions, weights = [origin.numpy()], [direction.numpy()], [config.current_weight]
    for j, pair in enumerate(pairs, start=1):
        if int(pair.sum()) >= _MIN_PAIRWISE_VOXELS:
            source = cameras[j].center.to(dtype=torch.float64, device="cpu").numpy()
            origins.append(source)
            directions.append(points[pair].mean(0).numpy() - source)
            weights.append(1.0)
    prior = None
    if isocenter is not None and config.prior_weight > 0:
        prior = (isocenter.numpy(), current.principal_axis.numpy(), config.prior_weight)
    point = triangulate(np.stack(origins), np.stack(directions), np.array(weights), prior=prior)
    return fallback if point is None else torch.from_numpy(point)


def _window_box(config: FusionConfig, points: torch.Tensor, pairs: list[torch.Tensor],
                current_logits: torch.Tensor, current: Camera, cameras: Sequence[Camera],
                centroid: torch.Tensor, grid: VoxelGrid, half: torch.Tensor, fallback: Box3D) -> Box3D:
    axis = current.principal_axis
    source = current.center
    depth = (points - source) @ axis
    lows, highs = [], []
    for j, pair in enumerate(pairs, start=1):
        other = cameras[j].to(dtype=torch.float64, device="cpu")
        wide = float(angle_between(current, other)) >= config.wide_deg
        if wide and int(pair.sum()) >= _MIN_PAIRWISE_VOXELS:
            q = torch.quantile(depth[pair], torch.tensor([0.1, 0.9], dtype=torch.float64))
            lows.append(float(q[0]))
            highs.append(float(q[1]))
    if lows and max(lows) <= min(highs):
        lo, hi = max(lows), min(highs)
    else:  # no wide view, or wide views that disagree on the depth
        middle = float((centroid.to(torch.float64) - source) @ axis)
        lo, hi = middle - config.window_mm, middle + config.window_mm
    rows, cols = torch.nonzero(current_logits.detach().cpu() > 0, as_tuple=True)
    if rows.numel() == 0:
        return fallback
    uv = torch.stack([cols, rows], -1).to(torch.float64) + 0.5
    origins, directions = current.rays(uv)
    # Points at camera depth z on the rays: o + d z / (d . axis); the box of segments is that of their ends.
    scale = 1.0 / (directions @ axis)
    ends = torch.cat([origins + directions * (lo * scale)[:, None],
                      origins + directions * (hi * scale)[:, None]])
    bounds_lo, bounds_hi = grid.bounds()
    box = Box3D(ends.min(0).values - half, ends.max(0).values + half).intersection(
        Box3D(bounds_lo.to(torch.float64), bounds_hi.to(torch.float64)))
    return fallback if box.is_empty else box


# ============================================================================================ results
@dataclass(frozen=True)
class Localization:
    """Where a prompted structure is, from the twin's views.

    Attributes
    ----------
    prompt : str
    mode : "3d" | "2d"
        "3d": fused from >= 2 views; "2d": the current image alone (no second suitable view, or an
        empty 3D result — `reason` says which).
    views : tuple
        `view_id`s used, current first.
    config : FusionConfig
    reconstruction : Reconstruction or None
        The kept voxels after post-processing ("3d" mode).
    centroid : (3,) float64 tensor, mm, world, or None
        3D: the config's centroid (`FusionConfig.centroid`); 2D: the 2D centroid's ray met with the
        plane through the isocentre parallel to the detector. None when nothing was found.
    bbox : Box3D or None
        3D mode only.
    rect : Rect
        The structure's rectangle in the current view's pixels (3D: `bbox` projected; 2D: the positive
        pixels' bounding rectangle); empty when nothing was found.
    fallback : Fallback2D or None
        2D mode: the current image's result.
    timings : dict str -> float, seconds
        "segment", "fuse", "postprocess", "total".
    reason : str
    """

    prompt: str
    mode: Literal["3d", "2d"]
    views: tuple
    config: FusionConfig
    reconstruction: Reconstruction | None
    centroid: torch.Tensor | None
    bbox: Box3D | None
    rect: Rect
    fallback: Fallback2D | None = None
    timings: dict[str, float] = field(default_factory=dict)
    reason: str = ""

    @property
    def found(self) -> bool:
        """True when a centroid exists."""
        return self.centroid is not None


# ============================================================================================ the twin
_PRESET_ANGLES = {"ap": (0.0, 0.0), "lateral": (90.0, 0.0)}


class DigitalTwin:
    """A patient digital twin over a growing history of views.

    Parameters
    ----------
    segmenter : Segmenter
        `(view, prompts) -> (len(prompts), h, w)` logits.
    grid : VoxelGrid, optional
        Fusion grid. Default: built per localization, 3 mm (`spacing_mm`), axis-aligned, around the
        current view's isocentre and covering the part of the current view's frustum within
        `depth_mm` of the isocentre, cut to what every selected view sees (the common field of view).
    rule : str or FusionConfig
        Fusion configuration: "best" (default; docs/evaluation.md), "paper", "mean", "vote", or a
        `FusionConfig`.
    min_separation, dedupe, max_views : view selection (`select_views`); the paper's 30°, 10°, 5.
    cache_size : int
        Segmentations kept, per (view, prompt), least recently used out.
    spacing_mm : float
        Voxel size of the default grid.
    depth_mm : float
        Half-depth along the current principal ray of the default grid's region (a torso is about
        250 x 350 mm across).
    sid : float, mm
        Source-isocentre distance used to place the isocentre on the current principal ray when a
        view has no `pose` (default the Loop-X's 747.09 mm, the paper's device).
    device : torch device, optional
        Fusion device (`backproject(device=...)`).
    """

    def __init__(
        self,
        segmenter: object,
        grid: VoxelGrid | None = None,
        rule: str | FusionConfig = "best",
        *,
        min_separation: float = 30.0,
        dedupe: float = 10.0,
        max_views: int = 5,
        cache_size: int = 512,
        spacing_mm: float = 3.0,
        depth_mm: float = 250.0,
        sid: float = LOOP_X.sid,
        device: torch.device | str | None = None,
    ) -> None:
        if not callable(segmenter):
            raise TypeError(f"segmenter: expected a Segmenter (view, prompts) -> logits, "
                            f"got {type(segmenter).__name__}")
        if grid is not None and not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid or None, got {type(grid).__name__}")
        if not isinstance(cache_size, int) or isinstance(cache_size, bool) or cache_size < 1:
            raise ValueError(f"cache_size: expected an int >= 1, got {cache_size!r}")
        for name, value in (("spacing_mm", spacing_mm), ("depth_mm", depth_mm), ("sid", sid)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive length in mm, got {value!r}")
        self.segmenter = segmenter
        self.grid = grid
        self.config = config_from(rule)
        self.min_separation, self.dedupe, self.max_views = min_separation, dedupe, max_views
        self.cache_size = cache_size
        self.spacing_mm, self.depth_mm, self.sid = float(spacing_mm), float(depth_mm), float(sid)
        self.device = device
        self.history: list[View] = []
        self._cache: OrderedDict[tuple, tuple[View | None, torch.Tensor]] = OrderedDict()

    def __repr__(self) -> str:
        return f"DigitalTwin({len(self.history)} views, config={self.config.name!r})"

    # ------------------------------------------------------------------ history
    def add(self, view: View) -> None:
        """Append a view to the history; it becomes the current view."""
        if not isinstance(view, View):
            raise TypeError(f"view: expected a View, got {type(view).__name__}")
        self.history.append(view)

    @property
    def current(self) -> View:
        """The most recently added view."""
        if not self.history:
            raise ValueError("history: the twin has no view yet (call add(view) first)")
        return self.history[-1]

    def _key(self, view: View) -> object:
        return view.view_id if view.view_id is not None else id(view)

    def segment(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """(len(prompts), h, w) logits of `view`: cached, or from one segmenter call for the missing ones."""
        prompts = check_prompts(prompts)
        key = self._key(view)
        missing = [p for p in dict.fromkeys(prompts) if (key, p) not in self._cache]
        if missing:
            out = validate_logits(self.segmenter(view, missing), view, missing,
                                  name=f"{self.segmenter!r} output")
            # A view without a view_id is keyed by id(view); the entry keeps the view alive so that its id
            # cannot be reused by another view (which would otherwise be served this view's logits).
            owner = view if view.view_id is None else None
            for p, lg in zip(missing, out):
                self._cache[(key, p)] = (owner, lg)
                self._cache.move_to_end((key, p))
        maps = []
        for p in prompts:
            self._cache.move_to_end((key, p))
            maps.append(self._cache[(key, p)][1])
        result = torch.stack(maps)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return result

    # ------------------------------------------------------------------ geometry helpers
    def isocenter(self, view: View) -> torch.Tensor:
        """(3,) float64 mm, world: `view.pose.isocenter`, else the point `sid` along its principal ray."""
        if view.pose is not None:
            return torch.tensor(view.pose.isocenter, dtype=torch.float64)
        cam = view.camera
        return cam.center.to(torch.float64).cpu() + self.sid * cam.principal_axis.to(torch.float64).cpu()

    def _frustum_box(self, view: View, iso: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cam = view.camera.to(dtype=torch.float64, device="cpu")
        h, w = cam.image_size
        corners = torch.tensor([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]], dtype=torch.float64)
        origins, dirs = cam.rays(corners)
        axis = cam.principal_axis
        depth_iso = float(axis @ (iso - cam.center))
        pts = []
        for depth in (max(1.0, depth_iso - self.depth_mm), depth_iso + self.depth_mm):
            t = depth / (dirs @ axis)
            pts.append(origins + t[:, None] * dirs)
        pts = torch.cat(pts)
        return pts.min(0).values, pts.max(0).values

    def default_grid(self, views: Sequence[View]) -> VoxelGrid:
        """The default fusion grid for `views` (current first); see the class docstring."""
        iso = self.isocenter(views[0])
        lo, hi = self._frustum_box(views[0], iso)
        for view in views[1:]:
            a, b = self._frustum_box(view, self.isocenter(view))
            lo2, hi2 = torch.maximum(lo, a), torch.minimum(hi, b)
            if bool((hi2 > lo2 + self.spacing_mm).all()):
                lo, hi = lo2, hi2
        return VoxelGrid.covering(lo, hi, self.spacing_mm)

    # ------------------------------------------------------------------ localization
    def _selected(self, current: View | None) -> list[View]:
        cur = self.current if current is None else current
        return select_views(self.history, cur, self.min_separation, self.dedupe, self.max_views)

    def localize(self, prompt: str, *, current: View | None = None) -> Localization:
        """Localize one prompted structure (see `localize_many`)."""
        return self.localize_many([prompt], current=current)[0]

    def localize_many(self, prompts: Sequence[str], *, current: View | None = None) -> list[Localization]:
        """Localize several prompts in one fused pass over the selected views.

        Parameters
        ----------
        prompts : sequence of str
        current : View, optional
            The view to localize in (default the most recently added).

        Returns
        -------
        list of Localization, one per prompt, in order.
        """
        from .backproject import backproject

        prompts = check_prompts(prompts)
        t0 = time.perf_counter()
        views = self._selected(current)
        logits = [self.segment(v, prompts) for v in views]
        t1 = time.perf_counter()
        if len(views) < 2:
            reason = f"no second view >= {self.min_separation:g}° from the current one"
            return [self._fallback(p, views[0], logits[0][i], t0, t1, reason) for i, p in enumerate(prompts)]
        cameras = [logits_camera(v, lg) for v, lg in zip(views, logits)]
        grid = self.grid if self.grid is not None else self.default_grid(views)
        cfg = self.config
        recs = backproject(list(logits), cameras, grid, min_views=cfg.min_views, rule=cfg.rule,
                           quorum=cfg.quorum, device=self.device)
        t2 = time.perf_counter()
        ids = tuple(v.view_id for v in views)
        iso = self.isocenter(views[0])
        out = []
        for i, (prompt, rec) in enumerate(zip(prompts, recs)):
            t3 = time.perf_counter()
            est = postprocess(rec, cfg, [lg[i] for lg in logits], cameras, iso)
            if est.centroid is None:
                out.append(self._fallback(prompt, views[0], logits[0][i], t0, t1,
                                          "the 3D reconstruction is empty"))
                continue
            t4 = time.perf_counter()
            # Segmentation and fusion ran once for all prompts: each localization reports the shared time.
            out.append(Localization(prompt, "3d", ids, cfg, est.reconstruction, est.centroid, est.bbox,
                                    est.bbox.project(views[0].camera),
                                    timings={"segment": t1 - t0, "fuse": t2 - t1, "postprocess": t4 - t3,
                                             "total": (t2 - t0) + (t4 - t3)}))
        return out

    def _fallback(self, prompt: str, view: View, logits: torch.Tensor, t0: float, t1: float,
                  reason: str) -> Localization:
        camera = logits_camera(view, logits)
        fb = localize_2d(logits.to(torch.float32), camera, self.isocenter(view))
        same = camera.image_size == view.camera.image_size
        rect = fb.rect if same else _rescale(fb.rect, camera, view.camera)
        centroid = None if fb.is_empty else fb.point
        t2 = time.perf_counter()
        return Localization(prompt, "2d", (view.view_id,), self.config, None, centroid, None, rect, fb,
                            timings={"segment": t1 - t0, "fuse": 0.0, "postprocess": t2 - t1,
                                     "total": t2 - t0},
                            reason=reason)

    # ------------------------------------------------------------------ actions
    def collimation(self, prompt: str, camera: Camera | None = None, *, margin_mm: float = 0.0) -> Rect:
        """The collimation rectangle (pixels) of `camera` (default the current view's) around a structure.

        3D mode: the structure's box (grown by `margin_mm`) projected into `camera`, clipped to the
        detector. 2D mode: the current image's rectangle; for another camera, its corners are placed on
        the plane through the isocentre parallel to the current detector and projected (exact for a
        camera that differs by a translation parallel to the detector, as in the paper's 2D mode).
        An empty `Rect` when nothing was found.
        """
        loc = self.localize(prompt)
        cam = self.current.camera if camera is None else camera
        if not isinstance(cam, Camera):
            raise TypeError(f"camera: expected a Camera or None, got {type(cam).__name__}")
        if loc.mode == "3d":
            return loc.bbox.expand(margin_mm).project(cam)
        if loc.rect.is_empty:
            return Rect.empty()
        current = self.current.camera
        if cam.allclose(current):
            return loc.rect
        corners = torch.tensor([[loc.rect.u0, loc.rect.v0], [loc.rect.u1, loc.rect.v0],
                                [loc.rect.u0, loc.rect.v1], [loc.rect.u1, loc.rect.v1]], dtype=torch.float64)
        iso = self.isocenter(self.current)
        c64 = current.to(dtype=torch.float64, device="cpu")
        origins, dirs = c64.rays(corners)
        axis = c64.principal_axis
        t = float(axis @ (iso - c64.center)) / (dirs @ axis)
        uv, _ = cam.to(dtype=torch.float64, device="cpu").project(origins + t[:, None] * dirs)
        if not bool(torch.isfinite(uv).all()):
            return Rect.empty()
        lo, hi = uv.min(0).values, uv.max(0).values
        return Rect(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])).clip(cam.image_size)

    def collimation_box(self, prompt: str, *, margin_mm: float = 0.0) -> Box3D:
        """The patient-space collimation box (mm, world) of a structure (the Loop-X's 3D collimation).

        Raises EmptyReconstructionError in 2D mode or when nothing was found: a box needs depth.
        """
        loc = self.localize(prompt)
        if loc.bbox is None:
            raise EmptyReconstructionError(f"collimation_box: no 3D box for {prompt!r} "
                                           f"({loc.mode} mode: {loc.reason})")
        return loc.bbox.expand(margin_mm)

    def viewfinder(
        self, prompt: str, orientation: Orientation = "ap", preset: CArmPose | None = None
    ) -> CArmPose:
        """A C-arm pose that centres a structure, looking from `orientation`.

        Parameters
        ----------
        prompt : str
            The anatomy, or "current" to keep the current isocentre.
        orientation : "ap" | "lateral" | "current"
            AP (alpha = beta = 0), lateral (LAO 90: detector on the patient's left) or the current
            view's angles.
        preset : CArmPose, optional
            Device (distances, detector) to use; default the current view's pose, else `LOOP_X` with
            2x binning.

        Returns
        -------
        CArmPose whose image centre (W/2, H/2) shows the structure's centroid: its isocentre is the
        centroid, or, with a slid detector (`detector_offset`), the centroid translated so that the ray
        through the image centre meets it at the same depth. In 2D mode the depth is unknown: the
        isocentre moves only parallel to the current detector (the paper's translation of the imaging
        centre), to where the 2D centroid's ray meets the plane of the current isocentre.

        Raises
        ------
        EmptyReconstructionError
            When the structure is not found in any view.
        """
        if orientation not in ("ap", "lateral", "current"):
            raise ValueError(f"orientation: expected 'ap', 'lateral' or 'current', got {orientation!r}")
        current = self.current
        base = preset if preset is not None else current.pose
        if base is None:
            base = LOOP_X.binned(2)
        if not isinstance(base, CArmPose):
            raise TypeError(f"preset: expected a CArmPose or None, got {type(preset).__name__}")
        if prompt.strip().lower() == "current":
            target = self.isocenter(current)
        else:
            loc = self.localize(prompt)
            if loc.centroid is None:
                raise EmptyReconstructionError(f"viewfinder: {prompt!r} was not found in the current view")
            target = loc.centroid
        if orientation == "current":
            if current.pose is not None:
                alpha, beta = current.pose.alpha, current.pose.beta
            else:
                from .geometry.carm import angles_from_direction

                alpha, beta = angles_from_direction(current.camera.principal_axis)
        else:
            alpha, beta = _PRESET_ANGLES[orientation]
        target = torch.as_tensor(target, dtype=torch.float64).cpu()
        pose = base.replace(alpha=alpha, beta=beta, isocenter=tuple(float(x) for x in target))
        keep_isocenter = prompt.strip().lower() == "current"
        if not keep_isocenter and any(float(x) != 0.0 for x in base.detector_offset):
            # A slid detector puts the isocentre at the principal point, not the image centre: translate
            # the whole C-arm (source and detector move rigidly with the isocentre) by the offset, at the
            # target's depth, between the target and the image centre's ray.
            cam = pose.camera(dtype=torch.float64)
            h, w = cam.image_size
            origin, direction = cam.rays(torch.tensor([[w / 2.0, h / 2.0]], dtype=torch.float64))
            axis = cam.principal_axis
            t = float(axis @ (target - cam.center)) / float(direction[0] @ axis)
            centre_point = origin[0] + t * direction[0]
            pose = pose.replace(isocenter=tuple(float(x) for x in 2 * target - centre_point))
        return pose


def _rescale(rect: Rect, src: Camera, dst: Camera) -> Rect:
    """A rectangle in `src` pixels as `dst` pixels, for two resolutions of one detector."""
    sy = dst.image_size[0] / src.image_size[0]
    sx = dst.image_size[1] / src.image_size[1]
    return Rect(rect.u0 * sx, rect.v0 * sy, rect.u1 * sx, rect.v1 * sy)


def with_name(config: FusionConfig, name: str, **changes: object) -> FusionConfig:
    """A copy of a config under another name, with some fields changed."""
    return replace(config, name=name, **changes)


__all__ = [
    "BEST",
    "CONFIGS",
    "PAPER",
    "DigitalTwin",
    "Estimate",
    "FusionConfig",
    "Localization",
    "config_from",
    "consensus_weights",
    "positive_centroid_uv",
    "postprocess",
    "sample_logits",
    "triangulate",
    "weighted_box",
    "with_name",
]

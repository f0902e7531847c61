"""Estimators: how a `FusionConfig` turns fused voxels into a centroid and a box.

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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from .geometry.camera import Camera, angle_between
from .grid import VoxelGrid
from .reconstruction import Box3D, Reconstruction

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



__all__ = [
    "BEST",
    "CONFIGS",
    "PAPER",
    "Estimate",
    "FusionConfig",
    "config_from",
    "consensus_weights",
    "positive_centroid_uv",
    "postprocess",
    "sample_logits",
    "triangulate",
    "weighted_box",
]

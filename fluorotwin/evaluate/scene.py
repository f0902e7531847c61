"""What the per-primary tasks of the paper's protocol share: a phantom's segmented session, and the subsets.

`build_scene` segments every view of a session for every prompt once (at the segmenter's resolution),
projects the ground truth into every view and packs it on the phantom's grid; `SceneSegmenter` answers a
`DigitalTwin` from those stored segmentations, so that the protocol's twins run exactly as a user's twin
with the same segmenter would, without segmenting again; `draw_subsets` draws the random view subsets per
primary (current) view, optionally only subsets of images that share a structure (the paper's "images
with common structures").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .. import metrics
from .._checks import clip_text
from ..geometry.camera import Camera
from ..grid import VoxelGrid
from ..pixels import pixel_centroid
from ..segment._cache import camera_key
from ..segment.protocol import check_prompts, check_view_and_prompts, logits_camera, segment_with_confidence
from ..views import View

if TYPE_CHECKING:
    from ..segment.oracle import OracleSegmenter


@dataclass
class Scene:
    """Everything the per-primary tasks need for one phantom (picklable, about 100 MB for 46 views, 31
    prompts and 128² logits).

    Attributes
    ----------
    name : str
    grid : VoxelGrid
        The evaluation grid = the ground truth's grid (axis-aligned, either sign of spacing); the protocol's
        twins fuse on it.
    views : list of View
        The session as the protocol's twins are given it: each view's camera and pose, no image (the
        segmentations are stored) and no timestamp (the paper ignores acquisition time, so the order in
        which a subset lists its views is the twin's order of recency).
    cameras : list of Camera
        Per view, the camera of its logits (float64, CPU).
    view_ids : list
    prompts : tuple of str
    logits : (V, P, h, w) float32 numpy
        The segmenter's logits per view and prompt (bit for bit what a float32 segmenter, such as the
        oracle, returned).
    confidence : (V, P) float32 numpy
        The segmenter's per-prompt confidence (predicted IoU) per view; NaN where it gave none.
    gt : (P, ceil(I J K / 8)) uint8
        Ground-truth masks on `grid`, bit-packed (C order).
    truth_pixels : (V, P) int64
        Pixels of each prompt's projected ground truth at the logits' resolution.
    truth_centroids_2d : (V, P, 2) float64, pixels (u, v) of the logits
        `fluorotwin.pixels.pixel_centroid` of the projected ground truth (NaN where it is empty).
    dice : (V, P) float64
        `fluorotwin.metrics.dice` of the positive logits against the projected ground truth (NaN where
        the ground truth is empty).
    centroids_2d : (V, P, 2) float64, pixels (u, v) of the logits
        The library's 2D centroid of each view's logits (`fluorotwin.pixels.pixel_centroid`: the
        probability-weighted mean of the positive pixel centres; NaN when none is positive).
    isocenters : (V, 3) float64, mm, world
        Each view's `pose.isocenter` (NaN for a view without a pose).
    """

    name: str
    grid: VoxelGrid
    views: list[View]
    cameras: list[Camera]
    view_ids: list
    prompts: tuple[str, ...]
    logits: np.ndarray
    confidence: np.ndarray
    gt: np.ndarray
    truth_pixels: np.ndarray
    truth_centroids_2d: np.ndarray
    dice: np.ndarray
    centroids_2d: np.ndarray
    isocenters: np.ndarray
    # gt_voxels' results, found once per process (a scene travels to each worker pickled).
    _gt_voxels: dict[int, torch.Tensor] = field(default_factory=dict, init=False, repr=False, compare=False)

    def isocenter(self, view: int) -> torch.Tensor | None:
        """(3,) float64 mm of view `view`'s isocentre, or None when it has no pose."""
        point = self.isocenters[view]
        return torch.from_numpy(point.copy()) if np.isfinite(point).all() else None

    def gt_mask(self, p: int) -> torch.Tensor:
        """(I, J, K) bool: the ground truth of prompt p on `grid`."""
        flat = np.unpackbits(self.gt[p], count=self.grid.num_voxels).astype(bool)
        return torch.from_numpy(flat.reshape(self.grid.shape))

    def gt_voxels(self, p: int) -> torch.Tensor:
        """(M,) int64: the flat indices of prompt p's ground-truth voxels on `grid`, increasing (cached)."""
        if p not in self._gt_voxels:
            flat = np.unpackbits(self.gt[p], count=self.grid.num_voxels)
            self._gt_voxels[p] = torch.from_numpy(np.flatnonzero(flat))
        return self._gt_voxels[p]

    def shows(self, min_pixels: int = 1) -> np.ndarray:
        """(V, P) bool: view v shows prompt p (its projected ground truth has >= `min_pixels` pixels)."""
        return self.truth_pixels >= max(1, int(min_pixels))

    def segmenter(self) -> SceneSegmenter:
        """A segmenter that answers from this scene's stored segmentations (`SceneSegmenter`)."""
        return SceneSegmenter(self)


class SceneSegmenter:
    """A `ConfidentSegmenter` that answers from a `Scene`'s stored segmentations: no model runs.

    A view is recognised by its `view_id` *and* its exact camera (as the twin's own cache keys it), so
    another image that reuses an id is refused rather than served the scene's logits. The logits are the
    stored float32 arrays, exactly as the scene's segmenter returned them, with its confidences: a twin
    given this segmenter computes bit for bit what it computes with the original one.

    Parameters
    ----------
    scene : Scene
    """

    def __init__(self, scene: Scene) -> None:
        if not isinstance(scene, Scene):
            raise TypeError(f"scene: expected a Scene, got {type(scene).__name__}")
        self.scene = scene
        self._views = {(v.view_id, camera_key(v.camera)): i for i, v in enumerate(scene.views)}
        self._prompts = {p: i for i, p in enumerate(scene.prompts)}

    def __repr__(self) -> str:
        return f"SceneSegmenter({self.scene.name!r}, {len(self._views)} views, {len(self._prompts)} prompts)"

    def _indices(self, view: View, prompts: Sequence[str]) -> tuple[int, list[int]]:
        prompts = check_view_and_prompts(view, prompts)
        v = self._views.get((view.view_id, camera_key(view.camera)))
        if v is None:
            raise ValueError(f"view: expected a view of scene {self.scene.name!r} (its view_id and camera), "
                             f"got view_id {clip_text(repr(view.view_id))}")
        missing = [p for p in prompts if p not in self._prompts]
        if missing:
            raise ValueError(f"prompts: expected prompts of scene {self.scene.name!r}, got unknown "
                             f"{clip_text(repr(missing))}")
        return v, [self._prompts[p] for p in prompts]

    def segment_with_confidence(
        self, view: View, prompts: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Stored logits (len(prompts), h, w) float32 and confidences (len(prompts),), or None when the
        scene's segmenter gave none for some of them."""
        v, rows = self._indices(view, prompts)
        logits = torch.from_numpy(self.scene.logits[v, rows])
        confidence = self.scene.confidence[v, rows]
        return logits, None if np.isnan(confidence).any() else torch.from_numpy(confidence)

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """Stored logits (len(prompts), h, w) float32 of `view`."""
        v, rows = self._indices(view, prompts)
        return torch.from_numpy(self.scene.logits[v, rows])


def _axis_aligned(grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), signed spacing (3,)) mm of an axis-aligned grid; ValueError otherwise.

    The evaluation's voxel-wise box counts index the grid along the world axes. An index axis may run
    against its world axis (negative spacing: a RAS-ordered NIfTI, slices stored head to feet).
    """
    a = grid.world_from_index.numpy()
    block = a[:3, :3]
    if not np.allclose(block, np.diag(np.diag(block))) or not bool((np.diag(block) != 0).all()):
        raise ValueError("grid: the evaluation needs an axis-aligned grid (each index axis along a world "
                         f"LPS axis), got world_from_index[:3, :3] = {np.round(block, 6).tolist()}")
    return a[:3, 3].copy(), np.diag(block).copy()


@dataclass
class _Segmented:
    """The per-view part of a scene (what `_segment_views` returns)."""

    logits: np.ndarray  # (v, P, h, w) float32
    confidence: np.ndarray  # (v, P) float32, NaN: none given
    truth_pixels: np.ndarray  # (v, P) int64
    truth_centroids_2d: np.ndarray  # (v, P, 2) float64
    dice: np.ndarray  # (v, P) float64
    cameras: list[Camera]  # the logits' cameras, float64


def _segment_views(phantom: Any, views: Sequence[View], prompts: Sequence[str], segmenter: Any) -> _Segmented:
    """Segment `views` for every prompt (one segmenter call per view) and project their ground truth.

    The ground truth of a view is the segmenter's own (`segmenter.ground_truth(view, prompt, size)`, the
    oracle's cached masks) when it has one, else `phantom.project_mask(prompt, camera)` at the logits'
    resolution.
    """
    truth_of = getattr(segmenter, "ground_truth", None)
    maps, confidences, cameras, pixels, centres, dice = [], [], [], [], [], []
    for view in views:
        lg, conf = segment_with_confidence(segmenter, view, list(prompts))
        lg = lg.detach().cpu()
        maps.append(lg.numpy().astype(np.float32, copy=False))
        confidences.append(np.full(len(prompts), np.nan, np.float32) if conf is None
                           else conf.detach().cpu().numpy().astype(np.float32))
        size = tuple(lg.shape[-2:])
        camera = logits_camera(view, lg)
        cameras.append(camera.to(dtype=torch.float64, device="cpu"))
        truths = []
        for prompt in prompts:
            if callable(truth_of):
                truth = np.asarray(truth_of(view, prompt, size), dtype=bool)
            else:
                truth = phantom.project_mask(prompt, camera)
                truth = np.asarray(truth.cpu() if isinstance(truth, torch.Tensor) else truth, dtype=bool)
            if truth.shape != size:
                raise ValueError(f"ground truth of {prompt!r} in view {clip_text(repr(view.view_id))}: "
                                 f"expected shape {size}, got {truth.shape}")
            truths.append(torch.from_numpy(truth))
        truth = torch.stack(truths)
        pixels.append(truth.sum((-2, -1)).numpy().astype(np.int64))
        centres.append(pixel_centroid(truth).numpy())
        dice.append([metrics.dice(lg[p] > 0, truth[p]) if truth[p].any() else np.nan
                     for p in range(len(prompts))])
    h, w = maps[0].shape[-2:] if maps else (0, 0)
    return _Segmented(np.stack(maps) if maps else np.zeros((0, len(prompts), h, w), np.float32),
                      np.array(confidences, np.float32).reshape(-1, len(prompts)),
                      np.array(pixels, np.int64).reshape(-1, len(prompts)),
                      np.array(centres, np.float64).reshape(-1, len(prompts), 2),
                      np.array(dice, np.float64).reshape(-1, len(prompts)), cameras)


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
        `phantom.grid` is the evaluation grid (axis-aligned), `phantom.mask(prompt)` a bool volume on it
        and `phantom.project_mask(prompt, camera)` its projection (used when the segmenter has no
        `ground_truth`).
    views : sequence of View
        The session (unique `view_id`s).
    prompts : sequence of str
    segmenter : Segmenter
        E.g. `OracleSegmenter`; a `ConfidentSegmenter`'s confidences are kept.
    name : str

    Returns
    -------
    Scene
    """
    prompts = check_prompts(prompts)
    views = list(views)
    ids = [v.view_id for v in views]
    if None in ids or len(set(ids)) != len(ids):
        raise ValueError(f"views: expected unique, non-None view_ids, got {clip_text(repr(ids))} "
                         f"({len(ids)} views)")
    grid = phantom.grid
    _axis_aligned(grid)
    seg = _segment_views(phantom, views, prompts, segmenter)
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
    bare = [View(None, v.camera, None, v.view_id, v.pose) for v in views]
    return Scene(name, grid, bare, seg.cameras, ids, prompts, seg.logits, seg.confidence, np.stack(gt),
                 seg.truth_pixels, seg.truth_centroids_2d, seg.dice,
                 pixel_centroid(torch.from_numpy(seg.logits)).numpy(), isocenters)


def draw_subsets(
    n_views: int,
    total: int = 2000,
    n_range: tuple[int, int] = (2, 5),
    seed: int = 0,
    *,
    shows: np.ndarray | None = None,
) -> list[list[tuple[int, ...]]]:
    """Random view subsets per primary view: `result[i]` lists tuples (i, j1, ..., j_{n-1}).

    About `total` subsets in all, spread evenly over primaries and over n in `n_range` (inclusive);
    additional views are drawn without replacement and subsets are unique (as sets) per primary. With
    `shows`, only subsets of images with a common structure are drawn (the paper's protocol): some prompt
    is shown by every view of the subset; the additional views are drawn among the views that share a
    prompt with the primary, and a draw without a common prompt is redrawn.

    Parameters
    ----------
    n_views : int
        Views in the session.
    total : int
        Subsets in all (fewer where a (primary, n) cell has fewer distinct subsets than its share).
    n_range : (lo, hi)
        Views per subset, the primary included: 2 <= lo <= hi <= n_views.
    seed : int
    shows : (n_views, P) bool, optional
        Which view shows which prompt (`Scene.shows`). A cell whose valid subsets are rare may end with
        fewer than its share: a cell gives up after 50 draws per subset asked plus 200.

    Returns
    -------
    list over primaries of lists of tuples of view indices, the primary first, the others ascending.
    `evaluate_primary` takes that order as the acquisition order, lowest index most recent. The paper
    ignores acquisition time and `random_views` draws its poses at random (a repeat, later in the
    session, jitters an earlier pose by a few degrees), so the order only breaks ties between views too
    close to keep both; it stays fixed so that every published protocol number reproduces.
    """
    lo, hi = n_range
    if not 2 <= lo <= hi or hi > n_views:
        raise ValueError(f"n_range: expected 2 <= lo <= hi <= n_views = {n_views}, got {n_range}")
    if total < 1:
        raise ValueError(f"total: expected a positive number of subsets, got {total}")
    if shows is not None:
        shows = np.asarray(shows)
        if shows.dtype != bool or shows.ndim != 2 or shows.shape[0] != n_views:
            raise ValueError(f"shows: expected a ({n_views}, P) bool array, got {shows.dtype} {shows.shape}")
    rng = np.random.default_rng(seed)
    cells = [(i, n) for i in range(n_views) for n in range(lo, hi + 1)]
    per_cell = np.full(len(cells), total // len(cells))
    per_cell[rng.permutation(len(cells))[: total % len(cells)]] += 1
    out: list[list[tuple[int, ...]]] = [[] for _ in range(n_views)]
    for (i, n), k in zip(cells, per_cell):
        if shows is None:
            others = np.array([j for j in range(n_views) if j != i])
        else:
            others = np.array([j for j in range(n_views) if j != i and (shows[j] & shows[i]).any()])
        if len(others) < n - 1:
            continue
        seen: set[tuple[int, ...]] = set()
        limit = math.comb(len(others), n - 1)
        tries = 0
        while len(seen) < min(int(k), limit) and (shows is None or tries < 50 * int(k) + 200):
            tries += 1
            extra = tuple(sorted(int(j) for j in rng.choice(others, n - 1, replace=False)))
            if extra in seen or (shows is not None and not shows[[i, *extra]].all(0).any()):
                continue
            seen.add(extra)
            out[i].append((i, *extra))
    return out


__all__ = ["Scene", "SceneSegmenter", "build_scene", "draw_subsets"]

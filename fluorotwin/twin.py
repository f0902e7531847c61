"""The patient digital twin: image history + segmenter + fusion -> 3D localization, collimation, viewfinding.

`DigitalTwin(segmenter)` keeps the views it is given (`add`), segments them on demand (one segmenter call
per view for all the prompts it needs, cached per (view, prompt)), selects views for fusion as the paper
does (`fluorotwin.views.select_views`: >= 30° apart, the most recent of near-duplicates, at most 5), fuses
their logits on a voxel grid (`fluorotwin.backproject.backproject`) and post-processes the result with a
named `FusionConfig`. Without a second suitable view it falls back to the current image alone, as the
paper does ("2d" mode).

The estimators (`FusionConfig`, `postprocess`, `postprocess_many`) live in `fluorotwin.estimators`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from ._checks import clip_text
from .boxes import Box3D, Rect
from .estimators import (
    FusionConfig,
    config_from,
    postprocess_many,
    triangulate,
)
from .fallback import Fallback2D, localize_2d
from .geometry.camera import Camera, angle_between
from .grid import VoxelGrid
from .reconstruction import EmptyReconstructionError, Reconstruction
from .segment._cache import camera_key
from .segment.protocol import check_prompts, logits_camera, segment_with_confidence
from .uncertainty import Uncertainty, image_ray, ray_information
from .views import View, check_selection, select_views

if TYPE_CHECKING:  # only for annotations: the C-arm module (pydantic) loads on first use
    from .geometry.carm import CArmPose

Orientation = Literal["ap", "lateral", "current"]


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
        "segment", "fuse", "postprocess", "total". `localize_many` segments, fuses and post-processes all
        its prompts together: each of its localizations reports those shared times.
    reason : str
    uncertainty : Uncertainty or None
        The centroid's Gaussian (`fluorotwin.uncertainty`): principal axes and sigmas (mm), its 90%
        region by `uncertainty.radii(0.9)`. In 2D mode the sigma along the current principal axis is
        infinite (the depth is unknown). None when nothing was found.
    box_confidence : float
        Probability, under `uncertainty`, that the centroid lies inside `bbox` (NaN when the depth is
        unknown: in 2D mode, or a 3D answer whose views fix no depth).
    current : View or None
        The view localized in (what a notebook draws the result on).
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
    uncertainty: Uncertainty | None = None
    box_confidence: float = math.nan
    current: View | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        # What a hand-edited results file is checked by (the twin builds only consistent ones).
        if self.mode not in ("3d", "2d"):
            raise ValueError(f"mode: expected '3d' or '2d', got {self.mode!r}")
        if self.mode == "3d" and (self.bbox is None or self.centroid is None):
            raise ValueError("mode: a '3d' localization needs its centroid and bbox")
        if self.centroid is not None and (not isinstance(self.centroid, torch.Tensor)
                                          or tuple(self.centroid.shape) != (3,)
                                          or not bool(torch.isfinite(self.centroid).all())):
            raise ValueError(f"centroid: expected a finite (3,) world point in mm or None, got "
                             f"{self.centroid!r:.200}")
        if not (isinstance(self.box_confidence, int | float) and (
                math.isnan(self.box_confidence) or 0.0 <= self.box_confidence <= 1.0)):
            raise ValueError(f"box_confidence: expected a probability in [0, 1] or NaN, got "
                             f"{self.box_confidence!r}")

    def _repr_png_(self) -> bytes | None:
        """The result drawn on its current view in a notebook (`fluorotwin.viz.localization_png`)."""
        if self.current is None:
            return None
        try:
            from .viz import localization_png

            # viz loads matplotlib on first use: the call, not the import, raises without the extra.
            return localization_png(self, self.current)
        except ImportError:
            return None

    @property
    def found(self) -> bool:
        """True when a centroid exists."""
        return self.centroid is not None


@dataclass(frozen=True)
class ViewSuggestion:
    """The next shot `DigitalTwin.suggest_view` advises.

    Attributes
    ----------
    pose : CArmPose
        Reachable (within the limits asked), isocentre at the structure's centroid.
    current_error_mm : float
        The centroid's predicted RMS error now, sqrt(trace(covariance)); inf when its depth is unknown.
    predicted_error_mm : float
        The same after adding this view: the information of one more ray through the centroid, added
        as if independent of the current segmentation. `fluorotwin.uncertainty` averages the other
        views' rays instead, so this is an optimistic bound, used to rank the poses; the error the
        twin reports after the shot is larger.
    separation_deg : float
        Acute angle between the suggested view and the nearest view of the history (>= the twin's
        `min_separation`, so that view selection will use it).
    """

    pose: CArmPose
    current_error_mm: float
    predicted_error_mm: float
    separation_deg: float

    @property
    def improvement(self) -> float:
        """Predicted fraction of the centroid's RMS error removed: 1 - predicted / current (1 from an
        unknown depth)."""
        if not math.isfinite(self.current_error_mm):
            return 1.0
        return 1.0 - self.predicted_error_mm / self.current_error_mm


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
    sid : float, mm, optional
        Source-isocentre distance that places the isocentre on a view's principal ray when the view has
        no `pose`. Default None: the twin assumes no device and takes the point nearest (least squares)
        to the principal rays of the selected views (of the whole history for a single-view answer);
        see `isocenter`.
    device : torch device, optional
        Fusion device (`backproject(device=...)`).

    Notes
    -----
    Thread safety: one writer and any number of readers may share a twin. Every public method takes the
    twin's lock (a re-entrant lock), so `add` from one thread and `localize` from others never see a
    half-updated history or segmentation cache; calls are serialized, not run in parallel.

    Segmentations are cached per (view_id, camera, prompt): a view is identified by its `view_id` *and* its
    exact camera, so two views that share an id but not a camera can never be served each other's logits;
    `add` refuses a second view with a known `view_id` whose camera or image differs.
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
        sid: float | None = None,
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
            if name == "sid" and value is None:
                continue
            if isinstance(value, bool) or not (isinstance(value, int | float) and math.isfinite(value)
                                               and value > 0):
                raise ValueError(f"{name}: expected a positive length in mm, got {value!r}")
        check_selection(min_separation, dedupe, max_views)
        self.segmenter = segmenter
        self.grid = grid
        self.config = config_from(rule)
        self.min_separation, self.dedupe, self.max_views = min_separation, dedupe, max_views
        self.cache_size = cache_size
        self.spacing_mm, self.depth_mm = float(spacing_mm), float(depth_mm)
        self.sid = None if sid is None else float(sid)
        self.device = device
        self.history: list[View] = []
        # (key, prompt) -> (the view when keyed by its id, logits, confidence, the image segmented)
        self._cache: OrderedDict[tuple, tuple] = OrderedDict()
        # The last default grid, with the views (held, so compared by identity) and settings it was built
        # from: every question between two shots fuses the same views on the same grid.
        self._last_grid: tuple[tuple[View, ...], tuple, VoxelGrid] | None = None
        self._lock = threading.RLock()

    def __repr__(self) -> str:
        return f"DigitalTwin({len(self.history)} views, config={self.config.name!r})"

    def _repr_html_(self) -> str | None:
        """An interactive 3D scene of the history's cameras in a notebook (`fluorotwin.viz.scene_html`)."""
        if not self.history:
            return None
        try:
            from .viz import scene_html

            return scene_html([v.camera for v in self.history])
        except ImportError:
            return None

    # ------------------------------------------------------------------ history
    def add(self, view: View) -> None:
        """Append a view to the history; it becomes the current view.

        Raises ValueError when the history already holds another view with the same `view_id` but a
        different camera or image (its cached segmentation would otherwise be ambiguous), or when the
        view has a timestamp and the history's do not, or the other way round (recency needs them all).
        """
        if not isinstance(view, View):
            raise TypeError(f"view: expected a View, got {type(view).__name__}")
        with self._lock:
            if self.history and (view.timestamp is None) != (self.history[-1].timestamp is None):
                # View selection orders by timestamp when every view has one and refuses a mix: a view
                # let in here would make every later localize fail.
                history = "have" if view.timestamp is None else "have no"
                this = "has none" if view.timestamp is None else f"has {view.timestamp!r}"
                raise ValueError(f"view: timestamp: the history's views {history} timestamps and this one "
                                 f"{this}; give every view a timestamp, or none")
            if view.view_id is not None:
                for old in self.history:
                    if old is view or old.view_id != view.view_id:
                        continue
                    if not (camera_key(old.camera) == camera_key(view.camera)
                            and _same_image(old.image, view.image)):
                        raise ValueError(
                            f"view: view_id {clip_text(repr(view.view_id))} is already in the history with "
                            "another camera or image; give each distinct image its own view_id")
            self.history.append(view)

    @property
    def current(self) -> View:
        """The most recently added view."""
        with self._lock:
            if not self.history:
                raise ValueError("history: the twin has no view yet (call add(view) first)")
            return self.history[-1]

    def _key(self, view: View) -> object:
        # The camera is part of the key: a reused view_id with another camera is another image.
        return (view.view_id if view.view_id is not None else id(view), camera_key(view.camera))

    def segment(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """(len(prompts), h, w) logits of `view`: cached, or from one segmenter call for the missing ones."""
        with self._lock:
            return self._segment(view, prompts)[0]

    def _segment(self, view: View, prompts: Sequence[str]) -> tuple[torch.Tensor, list[float | None]]:
        """Logits (len(prompts), h, w) and the segmenter's per-prompt confidences (None: not given)."""
        prompts = check_prompts(prompts)
        if not prompts:
            raise ValueError("prompts: expected at least one prompt, got none")
        key = self._key(view)
        missing = [p for p in dict.fromkeys(prompts) if (key, p) not in self._cache]
        for p in dict.fromkeys(prompts):
            if p not in missing and not _same_image(self._cache[(key, p)][3], view.image):
                # The key is (view_id, camera): another image under both (not in the history, where `add`
                # refuses it) would otherwise be served the cached image's logits.
                raise ValueError(f"view: view_id {clip_text(repr(view.view_id))} with this camera was "
                                 "segmented for another image; give each distinct image its own view_id")
        if missing:
            out, confidence = segment_with_confidence(self.segmenter, view, missing)
            # A view without a view_id is keyed by id(view); the entry keeps the view alive so that its id
            # cannot be reused by another view (which would otherwise be served this view's logits).
            owner = view if view.view_id is None else None
            for i, (p, lg) in enumerate(zip(missing, out)):
                conf = None if confidence is None else float(confidence[i])
                self._cache[(key, p)] = (owner, lg, conf, view.image)
                self._cache.move_to_end((key, p))
        entries = []
        for p in prompts:
            self._cache.move_to_end((key, p))
            entries.append(self._cache[(key, p)])
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return torch.stack([e[1] for e in entries]), [e[2] for e in entries]

    # ------------------------------------------------------------------ geometry helpers
    def isocenter(self, view: View, views: Sequence[View] | None = None) -> torch.Tensor | None:
        """(3,) float64 mm, world: where the C-arm of `view` points, from the views' own geometry.

        In order: `view.pose.isocenter`; the point `sid` along its principal ray when the twin was given a
        `sid`; the least-squares point nearest to the principal rays of `views` (default the whole
        history), when at least two of them are 1° or more apart; else None (one view without a pose:
        its depth is unknown).
        """
        if view.pose is not None:
            return torch.tensor(view.pose.isocenter, dtype=torch.float64)
        cam = view.camera.to(dtype=torch.float64, device="cpu")
        if self.sid is not None:
            return cam.center + self.sid * cam.principal_axis
        pool = [v for v in (self.history if views is None else views)]
        if view not in pool:
            pool = [view, *pool]
        cams = [v.camera.to(dtype=torch.float64, device="cpu") for v in pool]
        if max(float(angle_between(cam, other, direction="principal")) for other in cams) < 1.0:
            return None
        origins = np.stack([c.center.numpy() for c in cams])
        directions = np.stack([c.principal_axis.numpy() for c in cams])
        point = triangulate(origins, directions)
        return None if point is None else torch.from_numpy(point)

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
        iso = self.isocenter(views[0], views)
        lo, hi = self._frustum_box(views[0], iso)
        for view in views[1:]:
            a, b = self._frustum_box(view, self.isocenter(view, views))
            lo2, hi2 = torch.maximum(lo, a), torch.minimum(hi, b)
            if bool((hi2 > lo2 + self.spacing_mm).all()):
                lo, hi = lo2, hi2
        return VoxelGrid.covering(lo, hi, self.spacing_mm)

    def _default_grid_of(self, views: Sequence[View]) -> VoxelGrid:
        settings = (self.spacing_mm, self.depth_mm, self.sid)
        last = self._last_grid
        if (last is not None and last[1] == settings and len(last[0]) == len(views)
                and all(a is b for a, b in zip(last[0], views))):
            return last[2]
        grid = self.default_grid(views)
        self._last_grid = (tuple(views), settings, grid)
        return grid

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
        with self._lock:
            return self._localize_many(prompts, current)

    def _localize_many(self, prompts: Sequence[str], current: View | None) -> list[Localization]:
        from .backproject import backproject

        prompts = check_prompts(prompts)
        if not prompts:
            return []
        t0 = time.perf_counter()
        views = self._selected(current)
        segmented = [self._segment(v, prompts) for v in views]
        logits = [lg for lg, _ in segmented]
        t1 = time.perf_counter()
        cfg = self.config
        reason = None
        if len(views) < max(2, cfg.min_views):
            if len(views) < 2:
                reason = f"no second view >= {self.min_separation:g}° from the current one"
            else:
                reason = (f"{len(views)} views >= {self.min_separation:g}° apart, the rule "
                          f"{cfg.name!r} needs min_views = {cfg.min_views}")
        else:
            # Found once for the parallel-views check and the post-processing's depth prior (the default
            # grid, when not cached, finds it again).
            fused_iso = self.isocenter(views[0], views)
            if self.grid is None and fused_iso is None:
                # Views without poses whose principal rays are parallel (min_separation = 0 lets them
                # through) fix no point to build the default grid around: no depth either.
                reason = "the selected views are parallel and have no pose: no depth"
        if reason is not None:
            camera, iso = logits_camera(views[0], logits[0]), self.isocenter(views[0])
            return [self._fallback(p, views[0], logits[0][i], camera, iso, t0, t1, reason)
                    for i, p in enumerate(prompts)]
        cameras = [logits_camera(v, lg) for v, lg in zip(views, logits)]
        grid = self.grid if self.grid is not None else self._default_grid_of(views)
        recs = backproject(list(logits), cameras, grid, min_views=cfg.min_views, rule=cfg.rule,
                           quorum=cfg.quorum, device=self.device)
        t2 = time.perf_counter()
        estimates = postprocess_many(recs, cfg, logits, cameras, fused_iso,
                                     confidences=[conf for _, conf in segmented])
        t4 = time.perf_counter()
        ids = tuple(v.view_id for v in views)
        out = []
        alone: list[torch.Tensor | None] = []  # the current view's own isocentre for 2D answers, found once
        for i, (prompt, est) in enumerate(zip(prompts, estimates)):
            if est.centroid is None:
                alone = alone or [self.isocenter(views[0])]
                out.append(self._fallback(prompt, views[0], logits[0][i], cameras[0], alone[0], t0, t1,
                                          "the 3D reconstruction is empty"))
                continue
            confidence = math.nan
            if est.uncertainty is not None:
                confidence = est.uncertainty.box_confidence(est.bbox.lo, est.bbox.hi)
            # Segmentation, fusion and post-processing ran once for all prompts: each localization reports
            # the shared times.
            out.append(Localization(prompt, "3d", ids, cfg, est.reconstruction, est.centroid, est.bbox,
                                    est.bbox.project(views[0].camera),
                                    timings={"segment": t1 - t0, "fuse": t2 - t1, "postprocess": t4 - t2,
                                             "total": t4 - t0},
                                    uncertainty=est.uncertainty, box_confidence=confidence, current=views[0]))
        return out

    def _fallback(self, prompt: str, view: View, logits: torch.Tensor, camera: Camera,
                  iso: torch.Tensor | None, t0: float, t1: float, reason: str) -> Localization:
        """The 2D answer from `view`'s (h, w) `logits` alone; `camera` is `logits_camera(view, logits)`,
        `iso` `self.isocenter(view)` (found once by the caller for all prompts)."""
        if iso is None:
            # One view without a pose: the depth is unknown. The rectangle and the 2D centroid still stand
            # (any plane in front of the source gives them); the 3D point would be a guess: None.
            fb = localize_2d(logits.to(torch.float32), camera, camera.center.cpu().to(torch.float64)
                             + camera.principal_axis.cpu().to(torch.float64))
            reason = f"{reason}; depth unknown (one view without a pose: pass sid= or a CArmPose)"
        else:
            fb = localize_2d(logits.to(torch.float32), camera, iso)
        same = camera.image_size == view.camera.image_size
        rect = fb.rect if same else _rescale(fb.rect, camera, view.camera)
        centroid = None if fb.is_empty or iso is None else fb.point
        t2 = time.perf_counter()
        return Localization(prompt, "2d", (view.view_id,), self.config, None, centroid, None, rect, fb,
                            timings={"segment": t1 - t0, "fuse": 0.0, "postprocess": t2 - t1,
                                     "total": t2 - t0},
                            reason=reason, uncertainty=_lateral_uncertainty(logits, camera, centroid),
                            current=view)

    # ------------------------------------------------------------------ actions
    def collimation(self, prompt: str, camera: Camera | None = None, *, margin_mm: float = 0.0) -> Rect:
        """The collimation rectangle (pixels) of `camera` (default the current view's) around a structure.

        3D mode: the structure's box (grown by `margin_mm`) projected into `camera`, clipped to the
        detector. 2D mode: the current image's rectangle; for another camera, its corners are placed on
        the plane through the isocentre parallel to the current detector and projected (exact for a
        camera that differs by a translation parallel to the detector, as in the paper's 2D mode).
        An empty `Rect` when nothing was found.
        """
        with self._lock:
            loc = self.localize(prompt)
            cam = self.current.camera if camera is None else camera
            if not isinstance(cam, Camera):
                raise TypeError(f"camera: expected a Camera or None, got {type(cam).__name__}")
            if cam.batch_shape:
                raise ValueError(f"camera: expected an unbatched Camera, got batch shape "
                                 f"{tuple(cam.batch_shape)}")
            if loc.mode == "3d":
                return loc.bbox.expand(margin_mm).project(cam)
            if loc.rect.is_empty:
                return Rect.empty()
            current = self.current.camera
            if cam.allclose(current):
                return loc.rect
            r = loc.rect
            corners = torch.tensor([[r.u0, r.v0], [r.u1, r.v0], [r.u0, r.v1], [r.u1, r.v1]],
                                   dtype=torch.float64)
            iso = self.isocenter(self.current)
            if iso is None:
                raise ValueError("camera: the current view has no pose and no other view fixes its depth, so "
                                 "its 2D rectangle cannot be moved to another camera; pass sid= to the twin")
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
        with self._lock:
            loc = self.localize(prompt)
            if loc.bbox is None:
                raise EmptyReconstructionError(f"collimation_box: no 3D box for {prompt!r} "
                                               f"({loc.mode} mode: {loc.reason})")
            return loc.bbox.expand(margin_mm)

    def suggest_view(
        self,
        prompt: str,
        *,
        limits: object = None,
        step_deg: float = 5.0,
        preset: CArmPose | None = None,
    ) -> ViewSuggestion:
        """The reachable C-arm pose whose image would make a structure's centroid most certain.

        Every pose of a grid of primary/secondary angles within `limits` (isocentre at the current
        centroid, device from `preset`, else the current pose, else `LOOP_X` binned 2x) adds one ray
        through the centroid to the localization's information (`fluorotwin.uncertainty`); the pose
        with the smallest predicted covariance trace wins. Poses closer than the twin's
        `min_separation` to a view of the history are skipped: view selection would not fuse them.

        Parameters
        ----------
        prompt : str
        limits : object with `primary` and `secondary` (lo, hi) degree ranges (e.g.
            `fluorotwin.command.JointLimits`), or a mapping with those keys; a range left out (or
            None) is the default: primary (-90, 90), secondary (-30, 30).
        step_deg : float > 0, the angle grid's step (degrees).
        preset : CArmPose, optional

        Returns
        -------
        ViewSuggestion

        Raises
        ------
        EmptyReconstructionError
            When the structure is not found in the current view.
        ValueError
            When no pose within the limits is far enough from every view of the history.
        """
        if not (isinstance(step_deg, int | float) and not isinstance(step_deg, bool) and step_deg > 0):
            raise ValueError(f"step_deg: expected a positive angle in degrees, got {step_deg!r}")
        primary, secondary = _angle_ranges(limits)
        from .geometry.carm import LOOP_X, CArmPose

        with self._lock:
            loc = self.localize(prompt)
            if loc.uncertainty is None:
                raise EmptyReconstructionError(f"suggest_view: {clip_text(repr(prompt))} {_not_placed(loc)}")
            base = preset if preset is not None else (self.current.pose or LOOP_X.binned(2))
            if not isinstance(base, CArmPose):
                raise TypeError(f"preset: expected a CArmPose or None, got {type(preset).__name__}")
            history = [v.camera for v in self.history]
        unc = loc.uncertainty
        finite = torch.isfinite(unc.sigmas)
        inverse = torch.where(finite, 1.0 / unc.sigmas**2, torch.zeros_like(unc.sigmas))
        information = (unc.axes @ torch.diag(inverse) @ unc.axes.T).numpy()
        # One more view's ray error: that of the best-constrained direction, one ray's worth.
        sigma = float(unc.sigmas[finite].min()) if bool(finite.any()) else 10.0
        current = math.sqrt(float((unc.sigmas**2).sum()))
        centroid = tuple(float(x) for x in unc.mean)
        best = None
        for alpha in np.arange(primary[0], primary[1] + 1e-9, step_deg):
            for beta in np.arange(secondary[0], secondary[1] + 1e-9, step_deg):
                pose = base.replace(alpha=float(alpha), beta=float(beta), isocenter=centroid)
                camera = pose.camera(dtype=torch.float64)
                separation = min(float(angle_between(camera, h.to(dtype=torch.float64))) for h in history)
                if separation < self.min_separation - 1e-6:
                    continue
                direction = (unc.mean - camera.center).numpy()
                after = information + ray_information(direction[None], np.array([sigma]))
                predicted = math.sqrt(float(np.trace(np.linalg.inv(after))))
                if best is None or predicted < best.predicted_error_mm - 1e-9:
                    best = ViewSuggestion(pose, current, predicted, separation)
        if best is None:
            raise ValueError(f"limits: no pose within primary {primary} and secondary {secondary} is "
                             f"{self.min_separation:g}° from every view of the history")
        return best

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
        with self._lock:
            from .geometry.carm import LOOP_X, CArmPose

            if not isinstance(prompt, str):
                raise TypeError(f"prompt: expected a str, got {type(prompt).__name__}")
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
                if target is None:
                    raise ValueError("prompt: 'current' needs the current isocentre, unknown for one view "
                                     "without a pose; pass sid= to the twin")
            else:
                loc = self.localize(prompt)
                if loc.centroid is None:
                    raise EmptyReconstructionError(
                        f"viewfinder: {clip_text(repr(prompt))} {_not_placed(loc)}")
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


def _not_placed(loc: Localization) -> str:
    """Why a localization has no centroid: not found, or found in the image with its depth unknown."""
    if loc.rect is not None and not loc.rect.is_empty:
        return f"was found in the current image, but its depth is unknown ({loc.reason})"
    return "was not found in the current view"


def _same_image(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
    """Whether two view images are one (the same tensor: the usual case, free) or equal."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    return a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)


def _angle_ranges(limits: object) -> tuple[tuple[float, float], tuple[float, float]]:
    """(primary, secondary) (lo, hi) degree ranges from JointLimits-like objects, mappings or None."""
    defaults = {"primary": (-90.0, 90.0), "secondary": (-30.0, 30.0)}
    if limits is None:
        return defaults["primary"], defaults["secondary"]
    if isinstance(limits, dict):
        unknown = sorted(set(limits) - set(defaults), key=str)
        if unknown:
            raise ValueError(f"limits: expected the keys 'primary' and 'secondary', got {unknown!r}")
    get = limits.get if isinstance(limits, dict) else (lambda name: getattr(limits, name, None))
    out = []
    for name, bound in (("primary", 180.0), ("secondary", 90.0)):
        # A range left out keeps its default (limits={"primary": (-45, 45)}).
        value = get(name)
        value = defaults[name] if value is None else value
        try:
            lo, hi = (float(x) for x in value)
        except (TypeError, ValueError):
            raise ValueError(f"limits.{name}: expected a (lo, hi) range in degrees, got {value!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and -bound <= lo <= hi <= bound):
            raise ValueError(f"limits.{name}: expected lo <= hi within ±{bound:g}°, got {(lo, hi)}")
        out.append((lo, hi))
    return out[0], out[1]


def _lateral_uncertainty(
    logits: torch.Tensor, camera: Camera, centroid: torch.Tensor | None
) -> Uncertainty | None:
    """The 2D fallback's Gaussian: the current ray's error across it (the same model as in 3D mode,
    `fluorotwin.uncertainty.image_ray`), nothing known along it."""
    if centroid is None:
        return None
    cam = camera.to(dtype=torch.float64, device="cpu")
    depth = float((centroid - cam.center) @ cam.principal_axis)
    own = image_ray(logits, camera, depth)
    if own is None:
        return None
    return Uncertainty.from_information(centroid, ray_information(own[1][None], np.array([own[2]])))


def _rescale(rect: Rect, src: Camera, dst: Camera) -> Rect:
    """A rectangle in `src` pixels as `dst` pixels, for two resolutions of one detector."""
    sy = dst.image_size[0] / src.image_size[0]
    sx = dst.image_size[1] / src.image_size[1]
    return Rect(rect.u0 * sx, rect.v0 * sy, rect.u1 * sx, rect.v1 * sy)


__all__ = ["DigitalTwin", "FusionConfig", "Localization", "ViewSuggestion"]

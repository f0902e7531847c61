"""Views (an image with its camera and acquisition time) and the selection of views for fusion."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch

from ._checks import clip_text
from .geometry.camera import Camera, Direction

if TYPE_CHECKING:  # only for annotations: the C-arm module (pydantic) loads on first use
    from .geometry.carm import CArmPose


def _is_pose(value: object) -> bool:
    # Imported here: the C-arm module (pydantic) loads only once a pose is in play.
    from .geometry.carm import CArmPose

    return isinstance(value, CArmPose)


@dataclass(frozen=True, eq=False)
class View:
    """One acquired X-ray image and its geometry.

    Parameters
    ----------
    image : (H, W) or (C, H, W) float tensor, or None
        The image as seen from the source (row-major, `image[..., r, c]`); None when only the geometry
        is known (the phantom oracle segments from the camera alone).
    camera : Camera, unbatched
        Its camera; `image_size` must equal the image's (H, W).
    timestamp : float, seconds, optional
        Acquisition time; None means "order of arrival" (see `select_views`).
    view_id : str or int, optional
        A stable identifier (segmentation caches key on it).
    pose : CArmPose, optional
        The C-arm pose that produced the image, when known.
    metadata : dict
        Anything else (DICOM attributes, dose, ...).
    """

    image: torch.Tensor | None
    camera: Camera
    timestamp: float | None = None
    view_id: str | int | None = None
    pose: CArmPose | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def _repr_png_(self) -> bytes | None:
        """The view as a picture in a notebook (`fluorotwin.viz.view_png`); None without matplotlib."""
        try:
            from .viz import view_png

            # viz loads matplotlib on first use: the call, not the import, raises without the extra.
            return view_png(self)
        except ImportError:
            return None

    def __post_init__(self) -> None:
        if not isinstance(self.camera, Camera):
            raise TypeError(f"camera: expected a Camera, got {type(self.camera).__name__}")
        if self.camera.batch_shape:
            raise ValueError(
                f"camera: expected an unbatched Camera, got batch shape {tuple(self.camera.batch_shape)}"
            )
        if self.image is not None:
            if not isinstance(self.image, torch.Tensor):
                raise TypeError(
                    f"image: expected a torch.Tensor (H, W) or (C, H, W), got {type(self.image).__name__}"
                )
            if self.image.ndim not in (2, 3):
                raise ValueError(f"image: expected shape (H, W) or (C, H, W), got {tuple(self.image.shape)}")
            if tuple(self.image.shape[-2:]) != self.camera.image_size:
                raise ValueError(
                    f"image: expected (H, W) = {self.camera.image_size} to match camera.image_size, "
                    f"got {tuple(self.image.shape[-2:])}"
                )
        if self.timestamp is not None and (
            isinstance(self.timestamp, bool)
            or not isinstance(self.timestamp, numbers.Real)
            or not math.isfinite(self.timestamp)
        ):
            raise ValueError(
                f"timestamp: expected a finite number of seconds or None, got {self.timestamp!r}"
            )
        if self.view_id is not None and (isinstance(self.view_id, bool)
                                         or not isinstance(self.view_id, str | int)):
            # A list breaks the twin's cache keys; a float or tuple, the saved session's schema.
            raise TypeError(f"view_id: expected a str, an int or None, got {type(self.view_id).__name__} "
                            f"{clip_text(repr(self.view_id))}")
        if self.pose is not None and not _is_pose(self.pose):
            raise TypeError(f"pose: expected a CArmPose or None, got {type(self.pose).__name__}")

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W), pixels: the camera's image size."""
        return self.camera.image_size


# Angles are compared with this slack (degrees) so that views built exactly `min_separation` apart (an AP
# and a 30° oblique from `CArmPose`) count as separated although float64 rounding gives 29.999999999999996.
_ANGLE_TOL_DEG = 1e-6


def select_views(
    history: Sequence[View],
    current: View,
    min_separation: float = 30.0,
    dedupe: float = 10.0,
    max_views: int = 5,
    direction: Direction = "center",
) -> list[View]:
    """Choose the views to fuse with the current one: greedy, newest first.

    Algorithm (docs/method.md, "View selection"):

    1. `current` is selected first, always.
    2. The other views of `history` are considered from the most recent to the oldest. A view of
       `history` that *is* the current view (the same object, or an equal non-None `view_id`) is not
       considered again; repeats of one view (same object or `view_id`) count once, at their
       last-listed occurrence.
    3. A candidate is selected when its viewing line is at least ``threshold = max(min_separation,
       dedupe)`` degrees (acute angle between lines, `angle_between`) from the line of *every* view
       selected so far; otherwise it is skipped for good (it is not reconsidered, and being skipped
       it does not block any older view).
    4. Selection stops at `max_views` views.

    So of near-duplicates (under `dedupe` apart) at most one is selected, and it is the most recent one
    unless that one was itself skipped for being too close to a newer selected view. With the defaults
    (30 >= 10) `dedupe` changes nothing beyond `min_separation`; it takes over when ``min_separation <
    dedupe`` (e.g. ``min_separation=0`` keeps every view but near-duplicates).

    Recency: when every candidate has a `timestamp`, candidates are ordered by decreasing timestamp,
    equal timestamps by decreasing position in `history` (later listed = more recent). When no candidate
    has one, the position in `history` is the order of arrival (the last listed is the most recent).
    `current.timestamp` plays no part: the current view is first by definition.

    Parameters
    ----------
    history : sequence of View
        Earlier views in order of arrival (it may contain `current`); may be empty.
    current : View
        The view being examined (view 0 of the fusion).
    min_separation : float, degrees in [0, 90]
        Least acute angle between the viewing lines of any two selected views (the paper's 30°).
    dedupe : float, degrees in [0, 90]
        Views closer than this are near-duplicates, of which at most one is selected (the paper's 10°).
    max_views : int >= 1
        Most views returned, `current` included.
    direction : "center" or "principal"
        The viewing line: the ray through the image centre (default) or the principal axis.

    Returns
    -------
    list of View: `current` first, then the selected views from the most recent to the oldest.

    Raises
    ------
    TypeError
        `current` or an element of `history` is not a View.
    ValueError
        A parameter is out of range, or some candidates have timestamps and others do not (the
        order of recency would be a guess).
    """
    if not isinstance(current, View):
        raise TypeError(f"current: expected a View, got {type(current).__name__}")
    if isinstance(history, View) or not isinstance(history, Sequence):
        raise TypeError(f"history: expected a sequence of View, got {type(history).__name__}")
    for i, view in enumerate(history):
        if not isinstance(view, View):
            raise TypeError(f"history[{i}]: expected a View, got {type(view).__name__}")
    check_selection(min_separation, dedupe, max_views, direction)
    candidates = _candidates_newest_first(history, current)
    threshold = max(float(min_separation), float(dedupe)) - _ANGLE_TOL_DEG
    selected = [current]
    kept_lines = [_viewing_line(current, direction)]
    for view in candidates:
        if len(selected) >= max_views:
            break
        line = _viewing_line(view, direction)
        if all(_acute_angle_deg(line, other) >= threshold for other in kept_lines):
            selected.append(view)
            kept_lines.append(line)
    return selected


def check_selection(
    min_separation: object, dedupe: object, max_views: object, direction: object = "center"
) -> None:
    """Validate `select_views`' parameters (ValueError naming the first bad one), e.g. when a session
    stores them, so that a bad setting fails where it is given rather than at the first localization."""
    for name, value in (("min_separation", min_separation), ("dedupe", dedupe)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= value <= 90:
            raise ValueError(f"{name}: expected an angle in degrees in [0, 90], got {value!r}")
    if isinstance(max_views, bool) or not isinstance(max_views, numbers.Integral) or max_views < 1:
        raise ValueError(f"max_views: expected an integer >= 1, got {max_views!r}")
    if direction not in ("center", "principal"):
        raise ValueError(f"direction: expected 'center' or 'principal', got {direction!r}")


def _candidates_newest_first(history: Sequence[View], current: View) -> list[View]:
    """The views of `history` other than `current`, most recent first, each physical view once."""
    seen_objects = {id(current)}
    seen_ids = set() if current.view_id is None else {current.view_id}
    unique: list[View] = []
    for view in reversed(history):
        if id(view) in seen_objects or (view.view_id is not None and view.view_id in seen_ids):
            continue
        unique.append(view)
        seen_objects.add(id(view))
        if view.view_id is not None:
            seen_ids.add(view.view_id)
    timed = [view.timestamp is not None for view in unique]
    if any(timed) and not all(timed):
        missing = sum(not t for t in timed)
        raise ValueError(f"history: expected either every view or no view (other than current) to have a "
                         f"timestamp, got {missing} of {len(unique)} without one")
    if all(timed):
        # sorted() is stable, so equal timestamps keep the newest-arrival-first order.
        unique = sorted(unique, key=lambda view: -float(view.timestamp))  # type: ignore[arg-type]
    return unique


def _viewing_line(view: View, direction: Direction) -> torch.Tensor:
    return view.camera.viewing_direction(direction).to(torch.float64)


def _acute_angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    # The formula of `angle_between` (atan2 of |cross| and |dot|: accurate near 0° and 90°), on
    # precomputed unit directions so that each view's direction is computed once.
    cross = float(torch.linalg.norm(torch.linalg.cross(a, b)))
    dot = abs(float(a @ b))
    return math.degrees(math.atan2(cross, dot))

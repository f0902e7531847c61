"""The paper's 2D-only fallback: the current image alone, when no second suitable view exists.

The 3D estimate lies on the plane through the isocentre (or another given point) parallel to the detector;
the 2D centroid is `fluorotwin.pixels.pixel_centroid` (the library's one definition).
"""

from __future__ import annotations

import torch

from ._checks import as_tensor, check_finite, describe
from .boxes import Rect
from .geometry.camera import Camera
from .pixels import pixel_centroid
from .reconstruction import EmptyReconstructionError


class Fallback2D:
    """2D-only localization in the current image, when too few suitable views exist for 3D fusion.

    Built by `localize_2d` (or by deserialization, with the same values).

    Parameters
    ----------
    rect : Rect, pixels
        The positive pixels' bounding rectangle (``Rect.empty()`` when `count` is 0).
    count : int
        Number of positive pixels (logit > 0).
    centroid_uv : (2,) float64 tensor, pixels (column, row), or None when `count` is 0
    point : (3,) float64 tensor, mm, world (LPS), or None when `count` is 0
    camera : Camera
        The camera of the logits.
    isocenter : (3,) float64 tensor, mm, world
        The point the plane of `point` passes through.

    The properties `centroid_uv` and `point` raise EmptyReconstructionError when `count` is 0.
    """

    __slots__ = ("_centroid_uv", "_point", "camera", "count", "isocenter", "rect")

    def __init__(self, rect: Rect, count: int, centroid_uv: torch.Tensor | None, point: torch.Tensor | None,
                 camera: Camera, isocenter: torch.Tensor) -> None:
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"count: expected an int >= 0, got {count!r}")
        # An empty mask has no centroid and no point; a non-empty one has both (`fallback_2d` builds
        # them so): a mixed pair would answer `point` for a mask that found nothing.
        if (centroid_uv is None) != (count == 0) or (point is None) != (count == 0):
            raise ValueError(f"count: {count} positive pixels needs centroid_uv and point "
                             f"{'None' if count == 0 else 'given'}, got centroid_uv "
                             f"{'None' if centroid_uv is None else 'given'} and point "
                             f"{'None' if point is None else 'given'}")
        self.rect = rect
        self.count = count
        self._centroid_uv = centroid_uv
        self._point = point
        self.camera = camera
        self.isocenter = isocenter

    @property
    def is_empty(self) -> bool:
        """True when the mask has no positive pixel (`count` == 0)."""
        return self.count == 0

    @property
    def centroid_uv(self) -> torch.Tensor:
        """(2,) float64, pixels (column, row): the probability-weighted mean of the positive pixels' centres
        (c + ½, r + ½), `fluorotwin.pixels.pixel_centroid`."""
        if self._centroid_uv is None:
            raise EmptyReconstructionError("centroid_uv: the mask has no positive pixel (logit > 0)")
        return self._centroid_uv

    @property
    def point(self) -> torch.Tensor:
        """(3,) float64, mm, world: the centroid's ray met with the plane through the isocentre parallel to
        the detector (normal = the principal axis)."""
        if self._point is None:
            raise EmptyReconstructionError("point: the mask has no positive pixel (logit > 0)")
        return self._point

    def __repr__(self) -> str:
        return f"Fallback2D(count={self.count}, rect={self.rect})"


def localize_2d(logits: torch.Tensor, camera: Camera, isocenter: object) -> Fallback2D:
    """Localize a structure from the current image alone (the paper's fallback without a second view).

    Parameters
    ----------
    logits : (H, W) float tensor
        The segmenter's logits for one prompt at `camera`'s resolution (for a lower one pass
        ``camera.resized((H, W))``); positive = logit > 0.
    camera : Camera, unbatched, image_size (H, W)
    isocenter : (3,) float, mm, world (LPS)
        A point in front of the source; the 3D estimate lies on the plane through it parallel to the
        detector.

    Returns
    -------
    Fallback2D: the positive pixels' bounding `rect` and `count`; `centroid_uv` their probability-weighted
    mean pixel centre (`fluorotwin.pixels.pixel_centroid`); `point` where the ray through `centroid_uv`
    meets the plane. With no positive pixel, `count` is 0, `rect` is empty and `centroid_uv`/`point` raise
    EmptyReconstructionError.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    if camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}")
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point() or logits.ndim != 2:
        raise ValueError(f"logits: expected a (H, W) floating tensor, got {describe(logits)}")
    if tuple(logits.shape) != camera.image_size:
        raise ValueError(f"logits: expected shape (H, W) = {camera.image_size} to match camera.image_size, "
                         f"got {tuple(logits.shape)}")
    check_finite(logits, "logits")
    # A copy: the result must not change when the caller edits its tensor later.
    iso = as_tensor(isocenter, "isocenter").to(device=camera.device, dtype=torch.float64).clone()
    if iso.shape != (3,):
        raise ValueError(f"isocenter: expected shape (3,) (a world point in mm), got {tuple(iso.shape)}")
    check_finite(iso, "isocenter")
    normal = camera.principal_axis.to(torch.float64)
    source = camera.center.to(torch.float64)
    plane_depth = float(normal @ (iso - source))
    if plane_depth <= 0:
        raise ValueError(
            f"isocenter: expected a point in front of the source, got depth {plane_depth:.3g} mm"
        )

    mask = logits > 0
    count = int(mask.sum())
    if count == 0:
        return Fallback2D(Rect.empty(), 0, None, None, camera, iso)
    centroid_uv = pixel_centroid(logits).cpu()
    origin, direction = camera.to(dtype=torch.float64).rays(centroid_uv.to(camera.device))
    t = plane_depth / float(normal @ direction)
    return Fallback2D(Rect.from_mask(mask), count, centroid_uv, origin + t * direction, camera, iso)


__all__ = ["Fallback2D", "localize_2d"]

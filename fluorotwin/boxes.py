"""Axis-aligned boxes: `Rect` (pixels, a view's collimation rectangle) and `Box3D` (world mm).

Conventions (docs/conventions.md): world = LPS mm; pixels (u, v) = (column, row), continuous, pixel
(r, c) covers [c, c+1) x [r, r+1); the image area is [0, W) x [0, H). Projecting a box clips it against
the near plane and the detector, so the rectangle is exact for boxes that straddle the source plane.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import as_tensor, check_finite, check_image_size, check_shape, describe, finite_float
from .geometry.camera import Camera

# Depth (mm, the w of `Camera.project`) of the near plane a box is clipped against before projecting, so
# that no vertex divides by a depth near 0: the rectangle is exact unless a ray meets the box only within
# 1 µm of the source.
_NEAR_PLANE_MM = 1e-6

# The 6 faces of a box as cycles of `Box3D.corners()` rows (corner b takes hi along x if b & 4, along y
# if b & 2, along z if b & 1): x = lo, x = hi, y = lo, y = hi, z = lo, z = hi.
_BOX_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def _clip_polygon(
    polygon: list[list[float]], normal: tuple[float, float, float], offset: float
) -> list[list[float]]:
    """Sutherland-Hodgman: the part of a convex polygon (vertices in cyclic order) where normal . p +
    offset >= 0. Points are homogeneous pixel coordinates, an affine image of the world, so cutting
    edges there cuts the world polygon at the same points."""
    out: list[list[float]] = []
    n = len(polygon)
    for i in range(n):
        p, q = polygon[i], polygon[(i + 1) % n]
        fp = normal[0] * p[0] + normal[1] * p[1] + normal[2] * p[2] + offset
        fq = normal[0] * q[0] + normal[1] * q[1] + normal[2] * q[2] + offset
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), p[2] + t * (q[2] - p[2])])
    return out



# ============================================================================================ Rect
@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle in continuous pixel coordinates: [u0, u1) x [v0, v1).

    Parameters
    ----------
    u0, v0 : float, pixels
        Left (column) and top (row) edges.
    u1, v1 : float, pixels
        Right and bottom edges, u1 >= u0 and v1 >= v0. The pixel (r, c) is the rectangle
        ``Rect(c, r, c + 1, r + 1)``; the whole image is ``Rect(0, 0, W, H)``.

    A rectangle of zero width or height is empty (`is_empty`); operations that produce an empty result
    return ``Rect.empty()`` = ``Rect(0, 0, 0, 0)``, so empty results compare equal.
    """

    u0: float
    v0: float
    u1: float
    v1: float

    def __post_init__(self) -> None:
        for name in ("u0", "v0", "u1", "v1"):
            object.__setattr__(self, name, finite_float(getattr(self, name), name))
        if self.u1 < self.u0:
            raise ValueError(f"u1: expected u1 >= u0 = {self.u0}, got {self.u1}")
        if self.v1 < self.v0:
            raise ValueError(f"v1: expected v1 >= v0 = {self.v0}, got {self.v1}")

    @classmethod
    def empty(cls) -> Rect:
        """The canonical empty rectangle (0, 0, 0, 0)."""
        return cls(0.0, 0.0, 0.0, 0.0)

    @classmethod
    def image(cls, image_size: Sequence[int]) -> Rect:
        """The image area [0, W) x [0, H) of an image of `image_size` (H, W)."""
        h, w = check_image_size(image_size)
        return cls(0.0, 0.0, float(w), float(h))

    @classmethod
    def from_mask(cls, mask: torch.Tensor) -> Rect:
        """The smallest rectangle covering every True pixel of `mask` (H, W) bool (whole pixels)."""
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"mask: expected a (H, W) bool tensor, got {describe(mask)}")
        if mask.ndim != 2:
            raise ValueError(f"mask: expected shape (H, W), got {tuple(mask.shape)}")
        rows = torch.nonzero(mask.any(dim=1)).flatten()
        cols = torch.nonzero(mask.any(dim=0)).flatten()
        if rows.numel() == 0:
            return cls.empty()
        return cls(float(cols[0]), float(rows[0]), float(cols[-1]) + 1.0, float(rows[-1]) + 1.0)

    # ----------------------------------------------------------------------------------- measures
    @property
    def width(self) -> float:
        """u1 - u0, pixels."""
        return self.u1 - self.u0

    @property
    def height(self) -> float:
        """v1 - v0, pixels."""
        return self.v1 - self.v0

    @property
    def area(self) -> float:
        """width x height, square pixels."""
        return self.width * self.height

    @property
    def center(self) -> tuple[float, float]:
        """(u, v) pixels: the middle of the rectangle."""
        return ((self.u0 + self.u1) / 2.0, (self.v0 + self.v1) / 2.0)

    @property
    def is_empty(self) -> bool:
        """True when the rectangle has zero width or height."""
        return self.width <= 0.0 or self.height <= 0.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(u0, v0, u1, v1), pixels."""
        return (self.u0, self.v0, self.u1, self.v1)

    # ----------------------------------------------------------------------------------- tests
    def contains(self, uv: object) -> torch.Tensor:
        """(...) bool: the pixel positions `uv` (..., 2) (column, row) lie in [u0, u1) x [v0, v1)."""
        q = as_tensor(uv, "uv")
        check_shape(q, "uv", (2,), "(pixels (column, row))")
        u, v = q[..., 0], q[..., 1]
        return (u >= self.u0) & (u < self.u1) & (v >= self.v0) & (v < self.v1)

    # ----------------------------------------------------------------------------------- algebra
    def intersection(self, other: Rect) -> Rect:
        """The common part of two rectangles (``Rect.empty()`` when they do not overlap)."""
        if not isinstance(other, Rect):
            raise TypeError(f"other: expected a Rect, got {type(other).__name__}")
        u0, v0 = max(self.u0, other.u0), max(self.v0, other.v0)
        u1, v1 = min(self.u1, other.u1), min(self.v1, other.v1)
        if u1 <= u0 or v1 <= v0:
            return Rect.empty()
        return Rect(u0, v0, u1, v1)

    def iou(self, other: Rect) -> float:
        """Intersection over union of the areas, in [0, 1]; 0 when both are empty."""
        inter = self.intersection(other).area
        union = self.area + other.area - inter
        return inter / union if union > 0 else 0.0

    def expand(self, pixels: float) -> Rect:
        """Move every edge outward by `pixels` (negative shrinks; a shrink past the middle gives empty).

        An empty rectangle stays empty: it has no position to grow from.
        """
        d = finite_float(pixels, "pixels")
        if self.is_empty:
            return Rect.empty()
        u0, v0, u1, v1 = self.u0 - d, self.v0 - d, self.u1 + d, self.v1 + d
        if u1 <= u0 or v1 <= v0:
            return Rect.empty()
        return Rect(u0, v0, u1, v1)

    def clip(self, image_size: Sequence[int]) -> Rect:
        """The part inside the image area [0, W) x [0, H) of `image_size` (H, W)."""
        return self.intersection(Rect.image(image_size))

    def to_slices(self, image_size: Sequence[int] | None = None) -> tuple[slice, slice]:
        """(row slice, column slice) of the pixels that overlap the rectangle with positive area.

        Columns floor(u0) .. ceil(u1) - 1 and rows floor(v0) .. ceil(v1) - 1, clamped at 0 (a negative
        start would wrap in Python) and, when `image_size` (H, W) is given, at the image size; use as
        ``image[..., rows, cols]``. An empty rectangle gives empty slices.
        """
        if image_size is not None:
            h, w = check_image_size(image_size)
        if self.is_empty:
            return slice(0, 0), slice(0, 0)
        r0, r1 = max(0, math.floor(self.v0)), max(0, math.ceil(self.v1))
        c0, c1 = max(0, math.floor(self.u0)), max(0, math.ceil(self.u1))
        if image_size is not None:
            r0, r1, c0, c1 = min(r0, h), min(r1, h), min(c0, w), min(c1, w)
        return slice(r0, r1), slice(c0, c1)


# ============================================================================================ Box3D
@dataclass(frozen=True, eq=False)
class Box3D:
    """An axis-aligned box in the world: [lo, hi] (closed), mm, LPS.

    Parameters
    ----------
    lo, hi : (3,) float, mm, world (LPS)
        Opposite corners with hi >= lo on every axis. Stored as float64 on the input's device.

    A box with a zero side is empty (`is_empty`): it has no volume and projects to an empty `Rect`.
    """

    lo: torch.Tensor
    hi: torch.Tensor

    def __post_init__(self) -> None:
        lo = as_tensor(self.lo, "lo")
        hi = as_tensor(self.hi, "hi")
        for name, value in (("lo", lo), ("hi", hi)):
            if value.shape != (3,):
                raise ValueError(
                    f"{name}: expected shape (3,) (a world point in mm), got {tuple(value.shape)}"
                )
            check_finite(value, name)
        # Own copies: the box is immutable, so a caller editing its tensors later must not move it.
        hi = hi.to(device=lo.device, dtype=torch.float64, copy=True)
        lo = lo.to(dtype=torch.float64, copy=True)
        if not bool((hi >= lo).all()):
            raise ValueError(f"hi: expected every coordinate >= lo = {lo.tolist()}, got {hi.tolist()}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_points(cls, points: object) -> Box3D:
        """The smallest box containing `points` (N, 3) mm, world (N >= 1)."""
        x = as_tensor(points, "points")
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
            raise ValueError(f"points: expected shape (N, 3) with N >= 1, got {tuple(x.shape)}")
        check_finite(x, "points")
        return cls(x.min(0).values, x.max(0).values)

    # ----------------------------------------------------------------------------------- measures
    @property
    def size(self) -> torch.Tensor:
        """(3,) mm: hi - lo."""
        return self.hi - self.lo

    @property
    def center(self) -> torch.Tensor:
        """(3,) mm, world: (lo + hi) / 2."""
        return (self.lo + self.hi) / 2.0

    @property
    def volume(self) -> float:
        """mm^3."""
        return float(torch.prod(self.size))

    @property
    def is_empty(self) -> bool:
        """True when a side has zero length."""
        return bool((self.size <= 0).any())

    @property
    def device(self) -> torch.device:
        """The device of `lo` and `hi`."""
        return self.lo.device

    def to(self, device: torch.device | str | None) -> Box3D:
        """The same box on another device."""
        return Box3D(self.lo.to(device), self.hi.to(device))

    def corners(self) -> torch.Tensor:
        """(8, 3) mm, world: corner b takes hi along x if b & 4, along y if b & 2, along z if b & 1."""
        bits = torch.tensor([[(b >> 2) & 1, (b >> 1) & 1, b & 1] for b in range(8)], dtype=torch.bool,
                            device=self.device)
        return torch.where(bits, self.hi, self.lo)

    def contains(self, points: object) -> torch.Tensor:
        """(...) bool: `points` (..., 3) mm, world, lie in the closed box lo <= p <= hi."""
        x = as_tensor(points, "points")
        check_shape(x, "points", (3,), "(world points in mm)")
        lo = self.lo.to(device=x.device, dtype=torch.promote_types(x.dtype, torch.float64))
        hi = self.hi.to(lo)
        x = x.to(lo.dtype)
        return ((x >= lo) & (x <= hi)).all(dim=-1)

    # ----------------------------------------------------------------------------------- algebra
    def expand(self, mm: float | Sequence[float]) -> Box3D:
        """Move every face outward by `mm` (a length, or one per axis; negative shrinks).

        A side shrunk past zero collapses to zero length at its middle (the box becomes empty).
        """
        if isinstance(mm, int | float | np.floating | np.integer) and not isinstance(mm, bool):
            margin = torch.full((3,), finite_float(mm, "mm"), dtype=torch.float64, device=self.device)
        else:
            margin = as_tensor(mm, "mm").to(device=self.device, dtype=torch.float64)
            if margin.shape != (3,):
                raise ValueError(f"mm: expected a length or shape (3,), got shape {tuple(margin.shape)}")
            check_finite(margin, "mm")
        lo, hi = self.lo - margin, self.hi + margin
        mid = (self.lo + self.hi) / 2.0
        collapsed = hi < lo
        return Box3D(torch.where(collapsed, mid, lo), torch.where(collapsed, mid, hi))

    def intersection(self, other: Box3D) -> Box3D:
        """The common part; when the boxes do not overlap, an empty box (a zero side) at their gap."""
        if not isinstance(other, Box3D):
            raise TypeError(f"other: expected a Box3D, got {type(other).__name__}")
        lo = torch.maximum(self.lo, other.lo.to(self.lo))
        hi = torch.minimum(self.hi, other.hi.to(self.hi))
        return Box3D(lo, torch.maximum(lo, hi))

    def iou(self, other: Box3D) -> float:
        """Intersection over union of the volumes, in [0, 1]; 0 when both are empty."""
        inter = self.intersection(other).volume
        union = self.volume + other.volume - inter
        return inter / union if union > 0 else 0.0

    # ----------------------------------------------------------------------------------- projection
    def project(self, camera: Camera) -> Rect:
        """The tight rectangle (pixels) of the part of the box's perspective image that falls on the detector.

        Exactly: the bounding rectangle of the pixels (u, v) of the image area whose ray from the source
        meets the box at a depth of at least 1 µm. Each of the box's six faces is clipped against the
        visible frustum (depth >= 1 µm, 0 <= u <= W, 0 <= v <= H, five half-spaces that are linear in the
        homogeneous pixel coordinates (u·w, v·w, w) = P (x, 1)) and the clipped vertices are projected.
        Clipping before taking the rectangle matters for oblique views: the image of a long thin box can
        be a diagonal band whose own bounding rectangle overlaps the image although the band misses it.

        So: a box entirely behind the source, or whose image misses the image area, gives
        ``Rect.empty()``; a box with the source strictly inside it covers the whole image,
        ``Rect(0, 0, W, H)``; a box straddling the source plane projects to an unbounded region, whose
        rectangle reaches the image border on that side. An empty box gives ``Rect.empty()``. Mirrored
        cameras (negative K[0, 0] or K[1, 1]) and any image size need nothing special: u and v are those
        of `camera.project`.

        Parameters
        ----------
        camera : Camera, unbatched, on any device (the few numbers involved are computed on the CPU)

        Returns
        -------
        Rect, pixels (column, row), within [0, W] x [0, H]; ``Rect.empty()`` when the visible part has
        no area.
        """
        if not isinstance(camera, Camera):
            raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
        if camera.batch_shape:
            raise ValueError(
                f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}"
            )
        if self.is_empty:
            return Rect.empty()
        h, w = camera.image_size
        projection = camera.projection_matrix.to(device="cpu", dtype=torch.float64)
        corners = Box3D(self.lo.cpu(), self.hi.cpu()).corners()
        homogeneous = (corners @ projection[:, :3].T + projection[:, 3]).tolist()
        # The visible frustum as half-spaces a . (u·w, v·w, w) + c >= 0.
        frustum = (
            ((0.0, 0.0, 1.0), -_NEAR_PLANE_MM),
            ((1.0, 0.0, 0.0), 0.0),
            ((-1.0, 0.0, float(w)), 0.0),
            ((0.0, 1.0, 0.0), 0.0),
            ((0.0, -1.0, float(h)), 0.0),
        )
        us: list[float] = []
        vs: list[float] = []
        for face in _BOX_FACES:
            polygon = [homogeneous[b] for b in face]
            for normal, offset in frustum:
                polygon = _clip_polygon(polygon, normal, offset)
                if not polygon:
                    break
            for x, y, depth in polygon:
                us.append(x / depth)
                vs.append(y / depth)
        if not us:
            return Rect.empty()
        # Clipped vertices lie in [0, W] x [0, H] up to rounding of the last bit.
        u0, u1 = min(max(min(us), 0.0), w), min(max(max(us), 0.0), w)
        v0, v1 = min(max(min(vs), 0.0), h), min(max(max(vs), 0.0), h)
        rect = Rect(u0, v0, u1, v1)
        return Rect.empty() if rect.is_empty else rect

    def __repr__(self) -> str:
        lo = [round(v, 2) for v in self.lo.tolist()]
        hi = [round(v, 2) for v in self.hi.tolist()]
        return f"Box3D(lo={lo}, hi={hi})"


__all__ = ["Box3D", "Rect"]

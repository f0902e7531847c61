"""Results of fusion: the sparse `Reconstruction`, its world box `Box3D`, pixel rectangles `Rect`, and the
2D-only fallback `localize_2d`.

Conventions (docs/conventions.md): world = LPS mm; pixels (u, v) = (column, row), continuous, pixel
(r, c) covers [c, c+1) x [r, r+1); the image area is [0, W) x [0, H). A `VoxelGrid` maps voxel-centre
indices (i, j, k) to world mm; voxel (i, j, k) covers the index cell [i ± 1/2] x [j ± 1/2] x [k ± 1/2].
Semantics of boxes, centroids and empty results: docs/method.md, "Results".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, dataclass
from functools import cached_property

import numpy as np
import torch

from ._checks import as_tensor, check_finite, check_image_size, check_shape
from .geometry.camera import Camera
from .grid import VoxelGrid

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


class EmptyReconstructionError(ValueError):
    """A centroid, box or point was asked of a result that holds no voxel (or no positive pixel)."""


def _finite_float(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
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
            object.__setattr__(self, name, _finite_float(getattr(self, name), name))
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
            raise TypeError(f"mask: expected a (H, W) bool tensor, got {_describe(mask)}")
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
        d = _finite_float(pixels, "pixels")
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
            margin = torch.full((3,), _finite_float(mm, "mm"), dtype=torch.float64, device=self.device)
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


# ============================================================================================ Reconstruction
@dataclass(frozen=True, eq=False)
class Reconstruction:
    """The voxels of a prompted structure, stored sparsely.

    Parameters
    ----------
    grid : VoxelGrid
        The grid the voxels index, shape (I, J, K).
    voxels : (N,) torch.int64
        Flat C-order indices (``i * J * K + j * K + k``) of the kept voxels, strictly increasing (sorted
        and unique), in [0, I * J * K).
    values : (N,) torch.float32, same device as `voxels`
        Score of each kept voxel in [0, 1]: the mean sigmoid probability over the views where it was
        positive.
    prompt : str, optional (keyword)
        The prompt reconstructed.
    view_ids : tuple, optional (keyword)
        The `View.view_id` of the fused views, current view first.

    Notes
    -----
    Dense volumes (`mask`, `score`) are built on access; a 1 mm torso grid holds 85 M voxels, so only
    the N kept voxels are stored. The object is immutable, so `mask`, `indices`, `centroid` and `bbox`
    are cached on first access (`score` and `points` are not: 4 and 24 bytes per voxel).

    The `voxels` and `values` tensors are held as given, not copied (a 1 mm result may hold millions of
    voxels): do not modify them in place afterwards. Nothing here modifies them.

    Empty results (N = 0) are valid: `count` is 0, and `centroid`, `weighted_centroid` and `bbox` raise
    `EmptyReconstructionError` (a ValueError) rather than return NaN.
    """

    grid: VoxelGrid
    voxels: torch.Tensor
    values: torch.Tensor
    _: KW_ONLY
    prompt: str | None = None
    view_ids: tuple = ()

    def __post_init__(self) -> None:
        if not isinstance(self.grid, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid, got {type(self.grid).__name__}")
        voxels, values = self.voxels, self.values
        if not isinstance(voxels, torch.Tensor) or voxels.dtype != torch.int64 or voxels.ndim != 1:
            raise ValueError(
                f"voxels: expected a (N,) torch.int64 tensor of flat indices, got {_describe(voxels)}"
            )
        if not isinstance(values, torch.Tensor) or values.dtype != torch.float32 or values.ndim != 1:
            raise ValueError(f"values: expected a (N,) torch.float32 tensor, got {_describe(values)}")
        if values.shape != voxels.shape:
            raise ValueError(
                f"values: expected shape {tuple(voxels.shape)} to match voxels, got {tuple(values.shape)}"
            )
        if values.device != voxels.device:
            raise ValueError(f"values: expected the device of voxels ({voxels.device}), got {values.device}")
        n = voxels.numel()
        if n:
            total = self.grid.num_voxels
            first, last = int(voxels[0]), int(voxels[-1])
            if n > 1 and not bool((voxels[1:] > voxels[:-1]).all()):
                raise ValueError("voxels: expected strictly increasing flat indices (sorted, no repeats)")
            if first < 0 or last >= total:
                raise ValueError(
                    f"voxels: expected indices in [0, {total}) for grid shape {self.grid.shape}, "
                    f"got range [{first}, {last}]"
                )
            if not bool(((values >= 0) & (values <= 1)).all()):
                raise ValueError("values: expected scores in [0, 1] (NaN is not), got values outside")
        if self.prompt is not None and not isinstance(self.prompt, str):
            raise TypeError(f"prompt: expected a str or None, got {type(self.prompt).__name__}")
        if isinstance(self.view_ids, str) or not isinstance(self.view_ids, Sequence):
            raise TypeError(f"view_ids: expected a tuple of view ids, got {type(self.view_ids).__name__}")
        object.__setattr__(self, "view_ids", tuple(self.view_ids))

    @classmethod
    def from_mask(
        cls,
        grid: VoxelGrid,
        mask: torch.Tensor,
        score: torch.Tensor | None = None,
        *,
        prompt: str | None = None,
        view_ids: tuple = (),
    ) -> Reconstruction:
        """A reconstruction of the True voxels of `mask` (I, J, K) bool.

        `score` (I, J, K) float in [0, 1] gives their values; by default every value is 1.
        """
        if not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != grid.shape:
            raise ValueError(
                f"mask: expected a bool tensor of grid shape {grid.shape}, got {_describe(mask)}"
            )
        flat = mask.reshape(-1)
        voxels = torch.nonzero(flat).flatten()
        if score is None:
            values = torch.ones(voxels.shape, dtype=torch.float32, device=mask.device)
        else:
            if not isinstance(score, torch.Tensor) or tuple(score.shape) != grid.shape:
                raise ValueError(
                    f"score: expected a tensor of grid shape {grid.shape}, got {_describe(score)}"
                )
            values = score.reshape(-1).to(mask.device)[voxels].to(torch.float32)
            if not bool(((values >= 0) & (values <= 1)).all()):
                raise ValueError("score: expected values in [0, 1] at the True voxels of mask (NaN is not)")
        return cls(grid, voxels, values, prompt=prompt, view_ids=view_ids)

    # ----------------------------------------------------------------------------------- basics
    @property
    def count(self) -> int:
        """N, the number of kept voxels."""
        return int(self.voxels.numel())

    @property
    def is_empty(self) -> bool:
        """True when no voxel is kept (`count` == 0)."""
        return self.count == 0

    @property
    def device(self) -> torch.device:
        """The device of `voxels` and `values` (and of the volumes built from them)."""
        return self.voxels.device

    def to(self, device: torch.device | str | None) -> Reconstruction:
        """The same reconstruction with its tensors on `device`."""
        return Reconstruction(self.grid, self.voxels.to(device), self.values.to(device), prompt=self.prompt,
                              view_ids=self.view_ids)

    @cached_property
    def indices(self) -> torch.Tensor:
        """(N, 3) int64: voxel indices (i, j, k) of the kept voxels, in the order of `voxels` (cached)."""
        _, nj, nk = self.grid.shape
        v = self.voxels
        return torch.stack([v // (nj * nk), (v // nk) % nj, v % nk], dim=-1)

    @cached_property
    def mask(self) -> torch.Tensor:
        """(I, J, K) bool on `device`: the kept voxels (built on first access, then cached)."""
        flat = torch.zeros(self.grid.num_voxels, dtype=torch.bool, device=self.device)
        flat[self.voxels] = True
        return flat.reshape(self.grid.shape)

    @property
    def score(self) -> torch.Tensor:
        """(I, J, K) float32 on `device`: `values` at the kept voxels, 0 elsewhere (built on each access)."""
        flat = torch.zeros(self.grid.num_voxels, dtype=torch.float32, device=self.device)
        flat[self.voxels] = self.values
        return flat.reshape(self.grid.shape)

    @property
    def points(self) -> torch.Tensor:
        """(N, 3) float64, mm, world (LPS): the centres of the kept voxels."""
        return self.grid.index_to_world(self.indices.to(torch.float64))

    # ----------------------------------------------------------------------------------- summaries
    def _require_voxels(self, what: str) -> None:
        if self.is_empty:
            raise EmptyReconstructionError(
                f"{what}: the reconstruction{_about(self.prompt)} holds no voxel (count == 0)"
            )

    @cached_property
    def centroid(self) -> torch.Tensor:
        """(3,) float64, mm, world: mean of the kept voxel centres (cached).

        Raises EmptyReconstructionError (a ValueError) when `count` is 0.
        """
        self._require_voxels("centroid")
        return self.grid.index_to_world(self.indices.to(torch.float64).mean(0))

    @property
    def weighted_centroid(self) -> torch.Tensor:
        """(3,) float64, mm, world: the `values`-weighted mean of the kept voxel centres.

        Raises EmptyReconstructionError when `count` is 0, ValueError when every value is 0.
        """
        self._require_voxels("weighted_centroid")
        w = self.values.to(torch.float64)
        total = float(w.sum())
        if total <= 0:
            raise ValueError("values: weighted_centroid needs a positive total score, got all zeros")
        mean_index = (self.indices.to(torch.float64) * w[:, None]).sum(0) / total
        return self.grid.index_to_world(mean_index)

    @cached_property
    def bbox(self) -> Box3D:
        """The world axis-aligned box of the kept voxels' extent (their faces, not their centres; cached).

        It is the AABB of the corners of every kept voxel: for each world axis d, the extreme centre
        coordinate ± half a voxel's world extent along d, h_d = ½ Σ_m |world_from_index[d, m]| (exact for
        oblique and anisotropic grids too). Raises EmptyReconstructionError when `count` is 0.
        """
        self._require_voxels("bbox")
        points = self.points
        half = 0.5 * self.grid.world_from_index[:3, :3].abs().sum(1).to(points)
        return Box3D(points.min(0).values - half, points.max(0).values + half)

    # ----------------------------------------------------------------------------------- selections
    def filter(self, selection: torch.Tensor) -> Reconstruction:
        """The kept voxels that `selection` retains, as a new reconstruction (values kept).

        Parameters
        ----------
        selection : one of
            (I, J, K) bool tensor — keep the voxels where it is True;
            (N,) bool tensor — keep kept voxel n where ``selection[n]`` (N = `count`);
            (M,) int64 tensor — flat grid indices (any order, repeats allowed) to keep where kept.
        """
        if not isinstance(selection, torch.Tensor):
            raise TypeError(f"selection: expected a bool or int64 tensor, got {type(selection).__name__}")
        if selection.dtype == torch.bool and tuple(selection.shape) == self.grid.shape:
            keep = selection.to(self.device).reshape(-1)[self.voxels]
        elif selection.dtype == torch.bool and selection.shape == self.voxels.shape:
            keep = selection.to(self.device)
        elif selection.dtype == torch.int64 and selection.ndim == 1:
            keep = torch.isin(self.voxels, selection.to(self.device))
        else:
            raise ValueError(
                f"selection: expected a bool tensor of grid shape {self.grid.shape} or of shape "
                f"({self.count},), or a (M,) int64 tensor of flat indices; got {_describe(selection)}"
            )
        return self._subset(keep)

    def _subset(self, keep: torch.Tensor) -> Reconstruction:
        return Reconstruction(self.grid, self.voxels[keep], self.values[keep], prompt=self.prompt,
                              view_ids=self.view_ids)

    def _labels(self, connectivity: int) -> tuple[np.ndarray, int]:
        """Component label (1..n) of each kept voxel, labelling only the voxels' bounding sub-volume."""
        from scipy import ndimage

        idx = self.indices.cpu().numpy()
        lo = idx.min(0)
        local = idx - lo
        sub = np.zeros(tuple(local.max(0) + 1), dtype=bool)
        sub[local[:, 0], local[:, 1], local[:, 2]] = True
        structure = ndimage.generate_binary_structure(3, _CONNECTIVITY_RANK[connectivity])
        # 16-bit labels halve the label volume (340 -> 170 MB for a whole 1 mm torso grid); scipy raises
        # RuntimeError when there are more than 65535 components, and then 32 bits are used.
        try:
            labels, n = ndimage.label(sub, structure=structure, output=np.uint16)
        except RuntimeError:
            labels, n = ndimage.label(sub, structure=structure, output=np.int32)
        return labels[local[:, 0], local[:, 1], local[:, 2]].astype(np.int64), int(n)

    def components(self, connectivity: int = 26) -> list[Reconstruction]:
        """Connected components of the kept voxels, largest first.

        Parameters
        ----------
        connectivity : 6, 18 or 26
            Voxels sharing a face (6), a face or edge (18), or a face, edge or corner (26, default:
            thin oblique structures such as ribs stay in one piece).

        Returns
        -------
        list of Reconstruction (same grid, prompt and view ids), by decreasing `count`; equal counts in
        the order of their first voxel. Empty list for an empty reconstruction. Labelling runs on CPU
        (scipy.ndimage) over the kept voxels' bounding sub-volume only.
        """
        _check_connectivity(connectivity)
        if self.is_empty:
            return []
        labels, n = self._labels(connectivity)
        counts = np.bincount(labels, minlength=n + 1)[1:]
        _, first = np.unique(labels, return_index=True)
        order = sorted(range(n), key=lambda c: (-counts[c], first[c]))
        # Group once by a stable sort on the label: each group stays in increasing voxel order.
        grouped = np.argsort(labels, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)])
        out = []
        for c in order:
            members = torch.from_numpy(grouped[starts[c] : starts[c + 1]]).to(self.device)
            out.append(self._subset(members))
        return out

    def largest_component(self, connectivity: int = 26) -> Reconstruction:
        """The connected component with the most voxels (ties: the one whose first voxel comes first).

        An empty reconstruction, or one that is a single component, is returned as it is. See
        `components` for `connectivity`.
        """
        _check_connectivity(connectivity)
        if self.is_empty:
            return self
        labels, n = self._labels(connectivity)
        if n == 1:  # the common case after fusion: no copy of the voxels
            return self
        counts = np.bincount(labels)
        counts[0] = -1
        best = int(np.argmax(counts))  # argmax takes the lowest label among ties: labels follow voxel order
        keep = torch.from_numpy(labels == best).to(self.device)
        return self._subset(keep)

    def __repr__(self) -> str:
        prompt = f", prompt={self.prompt!r}" if self.prompt is not None else ""
        return f"Reconstruction(count={self.count}, grid={self.grid!r}{prompt}, device={self.device})"


class _LazyValuesReconstruction(Reconstruction):
    """A `Reconstruction` whose `values` are computed on first access (then cached), for fusion.

    `backproject`'s compiled backend finds the kept voxels without evaluating their values (whole
    accepted cells are listed without touching a voxel); `values_fn()` computes them, with the
    arithmetic of the per-voxel test, only when `values` (or `score`, `weighted_centroid`, `filter`,
    `components`, `to`, ...) is first used. The numbers are the ones an eager computation gives, bit for
    bit. The function and what it holds (the logits) are released once the values exist.

    Parameters
    ----------
    grid, voxels, prompt, view_ids : as for `Reconstruction`.
    values_fn : callable () -> (N,) torch.float32 on the device of `voxels`
        Must give the values of `voxels`, in (0, 1]. Fusion output satisfies the class invariants by
        construction (sorted unique indices in the grid), so the O(N) checks of `Reconstruction` are
        not repeated here.
    """

    def __init__(
        self,
        grid: VoxelGrid,
        voxels: torch.Tensor,
        values_fn: Callable[[], torch.Tensor],
        *,
        prompt: str | None = None,
        view_ids: tuple = (),
    ) -> None:
        if not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
        if not isinstance(voxels, torch.Tensor) or voxels.dtype != torch.int64 or voxels.ndim != 1:
            raise ValueError(
                f"voxels: expected a (N,) torch.int64 tensor of flat indices, got {_describe(voxels)}"
            )
        fields = {"grid": grid, "voxels": voxels, "prompt": prompt, "view_ids": tuple(view_ids),
                  "_values_fn": values_fn}
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @cached_property
    def values(self) -> torch.Tensor:  # type: ignore[override]
        """(N,) torch.float32: the mean sigmoid probability over the views where each voxel is positive."""
        values = self._values_fn()
        object.__setattr__(self, "_values_fn", None)
        return values

    def __reduce__(self) -> tuple:
        # Pickled and copied as a plain Reconstruction with its values computed: the deferred computation
        # is a closure over one fusion call.
        return (_eager_reconstruction, (self.grid, self.voxels, self.values, self.prompt, self.view_ids))


def _eager_reconstruction(
    grid: VoxelGrid, voxels: torch.Tensor, values: torch.Tensor, prompt: str | None, view_ids: tuple
) -> Reconstruction:
    return Reconstruction(grid, voxels, values, prompt=prompt, view_ids=view_ids)


# ============================================================================================ 2D fallback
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
        """(2,) float64, pixels (column, row): the mean of the positive pixels' centres (c + ½, r + ½)."""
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
    Fallback2D: the positive pixels' bounding `rect` and `count`; `centroid_uv` their mean pixel centre;
    `point` where the ray through `centroid_uv` meets the plane. With no positive pixel, `count` is 0,
    `rect` is empty and `centroid_uv`/`point` raise EmptyReconstructionError.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    if camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}")
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point() or logits.ndim != 2:
        raise ValueError(f"logits: expected a (H, W) floating tensor, got {_describe(logits)}")
    if tuple(logits.shape) != camera.image_size:
        raise ValueError(f"logits: expected shape (H, W) = {camera.image_size} to match camera.image_size, "
                         f"got {tuple(logits.shape)}")
    check_finite(logits, "logits")
    iso = as_tensor(isocenter, "isocenter").to(device=camera.device, dtype=torch.float64)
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
    rc = torch.nonzero(mask).to(torch.float64)
    centroid_uv = torch.stack([rc[:, 1].mean(), rc[:, 0].mean()]) + 0.5
    origin, direction = camera.to(dtype=torch.float64).rays(centroid_uv.to(camera.device))
    t = plane_depth / float(normal @ direction)
    return Fallback2D(Rect.from_mask(mask), count, centroid_uv, origin + t * direction, camera, iso)


# Neighbourhoods as the rank argument of scipy.ndimage.generate_binary_structure(3, rank).
_CONNECTIVITY_RANK = {6: 1, 18: 2, 26: 3}


def _check_connectivity(connectivity: object) -> None:
    if isinstance(connectivity, bool) or connectivity not in _CONNECTIVITY_RANK:
        raise ValueError(f"connectivity: expected 6, 18 or 26, got {connectivity!r}")


def _describe(value: object) -> str:
    if isinstance(value, torch.Tensor):
        return f"dtype {value.dtype}, shape {tuple(value.shape)}"
    return type(value).__name__


def _about(prompt: str | None) -> str:
    return f" of {prompt!r}" if prompt is not None else ""

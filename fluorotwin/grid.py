"""Voxel grids: a shape and the affine that maps voxel-centre indices to world millimetres.

Convention: `world_from_index` (4x4, column vectors) maps the index (i, j, k) of a voxel *centre* to
world LPS mm; volumes are tensors indexed `[i, j, k]` (as nibabel). Voxel (i, j, k) covers the
parallelepiped of index coordinates [i - 1/2, i + 1/2] x [j - 1/2, j + 1/2] x [k - 1/2, k + 1/2].
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ._checks import as_tensor, check_finite, check_shape

#: Most voxels along one index axis. The fusion kernels turn voxel indices into float32, which holds
#: every integer up to 2^24 exactly; past it two voxels would project as one.
MAX_AXIS = 2**24

#: Most voxels of a grid, I * J * K (2^40, about a 10,000^3 grid). Flat indices are int64 and the
#: hierarchical fusion keeps a few bytes of bookkeeping per 64 voxels, so this bounds what any call could
#: be asked to track; what one fusion call may allocate is bounded separately, by
#: `backproject(max_bytes=...)`. A module attribute, read at each construction: raise it to allow more.
MAX_VOXELS = 2**40


def _check_shape3(shape: object) -> tuple[int, int, int]:
    try:
        values = tuple(shape)  # type: ignore[arg-type]
    except TypeError as error:
        raise TypeError(f"shape: expected three positive integers (I, J, K), got {_cut(shape)}") from error
    if any(isinstance(v, bool | str | bytes) or not isinstance(v, numbers.Real | torch.Tensor)
           for v in values):
        raise TypeError(f"shape: expected three positive integers (I, J, K), got {_cut(shape)}")
    if len(values) != 3 or any(not _is_positive_integer(v) for v in values):
        raise ValueError(f"shape: expected three positive integers (I, J, K), got {_cut(shape)}")
    ints = (int(values[0]), int(values[1]), int(values[2]))
    if max(ints) > MAX_AXIS:
        raise ValueError(
            f"shape: expected at most fluorotwin.grid.MAX_AXIS = 2^24 voxels per axis (float32 voxel "
            f"indices are exact up to 2^24), got {_cut(ints)}"
        )
    total = ints[0] * ints[1] * ints[2]
    if total > MAX_VOXELS:
        raise ValueError(
            f"shape: expected at most fluorotwin.grid.MAX_VOXELS = {MAX_VOXELS} voxels in all, got "
            f"{_cut(ints)} = {total:.3g} voxels; set fluorotwin.grid.MAX_VOXELS to allow more"
        )
    return ints


def _is_positive_integer(v: object) -> bool:
    if isinstance(v, numbers.Integral):
        return int(v) > 0
    try:
        f = float(v)  # type: ignore[arg-type]
    except (OverflowError, ValueError, TypeError, RuntimeError):
        return False
    return math.isfinite(f) and f.is_integer() and f > 0


def _cut(value: object, limit: int = 200) -> str:
    """repr(value), cut to `limit` characters with its full length noted."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """A regular grid of voxels in the world.

    Parameters
    ----------
    shape : (I, J, K) int
        Number of voxels along each index axis.
    world_from_index : (4, 4) float
        Affine from voxel-centre index (i, j, k) to world LPS mm; its 3x3 block must be invertible
        (oblique and anisotropic grids are allowed).
    """

    shape: tuple[int, int, int]
    world_from_index: torch.Tensor

    def __post_init__(self) -> None:
        shape = _check_shape3(self.shape)
        affine = as_tensor(self.world_from_index, "world_from_index")
        check_shape(affine, "world_from_index", (4, 4), "(a 4x4 affine)")
        if affine.ndim != 2:
            raise ValueError(f"world_from_index: expected one (4, 4) affine, got shape {tuple(affine.shape)}")
        check_finite(affine, "world_from_index")
        # Grids are small metadata: keep them in float64 on the CPU; kernels move what they need.
        # Own copy (`.to` returns the caller's tensor when it is already float64 on the CPU): a caller
        # editing its tensor in place later must not move this frozen grid.
        affine = affine.to(device="cpu", dtype=torch.float64).clone()
        if not torch.allclose(affine[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
            raise ValueError(f"world_from_index: expected last row (0, 0, 0, 1), got {affine[3].tolist()}")
        block = affine[:3, :3]
        scale = float(torch.linalg.matrix_norm(block))
        if scale == 0 or abs(float(torch.linalg.det(block))) <= 1e-12 * scale**3:
            raise ValueError("world_from_index: expected an invertible 3x3 block (a singular grid affine)")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "world_from_index", affine)

    @classmethod
    def around(
        cls,
        center: object,
        extent_mm: float | Sequence[float],
        spacing_mm: float | Sequence[float] = 3.0,
    ) -> VoxelGrid:
        """An axis-aligned (LPS) grid centred on `center`.

        Parameters
        ----------
        center : (3,) float, mm, world (LPS)
        extent_mm : float or (3,) float, mm
            Side lengths to cover; the voxel count per axis is ceil(extent / spacing), so the grid
            covers at least the extent.
        spacing_mm : float or (3,) float, mm
            Voxel size (3 mm, the paper's isocentric grid, by default).
        """
        c = as_tensor(center, "center")
        check_shape(c, "center", (3,), "(a world point in mm)")
        check_finite(c, "center")
        extent = _positive3(extent_mm, "extent_mm")
        spacing = _positive3(spacing_mm, "spacing_mm")
        shape = tuple(max(1, math.ceil(e / s - 1e-9)) for e, s in zip(extent, spacing))
        affine = torch.eye(4, dtype=torch.float64)
        affine[:3, :3] = torch.diag(torch.tensor(spacing, dtype=torch.float64))
        offset = torch.tensor([(n - 1) / 2.0 * s for n, s in zip(shape, spacing)], dtype=torch.float64)
        affine[:3, 3] = c.to(torch.float64) - offset
        return cls(shape, affine)

    @classmethod
    def covering(cls, lo: object, hi: object, spacing_mm: float | Sequence[float] = 3.0) -> VoxelGrid:
        """An axis-aligned grid whose voxels cover the box [lo, hi] (mm, world LPS)."""
        a = as_tensor(lo, "lo").to(torch.float64)
        b = as_tensor(hi, "hi").to(torch.float64)
        check_shape(a, "lo", (3,), "(a world point in mm)")
        check_shape(b, "hi", (3,), "(a world point in mm)")
        check_finite(a, "lo")
        check_finite(b, "hi")
        if not bool((b > a).all()):
            raise ValueError(f"hi: expected every coordinate above lo = {a.tolist()}, got {b.tolist()}")
        return cls.around((a + b) / 2, (b - a).tolist(), spacing_mm)

    # ------------------------------------------------------------------ derived
    @property
    def num_voxels(self) -> int:
        """I * J * K."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def spacing(self) -> torch.Tensor:
        """(3,) mm: length of each index axis step in world."""
        return torch.linalg.norm(self.world_from_index[:3, :3], dim=0)

    @property
    def voxel_volume(self) -> float:
        """mm^3 of one voxel."""
        return abs(float(torch.linalg.det(self.world_from_index[:3, :3])))

    @property
    def index_from_world(self) -> torch.Tensor:
        """(4, 4) affine, world LPS mm -> continuous voxel index."""
        return torch.linalg.inv(self.world_from_index)

    @property
    def center(self) -> torch.Tensor:
        """(3,) mm, world: the centre of the grid."""
        mid = torch.tensor([(n - 1) / 2.0 for n in self.shape], dtype=torch.float64)
        return self.world_from_index[:3, :3] @ mid + self.world_from_index[:3, 3]

    def corners(self) -> torch.Tensor:
        """(8, 3) mm, world: the corners of the region the voxels cover (their outer faces)."""
        lo = torch.full((3,), -0.5, dtype=torch.float64)
        hi = torch.tensor(self.shape, dtype=torch.float64) - 0.5
        idx = torch.stack(torch.meshgrid(*[torch.stack([lo[d], hi[d]]) for d in range(3)], indexing="ij"), -1)
        return self.index_to_world(idx.reshape(8, 3))

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World axis-aligned bounds (lo (3,), hi (3,)) mm of the region the voxels cover."""
        c = self.corners()
        return c.min(0).values, c.max(0).values

    def unravel(self, flat: torch.Tensor) -> torch.Tensor:
        """(N, 3) int64 voxel indices (i, j, k) of (N,) integer flat indices, C order over `shape`, on
        `flat`'s device (no range check: the callers hold indices of this grid)."""
        _, nj, nk = self.shape
        return torch.stack([flat // (nj * nk), (flat // nk) % nj, flat % nk], dim=-1)

    def index_to_world(self, index: object) -> torch.Tensor:
        """(..., 3) world mm of continuous indices (..., 3)."""
        idx = as_tensor(index, "index")
        check_shape(idx, "index", (3,), "(voxel indices (i, j, k))")
        a = self.world_from_index.to(device=idx.device, dtype=torch.promote_types(idx.dtype, torch.float32))
        return idx.to(a.dtype) @ a[:3, :3].T + a[:3, 3]

    def world_to_index(self, points: object) -> torch.Tensor:
        """(..., 3) continuous voxel indices of world points (..., 3) mm."""
        x = as_tensor(points, "points")
        check_shape(x, "points", (3,), "(world points in mm)")
        a = self.index_from_world.to(device=x.device, dtype=torch.promote_types(x.dtype, torch.float32))
        return x.to(a.dtype) @ a[:3, :3].T + a[:3, 3]

    def centers(
        self, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """(I, J, K, 3) world coordinates (LPS mm) of every voxel centre.

        This materializes 3 floats per voxel: kernels should derive centres from the affine instead.
        """
        axes = [torch.arange(n, dtype=torch.float64, device=device) for n in self.shape]
        idx = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
        a = self.world_from_index.to(device)
        return (idx @ a[:3, :3].T + a[:3, 3]).to(dtype)

    def to_dict(self) -> dict:
        """Plain JSON-ready form: {"shape": [I, J, K], "world_from_index": 4x4 nested lists (mm)}."""
        return {"shape": list(self.shape), "world_from_index": self.world_from_index.tolist()}

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:.3g}" for s in self.spacing.tolist())
        center = [round(c, 2) for c in self.center.tolist()]
        return f"VoxelGrid(shape={self.shape}, spacing_mm=({sp}), center={center})"


def _positive3(value: float | Sequence[float], name: str) -> tuple[float, float, float]:
    if isinstance(value, numbers.Real):
        values = [float(value)] * 3
    else:
        try:
            values = [float(v) for v in value]
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name}: expected a length or three lengths in mm, got {value!r}") from error
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{name}: expected a positive length or three positive lengths in mm, got {value!r}")
    return values[0], values[1], values[2]

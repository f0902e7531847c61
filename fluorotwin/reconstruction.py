"""The result of fusion: `Reconstruction`, the sparse set of kept voxels with their scores.

Boxes (`Rect`, `Box3D`) live in `fluorotwin.boxes` and the 2D fallback in `fluorotwin.fallback`; their
old import paths from this module keep working.

Conventions (docs/conventions.md): world = LPS mm; pixels (u, v) = (column, row), continuous, pixel
(r, c) covers [c, c+1) x [r, r+1); the image area is [0, W) x [0, H). A `VoxelGrid` maps voxel-centre
indices (i, j, k) to world mm; voxel (i, j, k) covers the index cell [i ± 1/2] x [j ± 1/2] x [k ± 1/2].
Semantics of boxes, centroids and empty results: docs/method.md, "Results".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, dataclass
from functools import cached_property

import numpy as np
import torch

from ._checks import describe
from .boxes import Box3D, Rect
from .grid import VoxelGrid


class EmptyReconstructionError(ValueError):
    """A centroid, box or point was asked of a result that holds no voxel (or no positive pixel)."""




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
                f"voxels: expected a (N,) torch.int64 tensor of flat indices, got {describe(voxels)}"
            )
        if not isinstance(values, torch.Tensor) or values.dtype != torch.float32 or values.ndim != 1:
            raise ValueError(f"values: expected a (N,) torch.float32 tensor, got {describe(values)}")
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
                f"mask: expected a bool tensor of grid shape {grid.shape}, got {describe(mask)}"
            )
        flat = mask.reshape(-1)
        voxels = torch.nonzero(flat).flatten()
        if score is None:
            values = torch.ones(voxels.shape, dtype=torch.float32, device=mask.device)
        else:
            if not isinstance(score, torch.Tensor) or tuple(score.shape) != grid.shape:
                raise ValueError(
                    f"score: expected a tensor of grid shape {grid.shape}, got {describe(score)}"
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
        return self.grid.unravel(self.voxels)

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
                f"({self.count},), or a (M,) int64 tensor of flat indices; got {describe(selection)}"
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
                f"voxels: expected a (N,) torch.int64 tensor of flat indices, got {describe(voxels)}"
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


# Neighbourhoods as the rank argument of scipy.ndimage.generate_binary_structure(3, rank).
_CONNECTIVITY_RANK = {6: 1, 18: 2, 26: 3}


def _check_connectivity(connectivity: object) -> None:
    if isinstance(connectivity, bool) or connectivity not in _CONNECTIVITY_RANK:
        raise ValueError(f"connectivity: expected 6, 18 or 26, got {connectivity!r}")


def _about(prompt: str | None) -> str:
    return f" of {prompt!r}" if prompt is not None else ""


def __getattr__(name: str) -> object:
    # `Fallback2D` and `localize_2d` lived here before `fluorotwin.fallback`, which imports this module:
    # resolved on access (PEP 562) so that old imports keep working without an import cycle.
    if name in ("Fallback2D", "localize_2d"):
        from . import fallback

        return getattr(fallback, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Box3D", "EmptyReconstructionError", "Reconstruction", "Rect"]

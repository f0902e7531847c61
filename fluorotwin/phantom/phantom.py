"""A phantom: a CT (HU) and a TotalSegmentator-style label map on one voxel grid, with ground truth.

`Phantom` holds ``ct`` (HU) and ``labels`` (integer ids) on a `VoxelGrid` (world LPS mm) and a table
``names`` (label id -> TotalSegmentator structure name). It answers prompts through
`fluorotwin.anatomy.resolve`: the 3D mask of a prompt, its centroid and bounding box in world mm, its
projected 2D mask in a camera (the paper's ground truth: a pixel is in it when its ray crosses the
structure), and a DRR of the whole phantom.

Attenuation: CT numbers become linear attenuation mu = mu_water (1 + HU / 1000), clamped at 0, with
mu_water = 0.0193 / mm (water at ~70 keV effective energy; `fluorotwin.phantom.render.MU_WATER`).
`Phantom.drr` returns by default the *display* image: the line integrals of mu (the log-converted
radiograph, -ln(I / I0)) windowed per image to [0, 1] between their 0.5th and 99.5th percentiles,
bone bright and air dark (`render.display`, mode "neglog"); ``output="line_integral"`` returns the raw
optical depth.

Label tables: any table loads. Names outside `fluorotwin.anatomy.KNOWN_STRUCTURES` (a user's own names,
a task the vocabulary does not cover) are kept as they are, and label ids without a name are called
``label_<id>``; one warning lists both. Every structure is found by a prompt that names it exactly, and
by its normalized words where no vocabulary prompt has them (``anatomy.resolve(prompt,
structures=phantom.structures)``).

On-disk variants accepted by `Phantom.from_volumes` (and so `Phantom.from_nifti`): label maps of any
integer dtype (uint8, uint16, int32, ...), bool (one structure, id 1), or floats that hold whole
numbers (within 1e-3, as scaled NIfTI data can); volumes of shape (I, J, K, 1) (a 4-D file with one
time point). Refused, with the argument named: fractional, NaN or infinite label values, negative ids,
4-D volumes with more than one volume.
"""

from __future__ import annotations

import difflib
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from .. import anatomy
from ..geometry.camera import Camera
from ..grid import VoxelGrid
from . import render

__all__ = ["Phantom"]

DrrOutput = Literal["display", "line_integral"]


#: Label values of a float label map may differ from whole numbers by this much (scaled NIfTI data).
_INTEGRAL_TOL = 1e-3


def _as_volume(value: object, name: str) -> torch.Tensor:
    """An (I, J, K) tensor from a tensor or array of shape (I, J, K) or (I, J, K, 1) (a view if possible)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "u" and value.dtype.itemsize > 1:
            # torch's unsigned 16/32/64-bit tensors lack most operations: widen to the next signed type.
            value = value.astype(np.int32 if value.dtype.itemsize == 2 else np.int64)
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor or numpy array of shape (I, J, K), "
                        f"got {type(value).__name__}")
    if value.ndim == 4 and value.shape[3] == 1:
        value = value[..., 0]
    if value.ndim != 3:
        raise ValueError(f"{name}: expected shape (I, J, K) or (I, J, K, 1), got {tuple(value.shape)}")
    return value


def _as_label_ids(labels: torch.Tensor) -> torch.Tensor:
    """An integer label map from an integer, bool or whole-number float one (a new tensor for floats)."""
    if labels.dtype == torch.bool:
        return labels.to(torch.uint8)
    if labels.is_complex():
        raise TypeError(f"labels: expected an integer label map, got dtype {labels.dtype}")
    if not labels.is_floating_point():
        return labels
    if not bool(torch.isfinite(labels).all()):
        raise ValueError("labels: expected integer label ids, got NaN or inf")
    rounded = torch.round(labels)
    off = float((rounded - labels).abs().max()) if labels.numel() else 0.0
    if off > _INTEGRAL_TOL:
        raise ValueError(f"labels: expected integer label ids (floats within {_INTEGRAL_TOL} of whole "
                         f"numbers), got values up to {off:.3g} away from one")
    if labels.numel() and not (float(rounded.min()) >= -(2**31) and float(rounded.max()) < 2**31):
        raise ValueError(f"labels: expected label ids in [0, 2^31), got [{float(rounded.min()):g}, "
                         f"{float(rounded.max()):g}]")
    return rounded.to(torch.int32)


@dataclass(frozen=True, eq=False)
class Phantom:
    """A labelled CT on a voxel grid.

    Parameters
    ----------
    ct : (I, J, K) float tensor, Hounsfield units
        Stored as float32 on CPU (a copy when the input is not already that).
    labels : (I, J, K) integer tensor
        Label ids, 0 = background. Stored as int16 when the ids fit, else int32.
    grid : VoxelGrid
        Geometry of both volumes (voxel-centre index -> world LPS mm); its shape must be (I, J, K).
    names : mapping int -> str, or None
        Label id -> structure name, usually a TotalSegmentator one (`fluorotwin.anatomy.KNOWN_STRUCTURES`);
        several ids may share a name. Other names are kept as they are; ids of `labels` without an
        entry are named ``label_<id>`` (module docstring); entries for absent ids are dropped.

    The constructor keeps tensors that already have the stored dtype without copying them (the torso
    builder hands over fresh volumes); `from_volumes` always copies.

    Attributes
    ----------
    names : dict[int, str]
        Id -> structure name, for the ids that occur in `labels`.
    structures : dict[str, tuple[int, ...]]
        Structure name -> its label ids (present structures only).
    """

    ct: torch.Tensor
    labels: torch.Tensor
    grid: VoxelGrid
    names: Mapping[int, str] | None
    structures: dict[str, tuple[int, ...]] = field(init=False)
    _cache: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        ct = _as_volume(self.ct, "ct")
        labels = _as_volume(self.labels, "labels")
        if not isinstance(self.grid, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid, got {type(self.grid).__name__}")
        if not ct.is_floating_point():
            raise TypeError(f"ct: expected floating Hounsfield units, got dtype {ct.dtype}")
        if tuple(ct.shape) != self.grid.shape:
            raise ValueError(f"ct: expected shape {self.grid.shape} (the grid's), got {tuple(ct.shape)}")
        if tuple(labels.shape) != self.grid.shape:
            raise ValueError(f"labels: expected shape {self.grid.shape} (the grid's and ct's), "
                             f"got {tuple(labels.shape)}")
        ct = ct.detach().to(device="cpu", dtype=torch.float32)
        if not bool(torch.isfinite(ct).all()):
            raise ValueError("ct: expected finite Hounsfield units, got NaN or inf")
        labels = _as_label_ids(labels.detach().cpu())
        present = _present_ids(labels)
        if present and present[0] < 0:
            raise ValueError(f"labels: expected non-negative ids, got minimum {present[0]}")
        if present and present[-1] >= 2**31:
            raise ValueError(f"labels: expected label ids in [0, 2^31), got maximum {present[-1]}")
        table = {} if self.names is None else check_names(self.names)
        missing = [i for i in present if i != 0 and i not in table]
        dtype = torch.int16 if (not present or present[-1] <= torch.iinfo(torch.int16).max) else torch.int32
        labels = labels.to(dtype).contiguous()
        names = {i: table.get(i, f"label_{i}") for i in present if i != 0}
        _warn_unknown(names, missing)
        structures: dict[str, list[int]] = {}
        for label_id, name in names.items():
            structures.setdefault(name, []).append(label_id)
        object.__setattr__(self, "ct", ct.contiguous())
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "structures", {k: tuple(v) for k, v in sorted(structures.items())})
        object.__setattr__(self, "_cache", {})

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_volumes(
        cls, ct: object, labels: object, world_from_index: object, names: Mapping[int, str] | None = None
    ) -> Phantom:
        """A phantom from arrays: CT (HU), label map, their index -> world LPS affine and the name table.

        Parameters
        ----------
        ct : (I, J, K) or (I, J, K, 1) float tensor or array, HU
        labels : (I, J, K) or (I, J, K, 1) tensor or array of label ids
            Any integer dtype, bool, or floats holding whole numbers (module docstring).
        world_from_index : (4, 4) float, voxel-centre index -> world LPS mm (oblique allowed)
        names : mapping int -> str, or None
            Label id -> structure name (TotalSegmentator's or any other); ids without one are named
            ``label_<id>``.
        """
        labels_t = _as_volume(labels, "labels").clone()
        grid = VoxelGrid(tuple(labels_t.shape), world_from_index)
        return cls(_as_volume(ct, "ct").clone(), labels_t, grid, names)

    @classmethod
    def from_nifti(
        cls,
        ct_path: str | Path,
        labels_path: str | Path,
        names: Mapping[int, str] | str | Path | None = None,
        *,
        resample: bool = True,
    ) -> Phantom:
        """A phantom from a NIfTI CT and a TotalSegmentator label map (needs ``fluorotwin[io]``).

        Parameters
        ----------
        ct_path : path to a 3D NIfTI CT in HU.
        labels_path : path to a multi-label NIfTI, or a folder of ``<structure>.nii.gz`` binary masks
            (TotalSegmentator's two output layouts).
        names : dict id -> name, ``"total"`` (TotalSegmentator v2 ids), ``"total_v1"`` (v1 ids), a JSON/text
            sidecar path, or None
            (the table in the label file's header, or the folder's file names).
        resample : bool
            Bring labels on another grid onto the CT's by nearest neighbour (else raise).

        RAS -> LPS and oblique affines are handled by `fluorotwin.phantom.nifti.load_ct_and_labels`.
        """
        from .nifti import load_ct_and_labels

        ct, labels, world_from_index, table = load_ct_and_labels(ct_path, labels_path, names,
                                                                 resample=resample)
        return cls.from_volumes(ct, labels, world_from_index, table)

    # ------------------------------------------------------------------ prompts
    def label_ids(self, prompt: str) -> tuple[int, ...]:
        """The label ids of the structures a prompt names that are present in this phantom.

        A prompt equal to a structure name of this phantom is taken as is; anything else goes through
        `fluorotwin.anatomy.resolve` with this phantom's structure names (so names outside the
        vocabulary are found by their normalized words too). Raises `anatomy.UnknownPromptError` for
        an unknown prompt and ValueError when none of its structures is present (a group partly
        present, e.g. "vertebrae" in a torso without the cervical spine, gives the present part).
        """
        if not isinstance(prompt, str):
            raise TypeError(f"prompt: expected a str, got {type(prompt).__name__}")
        if prompt in self.structures:
            return self.structures[prompt]
        wanted = anatomy.resolve(prompt, self.structures)
        ids = tuple(i for name in sorted(wanted) for i in self.structures.get(name, ()))
        if not ids:
            shown = ", ".join(sorted(wanted)[:8]) + (", ..." if len(wanted) > 8 else "")
            close = difflib.get_close_matches(prompt.lower(), sorted(self.structures), n=3, cutoff=0.4)
            raise ValueError(f"prompt: {prompt!r} names {shown}, none of which is in this phantom "
                             f"({len(self.structures)} structures present; closest: {close})")
        return ids

    def mask(self, prompt: str) -> torch.Tensor:
        """(I, J, K) bool tensor on `grid`: the voxels of the structures `prompt` names (their union)."""
        ids = torch.tensor(self.label_ids(prompt), dtype=self.labels.dtype)
        return torch.isin(self.labels, ids)

    def volume(self, prompt: str) -> float:
        """Volume of a prompt's structures in millilitres (voxel count x voxel volume)."""
        return float(self.mask(prompt).sum()) * self.grid.voxel_volume / 1000.0

    def centroid(self, prompt: str) -> torch.Tensor:
        """(3,) float64 tensor, mm, world (LPS): mean of the voxel centres of a prompt's structures."""
        index = torch.nonzero(self.mask(prompt)).to(torch.float64)
        return self.grid.index_to_world(index.mean(dim=0))

    def bbox(self, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        """World axis-aligned box (lo (3,), hi (3,)) float64 mm covering the voxels of a prompt's structures.

        The box covers the voxels' full extent (centres +- half a voxel), for any grid affine.
        """
        index = torch.nonzero(self.mask(prompt)).to(torch.float64)
        lo, hi = index.min(dim=0).values - 0.5, index.max(dim=0).values + 0.5
        corners = torch.stack(torch.meshgrid(*[torch.stack([lo[d], hi[d]]) for d in range(3)],
                                             indexing="ij"), dim=-1).reshape(8, 3)
        world = self.grid.index_to_world(corners)
        return world.min(dim=0).values, world.max(dim=0).values

    # ------------------------------------------------------------------ rendering
    def attenuation(self, mu_water: float = render.MU_WATER) -> torch.Tensor:
        """(I, J, K) float32 tensor, 1/mm: mu = mu_water (1 + HU / 1000), clamped at 0 (cached)."""
        key = ("mu", float(mu_water))
        if key not in self._cache:
            self._cache[key] = render.hu_to_mu(self.ct, mu_water)
        return self._cache[key]

    def drr(
        self,
        camera: Camera,
        device: torch.device | str | None = None,
        *,
        output: DrrOutput = "display",
        mu_water: float = render.MU_WATER,
        **options: object,
    ) -> torch.Tensor:
        """A digitally reconstructed radiograph of the phantom as seen from `camera`'s source.

        Parameters
        ----------
        camera : Camera, unbatched
        device : torch device, optional
            Where to render (CPU by default); the image lives there.
        output : "display" or "line_integral"
            "display" (default): the log-converted radiograph windowed to [0, 1] per image (module
            docstring), bone bright. "line_integral": the optical depth ∫ mu dl (dimensionless, >= 0).
        mu_water : float, 1/mm
            Attenuation of water for the HU -> mu conversion.
        **options
            Passed to `fluorotwin.phantom.render.drr` (``method``, ``step_mm``, ``chunk_rays``,
            ``supersample``, ``backend``).

        Returns
        -------
        (H, W) float32 tensor.
        """
        if output not in ("display", "line_integral"):
            raise ValueError(f"output: expected 'display' or 'line_integral', got {output!r}")
        line = render.drr(self.attenuation(mu_water), self.grid, camera, device=device, **options)
        return render.display(line) if output == "display" else line

    def project_mask(
        self, prompt: str, camera: Camera, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """(H, W) bool tensor: the pixels whose ray crosses a voxel of the prompt's structures."""
        return render.project_mask(self.mask(prompt), self.grid, camera, device=device)

    def __repr__(self) -> str:
        return f"Phantom({self.grid!r}, {len(self.structures)} structures)"


def _present_ids(labels: torch.Tensor) -> list[int]:
    """Sorted distinct values of a label map.

    Counting in slabs (bincount) avoids the full sort of `torch.unique`, whose int64 temporaries reach
    several times the size of a 100 M-voxel map.
    """
    flat = labels.reshape(-1)
    lo, hi = int(flat.min()), int(flat.max())
    if lo < 0 or hi >= 1 << 16:
        return [int(i) for i in torch.unique(flat).tolist()]
    counts = torch.zeros(hi + 1, dtype=torch.int64)
    for start in range(0, flat.numel(), 1 << 23):
        counts += torch.bincount(flat[start : start + (1 << 23)].to(torch.int32), minlength=hi + 1)
    return torch.nonzero(counts).reshape(-1).tolist()


def check_names(names: object) -> dict[int, str]:
    """A label table as ``{int id: name}``: positive integer ids, non-empty str names (stripped).

    Any name is accepted (`Phantom` warns about names outside the vocabulary); shared by `Phantom` and
    `fluorotwin.phantom.nifti`.
    """
    if not isinstance(names, Mapping):
        raise TypeError(f"names: expected a mapping label id -> structure name, got {type(names).__name__}")
    table: dict[int, str] = {}
    for key, value in names.items():
        if isinstance(key, bool) or not isinstance(key, int | np.integer) or int(key) <= 0:
            raise ValueError(f"names: expected positive integer label ids as keys, got {key!r}")
        if not isinstance(value, str):
            raise TypeError(f"names: expected a str structure name for id {key}, got {type(value).__name__}")
        if not value.strip():
            raise ValueError(f"names: expected a non-empty structure name for id {key}, got {value!r}")
        table[int(key)] = value.strip()
    return table


def _warn_unknown(names: Mapping[int, str], unnamed: list[int]) -> None:
    """One warning for the names outside the vocabulary and the ids that had no name."""
    unknown = sorted({n for i, n in names.items() if n not in anatomy.KNOWN_STRUCTURES and i not in unnamed})
    parts = []
    if unknown:
        shown = ", ".join(repr(n[:60]) for n in unknown[:20]) + (", ..." if len(unknown) > 20 else "")
        parts.append(f"{len(unknown)} structure name(s) outside the anatomy vocabulary, kept as they are "
                     f"(prompt them by name): {shown}")
    if unnamed:
        shown = ", ".join(str(i) for i in unnamed[:20]) + (", ..." if len(unnamed) > 20 else "")
        parts.append(f"{len(unnamed)} label id(s) without a name, called label_<id>: {shown}")
    if parts:
        warnings.warn("names: " + "; ".join(parts), UserWarning, stacklevel=_outside_stacklevel())


def _outside_stacklevel() -> int:
    """The `warnings.warn` stacklevel of the first caller outside this package (and dataclass code)."""
    here = str(Path(__file__).parent)
    frame, level = sys._getframe(1), 1
    while frame is not None and (frame.f_code.co_filename.startswith(here)
                                 or frame.f_code.co_filename.startswith("<")):
        frame, level = frame.f_back, level + 1
    return level

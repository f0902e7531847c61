"""Read a CT and its TotalSegmentator-style labels from NIfTI; write volumes back for 3D viewers.

Frames: a NIfTI affine (nibabel's ``img.affine``: the sform, else the qform) maps voxel indices to
RAS mm: +x toward the patient's right, +y anterior, +z superior; fluorotwin's world LPS has +x left,
+y posterior, +z superior. So world_from_index (LPS) = diag(-1, -1, 1, 1) @ affine (RAS), for any
affine, oblique ones included. Arrays keep nibabel's index order ``[i, j, k]`` and are never
reoriented: the affine carries the orientation.

Label maps, in the two layouts TotalSegmentator writes:

* a **multi-label file** (``--ml``): integer label ids, with the id -> name table taken from, in order,
  the ``names`` argument (a dict, the string ``"total"`` for TotalSegmentator v2's ``total`` task or
  ``"total_v1"`` for TotalSegmentator v1's, or a sidecar file path: JSON ``{"1": "spleen", ...}`` (or
  ``{"spleen": 1, ...}``) or text lines ``<id> <name> [anything]`` as in a 3D Slicer colour table,
  ``#`` comments), else the label table TotalSegmentator stores in the NIfTI header extension (a
  CaretExtension XML ``LabelTable``), else none: the ids stay unnamed (`Phantom` calls them
  ``label_<id>``). Any names load, TotalSegmentator's other tasks and a user's own alike
  (`fluorotwin.phantom.phantom`). The two versions number their classes differently (v1's 7 is the
  aorta, v2's the pancreas), so a named version that the file contradicts is refused: ids only the
  other version has, or a name that differs from the table in the file's header (a v1 file without
  that table, read as v2, cannot be told apart);
* a **folder** of one binary NIfTI per structure, ``<structure>.nii.gz`` (or ``.nii``): ids are given
  1, 2, ... in sorted name order, or by ``names`` (id -> structure, selecting those files).

Labels are resampled onto the CT's grid (nearest neighbour: each CT voxel centre takes the label of the
label voxel that contains it, 0 outside) only when their grids differ by more than 1e-3 mm; with
``resample=False`` a difference raises.

nibabel is the optional extra ``io`` (``pip install fluorotwin[io]``), imported when a function is called.
"""

from __future__ import annotations

import json
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from ..anatomy import TOTALSEGMENTATOR_V1_LABELS, TOTALSEGMENTATOR_V2_LABELS
from .phantom import check_names

#: diag(-1, -1, 1, 1): LPS <-> RAS (its own inverse).
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

#: TotalSegmentator v2, task ``total``: label id -> structure name, ids 1..117 (the same table as
#: `fluorotwin.anatomy.TOTALSEGMENTATOR_V2_LABELS`; totalsegmentator/map_to_binary.py, ``class_map["total"]``,
#: github.com/wasserth/TotalSegmentator, Apache-2.0).
TOTALSEGMENTATOR_TOTAL: dict[int, str] = dict(TOTALSEGMENTATOR_V2_LABELS)

#: The name tables `names` may name: TotalSegmentator v2's ``total`` task and v1's (``class_map["total_v1"]``,
#: ids 1..104; `fluorotwin.anatomy.TOTALSEGMENTATOR_V1_LABELS`).
NAMED_TABLES: dict[str, dict[int, str]] = {"total": TOTALSEGMENTATOR_TOTAL,
                                           "total_v1": dict(TOTALSEGMENTATOR_V1_LABELS)}

_GRID_TOL_MM = 1e-3


def _nibabel():
    try:
        import nibabel
    except ImportError as error:
        raise ImportError("reading and writing NIfTI needs nibabel: pip install fluorotwin[io]") from error
    return nibabel


def _load(path: Path, name: str):
    nib = _nibabel()
    if not path.is_file():
        raise FileNotFoundError(f"{name}: no such NIfTI file: {path}")
    img = nib.load(str(path))
    shape = img.shape
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) != 3:
        raise ValueError(f"{name}: expected a 3D volume, got shape {img.shape} in {path}")
    header = getattr(img, "header", None)
    if header is not None and hasattr(header, "get_sform") and (
            int(header["sform_code"]) == 0 and int(header["qform_code"]) == 0):
        # nibabel then makes up an affine from the voxel sizes alone: the volume's place in the patient is
        # unknown, and a label map resampled onto it keeps almost nothing.
        raise ValueError(f"{name}: {path} has no spatial information (sform_code = qform_code = 0); set its "
                         "sform or qform to the scanner frame")
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise ValueError(f"{name}: expected an invertible, finite affine in {path}, got {affine.tolist()}")
    return img, tuple(int(n) for n in shape), LPS_FROM_RAS @ affine


def load_ct_and_labels(
    ct_path: str | Path,
    labels_path: str | Path,
    names: Mapping[int, str] | str | Path | None = None,
    *,
    resample: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[int, str]]:
    """A CT and its label map, on the CT's grid, in fluorotwin's frames.

    Parameters
    ----------
    ct_path : path to a 3D NIfTI CT (``.nii`` / ``.nii.gz``), values in HU (scale/offset applied).
    labels_path : path to a multi-label NIfTI, or to a folder of ``<structure>.nii.gz`` binary masks.
    names : dict id -> structure name, ``"total"`` (TotalSegmentator v2) or ``"total_v1"`` (v1), a
        sidecar path (JSON or text), or None
        The name table (module docstring). None reads it from the label file's header extension (or,
        for a folder, from the file names).
    resample : bool
        Resample labels whose grid differs from the CT's by nearest neighbour (default) or raise.

    Returns
    -------
    ct : (I, J, K) float32 tensor, HU
    labels : (I, J, K) int32 tensor, label ids (0 = background)
    world_from_index : (4, 4) float64 tensor, voxel-centre index -> world LPS mm
    names : dict[int, str], id -> structure name, for the ids present in the table (empty when a
        multi-label file has no table and `names` is None)
    """
    ct_img, ct_shape, ct_affine = _load(Path(ct_path), "ct_path")
    ct = np.asarray(ct_img.get_fdata(dtype=np.float32)).reshape(ct_shape)
    if not np.all(np.isfinite(ct)):
        raise ValueError(f"ct_path: expected finite CT values, got NaN or inf in {ct_path}")
    labels_path = Path(labels_path)
    if labels_path.is_dir():
        table = _folder_table(labels_path, names)
        labels = np.zeros(ct_shape, dtype=np.int32)
        for label_id, structure in sorted(table.items()):
            file = _structure_file(labels_path, structure)
            img, shape, affine = _load(file, f"labels_path/{file.name}")
            mask = _integer_array(img, shape, file) > 0
            mask = _on_ct_grid(mask, shape, affine, ct_shape, ct_affine, resample, file)
            overlap = int(np.count_nonzero(labels[mask]))
            if overlap:
                warnings.warn(f"labels_path: {structure} overlaps earlier structures in {overlap} voxels; "
                              f"they are given to {structure}", stacklevel=2)
            labels[mask] = label_id
    else:
        img, shape, affine = _load(labels_path, "labels_path")
        labels = _integer_array(img, shape, labels_path)
        table = _name_table(names, img, labels_path)
        if isinstance(names, str) and names in NAMED_TABLES:
            _check_named_table(names, labels, img, labels_path)
        labels = _on_ct_grid(labels, shape, affine, ct_shape, ct_affine, resample, labels_path)
    return (torch.from_numpy(np.ascontiguousarray(ct)), torch.from_numpy(np.ascontiguousarray(labels)),
            torch.from_numpy(ct_affine), table)


def _integer_array(img, shape: tuple[int, int, int], path: Path) -> np.ndarray:
    data = np.asarray(img.dataobj).reshape(shape)
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)):
            raise ValueError(f"labels_path: expected integer label ids, got NaN or inf in {path}")
        rounded = np.rint(data)
        if np.any(np.abs(rounded - data) > 1e-3):
            raise ValueError(f"labels_path: expected integer label ids, got fractional values in {path}")
        data = rounded
    elif data.dtype.kind not in "iub":
        raise ValueError(f"labels_path: expected integer label ids, got dtype {data.dtype} in {path}")
    if data.size and (data.min() < 0 or data.max() > np.iinfo(np.int32).max):
        raise ValueError(f"labels_path: expected label ids in [0, 2^31), got [{data.min()}, {data.max()}] "
                         f"in {path}")
    return data.astype(np.int32)


def _on_ct_grid(labels, shape, affine, ct_shape, ct_affine, resample: bool, path: Path) -> np.ndarray:
    """`labels` (on shape/affine) on the CT grid: as is when the grids agree, else nearest neighbour."""
    if shape == ct_shape and np.allclose(affine, ct_affine, rtol=0, atol=_GRID_TOL_MM):
        return labels
    if not resample:
        raise ValueError(f"labels_path: expected the CT's grid (shape {ct_shape}, affine "
                         f"{ct_affine.tolist()}), got shape {shape}, affine {affine.tolist()} in {path}; "
                         "pass resample=True")
    label_from_ct = np.linalg.inv(affine) @ ct_affine
    out = np.zeros(ct_shape, dtype=labels.dtype)
    ii, jj = np.meshgrid(np.arange(ct_shape[0]), np.arange(ct_shape[1]), indexing="ij")
    bounds = np.array(shape)[:, None]
    # One CT slice k at a time keeps the float64 index temporaries at 24 bytes per slice voxel.
    for k in range(ct_shape[2]):
        index = np.stack([ii.ravel(), jj.ravel(), np.full(ii.size, k), np.ones(ii.size)])
        target = np.rint((label_from_ct @ index)[:3]).astype(np.int64)
        inside = np.all((target >= 0) & (target < bounds), axis=0)
        flat = np.zeros(ii.size, dtype=labels.dtype)
        flat[inside] = labels[target[0, inside], target[1, inside], target[2, inside]]
        out[:, :, k] = flat.reshape(ii.shape)
    return out


def _name_table(names, img, path: Path) -> dict[int, str]:
    if names is None:
        table = _header_label_table(img)
        return {} if table is None else table
    if isinstance(names, str) and names in NAMED_TABLES:
        return dict(NAMED_TABLES[names])
    if isinstance(names, str | Path):
        return _read_sidecar(Path(names))
    return _check_table(names)


def _check_named_table(names: str, labels: np.ndarray, img, path: Path) -> None:
    """Refuse a TotalSegmentator version that the file contradicts (v1 and v2 number their classes
    differently, so the wrong one names every structure wrongly, silently): ids that only the other
    version has, or names that differ from the label table the file carries. Other ids outside the table
    stay unnamed (a user's own labels), as with any table. A v1 file without a header table read as v2
    cannot be told apart (v1's ids are all v2 ids)."""
    table = NAMED_TABLES[names]
    # The tables number 1..N: the ids a table lacks are the ones above N, a few voxels to sort (np.unique
    # of a whole CT's labels takes seconds).
    above = np.unique(labels[labels > max(table)]).tolist()
    for other, other_table in NAMED_TABLES.items():
        theirs = [i for i in above if i in other_table]
        if other != names and theirs:
            raise ValueError(f"labels_path: ids {_clip_ids(theirs)} of {path} are not in TotalSegmentator's "
                             f"{names!r} table (ids 1..{max(table)}) but are in its {other!r} table: a file "
                             f"of that version? try names={other!r}, or names=None to read the file's own "
                             "table")
    try:
        own = _header_label_table(img)
    except (ET.ParseError, ValueError, TypeError):  # a malformed header: the table asked for is used
        own = None
    if own:
        differ = [i for i in sorted(own) if i in table and own[i] != table[i]]
        if differ:
            i = differ[0]
            raise ValueError(f"labels_path: the label table of {path} names id {i} {own[i]!r}, where "
                             f"names={names!r} says {table[i]!r} ({len(differ)} ids differ): pass "
                             "names=None to use the file's own table")


def _clip_ids(ids: list[int], shown: int = 8) -> str:
    """Label ids for a message: the first `shown`, then how many more."""
    head = ", ".join(str(i) for i in ids[:shown])
    return f"[{head}{f', ... ({len(ids) - shown} more)' if len(ids) > shown else ''}]"


def _check_table(names: object) -> dict[int, str]:
    if not isinstance(names, Mapping):
        raise TypeError("names: expected a dict id -> structure name, 'total' or a path, "
                        f"got {type(names).__name__}")
    return check_names(names)


def _read_sidecar(path: Path) -> dict[int, str]:
    if not path.is_file():
        raise FileNotFoundError(f"names: no such name table file: {path} (the named tables are "
                                f"{', '.join(repr(k) for k in NAMED_TABLES)})")
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"names: expected a JSON object in {path}, got {type(data).__name__}")
        if all(isinstance(v, int) and not isinstance(v, bool) for v in data.values()):
            return _check_table({v: k for k, v in data.items()})
        try:
            return _check_table({int(k): v for k, v in data.items()})
        except ValueError as error:
            raise ValueError(f"names: expected {{id: name}} or {{name: id}} in {path}") from error
    table = {}
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2 or not re.fullmatch(r"\d+", parts[0]):
            raise ValueError(f"names: expected '<id> <name> ...' on line {number} of {path}, got {line!r}")
        if int(parts[0]) > 0:  # 0 is the background entry of colour tables
            table[int(parts[0])] = parts[1]
    return _check_table(table)


def _header_label_table(img) -> dict[int, str] | None:
    """TotalSegmentator's label table: CaretExtension XML, <Label Key="id"><![CDATA[name]]></Label>."""
    for extension in img.header.extensions:
        content = extension.get_content()
        if isinstance(content, bytes):
            content = content.decode("utf-8", errors="replace")
        if "<LabelTable" not in str(content):
            continue
        # nibabel pads extensions to 16 bytes with NULs.
        root = ET.fromstring(str(content).strip("\x00 \t\r\n"))
        table = {int(label.get("Key")): (label.text or "").strip() for label in root.iter("Label")}
        return _check_table({k: v for k, v in table.items() if k > 0 and v})
    return None


def _folder_table(folder: Path, names) -> dict[int, str]:
    if names is None:
        found = sorted({_strip_nifti(p.name) for p in folder.iterdir() if _strip_nifti(p.name)})
        if not found:
            raise ValueError(f"labels_path: no <structure>.nii.gz files in folder {folder}")
        return {i + 1: name for i, name in enumerate(found)}
    if isinstance(names, str) and names in NAMED_TABLES:
        table = {k: v for k, v in NAMED_TABLES[names].items() if _has_structure_file(folder, v)}
        if not table:
            raise ValueError(f"labels_path: no TotalSegmentator {names!r} structure files in {folder}")
        return table
    table = _read_sidecar(Path(names)) if isinstance(names, str | Path) else _check_table(names)
    for structure in table.values():
        _structure_file(folder, structure)
    return table


def _strip_nifti(filename: str) -> str | None:
    for suffix in (".nii.gz", ".nii"):
        if filename.endswith(suffix) and len(filename) > len(suffix):
            return filename[: -len(suffix)]
    return None


def _has_structure_file(folder: Path, structure: str) -> bool:
    return any((folder / f"{structure}{s}").is_file() for s in (".nii.gz", ".nii"))


def _structure_file(folder: Path, structure: str) -> Path:
    for suffix in (".nii.gz", ".nii"):
        file = folder / f"{structure}{suffix}"
        if file.is_file():
            return file
    raise FileNotFoundError(f"labels_path: no {structure}.nii.gz (or .nii) in folder {folder}")


def save_nifti(volume: torch.Tensor | np.ndarray, world_from_index: torch.Tensor | np.ndarray,
               path: str | Path) -> Path:
    """Write a volume on a fluorotwin grid as NIfTI (RAS affine), to overlay the CT in 3D Slicer or ITK-SNAP.

    Parameters
    ----------
    volume : (I, J, K) tensor or array
        bool is written as uint8; integers as int16 when they fit, else int32; floats as float32.
    world_from_index : (4, 4) float, voxel-centre index -> world LPS mm (``VoxelGrid.world_from_index``)
    path : output path (``.nii`` or ``.nii.gz``)

    Returns
    -------
    The path written. Its sform and qform are the RAS affine diag(-1, -1, 1, 1) @ world_from_index
    (code 1, scanner); units mm.
    """
    nib = _nibabel()
    data = volume.detach().cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)
    if data.ndim != 3:
        raise ValueError(f"volume: expected shape (I, J, K), got {data.shape}")
    affine = (world_from_index.detach().cpu().double().numpy() if isinstance(world_from_index, torch.Tensor)
              else np.asarray(world_from_index, dtype=np.float64))
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise ValueError(f"world_from_index: expected a finite (4, 4) affine, got shape {affine.shape}")
    if abs(np.linalg.det(affine[:3, :3])) < 1e-12 or not np.allclose(affine[3], [0, 0, 0, 1]):
        raise ValueError("world_from_index: expected an invertible affine with last row (0, 0, 0, 1)")
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    elif data.dtype.kind in "iu":
        limits = np.iinfo(np.int16)
        small = data.size == 0 or (data.min() >= limits.min and data.max() <= limits.max)
        data = data.astype(np.int16 if small else np.int32)
    elif data.dtype.kind == "f":
        if not np.all(np.isfinite(data)):
            raise ValueError("volume: expected finite values, got NaN or inf")
        data = data.astype(np.float32)
    else:
        raise TypeError(f"volume: expected a bool, integer or floating volume, got dtype {data.dtype}")
    ras = LPS_FROM_RAS @ affine
    img = nib.Nifti1Image(np.ascontiguousarray(data), ras)
    img.set_sform(ras, code=1)
    # A qform holds a rotation and voxel sizes only: for a sheared grid (a gantry tilt) nibabel would
    # write the nearest such affine, and a viewer preferring the qform would misplace the volume.
    columns = ras[:3, :3] / np.linalg.norm(ras[:3, :3], axis=0)
    img.set_qform(ras, code=1 if np.allclose(columns.T @ columns, np.eye(3), atol=1e-9) else 0)
    img.header.set_xyzt_units("mm")
    path = Path(path)
    nib.save(img, str(path))
    return path

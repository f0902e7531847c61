"""fluorotwin's JSON documents and the image archive each one owns.

`save_json(obj, path)` / `load_json(path)` handle cameras (batched too), C-arm poses, voxel grids, views and
view histories, reconstructions, localization results and twin sessions; `to_json(obj)` / `from_json(text)`
work on strings; `save_session(twin, path)` / `load_session(path, segmenter)` give back a live
`DigitalTwin`. Floats are written in their shortest round-trip form, so a float64 camera reloads bit for
bit (the same projection matrix, not a close one) and a reloaded session localizes to identical results.

Images are not JSON: `save_json` writes them into one ``.npz`` archive named after the JSON file, its full
name plus ``.npz`` (``session.json`` -> ``session.json.npz``, ``x.txt`` -> ``x.txt.npz``), so every document
owns its archive and no two documents can share one. A save never overwrites a file it did not write:
a ``.npz`` target is refused, and an existing archive is replaced only when it carries the ownership
marker of the same JSON file name.

Loading is safe on untrusted files: the JSON file and its archive must be regular files (checked with
``os.stat`` before anything is opened, so a named pipe is never opened), an image reference must be a bare
file name in the JSON file's own folder (no ``..``, no absolute path, no symbolic link out of the folder),
arrays are read without pickle after their stored header is checked against the reference's shape and
dtype, and every failure is a `DocumentError` (a `ValueError`) naming the JSON file and the key.
"""

from __future__ import annotations

import math
import os
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np
import torch
from pydantic import BaseModel, JsonValue, TypeAdapter, ValidationError

from ..geometry.camera import Camera
from ..geometry.carm import CArmPose
from ..grid import VoxelGrid
from ..views import View
from .schemas import (
    _DOCUMENT,
    CameraModel,
    Document,
    FallbackModel,
    GridModel,
    HistoryModel,
    ImageRef,
    LocalizationModel,
    PoseModel,
    ReconstructionModel,
    RectModel,
    SessionModel,
    UncertaintyModel,
    ViewModel,
)

ARCHIVE_SUFFIX = ".npz"
# The archive member that names the JSON file owning the archive: a save refuses to replace an archive
# without it (a user's own file) or with another owner's name.
_OWNER_KEY = "fluorotwin_owner"

T = TypeVar("T")


class DocumentError(ValueError):
    """A fluorotwin JSON document or its image archive that cannot be loaded or saved.

    The message names the JSON file (or ``text`` for a string) and the key (``data.views[1].image``) or
    archive member at fault.
    """


class ArchiveNotFoundError(DocumentError, FileNotFoundError):
    """The image archive a JSON document names is missing (it must stay beside its JSON file)."""


def archive_path(path: str | Path) -> Path:
    """The image archive owned by the JSON file `path`: the same folder, its full name plus ``.npz``."""
    path = Path(path)
    return path.with_name(path.name + ARCHIVE_SUFFIX)


def _cut(text: object, limit: int = 200) -> str:
    text = repr(text)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


# ---------------------------------------------------------------------------------------------- conversion
class _Images:
    """Collects view images while converting, to be written into one ``.npz`` archive."""

    def __init__(self, file: str | None) -> None:
        self.file = file
        self.arrays: dict[str, np.ndarray] = {}

    def add(self, image: torch.Tensor) -> ImageRef:
        key = f"image_{len(self.arrays)}"
        array = image.detach().cpu()
        # numpy has no bfloat16: store it as float32, which holds every bfloat16 value exactly.
        self.arrays[key] = (array.float() if array.dtype == torch.bfloat16 else array).numpy()
        return ImageRef(file=str(self.file), key=key, shape=list(array.shape), dtype=str(array.dtype))


def _non_finite(value: Any, path: str) -> tuple[str, float] | None:
    """(path, value) of the first NaN or infinite float in JSON-like metadata (JSON would write null)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    if isinstance(value, dict):
        items = value.items()
    else:
        items = enumerate(value) if isinstance(value, list | tuple) else ()
    for key, item in items:
        found = _non_finite(item, f"{path}[{key!r}]")
        if found is not None:
            return found
    return None


def _view_model(view: View, images: _Images | None, where: str) -> ViewModel:
    bad = _non_finite(view.metadata, f"{where}.metadata")
    if bad is not None:
        raise ValueError(f"{bad[0]}: expected a finite number (JSON has no NaN or infinity), got {bad[1]!r}")
    try:
        metadata = TypeAdapter(dict[str, JsonValue]).validate_python(view.metadata)
    except ValidationError as error:
        first = error.errors()[0]
        raise ValueError(f"{where}.metadata: expected JSON values (str, number, bool, None, lists and dicts "
                         f"of them), got {first['loc']} = {first['input']!r}") from error
    image = None
    if view.image is not None:
        if images is None:
            raise ValueError(f"{where}: the view carries an image, which JSON text cannot hold; use "
                             "save_json(obj, path), which writes images beside it as .npz, or "
                             "geometry_only=True to leave images out")
        if images.file is not None:
            image = images.add(view.image)
    return ViewModel(camera=CameraModel.from_camera(view.camera), timestamp=view.timestamp,
                     view_id=view.view_id, pose=view.pose, metadata=metadata, image=image)


def _reconstruction_model(reconstruction: Any) -> ReconstructionModel:
    # float32 scores widen to float64 exactly, so the reloaded values are bit-identical.
    return ReconstructionModel(grid=GridModel.from_grid(reconstruction.grid),
                               voxels=reconstruction.voxels.detach().cpu().tolist(),
                               values=reconstruction.values.detach().cpu().to(torch.float64).tolist(),
                               prompt=reconstruction.prompt, view_ids=list(reconstruction.view_ids))


def _to_model(obj: object, images: _Images | None) -> BaseModel:
    if isinstance(obj, Camera):
        return CameraModel.from_camera(obj)
    if isinstance(obj, CArmPose):
        return PoseModel(pose=obj)
    if isinstance(obj, VoxelGrid):
        return GridModel.from_grid(obj)
    if isinstance(obj, View):
        return _view_model(obj, images, "view")
    if isinstance(obj, Sequence) and not isinstance(obj, str) and all(isinstance(v, View) for v in obj):
        return HistoryModel(views=[_view_model(v, images, f"views[{i}]") for i, v in enumerate(obj)])
    # Imported on use, so that reading a camera does not load the twin and its fusion kernels.
    from ..reconstruction import Reconstruction
    from ..twin import DigitalTwin, Localization

    if isinstance(obj, Reconstruction):
        return _reconstruction_model(obj)
    if isinstance(obj, Localization):
        return _localization_model(obj)
    if isinstance(obj, DigitalTwin):
        return _session_model(obj, images)
    raise TypeError("obj: expected a Camera, CArmPose, VoxelGrid, View, sequence of Views, Reconstruction, "
                    f"Localization or DigitalTwin, got {type(obj).__name__}")


def _vector(x: torch.Tensor) -> tuple[float, ...]:
    return tuple(x.detach().cpu().to(torch.float64).reshape(-1).tolist())


def _rect_model(rect: Any) -> RectModel:
    return RectModel(u0=rect.u0, v0=rect.v0, u1=rect.u1, v1=rect.v1)


def _localization_model(loc: Any) -> LocalizationModel:
    import dataclasses

    fallback = None
    if loc.fallback is not None:
        f = loc.fallback
        empty = f.count == 0
        fallback = FallbackModel(rect=_rect_model(f.rect), count=f.count,
                                 centroid_uv=None if empty else _vector(f.centroid_uv),
                                 point=None if empty else _vector(f.point),
                                 camera=CameraModel.from_camera(f.camera), isocenter=_vector(f.isocenter))
    return LocalizationModel(
        prompt=loc.prompt, mode=loc.mode, view_ids=list(loc.views), config=dataclasses.asdict(loc.config),
        reconstruction=_reconstruction_model(loc.reconstruction) if loc.reconstruction is not None else None,
        centroid=_vector(loc.centroid) if loc.centroid is not None else None,
        bbox=(_vector(loc.bbox.lo), _vector(loc.bbox.hi)) if loc.bbox is not None else None,
        rect=_rect_model(loc.rect), fallback=fallback, timings=dict(loc.timings), reason=loc.reason,
        uncertainty=None if loc.uncertainty is None else UncertaintyModel(**loc.uncertainty.to_dict()),
        box_confidence=None if math.isnan(loc.box_confidence) else loc.box_confidence)


def _session_model(twin: Any, images: _Images | None) -> SessionModel:
    import dataclasses

    return SessionModel(
        config=dataclasses.asdict(twin.config), grid=GridModel.from_grid(twin.grid) if twin.grid else None,
        min_separation=twin.min_separation, dedupe=twin.dedupe, max_views=twin.max_views,
        cache_size=twin.cache_size, spacing_mm=twin.spacing_mm, depth_mm=twin.depth_mm, sid=twin.sid,
        history=HistoryModel(views=[_view_model(v, images, f"history[{i}]")
                                    for i, v in enumerate(twin.history)]))


def _tensor(values: Sequence[float] | None, device: torch.device | str | None) -> torch.Tensor | None:
    return None if values is None else torch.tensor(values, dtype=torch.float64, device=device)


def _localization_from_model(m: LocalizationModel, device: torch.device | str | None) -> Any:
    from ..estimators import FusionConfig
    from ..reconstruction import Box3D, Fallback2D, Rect
    from ..twin import Localization
    from ..uncertainty import Uncertainty

    rect = Rect(m.rect.u0, m.rect.v0, m.rect.u1, m.rect.v1)
    fallback = None
    if m.fallback is not None:
        f = m.fallback
        fallback = Fallback2D(Rect(f.rect.u0, f.rect.v0, f.rect.u1, f.rect.v1), f.count,
                              _tensor(f.centroid_uv, device), _tensor(f.point, device),
                              f.camera.to_camera(device), _tensor(f.isocenter, device))
    bbox = None if m.bbox is None else Box3D(_tensor(m.bbox[0], device), _tensor(m.bbox[1], device))
    reconstruction = m.reconstruction and _reconstruction_from_model(m.reconstruction, device)
    uncertainty = None
    if m.uncertainty is not None:
        u = m.uncertainty
        uncertainty = Uncertainty(torch.tensor(u.mean_mm, dtype=torch.float64),
                                  torch.tensor(u.axes, dtype=torch.float64).T,
                                  torch.tensor([math.inf if x is None else x for x in u.sigmas_mm],
                                               dtype=torch.float64))
    return Localization(m.prompt, m.mode, tuple(m.view_ids), FusionConfig(**m.config), reconstruction,
                        _tensor(m.centroid, device), bbox, rect, fallback, dict(m.timings), m.reason,
                        uncertainty, math.nan if m.box_confidence is None else m.box_confidence)


# ---------------------------------------------------------------------------------------------- loading
# What conversion of validated-but-inconsistent data may raise (a Camera refusing a non-rotation, an
# integer too large for int64, a FusionConfig without a field, ...): turned into a DocumentError at the
# key where it happened.
_CONVERSION_ERRORS = (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError,
                      OverflowError, ArithmeticError)
# What reading an archive may raise on a truncated, corrupted or foreign file.
#: The largest image a document may load (bytes): a 2880^2 float64 Loop-X image is 66 MB.
MAX_IMAGE_BYTES = 2**30

_ARCHIVE_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error,
                   NotImplementedError, RuntimeError, OverflowError, MemoryError)


@contextmanager
def _at(where: str, key: str) -> Iterator[None]:
    """Report any conversion failure inside the block as a DocumentError naming `where` and `key`."""
    try:
        yield
    except DocumentError:
        raise
    except _CONVERSION_ERRORS as error:
        raise DocumentError(f"{where}: {key}: {error}") from error


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "directory"), (stat.S_ISFIFO, "named pipe"), (stat.S_ISSOCK, "socket"),
                       (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device")):
        if test(mode):
            return name
    return "special file"


def _open_regular(file: Path, what: str, missing: type[Exception], hint: str = "") -> IO[bytes]:
    """Open `file` for reading only if it is a regular file; a FIFO or device is never opened."""
    try:
        mode = os.stat(file).st_mode
    except FileNotFoundError as error:
        raise missing(f"{what}: no such file {str(file)!r}{hint}") from error
    except OSError as error:
        raise DocumentError(f"{what}: cannot read {str(file)!r} ({error})") from error
    if not stat.S_ISREG(mode):
        raise DocumentError(f"{what}: expected a regular file, got a {_file_kind(mode)} at {str(file)!r}")
    # O_NONBLOCK: should the path be swapped for a FIFO between the stat and the open, the open returns
    # at once instead of waiting for a writer; the fstat below then refuses it.
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(file, flags)
    except OSError as error:
        raise DocumentError(f"{what}: cannot open {str(file)!r} ({error})") from error
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise DocumentError(f"{what}: expected a regular file, got a {_file_kind(mode)} at {str(file)!r}")
    return os.fdopen(fd, "rb")


def _archive_file(ref: ImageRef, base: Path, where: str, key: str) -> Path:
    """The archive `ref.file` names, which must be a bare file name in the JSON file's folder `base`."""
    name = ref.file
    bare = name not in ("", ".", "..") and "/" not in name and "\\" not in name and "\x00" not in name
    if not bare or Path(name).name != name or Path(name).is_absolute():
        raise DocumentError(f"{where}: {key}.file: expected the bare name of an archive in the JSON file's "
                            f"folder, got {_cut(name)}")
    file = base / name
    # A symbolic link may not lead out of the folder either.
    if file.resolve().parent != base.resolve():
        raise DocumentError(f"{where}: {key}.file: {name!r} resolves outside the JSON file's folder "
                            f"({str(file.resolve())!r})")
    return file


def _numpy_dtype(ref: ImageRef, where: str, key: str) -> tuple[torch.dtype, np.dtype]:
    dtype = getattr(torch, ref.dtype.removeprefix("torch."), None)
    # The name comes from the file: only a torch dtype may be looked up, never another torch attribute.
    if not isinstance(dtype, torch.dtype):
        raise DocumentError(f"{where}: {key}.dtype: expected a torch dtype name such as 'torch.float32', "
                            f"got {_cut(ref.dtype)}")
    # numpy has no bfloat16: `save_json` stores it as float32, which holds every bfloat16 value exactly.
    stored = torch.float32 if dtype == torch.bfloat16 else dtype
    try:
        return dtype, torch.empty(0, dtype=stored).numpy().dtype
    except TypeError as error:
        raise DocumentError(f"{where}: {key}.dtype: {ref.dtype!r} has no numpy equivalent") from error


class _Archives:
    """The archives a document names, each opened once, read member by member, closed at the end."""

    def __init__(self, base: Path | None, where: str) -> None:
        self.base, self.where = base, where
        self.open: dict[Path, zipfile.ZipFile] = {}

    def close(self) -> None:
        for archive in self.open.values():
            archive.close()

    def image(self, ref: ImageRef, key: str, image_size: tuple[int, int]) -> torch.Tensor:
        """The image `ref` names, (H, W) or (C, H, W) with (H, W) = `image_size` (its camera's): both the
        document's shape and the archive's are checked before any pixel is decompressed, and an image
        over `MAX_IMAGE_BYTES` is refused (a small hand-edited archive could otherwise expand to
        gigabytes)."""
        where = self.where
        size = tuple(int(n) for n in image_size)
        if len(ref.shape) not in (2, 3) or tuple(ref.shape[-2:]) != size:
            raise DocumentError(f"{where}: {key}.shape: expected (H, W) = {size} (the camera's image_size) "
                                f"or (C, H, W), got {list(ref.shape)}")
        if self.base is None:
            raise DocumentError(f"{where}: {key}: the image is stored in {ref.file!r}; load the document "
                                "with load_json(path) so the archive beside it can be found")
        file = _archive_file(ref, self.base, where, key)
        dtype, expected = _numpy_dtype(ref, where, key)
        member = f"{ref.key}.npy"
        try:
            if file not in self.open:
                handle = _open_regular(file, f"{where}: {key}.file", ArchiveNotFoundError,
                                       "; an image archive must stay beside its JSON file")
                try:
                    self.open[file] = zipfile.ZipFile(handle)
                except BaseException:
                    handle.close()
                    raise
            archive = self.open[file]
            if member not in archive.namelist():
                raise DocumentError(f"{where}: {key}.key: the archive {ref.file!r} has no array {ref.key!r}")
            # The header first: a wrong or huge shape is refused before its data is decompressed.
            with archive.open(member) as stream:
                version = np.lib.format.read_magic(stream)
                if version not in ((1, 0), (2, 0)):
                    raise DocumentError(f"{where}: {key}: array {ref.key!r} of {ref.file!r} has .npy format "
                                        f"version {version}, expected 1.0 or 2.0")
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, stored = read_header(stream)
                if list(shape) != list(ref.shape) or stored != expected:
                    raise DocumentError(f"{where}: {key}: array {ref.key!r} of {ref.file!r} is {stored} "
                                        f"{tuple(shape)}, but the document says {expected} "
                                        f"{tuple(ref.shape)}: the archive belongs to another document or "
                                        "was changed")
                nbytes = math.prod(shape) * stored.itemsize
                if nbytes > MAX_IMAGE_BYTES:
                    raise DocumentError(f"{where}: {key}: array {ref.key!r} of {ref.file!r} would take "
                                        f"{nbytes / 2**30:.3g} GiB, above MAX_IMAGE_BYTES = "
                                        f"{MAX_IMAGE_BYTES / 2**30:.3g} GiB")
            with archive.open(member) as stream:
                array = np.lib.format.read_array(stream, allow_pickle=False)
        except DocumentError:
            raise
        except _ARCHIVE_ERRORS as error:
            raise DocumentError(f"{where}: {key}: cannot read array {ref.key!r} of the archive {ref.file!r} "
                                f"({type(error).__name__}: {error})") from error
        return torch.from_numpy(np.ascontiguousarray(array)).to(dtype)


def _view_from_model(m: ViewModel, archives: _Archives, device: torch.device | str | None, key: str) -> View:
    image = (archives.image(m.image, f"{key}.image", m.camera.image_size).to(device)
             if m.image is not None else None)
    with _at(archives.where, key):
        return View(image, m.camera.to_camera(device), m.timestamp, m.view_id, m.pose, dict(m.metadata))


def _views_from_model(m: HistoryModel, archives: _Archives, device: torch.device | str | None,
                      key: str) -> list[View]:
    return [_view_from_model(v, archives, device, f"{key}.views[{i}]") for i, v in enumerate(m.views)]


def _reconstruction_from_model(m: ReconstructionModel, device: torch.device | str | None) -> Any:
    from ..reconstruction import Reconstruction

    voxels = torch.tensor(m.voxels, dtype=torch.int64).reshape(-1)
    values = torch.tensor(m.values, dtype=torch.float64).reshape(-1).to(torch.float32)
    return Reconstruction(m.grid.to_grid(), voxels.to(device), values.to(device), prompt=m.prompt,
                          view_ids=tuple(m.view_ids))


def _with_archives(base: Path | None, where: str, convert: Callable[[_Archives], T]) -> T:
    archives = _Archives(base, where)
    try:
        return convert(archives)
    finally:
        archives.close()


def _convert(m: BaseModel, archives: _Archives, device: torch.device | str | None) -> object:
    if isinstance(m, ViewModel):
        return _view_from_model(m, archives, device, "data")
    if isinstance(m, HistoryModel):
        return _views_from_model(m, archives, device, "data")
    if isinstance(m, SessionModel):
        return m
    with _at(archives.where, "data"):
        if isinstance(m, CameraModel):
            return m.to_camera(device)
        if isinstance(m, PoseModel):
            return m.pose
        if isinstance(m, GridModel):
            return m.to_grid()
        if isinstance(m, ReconstructionModel):
            return _reconstruction_from_model(m, device)
        if isinstance(m, LocalizationModel):
            return _localization_from_model(m, device)
    raise TypeError(f"data: unsupported kind {type(m).__name__}")


def _parse(text: str | bytes, where: str) -> Document:
    try:
        return _DOCUMENT.validate_json(text)
    except ValidationError as error:
        first = error.errors()[0]
        location = ".".join(str(x) for x in first["loc"])
        raise DocumentError(f"{where}: not a fluorotwin/1 JSON document ({location}: {first['msg']})"
                            ) from error


def _read_document(path: str | Path) -> tuple[Path, Document]:
    path = Path(path)
    with _open_regular(path, "path", FileNotFoundError) as handle:
        try:
            text = handle.read()
        except OSError as error:
            raise DocumentError(f"{path}: cannot read ({error})") from error
    return path, _parse(text, str(path))


# ---------------------------------------------------------------------------------------------- saving
def _owner(file: Path) -> str | None:
    """The JSON file name an existing archive says it belongs to (None: not a fluorotwin archive)."""
    try:
        with _open_regular(file, "archive", FileNotFoundError) as handle, zipfile.ZipFile(handle) as archive:
            if f"{_OWNER_KEY}.npy" not in archive.namelist():
                return None
            with archive.open(f"{_OWNER_KEY}.npy") as stream:
                owner = np.lib.format.read_array(stream, allow_pickle=False)
    except (DocumentError, *_ARCHIVE_ERRORS):
        return None
    return str(owner) if owner.dtype.kind == "U" and owner.ndim == 0 else None


def _check_target(path: Path) -> Path:
    """The archive of `path`, after refusing targets that would overwrite what the save did not write."""
    if path.suffix.lower() == ARCHIVE_SUFFIX:
        raise DocumentError(f"path: expected a JSON file name, got the archive name {str(path)!r} (.npz is "
                            "the suffix of the image archives save_json writes beside the JSON file)")
    for file, what in ((path, "path"), (archive_path(path), "archive")):
        try:
            mode = os.stat(file).st_mode
        except FileNotFoundError:
            continue
        if not stat.S_ISREG(mode):
            raise DocumentError(f"{what}: {str(file)!r} exists and is a {_file_kind(mode)}, not a file "
                                "save_json may replace")
    archive = archive_path(path)
    if archive.exists() and _owner(archive) != path.name:
        raise DocumentError(f"archive: {str(archive)!r} exists and was not written by save_json for "
                            f"{path.name!r}; remove it or choose another path")
    return archive


def _write_atomically(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write through a temporary file in the same folder, then rename: a reader never sees half a file."""
    handle = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False)
    try:
        with handle:
            write(handle)
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------- JSON API
def to_json(obj: object, *, geometry_only: bool = False, indent: int | None = 2) -> str:
    """Serialize a fluorotwin object to JSON text.

    Parameters
    ----------
    obj : Camera | CArmPose | VoxelGrid | View | Sequence[View] | Reconstruction | Localization | DigitalTwin
    geometry_only : bool
        Text cannot hold images: a view that carries one raises `ValueError` (use `save_json`, which
        writes images into the document's archive) unless ``geometry_only=True``, which leaves images out.
    indent : int or None
        JSON indentation (None: one line).

    Returns
    -------
    str, a ``{"format": "fluorotwin/1", "data": {...}}`` document; float64 values round-trip exactly.
    """
    images = _Images(None) if geometry_only else None
    return Document(data=_to_model(obj, images)).model_dump_json(indent=indent)


def from_json(text: str | bytes, *, device: torch.device | str | None = None) -> object:
    """Parse a document written by `to_json` back into the object (cameras and views on `device`).

    Every kind loads as its live object (a `Localization` with its `Reconstruction`, a `Camera`, ...)
    except sessions, which load as their `SessionModel` (`load_session` gives the live `DigitalTwin`);
    views whose images live in an archive need `load_json(path)`.

    Raises
    ------
    DocumentError (a ValueError)
        The text is not a valid document; the message starts with ``text:`` and names the key.
    """
    document = _parse(text, "text")
    return _with_archives(None, "text", lambda archives: _convert(document.data, archives, device))


def save_json(obj: object, path: str | Path, *, geometry_only: bool = False, indent: int | None = 2) -> Path:
    """Write `obj` to a JSON file, and the images of its views into the archive that file owns.

    Parameters
    ----------
    obj : see `to_json`
    path : str or Path
        The JSON file to write (its folder must exist); any name but a ``.npz`` one. An existing file
        there is replaced.
    geometry_only : bool
        Leave view images out (no archive is written).

    Returns
    -------
    Path of the JSON file. When views carry images, the archive ``archive_path(path)`` (the JSON file's
    name plus ``.npz``: ``s.json`` -> ``s.json.npz``) is written too, with a member naming its owner.

    Raises
    ------
    DocumentError (a ValueError)
        `path` ends in ``.npz``; `path` or its archive exists and is not a regular file; or the archive
        exists and was not written by `save_json` for this JSON file name (a user's file, another
        document's archive): nothing is overwritten then, and nothing is written.
    """
    path = Path(path)
    archive = _check_target(path)
    images = _Images(None) if geometry_only else _Images(archive.name)
    text = Document(data=_to_model(obj, images)).model_dump_json(indent=indent)
    if images.arrays:
        arrays = {**images.arrays, _OWNER_KEY: np.array(path.name)}
        _write_atomically(archive, lambda handle: np.savez_compressed(handle, **arrays))
    _write_atomically(path, lambda handle: handle.write(text.encode()))
    return path


def load_json(path: str | Path, *, device: torch.device | str | None = None) -> object:
    """Read a file written by `save_json` (images from the archive it names), on `device`.

    Session documents (`save_session`) load as their `SessionModel`; `load_session(path, segmenter)`
    gives the live `DigitalTwin`.

    Parameters
    ----------
    path : str or Path, a regular file
    device : torch device for cameras and images, optional

    Raises
    ------
    FileNotFoundError
        No file at `path`.
    ArchiveNotFoundError (a DocumentError and a FileNotFoundError)
        The archive the document names is missing.
    DocumentError (a ValueError)
        Anything else: `path` or the archive is not a regular file; the text is not a valid document; an
        image reference leads outside the JSON file's folder; an archive is truncated, corrupted, lacks
        the array or holds one of another shape or dtype; the values do not make the object (a camera
        whose rotation is not one). The message names `path` and the key.
    """
    path, document = _read_document(path)
    return _with_archives(path.parent, str(path), lambda archives: _convert(document.data, archives, device))


def save_session(twin: Any, path: str | Path, *, geometry_only: bool = False) -> Path:
    """Write a `DigitalTwin`'s settings and view history (images into its archive, as `save_json` does).

    The segmenter is code, not data: give it again to `load_session`. Reloaded with the same segmenter,
    the twin localizes to identical results (same views, cameras, fusion config and grid settings).
    """
    from ..twin import DigitalTwin

    if not isinstance(twin, DigitalTwin):
        raise TypeError(f"twin: expected a DigitalTwin, got {type(twin).__name__}")
    return save_json(twin, path, geometry_only=geometry_only)


def load_session(path: str | Path, segmenter: Any, *, device: torch.device | str | None = None) -> Any:
    """A `DigitalTwin` rebuilt from a `save_session` file, with `segmenter` and its views on `device`.

    Raises as `load_json` does; a document of another kind is a `DocumentError` too.
    """
    from ..estimators import FusionConfig
    from ..twin import DigitalTwin

    path, document = _read_document(path)
    data, where = document.data, str(path)
    if not isinstance(data, SessionModel):
        raise DocumentError(f"{where}: data.kind: expected a session document (save_session), got "
                            f"{data.kind!r}")
    with _at(where, "data.config"):
        config = FusionConfig(**data.config)
    with _at(where, "data"):
        twin = DigitalTwin(segmenter, data.grid.to_grid() if data.grid else None, config,
                           min_separation=data.min_separation, dedupe=data.dedupe, max_views=data.max_views,
                           cache_size=data.cache_size, spacing_mm=data.spacing_mm, depth_mm=data.depth_mm,
                           sid=data.sid, device=device)
    views = _with_archives(path.parent, where,
                           lambda archives: _views_from_model(data.history, archives, device, "data.history"))
    for i, view in enumerate(views):
        with _at(where, f"data.history.views[{i}]"):
            twin.add(view)
    return twin


def camera_to_json(camera: Camera, *, indent: int | None = 2) -> str:
    """JSON text of a `Camera` (batched too); `camera_from_json` gives back the same projection matrix."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    return to_json(camera, indent=indent)


def camera_from_json(text: str | bytes, *, device: torch.device | str | None = None) -> Camera:
    """The `Camera` of a document written by `camera_to_json` (or `to_json` of a camera)."""
    obj = from_json(text, device=device)
    if not isinstance(obj, Camera):
        raise DocumentError(f"text: expected a camera document, got {type(obj).__name__}")
    return obj


__all__ = [
    "ARCHIVE_SUFFIX",
    "ArchiveNotFoundError",
    "DocumentError",
    "archive_path",
    "camera_from_json",
    "camera_to_json",
    "from_json",
    "load_json",
    "load_session",
    "save_json",
    "save_session",
    "to_json",
]

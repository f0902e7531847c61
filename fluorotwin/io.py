"""Files: JSON for geometry and sessions; NIfTI, DICOM and meshes behind optional extras.

* **JSON** (pydantic, core): cameras (batched too), C-arm poses, voxel grids, views and view histories,
  reconstructions, localization results and whole twin sessions. `save_json(obj, path)` /
  `load_json(path)` handle every type; `to_json(obj)` / `from_json(text)` work on strings;
  `save_session(twin, path)` / `load_session(path, segmenter)` give back a live `DigitalTwin`.
  Floats are written in their shortest round-trip form, so a float64 camera reloads bit for bit (the
  same projection matrix, not a close one) and a reloaded session localizes to identical results.
  Images are not JSON: `save_json` writes them beside the file as one ``.npz`` archive
  (``session.json`` -> ``session.npz``) that the JSON names, so geometry stays readable and diffable.
* **NIfTI** (`io` extra, nibabel): reconstructions and masks with the grid's affine converted from LPS to
  RAS, so they overlay the CT in 3D Slicer or ITK-SNAP.
* **DICOM** (`io` extra, pydicom): an X-ray image with its standard geometry attributes -> `View`.
* **Meshes** (trimesh; marching cubes from the `mesh` extra, scikit-image): the reconstruction surface and
  its bounding box in world millimetres, exported to PLY, STL, OBJ or GLB.

Format: every JSON document is ``{"format": "fluorotwin/1", "data": {"kind": ..., ...}}``; matrices are
nested lists in row-major order (``intrinsic[i][j]`` = K[i, j]), batched cameras store a flat list of
matrices and their ``batch_shape``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, JsonValue, TypeAdapter, ValidationError

from .geometry.camera import Camera
from .geometry.carm import CArmPose
from .grid import VoxelGrid
from .views import View

if TYPE_CHECKING:
    import trimesh

FORMAT = "fluorotwin/1"

Row3 = tuple[float, float, float]
Row4 = tuple[float, float, float, float]
Matrix3 = tuple[Row3, Row3, Row3]
Matrix4 = tuple[Row4, Row4, Row4, Row4]
PositiveInt = Annotated[int, Field(gt=0)]
FloatName = Literal["float64", "float32", "float16", "bfloat16"]

_DTYPES: dict[str, torch.dtype] = {
    "float64": torch.float64,
    "float32": torch.float32,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
}


def _dtype_name(dtype: torch.dtype) -> str:
    for name, value in _DTYPES.items():
        if value == dtype:
            return name
    raise TypeError(f"dtype: expected a floating dtype in {sorted(_DTYPES)}, got {dtype}")


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


# ---------------------------------------------------------------------------------------------- models
class CameraModel(_Model):
    """JSON form of a `Camera`: K and camera_from_world per camera, the batch shape and the dtype."""

    kind: Literal["camera"] = "camera"
    image_size: tuple[PositiveInt, PositiveInt]
    batch_shape: list[Annotated[int, Field(ge=0)]] = []
    dtype: FloatName = "float64"
    intrinsic: list[Matrix3]
    camera_from_world: list[Matrix4]

    @classmethod
    def from_camera(cls, camera: Camera) -> CameraModel:
        batch = list(camera.batch_shape)
        # float64 holds every value of the narrower dtypes exactly, so widening loses nothing.
        k = camera.intrinsic.detach().to("cpu", torch.float64).reshape(-1, 3, 3)
        e = camera.camera_from_world.detach().to("cpu", torch.float64).reshape(-1, 4, 4)
        return cls(image_size=camera.image_size, batch_shape=batch, dtype=_dtype_name(camera.dtype),
                   intrinsic=k.tolist(), camera_from_world=e.tolist())

    def to_camera(self, device: torch.device | str | None = None) -> Camera:
        n = math.prod(self.batch_shape)
        if len(self.intrinsic) != n or len(self.camera_from_world) != n:
            raise ValueError(f"camera: batch_shape {self.batch_shape} needs {n} matrices, got "
                             f"{len(self.intrinsic)} intrinsic and {len(self.camera_from_world)} "
                             "camera_from_world")
        dtype = _DTYPES[self.dtype]
        k = torch.tensor(self.intrinsic, dtype=torch.float64).reshape(*self.batch_shape, 3, 3)
        e = torch.tensor(self.camera_from_world, dtype=torch.float64).reshape(*self.batch_shape, 4, 4)
        return Camera(k.to(device=device, dtype=dtype), e.to(device=device, dtype=dtype), self.image_size)


class PoseModel(_Model):
    """JSON form of a `CArmPose` (itself a pydantic model)."""

    kind: Literal["carm_pose"] = "carm_pose"
    pose: CArmPose


class GridModel(_Model):
    """JSON form of a `VoxelGrid`."""

    kind: Literal["voxel_grid"] = "voxel_grid"
    shape: tuple[PositiveInt, PositiveInt, PositiveInt]
    world_from_index: Matrix4

    @classmethod
    def from_grid(cls, grid: VoxelGrid) -> GridModel:
        return cls(shape=grid.shape, world_from_index=grid.world_from_index.tolist())

    def to_grid(self) -> VoxelGrid:
        return VoxelGrid(self.shape, torch.tensor(self.world_from_index, dtype=torch.float64))


class ImageRef(_Model):
    """Where a view's image is stored: an array `key` of the ``.npz`` archive `file` (relative path)."""

    file: str
    key: str
    shape: list[PositiveInt]
    dtype: str


class ViewModel(_Model):
    """JSON form of a `View`: geometry, time, id, pose, metadata and a reference to its image."""

    kind: Literal["view"] = "view"
    camera: CameraModel
    timestamp: float | None = None
    view_id: str | int | None = None
    pose: CArmPose | None = None
    metadata: dict[str, JsonValue] = {}
    image: ImageRef | None = None


class HistoryModel(_Model):
    """JSON form of a sequence of views (a twin's image history), oldest first."""

    kind: Literal["views"] = "views"
    views: list[ViewModel]


class ReconstructionModel(_Model):
    """JSON form of a `Reconstruction`: its grid, the kept voxels' flat C-order indices and their scores."""

    kind: Literal["reconstruction"] = "reconstruction"
    grid: GridModel
    voxels: list[Annotated[int, Field(ge=0)]]
    values: list[float]
    prompt: str | None = None
    view_ids: list[str | int | None] = []


class RectModel(_Model):
    """JSON form of a `Rect`: [u0, u1) x [v0, v1), pixels."""

    u0: float
    v0: float
    u1: float
    v1: float


class FallbackModel(_Model):
    """JSON form of a twin's 2D fallback (`Fallback2D`)."""

    rect: RectModel
    count: Annotated[int, Field(ge=0)]
    centroid_uv: tuple[float, float] | None
    point: Row3 | None
    camera: CameraModel
    isocenter: Row3


class LocalizationModel(_Model):
    """JSON form of a twin `Localization`: mode, views used, fusion config, reconstruction and summaries."""

    kind: Literal["localization"] = "localization"
    prompt: str
    mode: Literal["3d", "2d"]
    view_ids: list[str | int | None]
    config: dict[str, JsonValue]
    reconstruction: ReconstructionModel | None = None
    centroid: Row3 | None = None
    bbox: tuple[Row3, Row3] | None = None
    rect: RectModel
    fallback: FallbackModel | None = None
    timings: dict[str, float] = {}
    reason: str = ""


class SessionModel(_Model):
    """JSON form of a `DigitalTwin` session: its settings and its view history (the segmenter is code)."""

    kind: Literal["session"] = "session"
    config: dict[str, JsonValue]
    grid: GridModel | None = None
    min_separation: float
    dedupe: float
    max_views: int
    cache_size: int
    spacing_mm: float
    depth_mm: float
    sid: float
    history: HistoryModel


Content = Annotated[
    CameraModel | PoseModel | GridModel | ViewModel | HistoryModel | ReconstructionModel | LocalizationModel
    | SessionModel,
    Field(discriminator="kind"),
]


class Document(_Model):
    """A fluorotwin JSON file: a format tag and one object."""

    format: Literal["fluorotwin/1"] = FORMAT
    data: Content


_DOCUMENT = TypeAdapter(Document)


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


def _view_model(view: View, images: _Images | None, where: str) -> ViewModel:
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
    # Imported here: reconstruction and twin sit above io in the dependency order.
    from .reconstruction import Reconstruction
    from .twin import DigitalTwin, Localization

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
        rect=_rect_model(loc.rect), fallback=fallback, timings=dict(loc.timings), reason=loc.reason)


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
    from .reconstruction import Box3D, Fallback2D, Rect
    from .twin import FusionConfig, Localization

    rect = Rect(m.rect.u0, m.rect.v0, m.rect.u1, m.rect.v1)
    fallback = None
    if m.fallback is not None:
        f = m.fallback
        fallback = Fallback2D(Rect(f.rect.u0, f.rect.v0, f.rect.u1, f.rect.v1), f.count,
                              _tensor(f.centroid_uv, device), _tensor(f.point, device),
                              f.camera.to_camera(device), _tensor(f.isocenter, device))
    bbox = None if m.bbox is None else Box3D(_tensor(m.bbox[0], device), _tensor(m.bbox[1], device))
    reconstruction = m.reconstruction and _reconstruction_from_model(m.reconstruction, device)
    return Localization(m.prompt, m.mode, tuple(m.view_ids), FusionConfig(**m.config), reconstruction,
                        _tensor(m.centroid, device), bbox, rect, fallback, dict(m.timings), m.reason)


def _load_image(ref: ImageRef, base: Path | None, cache: dict[Path, Any]) -> torch.Tensor:
    if base is None:
        raise ValueError(f"image {ref.key}: stored in {ref.file!r}; load the document with load_json(path) "
                         "so the archive beside it can be found")
    file = base / ref.file
    if file not in cache:
        if not file.exists():
            raise FileNotFoundError(f"{file}: the image archive named by the JSON file is missing; keep the "
                                    ".npz beside its .json")
        cache[file] = np.load(file)
    dtype = getattr(torch, ref.dtype.removeprefix("torch."), None)
    # The name comes from the file: only a torch dtype may be looked up, never another torch attribute.
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"image {ref.key}: expected a torch dtype name such as 'torch.float32', got "
                         f"{ref.dtype!r}")
    return torch.from_numpy(np.array(cache[file][ref.key])).to(dtype)


def _view_from_model(m: ViewModel, base: Path | None, cache: dict, device: torch.device | str | None) -> View:
    image = _load_image(m.image, base, cache).to(device) if m.image is not None else None
    return View(image, m.camera.to_camera(device), m.timestamp, m.view_id, m.pose, dict(m.metadata))


def _reconstruction_from_model(m: ReconstructionModel, device: torch.device | str | None) -> Any:
    from .reconstruction import Reconstruction

    voxels = torch.tensor(m.voxels, dtype=torch.int64).reshape(-1)
    values = torch.tensor(m.values, dtype=torch.float64).reshape(-1).to(torch.float32)
    return Reconstruction(m.grid.to_grid(), voxels.to(device), values.to(device), prompt=m.prompt,
                          view_ids=tuple(m.view_ids))


def _from_model(m: BaseModel, base: Path | None, device: torch.device | str | None) -> object:
    cache: dict[Path, Any] = {}
    try:
        return _convert(m, base, cache, device)
    finally:
        for archive in cache.values():
            archive.close()


def _convert(m: BaseModel, base: Path | None, cache: dict, device: torch.device | str | None) -> object:
    if isinstance(m, CameraModel):
        return m.to_camera(device)
    if isinstance(m, PoseModel):
        return m.pose
    if isinstance(m, GridModel):
        return m.to_grid()
    if isinstance(m, ViewModel):
        return _view_from_model(m, base, cache, device)
    if isinstance(m, HistoryModel):
        return [_view_from_model(v, base, cache, device) for v in m.views]
    if isinstance(m, ReconstructionModel):
        return _reconstruction_from_model(m, device)
    if isinstance(m, LocalizationModel):
        return _localization_from_model(m, device)
    if isinstance(m, SessionModel):
        return m
    raise TypeError(f"data: unsupported kind {type(m).__name__}")


# ---------------------------------------------------------------------------------------------- JSON API
def to_json(obj: object, *, geometry_only: bool = False, indent: int | None = 2) -> str:
    """Serialize a fluorotwin object to JSON text.

    Parameters
    ----------
    obj : Camera | CArmPose | VoxelGrid | View | Sequence[View] | Reconstruction | Localization
    geometry_only : bool
        Text cannot hold images: a view that carries one raises `ValueError` (use `save_json`, which
        writes images beside the file) unless ``geometry_only=True``, which leaves images out.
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
    """
    return _from_model(_parse(text, "text").data, None, device)


def save_json(obj: object, path: str | Path, *, geometry_only: bool = False, indent: int | None = 2) -> Path:
    """Write `obj` to a JSON file; images of views go beside it into ``<stem>.npz``.

    Parameters
    ----------
    obj : see `to_json`
    path : str or Path, the ``.json`` file to write (its folder must exist).
    geometry_only : bool
        Leave view images out (no archive is written).

    Returns
    -------
    Path of the JSON file. A view history with images writes ``path.with_suffix(".npz")`` too.
    """
    path = Path(path)
    archive = path.with_suffix(".npz")
    images = _Images(None) if geometry_only else _Images(archive.name)
    text = Document(data=_to_model(obj, images)).model_dump_json(indent=indent)
    if images.arrays:
        np.savez_compressed(archive, **images.arrays)
    path.write_text(text)
    return path


def load_json(path: str | Path, *, device: torch.device | str | None = None) -> object:
    """Read a file written by `save_json` (images from the archive beside it), on `device`.

    Session documents (`save_session`) load as their `SessionModel`; `load_session(path, segmenter)`
    gives the live `DigitalTwin`.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"path: no such file {str(path)!r}")
    return _from_model(_parse(path.read_bytes(), str(path)).data, path.parent, device)


def _parse(text: str | bytes, where: str) -> Document:
    try:
        return _DOCUMENT.validate_json(text)
    except ValidationError as error:
        first = error.errors()[0]
        location = ".".join(str(x) for x in first["loc"])
        raise ValueError(f"{where}: not a fluorotwin/1 JSON document ({location}: {first['msg']})") from error


def save_session(twin: Any, path: str | Path, *, geometry_only: bool = False) -> Path:
    """Write a `DigitalTwin`'s settings and view history (images beside, as `save_json` does).

    The segmenter is code, not data: give it again to `load_session`. Reloaded with the same segmenter,
    the twin localizes to identical results (same views, cameras, fusion config and grid settings).
    """
    from .twin import DigitalTwin

    if not isinstance(twin, DigitalTwin):
        raise TypeError(f"twin: expected a DigitalTwin, got {type(twin).__name__}")
    return save_json(twin, path, geometry_only=geometry_only)


def load_session(path: str | Path, segmenter: Any, *, device: torch.device | str | None = None) -> Any:
    """A `DigitalTwin` rebuilt from a `save_session` file, with `segmenter` and its views on `device`."""
    from .twin import DigitalTwin, FusionConfig

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"path: no such file {str(path)!r}")
    data = _parse(path.read_bytes(), str(path)).data
    if not isinstance(data, SessionModel):
        raise ValueError(f"{path}: expected a session document (save_session), got kind {data.kind!r}")
    twin = DigitalTwin(segmenter, data.grid.to_grid() if data.grid else None, FusionConfig(**data.config),
                       min_separation=data.min_separation, dedupe=data.dedupe, max_views=data.max_views,
                       cache_size=data.cache_size, spacing_mm=data.spacing_mm, depth_mm=data.depth_mm,
                       sid=data.sid, device=device)
    for view in _from_model(data.history, path.parent, device):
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
        raise ValueError(f"text: expected a camera document, got {type(obj).__name__}")
    return obj


# ---------------------------------------------------------------------------------------------- NIfTI
def save_nifti(source: Any, path: str | Path, grid: VoxelGrid | None = None, *, score: bool = False) -> Path:
    """Write a reconstruction or a volume as NIfTI with a RAS affine, to overlay the CT in 3D viewers.

    Parameters
    ----------
    source : Reconstruction, or (I, J, K) bool/int/float volume with `grid`
        A reconstruction writes its mask (uint8 0/1), or with ``score=True`` its scores (float32 in
        [0, 1], 0 outside the kept voxels).
    path : str or Path, ``.nii`` or ``.nii.gz``
    grid : VoxelGrid
        The volume's grid (taken from the reconstruction when `source` is one).

    Returns
    -------
    Path written. The affine is diag(-1, -1, 1, 1) @ world_from_index (LPS -> RAS), sform and qform
    (`fluorotwin.phantom.nifti.save_nifti`), so a mask on the CT's grid overlays the CT voxel for voxel
    and any other grid lands at the right place in millimetres.
    """
    from .phantom.nifti import save_nifti as write

    if hasattr(source, "mask") and hasattr(source, "grid"):
        volume = source.score if score else source.mask
        return write(volume, source.grid.world_from_index, path)
    if score:
        raise ValueError("score: only a Reconstruction has scores; pass the volume itself")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected the VoxelGrid of the volume, got {type(grid).__name__}")
    shape = tuple(source.shape) if hasattr(source, "shape") else np.shape(source)
    if shape != grid.shape:
        raise ValueError(f"source: expected a volume of shape {grid.shape} (grid.shape), got {shape}")
    return write(source, grid.world_from_index, path)


# ---------------------------------------------------------------------------------------------- DICOM
_REQUIRED_DICOM = {
    "Rows": "(0028,0010)",
    "Columns": "(0028,0011)",
    "PositionerPrimaryAngle": "(0018,1510)",
    "PositionerSecondaryAngle": "(0018,1511)",
    "DistanceSourceToDetector": "(0018,1110)",
    "ImagerPixelSpacing": "(0018,1164)",
}


def _find_attribute(dataset: Any, keyword: str, frame: int = 0) -> Any:
    """The value of `keyword` for `frame`: top level, else the frame's own item of the Per-frame
    Functional Groups (Enhanced XA, where each frame has its own angles), else the Shared Functional
    Groups or any other sequence; never another frame's item."""
    if keyword in dataset:
        return dataset.data_element(keyword).value
    per_frame = dataset.get("PerFrameFunctionalGroupsSequence") or []
    scopes = [per_frame[frame]] if frame < len(per_frame) else []
    scopes += [element for element in dataset if element.keyword != "PerFrameFunctionalGroupsSequence"
               and element.VR == "SQ"]
    for scope in scopes:
        items = scope.value if hasattr(scope, "VR") else [scope]
        for item in items:
            for element in item.iterall():
                if element.keyword == keyword:
                    return element.value
    return None


def _seconds_of_day(value: Any) -> float | None:
    """DICOM TM 'HHMMSS.ffffff' -> seconds since midnight (None when absent or malformed)."""
    text = str(value or "").strip()
    if len(text) < 6 or not text[:6].isdigit():
        return None
    hours, minutes, seconds = int(text[:2]), int(text[2:4]), float(text[4:] or 0)
    return 3600.0 * hours + 60.0 * minutes + seconds


def _increment(dataset: Any, keyword: str, frame: int) -> float:
    """The per-frame angle increment of a cine file (0 when the attribute is absent)."""
    increments = _find_attribute(dataset, keyword)
    if increments in (None, ""):
        return 0.0
    steps = [float(x) for x in (increments if isinstance(increments, Sequence) else [increments])]
    return steps[frame] if frame < len(steps) else 0.0


def view_from_dicom(
    source: str | Path | Any,
    *,
    sid: float | None = None,
    isocenter: Sequence[float] = (0.0, 0.0, 0.0),
    frame: int = 0,
    view_id: str | int | None = None,
    dtype: torch.dtype = torch.float32,
) -> View:
    """A `View` from a DICOM X-ray (XA, XRF, Enhanced XA, DX) image with its geometry attributes.

    Geometry read (DICOM PS3.3 C.8.7.5): Positioner Primary Angle (0018,1510, LAO +) and Secondary Angle
    (0018,1511, cranial +), Distance Source to Detector (0018,1110), Imager Pixel Spacing (0018,1164,
    row then column spacing at the detector), Rows and Columns, and the display's Field of View Rotation
    (0018,7032) and Horizontal Flip (0018,7034), which become camera rotations/mirrors (never silent
    image edits). The source-to-isocentre distance comes from Distance Source to Isocenter (0018,9402,
    Enhanced XA) or from `sid`: Distance Source to Patient (0018,1111) is measured to the table, not the
    isocentre, and is never used for it. Files that lack any of these are refused with a `ValueError`
    naming the missing attributes.

    Parameters
    ----------
    source : path or pydicom.Dataset
    sid : float, mm, optional
        Source-to-isocentre distance, required when the file has no (0018,9402); a value in the file wins
        only when `sid` is None.
    isocenter : (3,) float, mm, world (LPS)
        Where the isocentre sits in the world frame (DICOM XA images carry no patient coordinates;
        angles are relative to a supine, head-first patient).
    frame : int
        Frame of a multi-frame (cine) file; Positioner Primary/Secondary Angle Increments (0018,1520/1521)
        are added when present, and an Enhanced XA file's Per-frame Functional Groups give each frame
        its own attributes.
    view_id : str or int, optional
        Default: the SOP Instance UID (with ``#frame`` for multi-frame files).
    dtype : torch.dtype
        Image dtype (pixel values are kept as stored: no windowing or inversion).

    Returns
    -------
    View with image (H, W) as stored (assumed as seen from the source), its camera, a `CArmPose`,
    timestamp = Acquisition Time in seconds of the day when present, and the DICOM attributes used in
    ``metadata``.
    """
    try:
        import pydicom
    except ImportError as error:
        raise ImportError("view_from_dicom needs pydicom: pip install fluorotwin[io]") from error
    if isinstance(source, str | Path):
        dataset = pydicom.dcmread(str(source))
        where = str(source)
    elif isinstance(source, pydicom.Dataset):
        dataset, where = source, "dataset"
    else:
        raise TypeError(f"source: expected a path or a pydicom Dataset, got {type(source).__name__}")
    frames = int(getattr(dataset, "NumberOfFrames", 1) or 1)
    if not (isinstance(frame, int) and 0 <= frame < frames):
        raise ValueError(f"frame: expected an index in [0, {frames}), got {frame!r}")
    values = {keyword: _find_attribute(dataset, keyword, frame) for keyword in _REQUIRED_DICOM}
    missing = [f"{key} {tag}" for key, tag in _REQUIRED_DICOM.items() if values[key] in (None, "")]
    file_sid = _find_attribute(dataset, "DistanceSourceToIsocenter", frame)
    if sid is None and file_sid in (None, ""):
        missing.append("DistanceSourceToIsocenter (0018,9402) or the sid= argument (Distance Source to "
                       "Patient (0018,1111) is to the table, not the isocentre)")
    if missing:
        hint = ""
        if any(int(element.tag.group) == 0x30BB for element in dataset):
            hint = ("; this looks like a Brainlab Loop-X file, whose geometry is a private 4x4 projection "
                    "matrix (30BB,2073) in detector mm: build the Camera with fluorotwin.geometry.interop."
                    "from_projection(P, image_size, units=\"mm\", pixel_spacing=(dv, du)) and the View "
                    "from it")
        raise ValueError(f"{where}: cannot build the X-ray geometry, missing {', '.join(missing)}{hint}")
    alpha = float(values["PositionerPrimaryAngle"]) + _increment(
        dataset, "PositionerPrimaryAngleIncrement", frame)
    beta = float(values["PositionerSecondaryAngle"]) + _increment(
        dataset, "PositionerSecondaryAngleIncrement", frame)
    rows, columns = int(values["Rows"]), int(values["Columns"])
    dv, du = (float(x) for x in values["ImagerPixelSpacing"])
    # Field of View Rotation is clockwise, and the flip applies after it (PS3.3 C.8.7.5.1.1): the
    # detector's own rows and columns are the stored ones turned back.
    rotation = round(float(getattr(dataset, "FieldOfViewRotation", 0) or 0))
    if rotation % 90:
        raise ValueError(f"{where}: FieldOfViewRotation (0018,7032): expected a multiple of 90, got "
                         f"{rotation}")
    if rotation % 180:
        rows, columns, dv, du = columns, rows, du, dv
    pose = CArmPose(alpha=alpha, beta=beta, isocenter=tuple(float(x) for x in isocenter),
                    sid=float(sid if sid is not None else file_sid),
                    sdd=float(values["DistanceSourceToDetector"]),
                    detector_size=(rows * dv, columns * du), pixels=(rows, columns))
    camera = pose.camera().rot90(-(rotation // 90))
    flipped = str(getattr(dataset, "FieldOfViewHorizontalFlip", "NO")).upper() == "YES"
    if flipped:
        camera = camera.flip_u()
    pixels = np.asarray(dataset.pixel_array)
    image = torch.from_numpy(np.array(pixels[frame] if frames > 1 else pixels, dtype=np.float64)).to(dtype)
    if tuple(image.shape) != camera.image_size:
        raise ValueError(f"{where}: pixel data of shape {tuple(image.shape)} does not match Rows x Columns "
                         f"{camera.image_size}")
    uid = str(getattr(dataset, "SOPInstanceUID", "")) or None
    if view_id is None and uid is not None:
        view_id = uid if frames == 1 else f"{uid}#{frame}"
    metadata: dict[str, JsonValue] = {
        "source": "dicom",
        "sop_instance_uid": uid,
        "modality": str(getattr(dataset, "Modality", "")),
        "photometric_interpretation": str(getattr(dataset, "PhotometricInterpretation", "")),
        "positioner_primary_angle": alpha,
        "positioner_secondary_angle": beta,
        "distance_source_to_detector": pose.sdd,
        "distance_source_to_isocenter": pose.sid,
        "imager_pixel_spacing": [dv, du],
        "field_of_view_rotation": rotation,
        "field_of_view_horizontal_flip": flipped,
        "frame": frame,
    }
    return View(image, camera, _seconds_of_day(getattr(dataset, "AcquisitionTime", None)), view_id,
                pose if rotation % 360 == 0 and not flipped else None, metadata)


# ---------------------------------------------------------------------------------------------- meshes
def _import_trimesh() -> Any:
    import trimesh

    return trimesh


def reconstruction_mesh(source: Any, grid: VoxelGrid | None = None, *, level: float = 0.5) -> trimesh.Trimesh:
    """The surface of a reconstruction (or of a mask) by marching cubes, in world millimetres.

    Parameters
    ----------
    source : Reconstruction, or (I, J, K) bool/float volume with `grid`
        A reconstruction's `.mask`, or a volume whose `level` iso-surface is wanted.
    grid : VoxelGrid
        The volume's grid (taken from the reconstruction when `source` is one).
    level : float
        Iso-value; 0.5 puts the surface of a binary mask halfway between inside and outside voxel centres.

    Returns
    -------
    trimesh.Trimesh, vertices (V, 3) in world LPS mm, faces wound outward (positive volume); the volume
    is padded so the surface closes at the grid's edge.
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as error:
        raise ImportError("reconstruction_mesh needs scikit-image: pip install fluorotwin[mesh]") from error
    trimesh = _import_trimesh()
    volume, grid = _volume_and_grid(source, grid)
    if not bool((volume > level).any()):
        raise ValueError(f"source: empty at level {level} (no voxel above it): there is no surface to mesh")
    padded = np.pad(volume.astype(np.float32), 1, constant_values=min(0.0, float(level) - 1.0))
    vertices, faces, _, _ = marching_cubes(padded, level=float(level))
    index = vertices.astype(np.float64) - 1.0
    affine = grid.world_from_index.numpy()
    world = index @ affine[:3, :3].T + affine[:3, 3]
    mesh = trimesh.Trimesh(world, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _volume_and_grid(source: Any, grid: VoxelGrid | None) -> tuple[np.ndarray, VoxelGrid]:
    if hasattr(source, "mask") and hasattr(source, "grid"):
        return source.mask.detach().cpu().numpy().astype(np.float32), source.grid
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected the VoxelGrid of the volume, got {type(grid).__name__}")
    volume = source.detach().cpu().numpy() if isinstance(source, torch.Tensor) else np.asarray(source)
    if volume.shape != grid.shape:
        raise ValueError(f"source: expected a volume of shape {grid.shape} (grid.shape), got {volume.shape}")
    return volume.astype(np.float32), grid


def box_mesh(box: Any) -> trimesh.Trimesh:
    """A closed box mesh of an axis-aligned `Box3D` (anything with `.lo`, `.hi` (3,) in world mm)."""
    trimesh = _import_trimesh()
    lo = torch.as_tensor(box.lo, dtype=torch.float64).cpu().numpy()
    hi = torch.as_tensor(box.hi, dtype=torch.float64).cpu().numpy()
    if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
        raise ValueError(f"box: expected lo < hi, both (3,) mm, got lo={lo.tolist()} hi={hi.tolist()}")
    transform = np.eye(4)
    transform[:3, 3] = (lo + hi) / 2
    return trimesh.creation.box(extents=hi - lo, transform=transform)


def export_mesh(meshes: trimesh.Trimesh | Sequence[trimesh.Trimesh], path: str | Path) -> Path:
    """Write one or several meshes (world mm) to PLY, STL, OBJ or GLB (chosen by the suffix).

    GLB keeps the meshes as separate nodes of one scene; the other formats hold one mesh, so several are
    concatenated. Coordinates are LPS millimetres as given (3D Slicer reads PLY/STL as LPS when told so;
    its default for models is LPS since version 4.11).
    """
    trimesh = _import_trimesh()
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in ("ply", "stl", "obj", "glb"):
        raise ValueError(f"path: expected a .ply, .stl, .obj or .glb file, got {path.name!r}")
    items = [meshes] if isinstance(meshes, trimesh.Trimesh) else list(meshes)
    if not items or not all(isinstance(m, trimesh.Trimesh) for m in items):
        raise TypeError("meshes: expected a trimesh.Trimesh or a non-empty sequence of them")
    if suffix == "glb":
        scene = trimesh.Scene()
        for i, mesh in enumerate(items):
            scene.add_geometry(mesh, node_name=f"mesh_{i}", geom_name=f"mesh_{i}")
        scene.export(str(path))
    else:
        (items[0] if len(items) == 1 else trimesh.util.concatenate(items)).export(str(path))
    return path


__all__ = [
    "FORMAT",
    "CameraModel",
    "Document",
    "FallbackModel",
    "GridModel",
    "HistoryModel",
    "ImageRef",
    "LocalizationModel",
    "PoseModel",
    "ReconstructionModel",
    "RectModel",
    "SessionModel",
    "ViewModel",
    "box_mesh",
    "camera_from_json",
    "camera_to_json",
    "export_mesh",
    "from_json",
    "load_json",
    "load_session",
    "reconstruction_mesh",
    "save_json",
    "save_nifti",
    "save_session",
    "to_json",
    "view_from_dicom",
]

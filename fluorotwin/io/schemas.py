"""The pydantic schemas of fluorotwin's JSON documents (``{"format": "fluorotwin/1", "data": {...}}``).

One model per kind of object; `Document` wraps one of them under a format tag, discriminated on
``data.kind``. Matrices are nested lists in row-major order (``intrinsic[i][j]`` = K[i, j]); batched cameras
store a flat list of matrices and their ``batch_shape``. Images never sit in the JSON: `ImageRef` names an
array of the ``.npz`` archive that the document owns (`fluorotwin.io.documents`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, JsonValue, TypeAdapter

from ..geometry.camera import Camera
from ..geometry.carm import CArmPose
from ..grid import VoxelGrid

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
    """Where a view's image is stored: the array `key` of the ``.npz`` archive `file`.

    `file` is a bare file name in the JSON file's own folder (loaders refuse anything else); `shape` and
    `dtype` (a torch dtype name, e.g. ``"torch.float32"``) must match the stored array.
    """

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


class UncertaintyModel(_Model):
    """JSON form of a centroid's `Uncertainty`: mean (mm), principal axes (rows), sigmas (mm, null =
    unknown: the 2D fallback's depth)."""

    mean_mm: Row3
    axes: tuple[Row3, Row3, Row3]
    sigmas_mm: tuple[float | None, float | None, float | None]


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
    uncertainty: UncertaintyModel | None = None
    box_confidence: float | None = None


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
    sid: float | None = None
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
    "UncertaintyModel",
    "ViewModel",
]

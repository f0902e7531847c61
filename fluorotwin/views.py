"""Views (an image with its camera and acquisition time) and the selection of views for fusion."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from .geometry.camera import Camera
from .geometry.carm import CArmPose


@dataclass(frozen=True, eq=False)
class View:
    """One acquired X-ray image and its geometry.

    Parameters
    ----------
    image : (H, W) or (C, H, W) float tensor, or None
        The image as seen from the source (row-major, `image[..., r, c]`); None when only the geometry
        is known (the phantom oracle segments from the camera alone).
    camera : Camera, unbatched
        Its camera; `image_size` must equal the image's (H, W).
    timestamp : float, seconds, optional
        Acquisition time; None means "order of arrival" (see `select_views`).
    view_id : str or int, optional
        A stable identifier (segmentation caches key on it).
    pose : CArmPose, optional
        The C-arm pose that produced the image, when known.
    metadata : dict
        Anything else (DICOM attributes, dose, ...).
    """

    image: torch.Tensor | None
    camera: Camera
    timestamp: float | None = None
    view_id: str | int | None = None
    pose: CArmPose | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.camera, Camera):
            raise TypeError(f"camera: expected a Camera, got {type(self.camera).__name__}")
        if self.camera.batch_shape:
            raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(self.camera.batch_shape)}")
        if self.image is not None:
            if not isinstance(self.image, torch.Tensor):
                raise TypeError(f"image: expected a torch.Tensor (H, W) or (C, H, W), got {type(self.image).__name__}")
            if self.image.ndim not in (2, 3):
                raise ValueError(f"image: expected shape (H, W) or (C, H, W), got {tuple(self.image.shape)}")
            if tuple(self.image.shape[-2:]) != self.camera.image_size:
                raise ValueError(f"image: expected (H, W) = {self.camera.image_size} to match camera.image_size, "
                                 f"got {tuple(self.image.shape[-2:])}")
        if self.timestamp is not None and not (
            isinstance(self.timestamp, int | float) and math.isfinite(self.timestamp)
        ):
            raise ValueError(f"timestamp: expected a finite number of seconds or None, got {self.timestamp!r}")
        if self.pose is not None and not isinstance(self.pose, CArmPose):
            raise TypeError(f"pose: expected a CArmPose or None, got {type(self.pose).__name__}")

    @property
    def image_size(self) -> tuple[int, int]:
        return self.camera.image_size

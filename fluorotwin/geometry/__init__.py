"""Pure camera geometry on torch tensors: pinhole cameras, C-arm poses, peer-library conversions."""

from . import interop
from .camera import Camera, angle_between, intrinsic_matrix, rq
from .carm import LOOP_X, MOBILE_CARM, CArmPose, angles_from_direction, detector_direction

__all__ = [
    "LOOP_X",
    "MOBILE_CARM",
    "CArmPose",
    "Camera",
    "angle_between",
    "angles_from_direction",
    "detector_direction",
    "interop",
    "intrinsic_matrix",
    "rq",
]

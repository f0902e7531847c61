"""fluorotwin: 3D knowledge of named anatomy from a few C-arm X-ray images.

Import as ``import fluorotwin as ft``. The public names below are the library's contract
(docs/index.md); conventions are in docs/conventions.md.
"""

from .geometry import carm
from .geometry.camera import Camera, angle_between
from .geometry.carm import CArmPose
from .grid import VoxelGrid

__version__ = "0.1.0"

__all__ = [
    "CArmPose",
    "Camera",
    "VoxelGrid",
    "__version__",
    "angle_between",
    "carm",
]

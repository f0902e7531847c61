"""fluorotwin: 3D knowledge of named anatomy from a few C-arm X-ray images.

Import as ``import fluorotwin as ft``. The names in ``__all__`` are the library's public contract;
frames, units and pixel conventions are written once in docs/conventions.md.

Submodules: ``ft.carm`` (C-arm poses, presets), ``ft.interop`` (OpenCV, projection matrices,
killeengeo/DeepDRR, DiffDRR, ASTRA, TIGRE), ``ft.anatomy`` (prompt vocabulary), ``ft.phantom``
(parametric torso, CT import, DRRs), ``ft.segment`` (segmenter plug-ins), ``ft.metrics``,
``ft.evaluate`` (the paper's protocol), ``ft.io`` (JSON, NIfTI, DICOM, meshes), ``ft.viz`` (matplotlib)
and ``ft.command`` (language and device layer). ``phantom``, ``metrics``, ``evaluate``, ``io``, ``viz`` and
``command`` load on first use, so that ``import fluorotwin`` stays light (docs/architecture.md).
"""

from __future__ import annotations

import importlib
from typing import Any

from . import anatomy, segment
from .backproject import backproject
from .boxes import Box3D, Rect
from .fallback import Fallback2D, localize_2d
from .geometry import interop
from .geometry.camera import Camera, angle_between
from .grid import VoxelGrid
from .reconstruction import EmptyReconstructionError, Reconstruction
from .twin import DigitalTwin, FusionConfig, Localization
from .views import View, select_views

__version__ = "0.1.0"

# Loaded on first attribute access (PEP 562): they pull scipy.ndimage, multiprocessing, matplotlib or the
# command layer, which a user who only fuses views should not pay for at import.
_LAZY_SUBMODULES = ("evaluate", "io", "metrics", "phantom", "viz", "command")
# The C-arm poses too: `CArmPose` is a pydantic model whose schema takes most of the import time.
_LAZY_NAMES = {"carm": "fluorotwin.geometry.carm", "CArmPose": "fluorotwin.geometry.carm"}

__all__ = [
    "Box3D",
    "CArmPose",
    "Camera",
    "DigitalTwin",
    "EmptyReconstructionError",
    "Fallback2D",
    "FusionConfig",
    "Localization",
    "Reconstruction",
    "Rect",
    "View",
    "VoxelGrid",
    "__version__",
    "anatomy",
    "angle_between",
    "backproject",
    "carm",
    "command",
    "evaluate",
    "interop",
    "io",
    "localize_2d",
    "metrics",
    "phantom",
    "segment",
    "select_views",
    "viz",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY_SUBMODULES:
        module = importlib.import_module(f".{name}", __name__)
        globals()[name] = module
        return module
    if name in _LAZY_NAMES:
        module = importlib.import_module(_LAZY_NAMES[name])
        value = module if name == "carm" else getattr(module, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fluorotwin' has no attribute {name!r}")

"""Pure camera geometry on torch tensors: pinhole cameras, C-arm poses, peer-library conversions."""

from . import interop
from .camera import Camera, angle_between, intrinsic_matrix, rq

# `carm` (CArmPose is a pydantic model, and building its schema is most of `import fluorotwin`) loads on
# first use (PEP 562).
_CARM_NAMES = ("LOOP_X", "MOBILE_CARM", "CArmPose", "angles_from_direction", "detector_direction")


def __getattr__(name: str) -> object:
    if name == "carm" or name in _CARM_NAMES:
        # importlib, not `from . import carm`: that form asks this module for `carm` first, which would
        # call this hook again, without end, until the submodule is loaded.
        import importlib

        carm = importlib.import_module(f"{__name__}.carm")
        return carm if name == "carm" else getattr(carm, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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

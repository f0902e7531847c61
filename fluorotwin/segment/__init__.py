"""Segmenters: the plug-in protocol, a phantom oracle with a calibrated error model, model adapters.

A segmenter maps one view and text prompts to logits `[len(prompts), h, w]`; one that can also rate its
answers gives a per-prompt confidence through `segment_with_confidence` (see `protocol`).
"""

import importlib

from .callable import CallableSegmenter
from .protocol import (
    ConfidentSegmenter,
    Segmenter,
    check_segmenter,
    logits_camera,
    segment_with_confidence,
    tiny_view,
)

# The oracle and the FluoroSAM adapter load on first use (PEP 562): the twin imports this package for the
# protocol alone, and `import fluorotwin` should not pay for the plug-ins.
_LAZY = {"Calibration": "oracle", "OracleSegmenter": "oracle", "calibrate": "oracle",
         "FluoroSAMSegmenter": "fluorosam"}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Calibration",
    "CallableSegmenter",
    "ConfidentSegmenter",
    "FluoroSAMSegmenter",
    "OracleSegmenter",
    "Segmenter",
    "calibrate",
    "check_segmenter",
    "logits_camera",
    "segment_with_confidence",
    "tiny_view",
]

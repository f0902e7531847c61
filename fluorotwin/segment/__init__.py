"""Segmenters: the plug-in protocol, a phantom oracle with a calibrated error model, model adapters.

A segmenter maps one view and text prompts to logits `[len(prompts), h, w]`; one that can also rate its
answers gives a per-prompt confidence through `segment_with_confidence` (see `protocol`).
"""

from .callable import CallableSegmenter
from .fluorosam import FluoroSAMSegmenter
from .oracle import Calibration, OracleSegmenter, calibrate
from .protocol import (
    ConfidentSegmenter,
    Segmenter,
    check_segmenter,
    logits_camera,
    segment_with_confidence,
    tiny_view,
)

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

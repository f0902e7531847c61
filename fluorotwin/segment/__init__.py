"""Segmenters: the plug-in protocol, a phantom oracle with a calibrated error model, model adapters.

A segmenter maps one view and text prompts to logits `[len(prompts), h, w]` (see `protocol`).
"""

from .callable import CallableSegmenter
from .fluorosam import FluoroSAMSegmenter
from .oracle import Calibration, OracleSegmenter, calibrate, neighbour_names, signed_distance
from .protocol import Segmenter, check_segmenter, logits_camera, tiny_view

__all__ = [
    "Calibration",
    "CallableSegmenter",
    "FluoroSAMSegmenter",
    "OracleSegmenter",
    "Segmenter",
    "calibrate",
    "check_segmenter",
    "logits_camera",
    "neighbour_names",
    "signed_distance",
    "tiny_view",
]

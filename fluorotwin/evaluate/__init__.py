"""The paper's evaluation protocol (Killeen et al.) at scale, and the comparison of fusion configurations.

`paper_protocol(phantoms, prompts)` runs the digital-twin experiment on phantoms and returns a
`ProtocolResult` whose `table(config)` is per prompt like the paper's Table 2 and `single_image()` like
its Table 1. The package is split by concern:

* `tables`: the paper's published numbers, read from the CSVs of `fluorotwin/data/` (`paper_table`,
  `PAPER_TABLE1`, `PAPER_TABLE2`, `PAPER_AVERAGE`); standard library only.
* `scene`: a phantom's session segmented once (`Scene`, `build_scene`), the segmenter that answers a
  twin from it (`SceneSegmenter`) and the view subsets of images with common structures (`draw_subsets`).
* `scoring`: per primary view, what `DigitalTwin.localize_many` answers, scored as `fluorotwin.metrics`
  defines the metrics, with its mode (`evaluate_primary`, `MODES`, `single_image_stats`).
* `runner`: calibration, executors and progress (`paper_protocol`, `ProtocolResult`).

Importing the package loads numpy, torch and the twin's fusion; the segmenters (and scipy with the
oracle) load when a scene is built. `tables` alone needs the standard library only.
"""

from .runner import ProtocolResult, paper_protocol
from .scene import Scene, SceneSegmenter, build_scene, draw_subsets
from .scoring import METRIC_NAMES, MODES, evaluate_primary, single_image_stats
from .tables import (
    AVERAGE_ROW,
    METRIC_COLUMNS,
    PAPER_AVERAGE,
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLES,
    paper_table,
)

__all__ = [
    "AVERAGE_ROW",
    "METRIC_COLUMNS",
    "METRIC_NAMES",
    "MODES",
    "PAPER_AVERAGE",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLES",
    "ProtocolResult",
    "Scene",
    "SceneSegmenter",
    "build_scene",
    "draw_subsets",
    "evaluate_primary",
    "paper_protocol",
    "paper_table",
    "single_image_stats",
]

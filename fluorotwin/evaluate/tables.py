"""The paper's published per-prompt tables (Killeen et al.), read from the CSVs of `fluorotwin/data/`.

The CSVs are the one copy of the published numbers: `paper_table` reads them, and `PAPER_TABLE1`,
`PAPER_TABLE2` and `PAPER_AVERAGE` are views of them in the shapes the evaluation uses. Values are as
printed in the paper: millimetres for centroid errors, precision, recall and DICE in [0, 1].

This module needs the standard library only, so that `fluorotwin.viz` can read the tables without the
evaluation's machinery.
"""

from __future__ import annotations

import csv
from pathlib import Path

#: The paper's tables, shipped as package data: "3d", the digital twin's 3D localization over 1990 view
#: subsets (Table 2); "2d", single-image FluoroSAM (Table 1, from the supplement).
PAPER_TABLES = {"3d": "digital_twin_3d.csv", "2d": "fluorosam_single_image.csv"}

#: The prompt column's value of each table's last row, the average over its prompts.
AVERAGE_ROW = "Avg."


def paper_table(which: str = "3d") -> dict[str, dict[str, float]]:
    """The paper's per-prompt table: prompt -> {column: value}, a fresh dict on each call.

    Parameters
    ----------
    which : "3d" or "2d"
        "3d": columns ``centroid_error_mm_{mean,std}``, ``bbox_precision_{mean,std}``,
        ``bbox_recall_{mean,std}`` (Table 2). "2d": ``dice_{mean,std}``, ``centroid_error_mm_{mean,std}``
        (Table 1; the 2D centroid error in detector millimetres).

    Returns
    -------
    dict prompt -> dict column -> float, in the paper's row order; the average row is kept under its
    name, `AVERAGE_ROW` ("Avg.").
    """
    if which not in PAPER_TABLES:
        raise ValueError(f"which: expected one of {sorted(PAPER_TABLES)}, got {which!r}")
    # A plain path beside the package: importlib.resources fails under some editable installs.
    text = (Path(__file__).resolve().parent.parent / "data" / PAPER_TABLES[which]).read_text()
    rows = csv.DictReader(text.splitlines())
    return {row["prompt"]: {k: float(v) for k, v in row.items() if k != "prompt"} for row in rows}


def _columns(which: str, stems: tuple[str, ...]) -> dict[str, tuple[float, ...]]:
    """Per prompt (the average row left out), the (mean, std) of each column stem, flattened in order."""
    return {prompt: tuple(row[f"{stem}_{stat}"] for stem in stems for stat in ("mean", "std"))
            for prompt, row in paper_table(which).items() if prompt != AVERAGE_ROW}


#: Table 1 (FluoroSAM, single image): prompt -> (DICE mean, DICE std, 2D centroid error mean, std in
#: detector mm).
PAPER_TABLE1: dict[str, tuple[float, float, float, float]] = _columns("2d", ("dice", "centroid_error_mm"))

#: The evaluation's metric names (`ProtocolResult.table`) -> Table 2's column stems.
METRIC_COLUMNS = {"centroid_error": "centroid_error_mm", "precision_box": "bbox_precision",
                  "recall_box": "bbox_recall"}

#: Table 2 (digital twin, 1990 subsets of 2 to 5 views): prompt -> (3D centroid error mean, std in mm, box
#: precision mean, std, box recall mean, std).
PAPER_TABLE2: dict[str, tuple[float, float, float, float, float, float]] = _columns(
    "3d", tuple(METRIC_COLUMNS.values()))

_AVERAGE_3D = paper_table("3d")[AVERAGE_ROW]

#: Table 2's "Avg." row under the evaluation's metric names: metric -> (mean, std) over the prompts
#: (51.68 ± 30.84 mm, precision 0.26 ± 0.22, recall 0.70 ± 0.26).
PAPER_AVERAGE: dict[str, tuple[float, float]] = {
    metric: (_AVERAGE_3D[f"{stem}_mean"], _AVERAGE_3D[f"{stem}_std"])
    for metric, stem in METRIC_COLUMNS.items()
}

__all__ = ["AVERAGE_ROW", "METRIC_COLUMNS", "PAPER_AVERAGE", "PAPER_TABLE1", "PAPER_TABLE2", "PAPER_TABLES",
           "paper_table"]

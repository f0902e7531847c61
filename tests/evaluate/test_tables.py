"""The paper's tables: one reader of the shipped CSVs, and the derived constants equal the printed rows."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

import fluorotwin
from fluorotwin import evaluate
from fluorotwin.evaluate import tables

DATA = Path(fluorotwin.__file__).parent / "data"


def _rows(name):
    with open(DATA / name, newline="") as f:
        return {row.pop("prompt"): {k: float(v) for k, v in row.items()} for row in csv.DictReader(f)}


def test_the_derived_tables_are_the_csv_rows():
    rows_3d, rows_2d = _rows("digital_twin_3d.csv"), _rows("fluorosam_single_image.csv")
    avg = rows_3d.pop("Avg.")
    rows_2d.pop("Avg.")
    assert evaluate.PAPER_AVERAGE == {
        "centroid_error": (avg["centroid_error_mm_mean"], avg["centroid_error_mm_std"]),
        "precision_box": (avg["bbox_precision_mean"], avg["bbox_precision_std"]),
        "recall_box": (avg["bbox_recall_mean"], avg["bbox_recall_std"]),
    }
    assert evaluate.PAPER_AVERAGE["centroid_error"] == (51.68, 30.84)  # as printed in the paper
    assert list(evaluate.PAPER_TABLE2) == list(rows_3d) and len(rows_3d) == 35
    for prompt, row in rows_3d.items():
        assert evaluate.PAPER_TABLE2[prompt] == tuple(row.values())
    assert list(evaluate.PAPER_TABLE1) == list(rows_2d) and len(rows_2d) == 41
    for prompt, row in rows_2d.items():
        assert evaluate.PAPER_TABLE1[prompt] == tuple(row.values())
    assert evaluate.PAPER_TABLE2["Liver"] == (89.05, 18.40, 0.16, 0.14, 0.85, 0.18)
    assert evaluate.PAPER_TABLE1["Vertebrae"] == (0.78, 0.15, 21.80, 24.04)


def test_paper_table_returns_fresh_rows_and_names_a_bad_table():
    table = tables.paper_table("3d")
    table["Liver"]["centroid_error_mm_mean"] = 0.0
    assert tables.paper_table("3d")["Liver"]["centroid_error_mm_mean"] == 89.05
    with pytest.raises(ValueError, match=r"which: expected one of \['2d', '3d'\], got '4d'"):
        tables.paper_table("4d")


def test_the_tables_module_needs_the_standard_library_only():
    # viz reads the tables through this module: loaded on its own, with numpy, torch, scipy and the
    # process machinery made unimportable, it must still give the tables.
    script = f"""
import importlib.abc, importlib.util, sys
BLOCKED = ("numpy", "torch", "scipy", "multiprocessing", "concurrent", "matplotlib", "fluorotwin")
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError("blocked: " + name)
for name in [m for m in sys.modules if m.split(".")[0] in BLOCKED]:
    del sys.modules[name]
sys.meta_path.insert(0, Block())
spec = importlib.util.spec_from_file_location("tables", {str(Path(tables.__file__))!r})
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
print(module.PAPER_AVERAGE["recall_box"], len(module.PAPER_TABLE1))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["(0.7,", "0.26)", "41"]

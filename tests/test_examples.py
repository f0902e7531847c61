"""The README's and docs' example and the scripts in examples/ run, at a small size, with sane numbers."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_readme_quick_start_is_exactly_the_two_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert re.findall(r"```\w*\n(.*?)```", section, flags=re.S) == ["make demo\nmake test\n"]


def test_front_page_example_runs(capsys):
    code = _python_blocks(ROOT / "README.md")[0]
    assert _python_blocks(ROOT / "docs" / "index.md")[0] == code  # one example, shown twice
    assert len([line for line in code.splitlines() if line.strip()]) <= 15
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    found = namespace["found"]
    assert found.mode == "3d" and found.found
    truth = namespace["phantom"].centroid("liver")
    assert float((found.centroid - truth).norm()) < 25.0  # a sanity bound: exact masks, AP + lateral
    assert "3d" in capsys.readouterr().out


def test_example_localize_two_views(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    error = _load("localize_two_views").main(["--small", "--output", str(tmp_path)])
    assert error < 20.0
    assert (tmp_path / "localize_two_views.png").stat().st_size > 10_000
    assert "centroid" in capsys.readouterr().out


def test_example_custom_segmenter(capsys):
    error = _load("custom_segmenter").main(["--small"])
    assert error < 60.0  # a crude threshold "model": roughly on the spine, not precise
    assert "satisfies the Segmenter protocol: True" in capsys.readouterr().out


def test_example_evaluate_your_ct_from_nifti(tmp_path, capsys):
    pytest.importorskip("nibabel")
    args = ["--write-example-data", str(tmp_path), "--small", "--workers", "1"]
    summary = _load("evaluate_your_ct").main(args)
    assert (tmp_path / "ct.nii.gz").exists() and (tmp_path / "labels.nii.gz").exists()
    assert summary["subsets"] > 0 and summary["tables"]["paper"]
    assert "paper" in capsys.readouterr().out


def test_the_loopx_notebook_runs(tmp_path, monkeypatch):
    """examples/loopx_series.ipynb, cell by cell in one namespace, at its SMALL size (no Jupyter needed)."""
    import json

    pytest.importorskip("IPython")
    pytest.importorskip("pydicom")
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    notebook = json.loads((ROOT / "examples" / "loopx_series.ipynb").read_text())
    namespace: dict = {}
    for i, cell in enumerate(notebook["cells"]):
        if cell["cell_type"] == "code":
            exec(compile("".join(cell["source"]), f"loopx_series.ipynb[{i}]", "exec"), namespace)
    assert namespace["SMALL"] is True
    views, found, phantom = namespace["views"], namespace["found"], namespace["phantom"]
    assert len(views) == 3 and all(v.pose is None for v in views)
    loc = found["lumbar vertebrae"]
    assert loc.mode == "3d" and len(loc.views) == 3
    assert float((loc.centroid - phantom.centroid("lumbar vertebrae")).norm()) < 15.0

"""The `fluorotwin` command line: help, one-line errors, the bench runner, the demo and eval jobs."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from fluorotwin import cli

COMMANDS = ("demo", "bench", "eval", "command")


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(name in text for name in COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_the_common_options(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--device", "--seed", "--output", "--debug"):
        assert option in text


def test_entry_point_runs_as_a_module():
    completed = subprocess.run([sys.executable, "-m", "fluorotwin.cli", "--help"], capture_output=True,
                               text=True, check=False)
    assert completed.returncode == 0 and "demo" in completed.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_errors_are_one_line_with_the_fix(capsys, tmp_path):
    assert cli.main(["demo", "--device", "cuda", "--output", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "use --device cpu" in err and "Traceback" not in err


def _bench_folder(tmp_path, body: str):
    folder = tmp_path / "benchmarks"
    folder.mkdir()
    (folder / "bench_fake.py").write_text(textwrap.dedent(body))
    return folder


FAKE_BENCH = """
    import argparse, json, sys
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--device", action="append")
    parser.add_argument("--json")
    args = parser.parse_args()
    print("size  ms")
    print("64    1.0")
    json.dump({"smoke": args.smoke, "device": args.device}, open(args.json, "w"))
"""


def test_bench_runs_scripts_with_the_shared_options(tmp_path, capsys):
    folder = _bench_folder(tmp_path, FAKE_BENCH)
    out = tmp_path / "out"
    args = ["bench", "--benchmarks", str(folder), "--size", "smoke", "--output", str(out), "--quiet"]
    assert cli.main(args) == 0
    assert json.loads((out / "bench_fake.json").read_text()) == {"smoke": True, "device": ["cpu"]}
    summary = json.loads((out / "bench_summary.json").read_text())
    assert summary["size"] == "smoke" and summary["runs"][0]["benchmark"] == "bench_fake"
    assert "size  ms" in capsys.readouterr().out


FAKE_EVAL = """
    import argparse, json, os
    parser = argparse.ArgumentParser()
    parser.add_argument("--configs", choices=["all", "paper+best"], default="all")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--output", default="benchmarks/bench_eval.json")
    args = parser.parse_args()
    json.dump({"configs": args.configs, "smoke": args.smoke, "cwd": os.getcwd()}, open(args.output, "w"))
"""


def test_bench_passes_each_script_the_options_it_declares(tmp_path):
    folder = tmp_path / "benchmarks"
    folder.mkdir()
    (folder / "bench_eval.py").write_text(textwrap.dedent(FAKE_EVAL))
    out = tmp_path / "out"
    assert cli.main(["bench", "--benchmarks", str(folder), "--size", "smoke", "--output", str(out)]) == 0
    # bench_eval names its JSON option --output, and its smoke run compares two configurations, not all;
    # scripts run from the checkout's root, where they find each other by relative path.
    written = json.loads((out / "bench_eval.json").read_text())
    assert written == {"configs": "paper+best", "smoke": True, "cwd": str(tmp_path)}
    summary = json.loads((out / "bench_summary.json").read_text())
    assert summary["runs"][0]["command"][-3:] == ["--smoke", "--configs", "paper+best"]


def test_bench_smoke_refuses_a_script_without_a_smoke_size(tmp_path, capsys):
    folder = _bench_folder(tmp_path, "print('full size only')\n")
    assert cli.main(["bench", "--benchmarks", str(folder), "--size", "smoke", "--output", str(tmp_path)]) == 1
    assert "bench_fake.py has no --smoke option" in capsys.readouterr().err


def test_unknown_prompt_is_refused_before_any_work(tmp_path, capsys):
    assert cli.main(["demo", "--prompts", "left big toe", "--output", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "unknown anatomy 'left big toe'" in err
    assert "ft.anatomy.known_prompts()" in err and "--debug" not in err
    assert not (tmp_path / "o").exists()  # refused before the output folder was made


def test_bench_failure_is_reported_on_one_line(tmp_path, capsys):
    folder = _bench_folder(tmp_path, "import sys\nsys.exit('broken kernel')\n")
    assert cli.main(["bench", "--benchmarks", str(folder), "--output", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "bench_fake.py failed" in err and "broken kernel" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(cli.CliError, match="broken kernel"):  # --debug before the command works too
        cli.main(["--debug", "bench", "--benchmarks", str(folder), "--output", str(tmp_path / "o")])


def test_bench_without_scripts_says_where_it_looked(tmp_path, capsys):
    assert cli.main(["bench", "--benchmarks", str(tmp_path), "--output", str(tmp_path / "o")]) == 1
    assert "no bench_*.py" in capsys.readouterr().err


def test_debug_shows_the_traceback(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    with pytest.raises(cli.CliError, match="no bench"):
        cli.main(["bench", "--debug", "--benchmarks", str(folder), "--output", str(tmp_path / "o")])


def test_demo_prints_the_table_and_writes_the_figure(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "demo"
    code = cli.main(["demo", "--output", str(out), "--image-size", "96", "--spacing-mm", "6",
                     "--grid-mm", "6", "--quiet", "--prompts", "lumbar vertebrae", "liver"])
    assert code == 0
    text = capsys.readouterr().out
    assert "centroid error (mm)" in text and "lumbar vertebrae" in text
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["prompt"] for r in rows] == ["lumbar vertebrae", "liver"]
    assert all(r["mode"] == "3d" and r["views"] == 3 for r in rows)
    # Exact masks from three views: close, whatever the details of the fusion (three views' hull of the
    # large liver is wider than the liver, which moves its centroid by about 20 mm).
    assert all(r["centroid_error_mm"] < 30.0 for r in rows)
    assert all(0.0 < r["bbox_recall"] <= 1.0 for r in rows)
    assert (out / "demo.png").stat().st_size > 10_000 and (out / "session.json").exists()


def test_eval_writes_csv_json_and_plots(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "eval"
    args = ["eval", "--phantoms", "1", "--views", "5", "--subsets", "6", "--prompts", "lumbar vertebrae",
            "--workers", "1", "--spacing-mm", "6", "--output", str(out), "--quiet"]
    code = cli.main(args)
    assert code == 0
    evaluation = json.loads((out / "evaluation.json").read_text())
    row = evaluation["tables"]["paper"]["lumbar vertebrae"]
    csv_lines = (out / "evaluation_paper.csv").read_text().splitlines()
    assert csv_lines[0].startswith("prompt,n,empty,centroid_error_mm_mean")
    assert csv_lines[1].split(",")[:2] == ["lumbar vertebrae", str(row["n"])]
    assert float(csv_lines[1].split(",")[3]) == pytest.approx(row["centroid_error"][0])
    assert (out / "per_prompt_centroid_error_mm_paper.png").exists()
    assert "centroid error (mm)" in capsys.readouterr().out


def test_command_runs_a_script_and_saves_images(tmp_path, capsys):
    script = tmp_path / "commands.txt"
    script.write_text("acquire\nhighlight the liver\nquit\nacquire\n")
    out = tmp_path / "session"
    assert cli.main(["command", "--script", str(script), "--output", str(out), "--image-size", "64"]) == 0
    text = capsys.readouterr().out
    assert "[001 ok]" in text and "[002 ok]" in text and "[003" not in text  # 'quit' ends the session
    assert (out / "001_image.png").exists() and (out / "002_overlay.png").exists()
    assert cli.main(["command", "--model", "m", "--output", str(out)]) == 1
    assert "--model needs --llm-url" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["eval", "--views", "1"], "argument --views: expected an integer >= 2, got 1"),
    (["eval", "--workers", "x"], "argument --workers: expected an integer, got 'x'"),
    (["demo", "--image-size", "5"], "argument --image-size: expected an integer >= 16, got 5"),
    (["demo", "--grid-mm", "0"], "argument --grid-mm: expected a finite number > 0, got '0'"),
    (["demo", "--spacing-mm", "nan"], "argument --spacing-mm: expected a finite number > 0, got 'nan'"),
    (["localize", "x.dcm", "--prompt", "liver", "--segmenter", "m:f", "--sid", "-600"],
     "argument --sid: expected a finite number > 0, got '-600'"),
])
def test_bad_numbers_are_refused_while_parsing(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)


def test_localize_names_its_own_options_before_reading_files(tmp_path, capsys):
    """--prompt (not --prompts) in the message; a bad --rule is refused before any file is read."""
    folder = tmp_path / "empty"
    folder.mkdir()
    assert cli.main(["localize", str(folder), "--prompt", "livr", "--segmenter", "m:f"]) == 1
    assert capsys.readouterr().err.startswith("fluorotwin localize: error: --prompt: unknown anatomy 'livr'")
    argv = ["localize", str(folder), "--prompt", "liver", "--segmenter", "m:f", "--rule", "bogus"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "--rule: expected a FusionConfig or one of" in err and "DICOM" not in err


def test_localize_imports_a_segmenter_module_of_the_current_folder(tmp_path, monkeypatch, capsys):
    """An installed console script does not put the current folder on sys.path (``python -m`` does): the
    documented ``--segmenter mymodule:segment`` still finds mymodule.py there."""
    import os

    (tmp_path / "my_cwd_segmenter.py").write_text("def segment(view, prompts):\n    raise RuntimeError\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd(), str(tmp_path))])
    folder = tmp_path / "empty"
    folder.mkdir()
    assert cli.main(["localize", str(folder), "--prompt", "liver", "--segmenter", "my_cwd_segmenter:segment",
                     "--output", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "cannot import module" not in err and "no DICOM file in the folder" in err

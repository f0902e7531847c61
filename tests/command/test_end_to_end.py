"""End to end on the real pieces: torso phantom, oracle segmenter, DigitalTwin, SimulatedCArm, Assistant."""

from __future__ import annotations

import io

import pytest

from fluorotwin.command.interpreters import OpenAIInterpreter
from fluorotwin.command.session import run_session

from .scripted_session import SESSION, build, run
from .test_interpreters import _Server

# Measured: 51 of the 55 commands succeed (92.7%); the failures are the twin's (see the report):
# two centring errors of 11 and 16 px (tolerance 9.6 px) and the heart outside the current image.
SESSION_THRESHOLD = 0.85


@pytest.fixture
def setup():
    return build()


def test_paper_session_against_ground_truth(setup):
    # AP shot, lateral shot, "focus in on the lower lumbar vertebrae" (3D), a shot with that field,
    # "give me a lateral view of the sacrum" (centred), highlight, "roll over 30 degrees and take a shot".
    assistant, phantom = setup
    outcomes = run(assistant, phantom, SESSION[:8])
    failed = [o for o in outcomes if not o[1]]
    assert not failed, failed
    assert assistant.device.exposures == 5


@pytest.mark.slow
def test_scripted_session_success_rate(setup):
    assistant, phantom = setup
    assert len(SESSION) >= 50
    outcomes = run(assistant, phantom)
    rate = sum(ok for _, ok, _, _ in outcomes) / len(outcomes)
    print(f"end-to-end success: {sum(ok for _, ok, _, _ in outcomes)}/{len(outcomes)} = {rate:.1%}")
    assert rate >= SESSION_THRESHOLD, [o for o in outcomes if not o[1]]


def test_terminal_session_prints_and_saves_images(setup, tmp_path):
    assistant, _ = setup
    commands = io.StringIO("take a shot\n\nshow me the liver\nhow are you\nquit\ntake a shot\n")
    printed = io.StringIO()
    results = run_session(assistant, commands, tmp_path, output=printed)
    assert len(results) == 3 and assistant.device.exposures == 1  # nothing after "quit"
    lines = printed.getvalue().splitlines()
    assert lines[0].startswith("[001 ok] Acquired image 1")
    assert lines[-1] == "[003 ok] Not a command; nothing done."
    for name in ("001_image.png", "002_overlay.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        # IHDR: width and height of the 96 x 96 acquisition.
        assert int.from_bytes(data[16:20], "big") == 96 and int.from_bytes(data[20:24], "big") == 96


def test_same_session_through_an_llm_endpoint(setup):
    assistant, _ = setup
    with _Server() as server:
        assistant.interpreter = OpenAIInterpreter(server.url, "canned")
        result = assistant("roll over thirty and take a shot")
        assert result.ok and assistant.device.pose.alpha == 30 and assistant.device.exposures == 1
        assistant.interpreter = OpenAIInterpreter(server.url, "malformed")
        before = assistant.device.log
        failed = assistant("rotate a lot")
        assert not failed.ok and "no action taken" in failed.message and assistant.device.log == before


def test_module_entry_point_runs_a_terminal_session(tmp_path, monkeypatch, capsys):
    from fluorotwin.command.session import main

    monkeypatch.setattr("sys.stdin", io.StringIO("take a shot\nhighlight the l4 vertebra\nexit\n"))
    assert main(["--output-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "RuleInterpreter" in out and "[001 ok] Acquired image 1" in out
    assert "[002 ok] Highlighted l4 vertebra" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["001_image.png", "002_overlay.png"]

"""The `suggest` action: phrase -> action, wire format, and the assistant's advice (no motion)."""

from __future__ import annotations

import re

import pytest

from fluorotwin.command.actions import DEVICE_KINDS, Acquire, Highlight, Suggest
from fluorotwin.command.interpreters import Context
from fluorotwin.command.protocol import format_actions, instructions, parse_actions
from fluorotwin.command.rules import RuleInterpreter

from .scripted_session import build


@pytest.mark.parametrize(("text", "prompt"), [
    ("What's the best next shot for the kidney?", "kidneys"),
    ("where should I shoot next for the left kidney", "left kidney"),
    ("Which view next for the sacrum?", "sacrum"),
    ("what view should I take of the L3 vertebra", "l3 vertebra"),
    ("recommend the best angle for the right lung", "right lung"),
])
def test_phrases_ask_for_a_suggestion(text, prompt):
    assert RuleInterpreter()(text) == [Suggest(prompt=prompt)]


def test_suggestion_without_anatomy_is_about_the_current_one():
    rules = RuleInterpreter()
    assert rules("which view next?") == [Suggest(prompt="current")]
    assert rules("best next shot", Context([Highlight(prompt="liver")])) == [Suggest(prompt="liver")]


def test_taking_the_next_shot_still_acquires():
    # "next shot" alone is an exposure request; only advice cues ("best", "which", "should I") suggest.
    assert RuleInterpreter()("take the next shot") == [Acquire()]


def test_wire_round_trip_and_instructions():
    actions = parse_actions("action;suggest;kidney\naction;SUGGEST; left  kidney ")
    assert actions == [Suggest(prompt="kidney"), Suggest(prompt="left kidney")]
    assert format_actions(actions) == "action;suggest;kidney\naction;suggest;left kidney"
    assert "suggest" not in DEVICE_KINDS  # no confirmation hook: it moves nothing
    assert "action;suggest;prompt" in instructions()


@pytest.fixture(scope="module")
def session():
    """The scripted session after an AP and a lateral shot, with a spy on suggest_view and confirm."""
    assistant, _ = build()
    assistant.suggest_step_deg = 15.0  # a coarse grid keeps the test fast; the search is the twin's
    asked = []
    assistant.confirm = lambda action, description: asked.append(action.kind) or True
    for command in ("take a shot", "roll over 90 degrees and take a shot"):
        assert assistant(command).ok
    calls = []
    suggest_view = assistant.twin.suggest_view

    def spy(prompt, **kwargs):
        calls.append((prompt, kwargs))
        return suggest_view(prompt, **kwargs)

    assistant.twin.suggest_view = spy
    return assistant, asked, calls


def test_assistant_reports_the_suggestion_without_moving(session):
    assistant, asked, calls = session
    pose, log, confirmed = assistant.device.pose, list(assistant.device.log), len(asked)
    result = assistant("What's the best next shot for the left kidney?")
    assert result.ok and result.actions == (Suggest(prompt="left kidney"),)
    assert assistant.device.pose == pose and assistant.device.log == log  # no motion, no exposure
    assert len(asked) == confirmed  # nothing to confirm
    # The device's joint limits and pose went to the twin.
    assert calls[-1] == ("left kidney", {"limits": assistant.device.limits, "step_deg": 15.0,
                                           "preset": pose})
    advice = result.steps[0].suggestion
    limits = assistant.device.limits
    assert limits.primary[0] <= advice.pose.alpha <= limits.primary[1]
    assert limits.secondary[0] <= advice.pose.beta <= limits.secondary[1]
    # The message states the advised angles and errors of the suggestion itself.
    match = re.fullmatch(r"Next shot for the left kidney: (LAO|RAO) ([\d.]+), (cranial|caudal) ([\d.]+) — "
                         r"predicted centroid error (\d+) mm, down from (\d+) mm \((\d+)° from the nearest "
                         r"view\)\. Not moved\.", result.message)
    assert match, result.message
    alpha = float(match[2]) * (1 if match[1] == "LAO" else -1)
    beta = float(match[4]) * (1 if match[3] == "cranial" else -1)
    assert alpha == pytest.approx(advice.pose.alpha, abs=0.05)
    assert beta == pytest.approx(advice.pose.beta, abs=0.05)
    assert int(match[5]) == round(advice.predicted_error_mm) < int(match[6]) == round(advice.current_error_mm)


def test_suggestion_follows_the_session_anatomy(session):
    assistant, _, calls = session
    assert assistant("show me the sacrum").ok
    result = assistant("which view next?")
    assert result.ok and calls[-1][0] == "sacrum" and result.message.startswith("Next shot for the sacrum:")


def test_no_suggestion_before_the_first_image():
    assistant, _ = build()
    result = assistant("best next shot for the liver")
    assert not result.ok and result.message == "No image yet: take a shot first."
    assert assistant.device.log == []

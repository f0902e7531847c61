"""Edges of the command layer found in review: dashes, negation, fuzzy correction, decimals, unreadable
numbers, "the other way", joint limits, stop words and the restatement of views and resets."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.command import actions
from fluorotwin.command.actions import Move, NoAction
from fluorotwin.command.assistant import Assistant
from fluorotwin.command.device import SimulatedCArm
from fluorotwin.command.interpreters import Context
from fluorotwin.command.rules import RuleInterpreter
from fluorotwin.command.text import says_stop, tokens
from fluorotwin.geometry.carm import MOBILE_CARM

from .test_assistant import FakeTwin
from .test_device import FlatPhantom

_DASHES = ["-", "\u2212", "\u2013", "\u2014", "\u2010", "\u2012", "\u2015", "\ufe58", "\ufe63", "\uff0d"]


def _assistant(confirm=None):
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(8, 8))
    heard: list[str] = []

    def record(action, description):
        heard.append(description)
        return True

    return Assistant(None, FakeTwin(), device, confirm=confirm or record), device, heard


# ------------------------------------------------------------------------------ 1: dashes as minus
@given(st.sampled_from(_DASHES), st.integers(1, 89), st.sampled_from([
    ("rotate {}{} degrees", "primary", True), ("rotate to {}{}", "primary", False),
    ("tilt {}{} degrees", "secondary", True), ("rotate LAO {}{}", "primary", True)]))
@settings(max_examples=60, deadline=None)
def test_every_unicode_dash_is_a_minus(dash, n, case):
    template, axis, relative = case
    assert RuleInterpreter()(template.format(dash, n)) == [Move(axis=axis, amount=-n, relative=relative)]


# ------------------------------------------------------------------------------ 4: negation
@given(st.sampled_from(["don't", "dont", "do not", "never", "no need to", "you should not", "please don't"]),
       st.sampled_from(["rotate LAO 30 degrees", "tilt cranial", "take a shot", "move left 2 cm", "reset",
                        "take a lateral shot", "fire"]))
@settings(max_examples=60, deadline=None)
def test_a_negated_command_never_acts(negation, command):
    assistant, device, heard = _assistant()
    result = assistant(f"{negation} {command}")
    assert device.exposures == 0 and device.pose == device.home and heard == []
    assert result.question is not None or any(isinstance(a, actions.Stop) for a in result.actions)


def test_a_negated_command_from_any_interpreter_is_refused():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(8, 8))
    assistant = Assistant(lambda text, context: [actions.Acquire()], FakeTwin(), device)
    result = assistant("no need to take a shot")
    assert device.exposures == 0 and result.question == 'Heard "no need": nothing done. What should I do?'


# ------------------------------------------------------------------------------ 6: fuzzy correction
@pytest.mark.parametrize("text", ["the present position is fine", "use preset two", "let me figure this out",
                                  "that was fierce", "explore the liver", "check the posture", "erase that",
                                  "keep the present angle", "it is bright", "a casual remark", "interior"])
def test_english_words_are_never_corrected_into_commands(text):
    assistant, device, heard = _assistant()
    assert tokens(text) == text.replace("two", "2").split()
    assistant(text)
    assert device.exposures == 0 and device.pose == device.home and heard == []


@pytest.mark.parametrize(("typed", "meant"), [("hilight", "highlight"), ("colimate", "collimate"),
                                              ("gallbladdr", "gallbladder"), ("lateal", "lateral")])
def test_misspellings_are_still_corrected(typed, meant):
    assert tokens(typed) == [meant]


# ------------------------------------------------------------------------------ 2: decimals, fractions
@pytest.mark.parametrize(("text", "axis", "amount"), [
    ("move left .5 cm", "lateral", 5), ("move left .5 mm", "lateral", 0.5),
    ("move up point five centimeters", "vertical", 5), ("rotate LAO 2½ degrees", "primary", 2.5),
    ("move left 1½ cm", "lateral", 15), ("move left one and a half cm", "lateral", 15),
    ("move left half a centimeter", "lateral", 5), ("move up a millimeter", "vertical", 1),
    ("tilt caudal a degree", "secondary", -1), ("move left three quarters of a centimeter", "lateral", 7.5),
    ("move left 2 1/2 mm", "lateral", 2.5), ("rotate LAO ¾ degrees", "primary", 0.75),
])
def test_decimals_and_fractions_move_what_was_said(text, axis, amount):
    assert RuleInterpreter()(text) == [Move(axis=axis, amount=amount)]


@given(st.integers(0, 20), st.integers(1, 9), st.sampled_from([("cm", 10), ("mm", 1)]),
       st.sampled_from(["left", "up"]))
@settings(max_examples=60, deadline=None)
def test_leading_dot_and_point_decimals(whole, tenth, unit, word):
    name, factor = unit
    expected = (whole + tenth / 10) * factor
    said = f".{tenth}" if whole == 0 else f"{whole}.{tenth}"
    spoken = f"{'' if whole == 0 else whole} point {tenth}"
    for text in (f"move {word} {said} {name}", f"move {word} {spoken} {name}"):
        (move,) = RuleInterpreter()(text)
        assert move.amount == pytest.approx(expected), text


# ------------------------------------------------------------------------------ 3: unreadable numbers
@pytest.mark.parametrize("amount", ["1e9", "nan", "inf", "thirty thousand", "one thousand", "a couple of",
                                    "a few", "1,000", "1,5", "9" * 400, "1.2.3"])
@pytest.mark.parametrize("template", ["rotate LAO {} degrees", "move left {} mm"])
def test_unreadable_numbers_ask_back(amount, template):
    assistant, device, heard = _assistant()
    result = assistant(template.format(amount))
    assert result.question is not None and device.pose == device.home and heard == []


@pytest.mark.parametrize("text", ["move left 2 meters", "move left 3 inches", "move up 1 m",
                                  "rotate LAO 2 radians", "move 2 feet", "move the table two feet",
                                  "slide 1 foot"])
def test_unknown_units_ask_back(text):
    # "2 feet" is a length, not 2 mm toward the feet ("move 2 cm toward the feet" is; below).
    (got,) = RuleInterpreter()(text)
    assert isinstance(got, NoAction) and got.question


def test_the_feet_as_a_direction_still_move():
    for text in ("move the table 2 cm toward the feet", "move feet 2 cm"):
        (move,) = RuleInterpreter()(text)
        assert move.axis == "longitudinal" and move.amount == -20.0, text


# ------------------------------------------------------------------------------ 5: the other way
@given(st.sampled_from([("primary", "rotate"), ("secondary", "tilt")]), st.integers(1, 40),
       st.sampled_from([1, -1]), st.integers(1, 40),
       st.sampled_from(["the other way", "the opposite way", "in the opposite direction"]))
@settings(max_examples=60, deadline=None)
def test_the_other_way_reverses_the_last_move(case, last, sign, n, words):
    axis, verb = case
    context = Context([Move(axis=axis, amount=sign * last)])
    assert RuleInterpreter()(f"{verb} {n} degrees {words}", context) == [Move(axis=axis, amount=-sign * n)]
    other = "tilt" if verb == "rotate" else "rotate"
    (asked,) = RuleInterpreter()(f"{other} {n} degrees {words}", context)
    assert isinstance(asked, NoAction) and asked.question
    (asked,) = RuleInterpreter()(f"{verb} {n} degrees {words}")
    assert isinstance(asked, NoAction) and asked.question


def test_a_repeat_in_the_wrong_unit_asks_back():
    context = Context([Move(axis="lateral", amount=20)])
    (asked,) = RuleInterpreter()("ten more degrees", context)
    assert isinstance(asked, NoAction) and asked.question
    assert RuleInterpreter()("ten more mm", context) == [Move(axis="lateral", amount=10)]


# ------------------------------------------------------------------------------ 7: joint limits
@given(st.sampled_from(["rotate LAO {} degrees", "rotate to RAO {}", "tilt cranial {} degrees"]),
       st.integers(121, 179))
@settings(max_examples=30, deadline=None)
def test_a_move_beyond_the_limits_is_refused_before_confirmation(template, n):
    assistant, device, heard = _assistant()
    result = assistant(template.format(n) + " and take a shot")
    assert not result.ok and result.steps[0].message.startswith("Refused, not moved: beyond the joint limits")
    assert heard == [] and device.pose == device.home and device.exposures == 0


# ------------------------------------------------------------------------------ 9: stop words
@pytest.mark.parametrize("text", ["st\u200bop", "st\u00adop", "ha\u2060lt", "fr\ufeffeeze", "stop\u200bnow",
                                  "ST0P", "stooop", "estop", "e-stop", "hold", "okay, hold!", "pause", "whoa",
                                  "hold up", "hold position", "don't move"])
def test_more_stops(text):
    assert says_stop(text) and RuleInterpreter()(text) == [actions.Stop()]


# ------------------------------------------------------------------------------ 8: restated views
def test_views_and_resets_are_restated_in_clinical_words():
    assistant, device, heard = _assistant()
    assistant("rotate RAO 40")
    heard.clear()
    assistant("lateral view")
    assert heard == ["Lateral view: rotating 130° from RAO 40 to LAO 90."]
    assistant("reset")
    assert heard[1] == "Back to the home position: rotating 90° from LAO 90 to LAO 0."
    assert device.pose == device.home


def test_the_shipped_lexicon_covers_the_dictionary_words_near_the_vocabulary():
    """Every 20th word of the CMU dictionary (the whole takes a minute of CPU; `python -m
    fluorotwin.command._lexicon` rebuilds the list from all of it), tested as the correction would: a word
    difflib would turn into a vocabulary word must be in the shipped lexicon of real words."""
    import difflib
    import re
    from pathlib import Path

    pocketsphinx = pytest.importorskip("pocketsphinx")
    from fluorotwin.command._lexicon import NEAR_VOCABULARY
    from fluorotwin.command.text import correctable_words

    targets = sorted(set(correctable_words()))
    path = Path(pocketsphinx.get_model_path()) / "en-us" / "cmudict-en-us.dict"
    words = sorted({re.sub(r"\(\d+\)$", "", line.split(" ", 1)[0]).lower()
                    for line in path.read_text(encoding="utf-8").splitlines()})
    sample = [w for w in words[::20] if len(w) >= 5 and w.isascii() and w.isalpha() and w not in targets]
    near = {w for w in sample if difflib.get_close_matches(w, targets, n=1, cutoff=0.8)}
    assert len(sample) > 5000 and near, (len(sample), len(near))
    assert near <= NEAR_VOCABULARY, sorted(near - NEAR_VOCABULARY)[:20]

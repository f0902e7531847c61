"""Numbers, signs and directions as clinicians say them (issue 17), and the assistant's restatement."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.command.actions import Move, NoAction
from fluorotwin.command.assistant import Assistant
from fluorotwin.command.device import SimulatedCArm
from fluorotwin.command.interpreters import Context
from fluorotwin.command.protocol import format_actions, parse_actions
from fluorotwin.command.rules import RuleInterpreter
from fluorotwin.geometry.carm import MOBILE_CARM

from .corpus import load_corpus
from .test_assistant import FakeTwin
from .test_device import FlatPhantom

_ONES = "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen " \
        "sixteen seventeen eighteen nineteen".split()
_TENS = {2: "twenty", 3: "thirty", 4: "forty", 5: "fifty", 6: "sixty", 7: "seventy", 8: "eighty", 9: "ninety"}


def spell(n: int, clinical: bool = False) -> str:
    """English words of 1 <= n <= 199, written independently of the interpreter's parser."""
    if n >= 100:
        rest = n - 100
        if clinical and rest >= 20:
            return f"one {spell(rest)}"  # "one twenty five" = 125, as angles are said
        return "one hundred" + (f" and {spell(rest)}" if rest else "")
    if n < 20:
        return _ONES[n]
    tens, ones = divmod(n, 10)
    return _TENS[tens] + (f" {_ONES[ones]}" if ones else "")


@pytest.mark.parametrize(("text", "expected"), [
    ("roll over minus thirty degrees", "action;move;primary;-30"),
    ("LAO minus thirty", "action;move;primary;-30"),
    ("thirty RAO", "action;move;primary;-30"),
    ("RAO thirty", "action;move;primary;-30"),
    ("rotate to RAO 30", "action;move;primary;=-30"),
    ("one twenty degrees LAO", "action;move;primary;120"),
    ("two and a half centimetres to the left", "action;move;lateral;25"),
    ("2.5 cm to the left", "action;move;lateral;25"),
    ("one point five centimetres down", "action;move;vertical;-15"),
    ("move up 5 mil", "action;move;vertical;5"),
    ("tilt fifteen degrees toward the feet", "action;move;secondary;-15"),
    ("rotate 20 degrees cranial", "action;move;secondary;20"),
    ("move 2 cm toward the head", "action;move;longitudinal;20"),
    ("r a o fifteen degrees", "action;move;primary;-15"),
    # Ambiguous sign or axis: no motion, a question back.
    ("RAO minus thirty", "action;none;RAO 30 or LAO 30?"),
    ("negative ten degrees caudal", "action;none;caudal 10 or cranial 10?"),
    ("rotate LAO 20, I mean RAO", "action;none;LAO or RAO?"),
    ("LAO 30 cranial 20", "action;none;One axis at a time: LAO/RAO or cranial/caudal?"),
    ("back thirty", "action;none;Back along which axis, and which way?"),
    ("rotate thirty degrees LAO and take a shot, no, RAO", "action;none;LAO or RAO?"),
    # An angle with no verb and no direction names no axis (mis-heard "thirty degrees RAO", "tilt ten
    # degrees caudal"); two translation axes in one clause (mis-heard "lower it one centimeter").
    ("thirty degrees on the", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("table ten degrees", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("table ten degrees gallbladder", "action;none;Which way? (heard a move and the gallbladder)"),
    ("give me thirty degrees go", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("minus 30 degrees", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("back 30 degrees", "action;none;Back along which axis, and which way?"),
    # A direction of another axis is no direction of this one (mis-heard "20 degrees of cranial tilt").
    ("give me twenty degrees up three mil to", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("tilt ten degrees left", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("rotate 30 degrees up", "action;none;Which way: LAO, RAO, cranial or caudal?"),
    ("lower right one centimeter", "action;none;One axis at a time: patient's left/right or up/down?"),
    ("pan fifteen millimeters to the feet of the patient's right",
     "action;none;One axis at a time: patient's left/right or head/feet?"),
    ("move up toward the head 1 cm", "action;none;One axis at a time: head/feet or up/down?"),
    # Anatomy inside a move is a mis-heard direction or verb (heard for "tilt 10 degrees caudal", "lower it").
    ("roll thirty degrees r a o and tilt ten degrees gallbladder",
     "action;none;Which way? (heard a move and the gallbladder)"),
    ("lumber right one centimeters", "action;none;Which way? (heard a move and the lumbar vertebrae)"),
    # The letters of an oblique that do not form one (mis-heard "go 10 degrees LAO"): no side, no axis.
    ("tilt ten degrees the o", "action;none;Which oblique: LAO or RAO?"),
    ("rotate a o twenty degrees", "action;none;Which oblique: LAO or RAO?"),
    ("rotate ten degrees l a o", "action;move;primary;10"),
    ("go ten degrees r a o", "action;move;primary;-10"),
    # ... but two axes in sequence are two moves, and "up the table" is the head, not up.
    ("move left then up", "action;move;lateral;10\naction;move;vertical;10"),
    ("shift 1 cm right and then down 5 mm", "action;move;lateral;-10\naction;move;vertical;-5"),
    ("move up the table 3 cm", "action;move;longitudinal;30"),
    ("move down the table 15 millimeters", "action;move;longitudinal;-15"),
    # A translation verb with head/feet slides the table (it tilted cranial 5 degrees before).
    ("move toward the head", "action;move;longitudinal;10"),
    ("tilt toward the head", "action;move;secondary;5"),
])
def test_clinical_numbers_and_signs(text, expected):
    assert format_actions(RuleInterpreter()(text)) == expected


def test_back_reverses_the_last_move():
    context = Context([Move(axis="secondary", amount=-10)])
    assert RuleInterpreter()("back thirty", context) == [Move(axis="secondary", amount=30)]
    # With the unit said too: it was read as LAO 30 (the unit picked the primary axis) before.
    assert RuleInterpreter()("back thirty degrees", context) == [Move(axis="secondary", amount=30)]


@given(st.integers(1, 179), st.sampled_from(["", "minus ", "negative "]),
       st.sampled_from([" degrees", "°", " degree"]), st.sampled_from(["", "please ", "give me ", "go ",
                                                                        "now ", "table "]),
       st.sampled_from(["", " on the", " please", " the", " go"]), st.booleans())
@settings(max_examples=80, deadline=None)
def test_an_angle_without_verb_or_direction_asks_back(n, sign, unit, before, after, in_words):
    # No rotation verb and no direction word: which axis, which way? Never the positive primary default.
    text = f"{before}{sign}{spell(n) if in_words else n}{unit}{after}"
    question = NoAction(question="Which way: LAO, RAO, cranial or caudal?")
    for context in (None, Context([Move(axis="secondary", amount=-10)])):
        assert RuleInterpreter()(text, context) == [question], text


_TRANSLATION_DIRECTIONS = {  # independent of the interpreter's tables: (axis, question name, words)
    "lateral": ("patient's left/right", ("left", "right", "to the left", "to the patient's right")),
    "longitudinal": ("head/feet", ("toward the head", "toward the feet", "inferiorly", "superiorly")),
    "vertical": ("up/down", ("up", "down")),
}
_ORDER = list(_TRANSLATION_DIRECTIONS)


@given(st.permutations(_ORDER), st.data(), st.integers(1, 20),
       st.sampled_from(["move", "shift", "slide", "pan"]))
@settings(max_examples=80, deadline=None)
def test_two_translation_axes_in_one_clause_ask_back_and_in_sequence_move(axes, data, n, verb):
    first, second = axes[:2]
    a = data.draw(st.sampled_from(_TRANSLATION_DIRECTIONS[first][1]))
    b = data.draw(st.sampled_from(_TRANSLATION_DIRECTIONS[second][1]))
    got = RuleInterpreter()(f"{verb} {a} {b} {n} mm")
    names = [_TRANSLATION_DIRECTIONS[x][0] for x in _ORDER if x in (first, second)]
    assert got == [NoAction(question=f"One axis at a time: {names[0]} or {names[1]}?")]
    moves = RuleInterpreter()(f"{verb} {a} {n} mm then {b}")
    assert [m.axis for m in moves] == [first, second] and moves[0].amount == pytest.approx(
        n * (1 if a in ("left", "to the left", "toward the head", "superiorly", "up") else -1))


# A small grammar of clinical move phrases: (axis, +1/-1 direction words, how the amount is said).
_DIRECTIONS = {
    "primary": (("LAO", "to the left"), ("RAO", "to the right")),
    "secondary": (("cranial", "toward the head"), ("caudal", "toward the feet")),
}
_VERBS = {"primary": ("roll over", "rotate", "swing"), "secondary": ("tilt", "angle")}


@st.composite
def angular_phrase(draw):
    axis = draw(st.sampled_from(["primary", "secondary"]))
    sign = draw(st.sampled_from([1, -1]))
    word = draw(st.sampled_from(_DIRECTIONS[axis][0 if sign > 0 else 1]))
    n = draw(st.integers(1, 179 if axis == "primary" else 89))
    # "to the left one" is "the left one" (a pronoun) as much as a number: said in digits there.
    spoken = n != 1 or not word.endswith(("left", "right"))
    said = draw(st.sampled_from([str(n), spell(n), spell(n, clinical=True)] if spoken else [str(n)]))
    unit = draw(st.sampled_from(["", " degrees", "°", " degree"]))
    amount = f"{said}{unit}"
    verb = draw(st.sampled_from(_VERBS[axis]))
    minus = sign > 0 and word in ("LAO", "cranial") and draw(st.booleans())  # "LAO minus thirty" = -30
    if minus:
        text = f"{verb} {word} minus {amount}"
    else:
        text = draw(st.sampled_from([f"{verb} {amount} {word}", f"{verb} {word} {amount}"]))
    return text, Move(axis=axis, amount=(-1 if minus else sign) * n)


@st.composite
def translation_phrase(draw):
    axis, words = draw(st.sampled_from([
        ("lateral", (("to the left", "toward the patient's left"),
                     ("to the right", "to the patient's right"))),
        ("longitudinal", (("toward the head",), ("toward the feet", "inferiorly"))),
        ("vertical", (("up",), ("down",))),
    ]))
    sign = draw(st.sampled_from([1, -1]))
    word = draw(st.sampled_from(words[0 if sign > 0 else 1]))
    whole = draw(st.integers(1, 20))
    half = draw(st.booleans())
    unit, factor = draw(st.sampled_from([("mm", 1), ("millimetres", 1), ("mil", 1), ("cm", 10),
                                         ("centimetres", 10)]))
    if half:
        said = draw(st.sampled_from([f"{whole}.5", f"{spell(whole)} and a half"]))
    else:
        said = draw(st.sampled_from([str(whole), spell(whole)]))
    verb = draw(st.sampled_from(["move", "shift", "slide"]))
    orders = [f"{verb} {said} {unit} {word}", f"{verb} {word} {said} {unit}"]
    if whole == 1 and word.endswith(("left", "right")):
        orders = orders[:1]  # "to the left one and a half" reads as "the left one" (a pronoun) too
    text = draw(st.sampled_from(orders))
    return text, Move(axis=axis, amount=sign * (whole + 0.5 * half) * factor)


@given(st.one_of(angular_phrase(), translation_phrase()))
@settings(max_examples=150, deadline=None)
def test_generated_clinical_phrases_parse_to_the_said_move(case):
    text, expected = case
    (got,) = RuleInterpreter()(text)
    assert got.axis == expected.axis and got.relative
    assert got.amount == pytest.approx(expected.amount), text


@given(st.sampled_from(["LAO", "RAO"]), st.sampled_from(["RAO", "LAO"]), st.integers(1, 90))
@settings(max_examples=50, deadline=None)
def test_opposite_directions_never_guess(first, second, n):
    got = RuleInterpreter()(f"rotate {first} {spell(n)}, no, {second}")
    if first == second:
        assert got[0].amount == (n if first == "LAO" else -n)
    else:
        assert got == [NoAction(question="LAO or RAO?")]


# ---------------------------------------------------------------------------------- restatement
_SAID = {  # the user's direction words and their sign, per axis (DESIGN §3)
    "primary": ({"lao", "left"}, {"rao", "right"}),
    "secondary": ({"cranial", "cephalad", "head", "up"}, {"caudal", "caudad", "feet", "down"}),
    "lateral": ({"left"}, {"right"}),
    "longitudinal": ({"head", "superior", "superiorly"}, {"feet", "foot", "inferior", "inferiorly"}),
    "vertical": ({"up", "raise", "higher", "lift"}, {"down", "lower", "drop"}),
}
_RESTATED = {"toward LAO": 1, "toward RAO": -1, "toward cranial": 1, "toward caudal": -1,
             "toward the patient's left": 1, "toward the patient's right": -1, "toward the head": 1,
             "toward the feet": -1, "mm up": 1, "mm down": -1}


def _said_sign(text: str, axis: str) -> int | None:
    words = set(re.findall(r"[a-z]+", text.lower()))
    pos, neg = (bool(words & s) for s in _SAID[axis])
    return None if pos == neg else 1 if pos else -1


def _recorder(heard):
    """A confirmation hook that records each description and refuses (so nothing moves)."""
    def confirm(action, description):
        heard.append(description)
        return False
    return confirm


def test_every_corpus_move_is_restated_with_the_sign_the_user_said():
    checked = 0
    for record in load_corpus():
        expected = [a for a in parse_actions(record["expected"]) if isinstance(a, Move) and a.relative]
        if not expected:
            continue
        heard: list[str] = []
        device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(8, 8))
        assistant = Assistant(None, FakeTwin(), device, confirm=_recorder(heard))
        if "context" in record:
            assistant.context = Context(parse_actions(record["context"]))
        assistant(record["text"])
        assert heard, record
        restated = [s for phrase, s in _RESTATED.items() if phrase in heard[0]]
        assert restated == [1 if expected[0].amount > 0 else -1], (record, heard[0])
        said = _said_sign(record["text"], expected[0].axis)
        assert said is None or restated[0] == said, (record, heard[0])
        checked += 1
    assert checked >= 20


def test_confusable_numbers_are_flagged_in_the_restatement():
    heard: list[str] = []
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(8, 8))
    assistant = Assistant(None, FakeTwin(), device, confirm=_recorder(heard))
    assistant("roll over fifty degrees")
    assert heard == ['Rotating 50° toward LAO, to LAO 50. Heard "fifty" (50), not 15: check the number.']
    heard.clear()
    assistant("rotate 20 degrees RAO")
    assert heard == ["Rotating 20° toward RAO, to RAO 20."]

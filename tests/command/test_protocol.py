"""Wire protocol: parsing, formatting, round trips, and the generated instruction text."""

from __future__ import annotations

import re

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from fluorotwin.command import actions
from fluorotwin.command.protocol import (
    PROTOCOL_VERSION,
    ProtocolError,
    format_actions,
    instructions,
    parse_actions,
)

_WORD = st.text(alphabet="abcdefghijklmnopqrstuvwxyzLRT0123456789-'()", min_size=1, max_size=10)
_PROMPTS = st.lists(_WORD, min_size=1, max_size=4).map(" ".join)
_AMOUNTS = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)

_ACTIONS = st.one_of(
    st.builds(actions.Move,
              axis=st.sampled_from(["primary", "secondary", "lateral", "longitudinal", "vertical"]),
              amount=_AMOUNTS, relative=st.booleans()),
    st.just(actions.Acquire()), st.just(actions.Stop()), st.just(actions.Reset()),
    st.just(actions.OpenCollimation()),
    st.builds(actions.Highlight, prompt=_PROMPTS), st.builds(actions.Collimate, prompt=_PROMPTS),
    st.builds(actions.ViewAction, view_name=st.sampled_from(["ap", "lateral", "current"]), prompt=_PROMPTS),
)


def test_paper_wire_examples_parse_to_the_documented_actions():
    text = """action;move;primary;20
action;acquire
action;highlight;liver
action;collimate;lower lumbar vertebrae
action;view;lateral;sacrum
action;view;ap;current"""
    assert parse_actions(text) == [
        actions.Move(axis="primary", amount=20.0, relative=True), actions.Acquire(),
        actions.Highlight(prompt="liver"), actions.Collimate(prompt="lower lumbar vertebrae"),
        actions.ViewAction(view_name="lateral", prompt="sacrum"),
        actions.ViewAction(view_name="ap", prompt="current"),
    ]


def test_absolute_move_uses_leading_equals():
    (move,) = parse_actions("action;move;secondary;=-12.5")
    assert move == actions.Move(axis="secondary", amount=-12.5, relative=False)
    assert format_actions([move]) == "action;move;secondary;=-12.5"
    assert move.unit == "deg" and actions.Move(axis="vertical", amount=1).unit == "mm"


@given(st.lists(_ACTIONS, min_size=1, max_size=6))
def test_round_trip(batch):
    assert parse_actions(format_actions(batch)) == batch


@given(st.lists(_ACTIONS, min_size=1, max_size=6))
def test_round_trip_through_json_adapter(batch):
    assert [actions.ACTION_ADAPTER.validate_python(a.model_dump()) for a in batch] == batch


def test_prose_and_fences_are_ignored_and_keywords_case_insensitive():
    reply = "Sure! Here you go:\n```\n Action;MOVE;Primary;-15 \n- `action;acquire;`\n```\nDone."
    assert parse_actions(reply) == [actions.Move(axis="primary", amount=-15), actions.Acquire()]


@pytest.mark.parametrize(("reply", "pattern"), [
    ("action;move;sideways;20", r"line 1 .*axis: expected one of primary"),
    ("action;move;primary;twenty", r"amount: expected a number"),
    ("action;move;primary;nan", r"amount: expected a finite number"),
    ("action;move;primary", r"move: expected 2 argument"),
    ("action;acquire\naction;fly;away", r"line 2 .*kind: expected one of move"),
    ("action;view;oblique;liver", r"view_name: expected one of ap, lateral, current"),
    ("action;view;ap", r"view: expected 2 argument"),
    ("action;highlight;", r"highlight: expected 1 argument"),
    ("action;collimate; ;", r"collimate: expected 1 argument"),
    ("action;view;;liver", r"view_name: expected one of"),
    ("action;acquire;now", r"acquire: expected 0 argument"),
    ("I'd love to help with that.", r"expected at least one line starting with 'action;'"),
    ("action;none\naction;acquire", r"`action;none` must be the only action"),
])
def test_malformed_replies_name_the_line_and_field(reply, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        parse_actions(reply)


def test_error_carries_line_number():
    with pytest.raises(ProtocolError) as info:
        parse_actions("ok\naction;acquire\naction;move;primary;x")
    assert info.value.line_number == 3 and info.value.line == "action;move;primary;x"


def test_models_validate_fields():
    with pytest.raises(ValidationError, match="prompt"):
        actions.Highlight(prompt="liver;kidney")
    with pytest.raises(ValidationError):
        actions.Move(axis="primary", amount=float("inf"))
    with pytest.raises(ValidationError):
        actions.Acquire(extra=1)
    assert actions.Highlight(prompt="  right \t lung ").prompt == "right lung"
    assert parse_actions("action;none") == [actions.NoAction()]


def test_parse_rejects_non_string():
    with pytest.raises(TypeError, match="text: expected a str"):
        parse_actions(b"action;acquire")


def test_instructions_are_generated_from_the_models_and_examples_parse():
    text = instructions(vocabulary=["liver", "sacrum"])
    assert f"version {PROTOCOL_VERSION}" in text
    for model in actions.ACTION_MODELS:
        assert model.description in text and model.syntax in text
        for _, reply in model.examples:
            parsed = parse_actions(reply)
            assert format_actions(parsed) == reply
    # The paper's instruction for `view` (Methods) survives verbatim, modulo line wrapping.
    squashed = re.sub(r"\s+", " ", text)
    for fragment in ("A `view` action requests a specific view", "action;view;view_name;prompt",
                     "where `view_name={ap|lateral|current}` and `prompt` is derived from the user input "
                     "to be used as a language prompt for a segmentation model",
                     "If no anatomy is specified, use `prompt=current`"):
        assert fragment in squashed
    assert "Known anatomy prompts (prefer these wordings): liver, sacrum." in text
    # Every reply line of every example block parses.
    blocks = re.findall(r"Reply:\n((?:    .*\n?)+)", text)
    assert len(blocks) >= len(actions.ACTION_MODELS) + 3
    for block in blocks:
        parse_actions(block)

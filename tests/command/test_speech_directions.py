"""Wrong-direction cases found on the spoken path (benchmarks/bench_speech.py, docs/speech.md), pinned."""

from __future__ import annotations

import pytest

from fluorotwin.command.actions import Move
from fluorotwin.command.interpreters import Context
from fluorotwin.command.rules import RuleInterpreter


@pytest.mark.parametrize(("text", "last", "expected"), [
    # Read as LAO 10 after RAO 20 (a reversed sign): a repeat keeps the last move's way.
    ("another ten degrees", Move(axis="primary", amount=-20.0), Move(axis="primary", amount=-10.0)),
    ("rotate another ten degrees", Move(axis="primary", amount=-20.0), Move(axis="primary", amount=-10.0)),
    ("another five degrees", Move(axis="secondary", amount=-10.0), Move(axis="secondary", amount=-5.0)),
    # A direction said with the repeat wins; a verb of the other axis is not a repeat.
    ("another ten degrees LAO", Move(axis="primary", amount=-20.0), Move(axis="primary", amount=10.0)),
    ("tilt another ten degrees", Move(axis="primary", amount=-20.0), Move(axis="secondary", amount=10.0)),
])
def test_repeated_moves_keep_their_direction(text, last, expected):
    assert RuleInterpreter()(text, Context([last])) == [expected]

"""Text helpers: Unicode folding, the one stop vocabulary, number words, confusable numbers, echo."""

from __future__ import annotations

import pytest

from fluorotwin.command.actions import Stop
from fluorotwin.command.text import STOP_WORDS, confusable_numbers, echo, fold, says_stop, tokens


def test_fold_handles_full_width_case_and_accents():
    assert fold("ＳＴＯＰ") == "stop" and fold("Stóp") == "stop" and fold("CRÂNIAL") == "cranial"


@pytest.mark.parametrize("word", STOP_WORDS)
def test_every_stop_word_stops_inside_a_sentence(word):
    assert says_stop(f"okay, {word.upper()} right now please")


@pytest.mark.parametrize("text", ["stopcock open", "a nonstop day", "the waiter", "take a shot",
                                  "rotate about 20 degrees", "hold the retractor", "how are you"])
def test_not_a_stop(text):
    assert not says_stop(text)


def test_stop_vocabulary_is_the_one_in_the_instruction_text():
    assert all(f"'{w}'" in Stop.description for w in STOP_WORDS)


@pytest.mark.parametrize(("spoken", "value"), [
    ("one twenty", "120"), ("one twenty five", "125"), ("two and a half", "2.5"), ("one point five", "1.5"),
    ("a hundred and ten", "110"), ("twenty", "20"), ("seven point two five", "7.25"),
])
def test_number_words(spoken, value):
    assert tokens(f"rotate {spoken} degrees") == ["rotate", value, "degrees"]


def test_signs_and_units_are_kept():
    assert tokens("minus 30 mil") == ["minus", "30", "mm"]
    assert tokens("-2.5 centimetres") == ["minus", "2.5", "cm"]


def test_confusable_numbers():
    assert confusable_numbers("roll over FIFTEEN degrees and tilt thirty") == [("fifteen", 15, 50),
                                                                              ("thirty", 30, 13)]
    assert confusable_numbers("rotate 15 degrees") == []


def test_echo_cuts_and_notes_the_length():
    assert echo("short") == "'short'"
    long = echo("x" * 300_000)
    assert len(long) < 250 and long.endswith("… (300000 characters)")
    assert echo("a sentence", quote=False) == "a sentence"

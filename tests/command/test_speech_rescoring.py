"""Speech: spoken forms, grammar templates from phrases, and the n-best re-scoring (no audio needed)."""

from __future__ import annotations

import pytest

from fluorotwin.command.actions import Acquire, Move
from fluorotwin.command.interpreters import Context
from fluorotwin.command.rules import RuleInterpreter
from fluorotwin.command.speech import choose_transcript, command_grammar, phrase_templates, spoken_words
from fluorotwin.command.text import tokens


@pytest.mark.parametrize(("written", "said"), [
    ("Roll 30° RAO", "roll thirty degrees r a o"),
    ("Give me an AP of L4", "give me an a p of l four"),
    ("Rotate to 120", "rotate to one twenty"),
    ("Move 2.5 cm toward the feet", "move two point five centimeters toward the feet"),
    ("Pan 15mm to the patient's left", "pan fifteen millimeters to the patient's left"),
    ("Identify the T12 vertebra", "identify the t twelve vertebra"),
])
def test_spoken_words_are_what_a_speaker_says(written, said):
    assert " ".join(spoken_words(written)) == said


@pytest.mark.parametrize("written", ["Roll 30 degrees RAO", "Rotate to 120", "Tilt 45 caudal", "LAO 105"])
def test_spoken_numbers_read_back_as_the_written_ones(written):
    # The rule interpreter's number words invert the spoken form: what is said means what was written.
    assert tokens(" ".join(spoken_words(written))) == tokens(written)


def test_templates_generalize_anatomy_numbers_and_directions():
    templates, wordings = phrase_templates(["Roll 45 degrees to the right", "Show me the lumbar spine",
                                            "Take another one", "Collimate to L3 through L5"])
    assert templates == ["collimate to <anatomy> through <anatomy>", "roll <number> degrees to the <side>",
                         "show me the <anatomy>", "take another one"]  # "another one" is no number
    assert wordings == ["l five", "l three", "lumbar spine"]
    grammar = command_grammar(["liver"], phrases=["Roll 45 degrees to the right"])
    assert "<template> = ( roll <number> degrees to the <side> );" in grammar
    assert "<side> = " in grammar and "| <template> )" in grammar
    # Without phrases, no template rule (the grammar of the vocabulary alone).
    assert "<template>" not in command_grammar(["liver"])


def test_templates_with_unpronounceable_words_are_left_out():
    grammar = command_grammar(["liver"], known_words={"show", "me", "the", "liver"},
                              phrases=["show me the liver", "zap the liver"])
    assert "( show me the <anatomy> )" in grammar and "zap" not in grammar


def test_a_hypothesis_that_is_a_command_beats_a_better_scored_one_that_is_not():
    rules = RuleInterpreter()
    assert choose_transcript(["the pass me", "take a shot"], rules) == "take a shot"
    assert rules(choose_transcript(["the pass me", "take a shot"], rules)) == [Acquire()]
    # The first command wins, not the longest; nothing readable keeps the best-scored hypothesis.
    assert choose_transcript(["roll over thirty degrees", "roll over thirteen degrees"], rules) == \
        "roll over thirty degrees"
    assert choose_transcript(["thanks", "thank you"], rules) == "thanks"
    assert choose_transcript([], rules) == ""


def test_a_stop_near_the_top_wins_and_deeper_ones_are_no_command():
    rules = RuleInterpreter()
    assert choose_transcript(["rotate thirty degrees", "stop"], rules) == "stop"
    assert choose_transcript(["the pass", "halt"], rules) == "halt"
    # Deep in the list a stop word is mostly a mis-heard number ("move freeze centimeters"): it neither
    # stops nor is taken as the command around it; the next command is.
    hypotheses = ["move three centimeters toward the head", "move three centimeters", "move freeze"]
    assert choose_transcript(hypotheses, rules) == hypotheses[0]
    deep = ["the pass", "a pass", "move freeze", "take a shot"]
    assert choose_transcript(deep, rules, command_depth=None) == "take a shot"
    # stop_depth=None: a stop anywhere wins (the earlier default).
    assert choose_transcript(deep, rules, stop_depth=None) == "move freeze"


def test_commands_are_read_from_the_best_hypotheses_only():
    rules = RuleInterpreter()
    hypotheses = ["the pass me", "a pass me", "take a shot"]
    assert choose_transcript(hypotheses, rules) == "the pass me"  # COMMAND_DEPTH = 2
    assert choose_transcript(hypotheses, rules, command_depth=3) == "take a shot"
    assert choose_transcript(hypotheses, rules, command_depth=None) == "take a shot"
    assert choose_transcript(["rotate thirty degrees", "stop"], rules, stop_depth=1) == \
        "rotate thirty degrees"


def test_rescoring_reads_references_in_the_context():
    # "another ten degrees" is a command only with an earlier move to repeat.
    rules = RuleInterpreter()
    hypotheses = ["and other ten", "another ten degrees"]  # after RAO 20: RAO 10 more
    context = Context([Move(axis="primary", amount=-20.0)])
    heard = choose_transcript(hypotheses, rules, context)
    assert heard == "another ten degrees" and rules(heard, context) == [Move(axis="primary", amount=-10.0)]


def test_rescoring_checks_its_input():
    with pytest.raises(TypeError, match="hypotheses: expected a sequence of str"):
        choose_transcript("take a shot", RuleInterpreter())
    with pytest.raises(ValueError, match="stop_depth: expected an int >= 1 or None, got 0"):
        choose_transcript(["take a shot"], RuleInterpreter(), stop_depth=0)
    with pytest.raises(ValueError, match="command_depth: expected an int >= 1 or None, got True"):
        choose_transcript(["take a shot"], RuleInterpreter(), command_depth=True)

"""Speech: the command language model (sentences, ARPA text) and the transcriber's options, no audio."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from fluorotwin.command.speech import SPEECH_PROMPTS, language_model_sentences, spoken_words

CORPUS = Path(__file__).parents[1] / "data" / "command_corpus.jsonl"


def _split() -> tuple[list[str], list[str]]:
    """(training, held-out) phrases of the typed corpus, split as benchmarks/bench_speech.py splits them."""
    texts = [json.loads(line)["text"] for line in CORPUS.read_text().splitlines() if line.strip()]
    return [t for i, t in enumerate(texts) if i % 4 != 3], [t for i, t in enumerate(texts) if i % 4 == 3]


def _said(n: int) -> str:
    return " ".join(spoken_words(str(n)))


@pytest.fixture(scope="module")
def sentences() -> list[str]:
    return language_model_sentences(_split()[0])


def test_sentences_hold_every_training_phrase_and_class_member(sentences):
    said = set(sentences)
    assert {" ".join(spoken_words(p)) for p in _split()[0]} <= said
    text = "\n".join(f" {s} " for s in sentences)
    # Every number 0..360, as spoken_words says it, stands whole in a sentence.
    for n in range(361):
        assert f" {_said(n)} " in text, n
    for prompt in SPEECH_PROMPTS:
        assert f" the {' '.join(spoken_words(prompt))} \n" in text, prompt
    for direction in ("l a o", "r a o", "cranial", "caudal", "left", "right", "up", "down"):
        assert f" {direction} " in text, direction


def test_held_out_words_said_by_the_vocabulary_are_in_the_sentences(sentences):
    # A held-out phrasing made of vocabulary words has them all in the model, whatever their order:
    # "thirty degrees r a o" reuses a number, a unit and an oblique; "display" and "identify" are cues of
    # the interpreter that no training phrase uses.
    words = {w for s in sentences for w in s.split()}
    for text in ("thirty degrees RAO", "Show the lungs", "Lower it 1 cm", "Find the T12 vertebra",
                 "Go 20 RAO", "tilt negative ten degrees", "LAO minus 30", "back 30", "Rotate 345 degrees",
                 "Display the lungs", "Identify the T12 vertebra", "Park the C-arm", "Expose"):
        assert set(spoken_words(text)) <= words, text


def test_every_cue_word_of_the_interpreter_can_be_heard():
    # A word the rules read but the model cannot say is a command no speaker can give: every word of
    # every cue phrase of RuleInterpreter (as said: "xray" is "x ray") is a word of the vocabulary-only
    # sentences, verbs and directions included.
    from fluorotwin.command.rules import CUE_PHRASES

    words = {w for s in language_model_sentences(()) for w in s.split()}
    said = {w for cues in CUE_PHRASES.values() for cue in cues for w in spoken_words(cue)}
    assert said - words == set()
    for word in ("display", "identify", "park", "expose", "orbit", "spin", "lift", "higher", "inferiorly"):
        assert word in said, word  # the cue table holds what the rules read (not a vacuous check)


def test_every_direction_and_unit_of_the_move_forms_stands_in_a_sentence():
    # The round robin over the move forms skipped some: "caudally" was in no sentence, and a spoken
    # "tilt five degrees caudally" came out "tilt five degrees go oblique" (caudal done cranial).
    text = "\n".join(f" {s} " for s in language_model_sentences(()))
    for phrase in ("caudally", "cranially", "right anterior oblique", "left anterior oblique",
                   "to the patient's left", "to the patient's right", "superiorly", "inferiorly",
                   "degree", "degrees", "millimetres", "centimetres", "mil"):
        assert f" {phrase} " in text, phrase


def test_templates_are_filled_with_the_amounts_commonly_said():
    # Filled from 0, 1, 2, ... the templates of one example made "rotate fourteen degrees" likelier than
    # "rotate forty degrees": spoken "rotate forty degrees l a o" was heard "fourteen" in all 8 conditions
    # of the dev split.
    sentences = language_model_sentences(["Rotate 30 degrees LAO"])
    count = {n: sum(s.startswith(f"rotate {n} degrees ") for s in sentences) for n in ("forty", "fourteen")}
    assert count["forty"] > count["fourteen"]


def test_the_words_the_rules_read_outside_their_cues_can_be_heard():
    # Axis names, absolute and levelling moves, and the device ("set the primary angle to 20 degrees",
    # "level the tilt", "reset the C-arm") are read by RuleInterpreter but are no cue phrase of it.
    from fluorotwin.command.rules import RuleInterpreter

    sentences = set(language_model_sentences(()))
    words = {w for s in sentences for w in s.split()}
    for text in ("Set the primary angle to 20 degrees", "set the secondary angle to 10 degrees",
                 "Level the tilt", "straighten the tilt", "Reset the C-arm"):
        assert set(spoken_words(text)) <= words, text
        assert RuleInterpreter()(text) != RuleInterpreter()("what time is it"), text  # a command


def test_two_structures_and_polite_commands_have_sentences():
    sentences = language_model_sentences(())
    spoken = [" ".join(spoken_words(p)) for p in SPEECH_PROMPTS]
    # Every prompt is the first of two structures in one request once ("show me the liver and the spleen").
    for prompt in spoken:
        assert any(f" the {prompt} and the " in f" {s} " for s in sentences), prompt
    for text in ("x ray please", "take a shot please", "now take a shot", "reset please", "now go home"):
        assert text in sentences, text


def test_sentences_filter_unknown_words_and_are_reproducible():
    known = {"take", "a", "shot", "stop", "show", "me", "the", "liver"}
    kept = language_model_sentences(["take a shot", "zap the liver"], prompts=["liver"], known_words=known)
    assert "take a shot" in kept and "stop" in kept
    assert all(set(s.split()) <= known for s in kept) and not any("zap" in s for s in kept)
    phrase = ["Roll 30 degrees RAO"]
    assert language_model_sentences(phrase) == language_model_sentences(phrase)
    with pytest.raises(TypeError, match="phrases: expected an iterable of str"):
        language_model_sentences([b"take a shot"])


def _arpa_sections(text: str) -> dict[int, list[list[str]]]:
    """{order: rows of words} of an ARPA model, read independently of PocketSphinx."""
    sections: dict[int, list[list[str]]] = {}
    order = None
    for line in text.splitlines():
        header = re.fullmatch(r"\\(\d)-grams:", line.strip())
        if header:
            order = int(header.group(1))
            sections[order] = []
        elif line.strip() in ("\\end\\", "\\data\\"):
            order = None
        elif order is not None and line.strip():
            fields = line.split()
            sections[order].append(fields[1:1 + order])
    return sections


@pytest.fixture(scope="module")
def arpa() -> str:
    pytest.importorskip("pocketsphinx")
    from fluorotwin.command.speech import _EXTRA_WORDS, _dictionary, command_language_model

    return command_language_model(_split()[0], known_words=_dictionary() | set(_EXTRA_WORDS))


def test_language_model_is_a_trigram_arpa_model_over_the_training_words(arpa):
    from fluorotwin.command.speech import _EXTRA_WORDS, _dictionary

    sections = _arpa_sections(arpa)
    counts = {int(n): int(c) for n, c in re.findall(r"^ngram (\d)=(\d+)$", arpa, re.M)}
    assert sorted(sections) == [1, 2, 3] and counts == {n: len(rows) for n, rows in sections.items()}
    unigrams = {row[0] for row in sections[1]}
    assert {"<s>", "</s>"} <= unigrams
    known = _dictionary() | set(_EXTRA_WORDS)
    for phrase in _split()[0]:
        words = spoken_words(phrase)
        if set(words) <= known:
            assert set(words) <= unigrams, phrase
    bigrams = {tuple(row) for row in sections[2]}
    # A held-out order of training words: its number-unit-direction bigrams were generated.
    assert {("thirty", "degrees"), ("degrees", "caudal"), ("a", "o"), ("o", "thirty")} <= bigrams


def test_pocketsphinx_reads_the_model(arpa, tmp_path):
    from pocketsphinx import Config, LogMath, NGramModel

    path = tmp_path / "commands.arpa"
    path.write_text(arpa)
    model = NGramModel(Config(), LogMath(), str(path))
    # A word of the model scores above one that is not in it (the unknown word's floor).
    assert model.prob(["caudal"]) > model.prob(["zygomatic"])


def test_transcriber_checks_its_options():
    pytest.importorskip("pocketsphinx")
    from fluorotwin.command.speech import PocketSphinxTranscriber

    with pytest.raises(ValueError, match="noise_floor: expected a finite number >= 0"):
        PocketSphinxTranscriber(language_model=False, noise_floor=float("nan"))
    with pytest.raises(TypeError, match="language_model: expected a bool or an ARPA string"):
        PocketSphinxTranscriber(language_model=3)
    with pytest.raises(TypeError, match="options: expected a mapping"):
        PocketSphinxTranscriber(language_model=False, options=[("beam", 1e-40)])
    with pytest.raises(ValueError, match="options: 'samprate' is fixed at 16000 Hz"):
        PocketSphinxTranscriber(language_model=False, options={"samprate": 8000})


def test_decoder_options_are_the_defaults_under_the_callers():
    pytest.importorskip("pocketsphinx")
    from fluorotwin.command.speech import DECODER_OPTIONS, PocketSphinxTranscriber

    default = PocketSphinxTranscriber(language_model=False)
    assert default.options == dict(DECODER_OPTIONS) and default._decoder.config["topn"] == 8
    # PocketSphinx's own default is 4 Gaussians per codebook: the transcriber's differs on purpose.
    from pocketsphinx import Config

    assert Config()["topn"] == 4
    tuned = PocketSphinxTranscriber(language_model=False, options={"topn": 4, "wip": 0.2})
    assert tuned.options == {"topn": 4, "wip": 0.2}
    assert tuned._decoder.config["topn"] == 4 and tuned._decoder.config["wip"] == pytest.approx(0.2)
    assert dict(DECODER_OPTIONS) == {"topn": 8}  # the caller's mapping did not change the defaults


def test_noise_floor_is_seeded_and_leaves_the_input_alone():
    pytest.importorskip("pocketsphinx")
    from fluorotwin.command.speech import PocketSphinxTranscriber

    transcriber = PocketSphinxTranscriber(language_model=False, noise_floor=100.0)
    silence = np.zeros(1600, np.int16)
    first, second = transcriber._samples(silence, 16000), transcriber._samples(silence, 16000)
    samples = np.frombuffer(first, np.int16)
    assert first == second and not silence.any()
    assert 80.0 < samples.std() < 120.0  # the floor's standard deviation, within sampling error of 1600

"""Speech: grammar, WAV I/O, and espeak-ng audio -> PocketSphinx -> RuleInterpreter, end to end."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from fluorotwin.command.interpreters import RuleInterpreter
from fluorotwin.command.protocol import parse_actions
from fluorotwin.command.speech import SAMPLE_RATE, Transcriber, command_grammar, read_wav, write_wav

FIXTURES = Path(__file__).parents[1] / "data" / "command_speech"
sys.path.insert(0, str(FIXTURES))
from make_wavs import COMMANDS, slug, synthesize  # noqa: E402


def test_grammar_speaks_levels_and_filters_unknown_words():
    grammar = command_grammar(["l4 vertebra", "rib left 5", "liver", "zygomatic arch"],
                              known_words={"l", "four", "vertebra", "rib", "left", "five", "liver"})
    assert "( l four vertebra )" in grammar and "( rib left five )" in grammar and "( liver )" in grammar
    assert "zygomatic" not in grammar
    assert grammar.startswith("#JSGF V1.0;") and "public <utterance>" in grammar


def test_wav_round_trip_and_resampling(tmp_path):
    tone = (8000 * np.sin(2 * np.pi * 440 * np.arange(22050) / 22050)).astype(np.int16)
    write_wav(tmp_path / "a.wav", tone, sample_rate=22050)
    back = read_wav(tmp_path / "a.wav")
    assert back.dtype == np.int16 and back.shape == (SAMPLE_RATE,)
    # Resampling keeps the tone: its spectrum peaks at 440 Hz (1 Hz bins for a 1 s signal).
    assert int(np.argmax(np.abs(np.fft.rfft(back.astype(np.float64))))) == 440
    with pytest.raises(ValueError, match="audio: expected"):
        write_wav(tmp_path / "b.wav", tone.astype(np.float32))


@pytest.fixture(scope="module")
def transcriber(default_transcriber):
    """The default recognizer, whose language model is the training split of the typed corpus (three of
    the six commands below are held-out phrasings: "center on the heart", "tilt ten degrees caudal",
    "focus in on the lower lumbar vertebrae")."""
    return default_transcriber


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Freshly synthesized WAVs when espeak-ng is installed, else the committed ones."""
    if shutil.which("espeak-ng") is None:
        return FIXTURES
    out = tmp_path_factory.mktemp("speech")
    for text, _ in COMMANDS:
        synthesize(text, out / f"{slug(text)}.wav")
    return out


def test_transcriber_checks_its_input(transcriber):
    assert isinstance(transcriber, Transcriber)
    with pytest.raises(ValueError, match="sample_rate: expected 16000"):
        transcriber(np.zeros(100, np.int16), sample_rate=8000)
    with pytest.raises(ValueError, match="audio: expected"):
        transcriber(np.zeros((2, 100), np.int16))


@pytest.mark.parametrize(("text", "expected"), COMMANDS)
def test_spoken_commands_end_to_end(transcriber, recordings, text, expected):
    heard = transcriber.transcribe_file(recordings / f"{slug(text)}.wav")
    assert RuleInterpreter()(heard) == parse_actions(expected), heard


def _fake_sounddevice(devices: bool) -> object:
    """A stand-in for the `sounddevice` module: an input device or none, 16-bit silence recorded."""
    import types

    module = types.ModuleType("sounddevice")

    class PortAudioError(Exception):
        pass

    def query_devices(kind=None):
        if not devices:
            raise ValueError("No input device matching")
        return {"name": "test microphone", "max_input_channels": 1}

    module.PortAudioError = PortAudioError
    module.query_devices = query_devices
    module.rec = lambda frames, samplerate, channels, dtype: np.zeros((frames, channels), dtype=dtype)
    module.wait = lambda: None
    return module


def test_speech_from_the_microphone_says_clearly_when_there_is_none(tmp_path, monkeypatch, capsys):
    """`fluorotwin command --speech mic` stops with one line naming what is missing: the sounddevice
    package (or PortAudio), or an audio input device; the advice is to pass WAV files."""
    from fluorotwin import cli

    monkeypatch.setitem(sys.modules, "sounddevice", None)  # not installed: importing it fails
    assert cli.main(["command", "--speech", "mic", "--output", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "--speech mic" in err and "fluorotwin[microphone]" in err and "WAV files" in err
    monkeypatch.setitem(sys.modules, "sounddevice", _fake_sounddevice(devices=False))
    assert cli.main(["command", "--speech", "mic", "--output", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "no microphone" in err and "no audio input device" in err and "WAV files" in err


def test_microphone_records_the_asked_seconds_at_16_khz(monkeypatch):
    from fluorotwin.command.speech import record_microphone

    monkeypatch.setitem(sys.modules, "sounddevice", _fake_sounddevice(devices=True))
    audio = record_microphone(0.5)
    assert audio.shape == (SAMPLE_RATE // 2,) and audio.dtype == np.int16
    for bad in (0, -1.0, 61, float("nan"), "2", True):
        with pytest.raises(ValueError, match="seconds"):
            record_microphone(bad)

"""Speech: each call of the transcriber is an utterance of its own (no state from the one before)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fluorotwin.command.speech import read_wav

FIXTURES = Path(__file__).parents[1] / "data" / "command_speech"


def _noisy(samples: np.ndarray, std: float, seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0.0, std, samples.size)
    return np.clip(np.round(samples + noise), -32768, 32767).astype(np.int16)


def test_a_transcript_does_not_depend_on_the_utterance_before(default_transcriber):
    # PocketSphinx's feature extraction carries its noise estimate over from the utterance before: the
    # same audio gave other n-best lists after another utterance until the transcriber reset it.
    wavs = sorted(FIXTURES.glob("*.wav"))
    heard = _noisy(read_wav(wavs[0]), 1500.0, 1)
    first = default_transcriber.hypotheses(heard)
    default_transcriber.hypotheses(read_wav(wavs[1]))  # a clean utterance in between
    after_clean = default_transcriber.hypotheses(heard)
    default_transcriber.hypotheses(_noisy(read_wav(wavs[2]), 4000.0, 2))  # a much noisier one
    after_noisy = default_transcriber.hypotheses(heard)
    assert first and first == after_clean == after_noisy

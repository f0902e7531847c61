"""Speech input (optional extra ``speech``): the `Transcriber` protocol and an offline PocketSphinx one.

`PocketSphinxTranscriber` runs CMU PocketSphinx 5 with the US-English acoustic model and dictionary
that its PyPI package ships (nothing is downloaded at run time). Out of the box its general language
model is poor on command speech (synthesized "take a shot" came out as "do us all"), so by default it
decodes against a JSGF grammar built from the command vocabulary — the verbs and cues of
`RuleInterpreter`, numbers, directions, and the anatomy prompts of `SPEECH_PROMPTS` (digits spelled,
"l4 vertebra" spoken "l four vertebra"). Words missing from the shipped dictionary get pronunciations
from `_EXTRA_WORDS`; prompts with other unknown words are left out of the grammar.

Limits (measured, see tests/data/command_speech/evaluate.py): a grammar forces speech into its
commands, so talk that is not a command can come out as one — keep the confirmation hook on; a loop of
common "chatter" words to absorb such talk made decoding 10-50x slower and was dropped. Phrasings
outside the grammar come out truncated or empty (interpreted as `none`, or a prompt-less command).

Audio is 16 kHz mono 16-bit PCM (`read_wav` resamples other rates).
"""

from __future__ import annotations

import functools
import math
import os
import re
import wave
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

SAMPLE_RATE = 16000

# ARPAbet pronunciations of our words that the shipped cmudict lacks.
_EXTRA_WORDS = {
    "collimate": "K AA L AH M EY T", "collimation": "K AA L AH M EY SH AH N",
    "collimator": "K AA L AH M EY T ER", "fluoro": "F L UH R OW", "sacrum": "S EY K R AH M",
    "sternum": "S T ER N AH M", "clavicles": "K L AE V IH K AH L Z", "femurs": "F IY M ER Z",
    "iliac": "IH L IY AE K", "gluteal": "G L UW T IY AH L", "gluteus": "G L UW T IY AH S",
    "costal": "K AA S T AH L", "scapulae": "S K AE P Y AH L IY", "cartilages": "K AA R T AH L IH JH IH Z",
    "subclavian": "S AH B K L EY V IY AH N", "iliopsoas": "IH L IY OW S OW AH S",
    "medius": "M IY D IY AH S", "minimus": "M IH N IH M AH S", "humeri": "HH Y UW M ER AY",
    "atrial": "EY T R IY AH L", "autochthon": "AO T AA K TH AH N", "autochthons": "AO T AA K TH AH N Z",
    "brachiocephalic": "B R EY K IY OW S AH F AE L IH K",
}

_DIGITS = {"1": "one", "2": "two", "3": "three", "4": "four", "5": "five", "6": "six", "7": "seven",
           "8": "eight", "9": "nine", "10": "ten", "11": "eleven", "12": "twelve"}

# Spoken command phrases per intent, mirroring RuleInterpreter's cues (its tests cover their meaning).
_PHRASES = {
    "highlight": ["show me", "show", "highlight", "where is", "segment", "outline", "find", "locate"],
    "collimate": ["collimate to", "collimate on", "focus in on", "focus on", "cone down to", "zoom in on"],
    "view": ["give me a lateral view of", "give me an a p view of", "give me a view of", "lateral view of",
             "a p view of", "center on", "go to", "move to"],
    "acquire": ["take a shot", "take an image", "take an x ray", "shoot", "fluoro", "acquire an image"],
    "simple": ["stop", "halt", "reset", "go home", "open the collimator", "open the collimation",
               "give me a lateral", "give me an a p", "go to a p", "now collimate to it", "collimate to it",
               "same view of the left one", "same view of the right one", "the other side"],
    "rotate": ["roll over", "rotate", "tilt", "angle", "move", "shift"],
    "direction": ["left", "right", "to the left", "to the right", "cranial", "caudal", "l a o", "r a o",
                  "toward the head", "toward the feet", "up", "down"],
    "unit": ["degrees", "millimeters", "centimeters"],
}
_NUMBERS = ["five", "ten", "fifteen", "twenty", "twenty five", "thirty", "thirty five", "forty",
            "forty five", "fifty", "sixty", "seventy", "eighty", "ninety", "one", "two", "three", "four"]
#: Anatomy of the default grammar: the structures of the paper's tables and the common organs and
#: bones. The whole vocabulary (~230 prompts) makes decoding several times slower and less accurate.
SPEECH_PROMPTS = (
    "liver", "spleen", "heart", "stomach", "pancreas", "gallbladder", "urinary bladder", "colon", "aorta",
    "esophagus", "trachea", "sternum", "sacrum", "pelvis", "spinal cord", "lungs", "left lung",
    "right lung", "kidneys", "left kidney", "right kidney", "ribs", "left ribs", "right ribs",
    "vertebrae", "cervical vertebrae", "thoracic vertebrae", "lumbar vertebrae",
    "upper thoracic vertebrae", "lower thoracic vertebrae", "upper lumbar vertebrae",
    "lower lumbar vertebrae", "l1 vertebra", "l2 vertebra", "l3 vertebra", "l4 vertebra", "l5 vertebra",
    "t11 vertebra", "t12 vertebra", "left femur", "right femur", "left hip", "right hip", "left scapula",
    "right scapula", "left clavicle", "right clavicle", "left lower lobe", "right lower lobe",
)


@runtime_checkable
class Transcriber(Protocol):
    """Speech -> text.

    ``__call__(audio, sample_rate=16000) -> str``: `audio` is (N,) mono samples, int16 PCM or float in
    [-1, 1]; the result is lower-case text (empty when nothing was recognized).
    """

    def __call__(self, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> str: ...


def read_wav(path: str | os.PathLike) -> np.ndarray:
    """(N,) int16 mono samples of a PCM WAV file at 16 kHz (resampled and down-mixed when needed)."""
    with wave.open(str(path)) as f:
        if f.getsampwidth() != 2:
            raise ValueError(f"path: expected 16-bit PCM, got {8 * f.getsampwidth()}-bit in {path}")
        rate, channels = f.getframerate(), f.getnchannels()
        data = np.frombuffer(f.readframes(f.getnframes()), dtype=np.int16).astype(np.float64)
    if channels > 1:
        data = data.reshape(-1, channels).mean(axis=1)
    if rate != SAMPLE_RATE:
        from scipy.signal import resample_poly

        g = math.gcd(SAMPLE_RATE, rate)
        data = resample_poly(data, SAMPLE_RATE // g, rate // g)
    return np.clip(np.round(data), -32768, 32767).astype(np.int16)


def write_wav(path: str | os.PathLike, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> None:
    """Write (N,) int16 mono samples as a PCM WAV file."""
    samples = np.asarray(audio)
    if samples.ndim != 1 or samples.dtype != np.int16:
        raise ValueError(f"audio: expected (N,) int16 samples, got {samples.shape} {samples.dtype}")
    with wave.open(str(path), "wb") as f:
        f.setnchannels(1)
        f.setsampwidth(2)
        f.setframerate(sample_rate)
        f.writeframes(samples.tobytes())


def _spoken(prompt: str) -> str:
    # "l4 vertebra" -> "l four vertebra", "rib left 5" -> "rib left five".
    words = []
    for word in prompt.split():
        level = re.fullmatch(r"([ctls])(\d+)", word)
        if level:
            words += [level.group(1), _DIGITS.get(level.group(2), level.group(2))]
        else:
            words.append(_DIGITS.get(word, word))
    return " ".join(words)


def _alternatives(phrases: Iterable[str]) -> str:
    return " | ".join(f"( {p} )" for p in sorted(set(phrases)))


@functools.lru_cache(maxsize=1)
def _dictionary() -> frozenset[str]:
    from pocketsphinx import get_model_path

    with open(os.path.join(get_model_path(), "en-us", "cmudict-en-us.dict")) as f:
        return frozenset(line.split(maxsplit=1)[0].split("(")[0] for line in f if line.strip())


def command_grammar(prompts: Sequence[str] | None = None, known_words: Iterable[str] | None = None) -> str:
    """The JSGF grammar of spoken commands (see the module docstring).

    Parameters
    ----------
    prompts : sequence of str, optional
        Anatomy prompts; default `SPEECH_PROMPTS` (any of `fluorotwin.anatomy.known_prompts()` work).
    known_words : iterable of str, optional
        Words the recognizer can pronounce; prompts with other words are left out. Default: no filter.

    Returns
    -------
    str
        A JSGF V1.0 grammar whose public rule is ``<utterance>``.
    """
    spoken = sorted({_spoken(p) for p in (SPEECH_PROMPTS if prompts is None else prompts)})
    if known_words is not None:
        known = set(known_words)
        spoken = [p for p in spoken if set(p.split()) <= known]
    rules = {name: _alternatives(phrases) for name, phrases in _PHRASES.items()}
    return "\n".join([
        "#JSGF V1.0;",
        "grammar fluorotwin;",
        "public <utterance> = <command> [ ( and | then | and then ) <command> ];",
        "<command> = [ now ] ( <simple> | <acquire> | <prompted> | <motion> ) [ please ];",
        f"<simple> = {rules['simple']};",
        f"<acquire> = {rules['acquire']};",
        "<prompted> = ( <highlight> | <collimate> | <view> ) [ the ] <anatomy>;",
        f"<highlight> = {rules['highlight']};",
        f"<collimate> = {rules['collimate']};",
        f"<view> = {rules['view']};",
        "<motion> = <rotate> [ <direction> ] [ <number> [ <unit> ] ] [ <direction> ];",
        f"<rotate> = {rules['rotate']};",
        f"<direction> = {rules['direction']};",
        f"<unit> = {rules['unit']};",
        f"<number> = {_alternatives(_NUMBERS)};",
        f"<anatomy> = {_alternatives(spoken)};",
    ]) + "\n"


class PocketSphinxTranscriber:
    """Offline speech recognition with PocketSphinx 5 (optional extra ``speech``).

    Parameters
    ----------
    grammar : bool or str
        True (default): decode against `command_grammar()`; a str: that JSGF grammar; False: the
        shipped general US-English language model.
    prompts : sequence of str, optional
        Anatomy prompts of the default grammar.

    Calls are independent utterances (one `start_utt`/`end_utt` each).
    """

    def __init__(self, grammar: bool | str = True, prompts: Sequence[str] | None = None) -> None:
        try:
            from pocketsphinx import Decoder
        except ImportError:
            raise ImportError("PocketSphinxTranscriber needs pocketsphinx: "
                              "pip install fluorotwin[speech]") from None
        if not isinstance(grammar, bool | str):
            raise TypeError(f"grammar: expected a bool or a JSGF string, got {type(grammar).__name__}")
        self._decoder = Decoder(samprate=SAMPLE_RATE, loglevel="ERROR")
        self.grammar: str | None = None
        if grammar is not False:
            dictionary = _dictionary()
            for word, phones in _EXTRA_WORDS.items():
                if word not in dictionary:
                    self._decoder.add_word(word, phones, False)
            known = dictionary | set(_EXTRA_WORDS)
            text = grammar if isinstance(grammar, str) else command_grammar(prompts, known)
            self._decoder.add_jsgf_string("commands", text)
            self._decoder.activate_search("commands")
            self.grammar = text

    def __repr__(self) -> str:
        return f"PocketSphinxTranscriber(grammar={'custom' if self.grammar else None!r})"

    def __call__(self, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> str:
        """Transcribe one utterance: (N,) int16 PCM or float in [-1, 1], at `sample_rate` Hz."""
        samples = np.asarray(audio)
        if samples.ndim != 1 or samples.size == 0:
            raise ValueError(f"audio: expected (N,) mono samples with N > 0, got shape {samples.shape}")
        if sample_rate != SAMPLE_RATE:
            raise ValueError(f"sample_rate: expected {SAMPLE_RATE} Hz (resample with read_wav), "
                             f"got {sample_rate}")
        if samples.dtype != np.int16:
            if not np.issubdtype(samples.dtype, np.floating) or not np.isfinite(samples).all():
                raise ValueError("audio: expected int16 PCM or finite floats in [-1, 1], "
                                 f"got {samples.dtype}")
            samples = np.clip(np.round(samples * 32767.0), -32768, 32767).astype(np.int16)
        self._decoder.start_utt()
        self._decoder.process_raw(samples.tobytes(), full_utt=True)
        self._decoder.end_utt()
        hypothesis = self._decoder.hyp()
        return hypothesis.hypstr.lower() if hypothesis is not None else ""

    def transcribe_file(self, path: str | os.PathLike) -> str:
        """Transcribe a WAV file (see `read_wav`)."""
        return self(read_wav(Path(path)))


__all__ = ["SAMPLE_RATE", "PocketSphinxTranscriber", "Transcriber", "command_grammar", "read_wav",
           "write_wav"]

"""Interpreters: text (a typed or transcribed utterance) + session context -> actions.

`RuleInterpreter` is the embedded default: no network, no model. `OpenAIInterpreter` asks any server that
speaks the OpenAI chat-completions API (OpenAI, vLLM, llama.cpp server, Ollama) with the instruction text
of `fluorotwin.command.protocol`.

How `RuleInterpreter` reads an utterance
---------------------------------------
1. Normalize: lower case; known speech-to-text errors of our vocabulary are corrected ("column 8" ->
   "collimate", "lumber" -> "lumbar", "sake rum" -> "sacrum", "l a o" -> "lao"); number words become
   digits ("twenty five" -> 25, "a hundred and twenty" -> 120); "30°" -> "30 degrees", "2cm" -> "2 cm";
   misspelled command and anatomy words are corrected by closest match (difflib ratio >= 0.8).
2. Split into clauses at sentence ends (. ? ! ;) and at "and"/"then"; a clause with no command cue of its own
   ("... the liver and the spleen") is joined back to the one before.
3. Per clause, the first matching intent wins, in the order stop > open_collimation > reset > collimate
   > view > highlight > move; an acquire cue ("take a shot", "fluoro", "shoot", "x-ray") adds an
   `acquire` after a move or view in the same clause ("take a lateral shot" = view lateral + acquire).
   `stop` anywhere makes the whole reply `[Stop()]`. No intent at all gives `[NoAction()]`.
4. Anatomy is the longest run of words that `fluorotwin.anatomy.canonical` accepts, reported in its
   canonical wording; an unresolved run is passed on verbatim (the twin then reports the unknown prompt
   with suggestions). References resolve through the `Context`: "it", "that", "there", "same" -> the
   current anatomy; "the left one" / "the other side" -> the current anatomy with its side set or
   mirrored; "same view" -> the last view's orientation. Without a context, a reference becomes the
   protocol's ``current``.
5. Moves: "roll (over)"/"rotate"/LAO/RAO -> primary (patient's left = LAO = +); "tilt"/cranial/caudal ->
   secondary (cranial +); "move/shift/slide" with left/right -> lateral, with head/feet/superior/inferior
   -> longitudinal, up/down/raise/lower -> vertical. Units: degrees for angles, mm for translations (cm
   converted). "to <number>" or "set ... to" is absolute, anything else relative. No number:
   `default_angle` (5 degrees) or `default_translation` (10 mm); "straighten"/"level"/"zero" -> absolute 0.
   A bare amount ("ten more degrees") repeats the axis and direction of the last move in the context.
"""

from __future__ import annotations

import difflib
import functools
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from .. import anatomy
from .actions import (
    CURRENT,
    Acquire,
    Action,
    Collimate,
    Highlight,
    Move,
    NoAction,
    OpenCollimation,
    Reset,
    Stop,
    ViewAction,
)
from .protocol import ProtocolError, format_actions, instructions, parse_actions


# ------------------------------------------------------------------------------------------- context
@dataclass
class Context:
    """What a session has done so far, for resolving references ("collimate to it", "the left one").

    Parameters
    ----------
    history : list of Action
        Executed actions, oldest first, with ``current`` prompts already resolved. The assistant appends
        to it (`record`); interpreters only read it.
    """

    history: list[Action] = field(default_factory=list)

    def record(self, actions: Iterable[Action]) -> None:
        """Append executed actions (prompts should be concrete, not ``current``)."""
        self.history.extend(actions)

    @property
    def current_prompt(self) -> str | None:
        """The anatomy of the most recent highlight/collimate/view with a concrete prompt, or None."""
        for action in reversed(self.history):
            prompt = getattr(action, "prompt", None)
            if prompt is not None and prompt != CURRENT:
                return prompt
        return None

    @property
    def last_view_name(self) -> str | None:
        """The orientation of the most recent view action, or None."""
        for action in reversed(self.history):
            if isinstance(action, ViewAction):
                return action.view_name
        return None

    @property
    def last_move(self) -> Move | None:
        """The most recent relative move, or None."""
        for action in reversed(self.history):
            if isinstance(action, Move) and action.relative:
                return action
        return None


@runtime_checkable
class Interpreter(Protocol):
    """Turns an utterance into actions.

    ``__call__(text, context=None) -> list[Action]``: at least one action, ``[NoAction()]`` for speech
    that is not a command. An interpreter that cannot produce a valid reply raises `InterpreterError`
    (and so causes no device action).
    """

    def __call__(self, text: str, context: Context | None = None) -> list[Action]: ...


class InterpreterError(RuntimeError):
    """An interpreter could not produce a valid reply (network failure, timeout, malformed replies)."""


# ------------------------------------------------------------------------------------ normalization
_NUMBER_WORDS = {
    "zero": 0, "oh": 0, "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7,
    "eight": 8, "nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "thirteen": 13, "fourteen": 14,
    "fifteen": 15, "sixteen": 16, "seventeen": 17, "eighteen": 18, "nineteen": 19, "twenty": 20,
    "thirty": 30, "forty": 40, "fourty": 40, "fifty": 50, "sixty": 60, "seventy": 70, "eighty": 80,
    "ninety": 90,
}

# Phrase-level corrections of speech-to-text errors seen for our vocabulary (regex -> replacement);
# applied before tokenizing. The paper saw "collimate" transcribed as "column 8".
_SPEECH_FIXES: tuple[tuple[str, str], ...] = (
    (r"\bx[\s-]?rays?\b", "xray"),
    (r"\bcolumn[\s-]?(?:8|eight|ate|it|mate|made)\b", "collimate"),
    (r"\b(?:call|cole?|coll?y|collie|kali|cali)[\s-]?(?:a|uh|the)?[\s-]?(?:mate|mates|made)\b", "collimate"),
    (r"\bcollimate?or\b", "collimator"),
    (r"\b(?:sake|sac|sack|say)[\s-]?(?:rum|crum|crumb|rum's)\b", "sacrum"),
    (r"\bsacred\b", "sacrum"),
    (r"\blumber\b", "lumbar"),
    (r"\bverte[\s-]?(?:bray|bree|brae|bra)\b", "vertebrae"),
    (r"\bvertebrates?\b", "vertebrae"),
    (r"\b(left|right) long\b", r"\1 lung"),
    (r"\b(?:high|hi)[\s-]?lights?\b", "highlight"),
    (r"\b(?:flora|floral|floro|fluro|flouro|flur oh|floor oh)\b", "fluoro"),
    (r"\bl\.?\s?a\.?\s?o\b\.?", "lao"),
    (r"\br\.?\s?a\.?\s?o\b\.?", "rao"),
    (r"\ba\.?\s?p\b\.?", "ap"),
    (r"\bp\.?\s?a\b\.?", "ap"),
    (r"\b(?:later all|lateral-?ly)\b", "lateral"),
    (r"\b(?:cordial|cranially|cranium)\b", "cranial"),
    (r"\b(?:caudally|caudle|cottle|coddle)\b", "caudal"),
    (r"\bcentre\b", "center"),
    (r"\bcentered|centred\b", "center"),
    (r"\bmillimet(?:er|re)s?\b", "mm"),
    (r"\bcentimet(?:er|re)s?\b", "cm"),
    (r"\b(?:degree|degs?)\b", "degrees"),
    (r"\bright anterior oblique\b", "rao"),
    (r"\bleft anterior oblique\b", "lao"),
    (r"\banteroposterior|anterior posterior|antero posterior|posteroanterior|frontal\b", "ap"),
)

# Words the command grammar uses. They end anatomy runs, and misspellings are corrected toward them.
_COMMAND_WORDS = frozenset("""
primary secondary stop halt abort freeze cancel wait emergency reset home position default original start park
open collimation collimator collimate uncollimate full field wide remove close cone narrow tighten focus zoom
restrict crop view lateral ap side true current same center line look go bring get give move shift slide
translate pan roll rotate tilt angle swing orbit over lao rao cranial caudal caudad cephalad toward towards
head feet foot superior inferior superiorly inferiorly up down raise lower higher table by to degrees mm cm
more another again show highlight where segment outline display mark point find identify locate visualize
overlay see take shot shoot fluoro acquire xray image picture exposure snap fire radiograph one me us please
now can could you would will i want need let lets let's a an the of on in into at it that this there its
for and then also with bit little slightly some just quickly okay ok so back neutral level straight zero
straighten set make put over onto
""".split())
# Common words that must never be "corrected" toward a command word ("about" is 0.8 from "abort").
_PLAIN_WORDS = frozenset("""
ahead about other others think thing things there their these those where which while would could should
after again before below above under thank thanks great good right left looks look looking fine think
today maybe little point first second third later sorry hello patient doctor nurse drill screw guide
guidewire table there's where's what's that's it's let's please great stable sound sounds hmm okay
primary secondary angle angles mean done part everyone work nice pass
""".split())
_REFERENCE_WORDS = frozenset({"it", "that", "this", "there", "same", "them", "those", "its"})
_MIRROR_WORDS = frozenset({"other", "opposite", "contralateral"})
_RUN_FILLERS = frozenset({"the", "a", "an", "of", "please", "now", "just", "me"})


def _words_to_numbers(tokens: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(tokens):
        word = tokens[i]
        # "the left one", "that one", "take one": 'one' is a pronoun, not a number, after these words.
        if word == "one" and out and out[-1] in {"left", "right", "other", "that", "this", "same", "take",
                                                  "another", "new", "the", "a"}:
            out.append(word)
            i += 1
            continue
        hundred = word in ("a", "one") and i + 1 < len(tokens) and tokens[i + 1] == "hundred"
        if word in _NUMBER_WORDS or hundred:
            value, j = 0, i
            if tokens[j] in ("a", "one") and j + 1 < len(tokens) and tokens[j + 1] == "hundred":
                value, j = 100, j + 2
                if j + 1 < len(tokens) and tokens[j] == "and" and tokens[j + 1] in _NUMBER_WORDS:
                    j += 1
            while j < len(tokens) and tokens[j] in _NUMBER_WORDS:
                step = _NUMBER_WORDS[tokens[j]]
                if value % 100 >= 20 and value % 10 == 0 and step < 10:
                    value += step  # "twenty five"
                elif value % 100 == 0 and (value == 0 or step < 100):
                    if value and step == 0:
                        break
                    value += step
                else:
                    break
                j += 1
                if j < len(tokens) and tokens[j] == "hundred" and value < 10:
                    value *= 100
                    j += 1
                    if j + 1 < len(tokens) and tokens[j] == "and" and tokens[j + 1] in _NUMBER_WORDS:
                        j += 1
            if j > i and tokens[i] == "oh" and value == 0:
                out.append(word)  # "oh" alone is an interjection
                i += 1
                continue
            out.append(str(value))
            i = j
            continue
        out.append(word)
        i += 1
    return out


@functools.lru_cache(maxsize=1)
def _anatomy_words() -> frozenset[str]:
    words: set[str] = set()
    for prompt in anatomy.known_prompts():
        words.update(prompt.split())
    # Synonyms the vocabulary accepts that its canonical prompts do not spell out.
    words.update({"spine", "vertebrae", "vertebra", "shoulder", "blade", "thigh", "collarbone", "breastbone",
                  "backbone", "lumbar", "thoracic", "cervical", "kidneys", "lungs", "ribs", "hips", "bladder",
                  "pelvic", "spinal", "cord", "sacral", "lobe", "upper", "lower", "middle", "gall"})
    return frozenset(w for w in words if not w.isdigit())


@functools.lru_cache(maxsize=1)
def _correctable_words() -> tuple[str, ...]:
    return tuple(sorted((_COMMAND_WORDS | _anatomy_words()) - {"a", "an", "i"}))


@functools.lru_cache(maxsize=4096)
def _correct_word(word: str) -> str:
    if (len(word) < 5 or not word.isalpha() or word in _COMMAND_WORDS or word in _PLAIN_WORDS
            or word in _anatomy_words()):
        return word
    match = difflib.get_close_matches(word, _correctable_words(), n=1, cutoff=0.8)
    return match[0] if match else word


def _normalize(text: str) -> list[str]:
    text = text.lower().replace("°", " degrees ").replace("’", "'")
    text = re.sub(r"\b(where|what|that|it|there|here)'s\b", r"\1 is", text)
    for pattern, replacement in _SPEECH_FIXES:
        text = re.sub(pattern, replacement, text)
    text = re.sub(r"(\d)\s*(degrees|mm|cm|deg)\b", r"\1 \2", text)
    text = re.sub(r"(?<![\w.])-\s*(\d)", r"minus \1", text)
    text = re.sub(r"[?!;]", " | ", text)  # sentence ends split clauses; commas do not ("20 degrees, LAO")
    text = re.sub(r"[^a-z0-9.'=\s|]", " ", text.replace("-", " "))
    text = re.sub(r"(?<!\d)\.|\.(?!\d)", " | ", text)  # sentence stops (not decimal points) split clauses
    tokens = [t.strip("'") for t in text.split()]
    tokens = [t for t in tokens if t]
    tokens = _words_to_numbers(tokens)
    return [_correct_word(t) for t in tokens]


# ------------------------------------------------------------------------------------------- anatomy
@functools.lru_cache(maxsize=8192)
def _canonical(phrase: str) -> str | None:
    try:
        return anatomy.canonical(phrase)
    except ValueError:
        return None


def _anatomy_runs(tokens: list[str]) -> list[list[str]]:
    runs: list[list[str]] = [[]]
    for token in tokens:
        breaker = (token in _COMMAND_WORDS and token not in _anatomy_words() and token not in _RUN_FILLERS
                   and token not in ("and", "to"))
        if breaker or (re.fullmatch(r"[\d.]+", token) and not (runs[-1] and runs[-1][-1] in "ctl")):
            runs.append([])
        else:
            runs[-1].append(token)
    return [r for r in runs if any(t not in _RUN_FILLERS and t not in ("and", "to") for t in r)]


def _find_anatomy(tokens: list[str]) -> tuple[str | None, str | None]:
    """(canonical prompt, raw words) of the best anatomy run: a resolvable one first, the longest first."""
    best_raw: str | None = None
    for run in _anatomy_runs(tokens):
        n = len(run)
        for length in range(n, 0, -1):
            for start in range(n - length + 1):
                span = run[start:start + length]
                if span[0] in _RUN_FILLERS | {"and", "to"} or span[-1] in _RUN_FILLERS | {"and", "to"}:
                    continue
                found = _canonical(" ".join(span))
                if found is not None:
                    return found, " ".join(span)
        words = [t for t in run if t not in _RUN_FILLERS | _REFERENCE_WORDS | _MIRROR_WORDS | {"one", "side"}]
        if words and best_raw is None and not set(words) <= {"left", "right", "and", "to"}:
            best_raw = " ".join(words)
    return None, best_raw


def _with_side(prompt: str, side: str | None) -> str:
    """`prompt` mirrored (side None) or set to `side` ("left"/"right"), in canonical wording if possible."""
    words = prompt.split()
    swap = {"left": "right", "right": "left"}
    if side is None:
        words = [swap.get(w, w) for w in words]
    elif "left" in words or "right" in words:
        words = [side if w in swap else w for w in words]
    else:
        words = [side, *words]
    mirrored = " ".join(words)
    return _canonical(mirrored) or mirrored


# ------------------------------------------------------------------------------------------- intents
def _has(tokens: Sequence[str], *phrases: str) -> bool:
    joined = f" {' '.join(tokens)} "
    return any(f" {p} " in joined for p in phrases)


def _is_stop(t: list[str]) -> bool:
    return _has(t, "stop", "halt", "abort", "freeze", "emergency", "cancel that", "cancel", "hold it", "wait")


def _is_open(t: list[str]) -> bool:
    collimation = _has(t, "collimation", "collimator", "collimate", "shutters", "field")
    return (_has(t, "open") and collimation) or _has(
        t, "full field", "uncollimate", "remove collimation", "remove the collimation", "open up",
        "open it up", "wide open", "no collimation", "open the field", "undo collimation",
        "undo the collimation")


def _is_reset(t: list[str]) -> bool:
    return _has(t, "reset", "home", "default position", "starting position", "start position",
                "original position", "park", "start over")


def _is_collimate(t: list[str]) -> bool:
    return _has(t, "collimate", "collimation", "collimator", "cone down", "cone in", "narrow", "tighten",
                "focus", "zoom in", "zoom on", "zoom to", "close in", "restrict", "crop")


_VIEW_CUES = ("view", "lateral", "ap", "center on", "center over", "center", "line up", "look at",
              "bring up", "get me", "position over", "position on", "go to", "go over", "move to",
              "move over", "take me to", "navigate to", "over the", "projection")


def _view_name(t: list[str], context: Context | None) -> str:
    if _has(t, "lateral", "side view", "side on", "from the side"):
        return "lateral"
    if _has(t, "ap", "front", "straight on"):
        return "ap"
    if _has(t, "same view", "same angle", "same orientation", "same projection") and context is not None:
        return context.last_view_name or "current"
    return "current"


def _is_highlight(t: list[str]) -> bool:
    return _has(t, "show", "highlight", "where", "segment", "outline", "display", "mark", "point out", "find",
                "identify", "locate", "visualize", "overlay", "see")


def _is_acquire(t: list[str]) -> bool:
    return _has(t, "shot", "shoot", "fluoro", "acquire", "xray", "exposure", "snap", "fire", "radiograph",
                "picture", "take an image", "take one", "take another", "another one", "grab an image",
                "get an image", "take the image", "image please", "expose")


_ROTATE = ("roll", "rotate", "swing", "spin", "turn")
_TILT = ("tilt", "angle", "orbit")
_TRANSLATE = ("move", "shift", "slide", "translate", "pan", "bring", "go", "raise", "lower", "drop", "lift")


def _amount(t: list[str]) -> tuple[float | None, str | None, bool]:
    """(amount, unit 'deg'|'mm'|None, absolute) of the first number in a clause."""
    for i, token in enumerate(t):
        if re.fullmatch(r"=?\d+(?:\.\d+)?", token) and not (i and t[i - 1] in "ctl"):
            absolute = token.startswith("=") or (i > 0 and t[i - 1] in ("to", "at")) or _has(t, "set")
            value = float(token.lstrip("="))
            if i > 0 and t[i - 1] in ("minus", "negative"):
                value = -value
            unit = None
            following = t[i + 1:i + 3]
            if following and following[0] == "degrees":
                unit = "deg"
            elif following and following[0] in ("mm", "cm"):
                unit = "mm"
                value *= 10.0 if following[0] == "cm" else 1.0
            return value, unit, absolute
    return None, None, False


def _is_move(t: list[str]) -> bool:
    amount, _, _ = _amount(t)
    return (_has(t, *_ROTATE, *_TILT, "lao", "rao", "primary", "secondary", "cranial", "caudal", "caudad",
                 "cephalad", "raise", "lower it", "lower the", "straighten", "level")
            or (_has(t, *_TRANSLATE) and _has(t, "left", "right", "up", "down", "head", "feet", "foot",
                                              "superior", "inferior", "superiorly", "inferiorly"))
            or (amount is not None and _has(t, "degrees", "mm", "more", "left", "right", "up", "down")))


class RuleInterpreter:
    """The embedded rule-based interpreter (the default): no network, no model.

    Parameters
    ----------
    default_angle : float, degrees
        Step of an angular move with no number ("tilt a bit cranial").
    default_translation : float, mm
        Step of a translation with no number ("move up a little").

    See the module docstring for the grammar. Calls are deterministic and side-effect free.
    """

    def __init__(self, *, default_angle: float = 5.0, default_translation: float = 10.0) -> None:
        for name, value in (("default_angle", default_angle), ("default_translation", default_translation)):
            if not isinstance(value, int | float) or not value > 0:
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        self.default_angle = float(default_angle)
        self.default_translation = float(default_translation)

    def __repr__(self) -> str:
        return (f"RuleInterpreter(default_angle={self.default_angle}, "
                f"default_translation={self.default_translation})")

    def __call__(self, text: str, context: Context | None = None) -> list[Action]:
        """Actions for one utterance (see the module docstring); ``[NoAction()]`` when not a command."""
        if not isinstance(text, str):
            raise TypeError(f"text: expected a str utterance, got {type(text).__name__}")
        if context is not None and not isinstance(context, Context):
            raise TypeError(f"context: expected a Context or None, got {type(context).__name__}")
        tokens = _normalize(text)
        if _is_stop(tokens):
            return [Stop()]
        actions: list[Action] = []
        for clause in self._clauses(tokens):
            actions.extend(self._clause(clause, context, actions))
        return actions or [NoAction()]

    def _has_intent(self, t: list[str]) -> bool:
        return (_is_open(t) or _is_reset(t) or _is_collimate(t) or _has(t, *_VIEW_CUES) or _is_highlight(t)
                or _is_acquire(t) or _is_move(t))

    def _clauses(self, tokens: list[str]) -> list[list[str]]:
        pieces: list[list[str]] = [[]]
        for i, token in enumerate(tokens):
            if token == "|" or token in ("then", "also") or (
                    token == "and" and i + 1 < len(tokens) and tokens[i + 1] != "then"):
                pieces.append([])
            elif token != "and":
                pieces[-1].append(token)
        clauses: list[list[str]] = []
        for piece in pieces:
            if not piece:
                continue
            if clauses and not self._has_intent(piece):
                clauses[-1] = [*clauses[-1], "and", *piece]  # "the liver and the spleen"
            else:
                clauses.append(piece)
        return clauses

    def _prompt(self, t: list[str], context: Context | None) -> str:
        found, raw = _find_anatomy(t)
        side = ("left" if _has(t, "left one", "left side") else
                "right" if _has(t, "right one", "right side") else None)
        mirror = any(w in _MIRROR_WORDS for w in t)
        current = context.current_prompt if context is not None else None
        if found is None and (side or mirror):
            return _with_side(current, side) if current else CURRENT
        if found is not None:
            sided = set(found.split()) & {"left", "right"}
            hint = "left" if _has(t, "on the left") else "right" if _has(t, "on the right") else None
            return _with_side(found, hint) if hint and not sided else found
        if raw is not None and not set(raw.split()) <= _REFERENCE_WORDS:
            return raw
        return current or CURRENT

    def _clause(self, t: list[str], context: Context | None, so_far: list[Action]) -> list[Action]:
        # References inside one utterance ("highlight the liver and collimate to it") see earlier actions.
        local = Context([*(context.history if context else []), *so_far]) if (context or so_far) else None
        if _is_open(t):
            return [OpenCollimation()]
        if _is_reset(t):
            return [Reset()]
        if _is_collimate(t):
            return [Collimate(prompt=self._prompt(t, local))]
        acquire = [Acquire()] if _is_acquire(t) else []
        found, _ = _find_anatomy(t)
        view_cue = _has(t, *_VIEW_CUES) and not (_is_move(t) and _amount(t)[0] is not None)
        if view_cue and (found is not None or _has(t, "view", "lateral", "ap", "center", "projection")
                         or any(w in _REFERENCE_WORDS | _MIRROR_WORDS for w in t)):
            return [ViewAction(view_name=_view_name(t, local), prompt=self._prompt(t, local)), *acquire]
        if _is_highlight(t) and not (acquire and found is None):
            return [Highlight(prompt=self._prompt(t, local))]
        if _is_move(t):
            move = self._move(t, local)
            return [move, *acquire] if move is not None else acquire
        if not acquire and local is not None and _has(t, "left one", "right one", "other one", "other side"):
            # "Now the left one": the last anatomy action again, on the named (or the other) side.
            last = next((a for a in reversed(local.history) if hasattr(a, "prompt")), None)
            if last is not None:
                return [last.model_copy(update={"prompt": self._prompt(t, local)})]
        return acquire

    def _move(self, t: list[str], context: Context | None) -> Move | None:
        amount, unit, absolute = _amount(t)
        if _has(t, "straighten", "level", "neutral", "zero") and amount is None:
            amount, absolute = 0.0, True
        left, right = _has(t, "left"), _has(t, "right")
        cranial = _has(t, "cranial", "cephalad", "toward the head", "towards the head", "headward")
        caudal = _has(t, "caudal", "caudad", "toward the feet", "towards the feet", "footward")
        if _has(t, "primary", "secondary"):
            axis = "primary" if _has(t, "primary") else "secondary"
            sign = -1.0 if _has(t, "rao", "right", "caudal", "caudad") else 1.0
        elif _has(t, "lao"):
            axis, sign = "primary", 1.0
        elif _has(t, "rao"):
            axis, sign = "primary", -1.0
        elif unit == "deg" or _has(t, *_ROTATE, *_TILT) or ((cranial or caudal) and unit != "mm"):
            tilt = _has(t, *_TILT) or ((cranial or caudal) and not _has(t, *_ROTATE))
            axis = "secondary" if tilt else "primary"
            if axis == "secondary":
                sign = -1.0 if caudal or _has(t, "down", "feet") else 1.0
            else:
                sign = -1.0 if right else 1.0
        elif left or right:
            axis, sign = "lateral", -1.0 if right else 1.0
        elif cranial or caudal or _has(t, "head", "feet", "foot", "superior", "inferior", "superiorly",
                                       "inferiorly", "up the table", "down the table"):
            axis = "longitudinal"
            down = caudal or _has(t, "feet", "foot", "inferior", "inferiorly", "down the table")
            sign = -1.0 if down else 1.0
        elif _has(t, "up", "raise", "higher", "lift", "down", "lower", "drop"):
            axis, sign = "vertical", -1.0 if _has(t, "down", "lower", "drop") else 1.0
        elif amount is not None and context is not None and context.last_move is not None:
            last = context.last_move
            axis, sign = last.axis, 1.0 if last.amount >= 0 else -1.0
        else:
            return None
        if amount is None:
            amount = self.default_angle if axis in ("primary", "secondary") else self.default_translation
        if absolute:
            value = amount * sign if amount >= 0 else amount
        else:
            value = abs(amount) * sign if amount >= 0 else amount
        return Move(axis=axis, amount=value, relative=not absolute)


# --------------------------------------------------------------------------------------- LLM client
_KEY_ENVIRONMENT = ("FLUOROTWIN_LLM_API_KEY", "OPENAI_API_KEY")


class OpenAIInterpreter:
    """An interpreter backed by any OpenAI-compatible chat-completions endpoint (optional extra ``llm``).

    Parameters
    ----------
    base_url : str
        The API root including its version, e.g. ``https://api.openai.com/v1``, ``http://localhost:8000/v1``
        (vLLM), ``http://localhost:8080/v1`` (llama.cpp server), ``http://localhost:11434/v1`` (Ollama);
        requests go to ``{base_url}/chat/completions``.
    model : str
        Model name as the server knows it.
    api_key : str, optional
        Bearer token. Default: ``$FLUOROTWIN_LLM_API_KEY``, else ``$OPENAI_API_KEY``, else none (local
        servers). The key is sent only in the Authorization header; it never appears in `repr`, logs or
        error messages.
    timeout : float, seconds
        Per-request timeout (connect and read).
    temperature : float
        Sampling temperature (0 = as deterministic as the server allows).
    vocabulary : sequence of str, optional
        Anatomy prompts listed in the instruction text; default `fluorotwin.anatomy.known_prompts()`.
    max_tokens : int
        Reply length limit.

    A reply that fails `parse_actions` is retried once with the parser's error fed back; a second
    failure, a timeout, a transport error or a non-2xx status raises `InterpreterError` — never actions.
    """

    def __init__(self, base_url: str, model: str, api_key: str | None = None, *, timeout: float = 10.0,
                 temperature: float = 0.0, vocabulary: Sequence[str] | None = None,
                 max_tokens: int = 256) -> None:
        if not isinstance(base_url, str) or not re.match(r"https?://", base_url):
            raise ValueError("base_url: expected an http(s) URL such as 'http://localhost:8000/v1', "
                             f"got {base_url!r}")
        if not isinstance(model, str) or not model:
            raise ValueError(f"model: expected a non-empty model name, got {model!r}")
        if not isinstance(timeout, int | float) or not timeout > 0:
            raise ValueError(f"timeout: expected a positive number of seconds, got {timeout!r}")
        if not isinstance(max_tokens, int) or max_tokens < 1:
            raise ValueError(f"max_tokens: expected a positive int, got {max_tokens!r}")
        if api_key is not None and not isinstance(api_key, str):
            raise TypeError(f"api_key: expected a str or None, got {type(api_key).__name__}")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.timeout = float(timeout)
        self.temperature = float(temperature)
        self.max_tokens = max_tokens
        key = api_key if api_key is not None else next(
            (os.environ[name] for name in _KEY_ENVIRONMENT if os.environ.get(name)), None)
        self.__key = key
        words = anatomy.known_prompts() if vocabulary is None else list(vocabulary)
        self.system_prompt = instructions(words)

    def __repr__(self) -> str:
        return (f"OpenAIInterpreter(base_url={self.base_url!r}, model={self.model!r}, "
                f"api_key={'<set>' if self.__key else None}, timeout={self.timeout})")

    def _post(self, messages: list[dict[str, str]]) -> str:
        try:
            import httpx
        except ImportError:
            raise ImportError("OpenAIInterpreter needs httpx: pip install fluorotwin[llm]") from None
        headers = {"Content-Type": "application/json"}
        if self.__key:
            headers["Authorization"] = f"Bearer {self.__key}"
        body = {"model": self.model, "messages": messages, "temperature": self.temperature,
                "max_tokens": self.max_tokens}
        url = f"{self.base_url}/chat/completions"
        try:
            response = httpx.post(url, json=body, headers=headers, timeout=self.timeout)
        except httpx.TimeoutException:
            raise InterpreterError(f"LLM request to {url} timed out after {self.timeout:g} s") from None
        except httpx.HTTPError as error:
            raise InterpreterError(f"LLM request to {url} failed: {type(error).__name__}") from None
        if response.status_code // 100 != 2:
            raise InterpreterError(f"LLM server {url} answered HTTP {response.status_code}: "
                                   f"{response.text[:200]!r}")
        try:
            content = response.json()["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise InterpreterError(f"LLM server {url} sent no chat completion: "
                                   f"{response.text[:200]!r}") from None
        if not isinstance(content, str):
            raise InterpreterError(f"LLM server {url} sent a non-text message content: {content!r}")
        return content

    def __call__(self, text: str, context: Context | None = None) -> list[Action]:
        """Actions for one utterance; raises `InterpreterError` instead of returning unvalidated ones."""
        if not isinstance(text, str):
            raise TypeError(f"text: expected a str utterance, got {type(text).__name__}")
        user = text
        if context is not None and context.current_prompt is not None:
            user = (f"(Session: the current anatomy is '{context.current_prompt}'; the last actions were:\n"
                    f"{format_actions(context.history[-3:])})\n{text}")
        messages = [{"role": "system", "content": self.system_prompt}, {"role": "user", "content": user}]
        reply = self._post(messages)
        try:
            return parse_actions(reply)
        except ProtocolError as error:
            messages += [{"role": "assistant", "content": reply},
                         {"role": "user", "content": f"Your reply did not follow the protocol: {error}. "
                                                     "Reply again with action lines only."}]
        second = self._post(messages)
        try:
            return parse_actions(second)
        except ProtocolError as error:
            raise InterpreterError("LLM reply malformed twice; no action taken. "
                                   f"Last error: {error}") from None


__all__ = ["Context", "Interpreter", "InterpreterError", "OpenAIInterpreter", "RuleInterpreter"]

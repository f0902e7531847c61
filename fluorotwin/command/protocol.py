"""The wire protocol between an interpreter (an LLM, or the embedded rules) and the assistant.

One action per line, fields separated by ``;`` (the format of Killeen et al.)::

    action;move;primary;20          move the primary angle BY +20 degrees (relative, the default)
    action;move;primary;=20         move the primary angle TO +20 degrees (absolute: a leading '=')
    action;acquire
    action;stop
    action;reset
    action;open_collimation         open the collimator (closing onto anatomy is `collimate`)
    action;highlight;liver
    action;collimate;lower lumbar vertebrae
    action;view;lateral;sacrum
    action;view;ap;current          `current` = the anatomy the session is about
    action;suggest;left kidney      advise the next shot of an anatomy (a message; nothing moves)
    action;none                     not a command; must be alone in its reply
    action;none;LAO or RAO?         an ambiguous command: nothing runs, the question is asked back

Parsing is strict about `action;` lines — a malformed one raises `ProtocolError` naming the line and the
field — and tolerant of everything else: LLM replies often wrap the actions in prose or code fences, so
lines that do not start with ``action;`` are ignored. A reply with no action line at all is an error
(an explicit ``action;none`` is the way to say "no command"). Keywords (``action``, the kind, the axis,
the view name) are case-insensitive; prompts keep their case with whitespace collapsed; trailing empty
fields (``action;acquire;``) are tolerated.

The LLM instruction text is generated from the action models (`instructions()`), so the models in
`fluorotwin.command.actions` are the one source of truth; `PROTOCOL_VERSION` changes whenever the wire
format or the instruction text changes meaning.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import get_args

from pydantic import ValidationError

from .actions import ACTION_MODELS, Action, Move, NoAction, ViewAction, _Action
from .text import echo

#: Version of the wire format and instruction text; bump on any change of meaning.
PROTOCOL_VERSION = "1.2"  # 1.1: `action;none;question`; 1.2: `action;suggest;prompt`

_PREFIX = "action;"
_MODELS = {model.model_fields["kind"].default: model for model in ACTION_MODELS}
_KINDS = tuple(_MODELS)
# Kinds whose only field is `kind`; `none` takes an optional question, so it is not among them.
_NO_ARGUMENTS = frozenset(k for k, m in _MODELS.items() if set(m.model_fields) == {"kind"})
_AXES = get_args(Move.model_fields["axis"].annotation)
_VIEW_NAMES = get_args(ViewAction.model_fields["view_name"].annotation)

#: Multi-action worked examples appended to the per-action ones.
_SEQUENCE_EXAMPLES: tuple[tuple[str, str], ...] = (
    ("Roll over 30 degrees and take a shot", "action;move;primary;30\naction;acquire"),
    ("Give me an AP of the pelvis and shoot", "action;view;ap;pelvis\naction;acquire"),
    ("Where's the left kidney? Collimate to it.",
     "action;highlight;left kidney\naction;collimate;left kidney"),
)


class ProtocolError(ValueError):
    """A reply that does not follow the protocol.

    Attributes
    ----------
    line_number : int or None
        1-based line of the reply at fault (None when the reply as a whole is at fault).
    line : str or None
        That line's text.
    """

    def __init__(self, message: str, line_number: int | None = None, line: str | None = None) -> None:
        super().__init__(message)
        self.line_number = line_number
        self.line = line


def _clean(line: str) -> str:
    # Markdown inline code and list bullets are common LLM wrapping around otherwise valid lines.
    text = line.strip().strip("`").strip()
    if text[:2] in ("- ", "* "):
        text = text[2:].strip().strip("`").strip()
    return text


def _parse_amount(field: str) -> tuple[float, bool]:
    text = field.strip()
    relative = not text.startswith("=")
    if not relative:
        text = text[1:].strip()
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"amount: expected a number ('=number' for absolute), got {echo(field)}") from None
    if not math.isfinite(value):
        raise ValueError(f"amount: expected a finite number, got {echo(field)}")
    return value, relative


def _parse_line(line: str) -> Action:
    fields = [f.strip() for f in line.split(";")]
    while len(fields) > 2 and fields[-1] == "":
        fields.pop()
    kind = fields[1].lower()
    args = fields[2:]
    if kind not in _KINDS:
        raise ValueError(f"kind: expected one of {', '.join(_KINDS)}, got {echo(fields[1])}")

    def arity(names: Sequence[str]) -> None:
        if len(args) != len(names):
            expected = ";".join(["action", kind, *names])
            raise ValueError(f"{kind}: expected {len(names)} argument(s) as {expected!r}, got {len(args)}")

    if kind in _NO_ARGUMENTS:
        arity(())
        return _MODELS[kind]()
    if kind == "none":
        if len(args) > 1:
            raise ValueError("none: expected 'action;none' or 'action;none;question', "
                             f"got {len(args)} arguments")
        return NoAction(question=args[0] if args else None)
    if kind == "move":
        arity(("axis", "amount"))
        axis = args[0].lower()
        if axis not in _AXES:
            raise ValueError(f"axis: expected one of {', '.join(_AXES)}, got {echo(args[0])}")
        amount, relative = _parse_amount(args[1])
        return Move(axis=axis, amount=amount, relative=relative)
    if kind == "view":
        arity(("view_name", "prompt"))
        view_name = args[0].lower()
        if view_name not in _VIEW_NAMES:
            raise ValueError(f"view_name: expected one of {', '.join(_VIEW_NAMES)}, got {echo(args[0])}")
        return ViewAction(view_name=view_name, prompt=args[1])
    arity(("prompt",))
    return _MODELS[kind](prompt=args[0])  # highlight, collimate, suggest


def parse_actions(text: str) -> list[Action]:
    """Parse a protocol reply into actions, in order.

    Parameters
    ----------
    text : str
        The reply; lines not starting with ``action;`` (case-insensitive, after stripping whitespace,
        backticks and a ``-``/``*`` bullet) are ignored.

    Returns
    -------
    list of Action
        At least one action; ``[NoAction()]`` for an explicit "not a command".

    Raises
    ------
    ProtocolError
        A malformed ``action;`` line (the message names the line and the field), no action line at all,
        or ``none`` combined with other actions.
    """
    if not isinstance(text, str):
        raise TypeError(f"text: expected a str reply, got {type(text).__name__}")
    actions: list[Action] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = _clean(raw)
        if not line.lower().startswith(_PREFIX):
            continue
        try:
            actions.append(_parse_line(line))
        except ValidationError as error:
            detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in error.errors())
            raise ProtocolError(f"line {number} {echo(line)}: {detail}", number, line) from None
        except ValueError as error:
            raise ProtocolError(f"line {number} {echo(line)}: {error}", number, line) from None
    if not actions:
        raise ProtocolError(f"reply: expected at least one line starting with {_PREFIX!r}, got none in "
                            f"{echo(text)}")
    if len(actions) > 1 and any(isinstance(a, NoAction) for a in actions):
        raise ProtocolError("reply: `action;none` must be the only action of a reply, got it among "
                            f"{len(actions)} actions")
    return actions


def has_stop_line(text: str) -> bool:
    """True when a reply has an ``action;stop`` line, however malformed its other lines are.

    The salvage of a reply that `parse_actions` rejects: a stop must never be lost to a typo elsewhere.
    """
    for raw in text.splitlines():
        fields = [f.strip().lower() for f in _clean(raw).split(";")]
        if len(fields) >= 2 and fields[0] == "action" and fields[1] == "stop":
            return True
    return False


def _format_number(value: float) -> str:
    # Integers print without '.0'; other floats use repr, which round-trips exactly.
    if value == int(value) and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


def format_action(action: _Action) -> str:
    """The wire line of one action (no newline)."""
    if isinstance(action, Move):
        return f"action;move;{action.axis};{'' if action.relative else '='}{_format_number(action.amount)}"
    if "prompt" in type(action).model_fields and not isinstance(action, ViewAction):
        return f"action;{action.kind};{action.prompt}"
    if isinstance(action, ViewAction):
        return f"action;view;{action.view_name};{action.prompt}"
    if isinstance(action, NoAction) and action.question is not None:
        return f"action;none;{action.question}"
    if isinstance(action, _Action):
        return f"action;{action.kind}"
    raise TypeError(f"action: expected an Action model, got {type(action).__name__}")


def format_actions(actions: Iterable[_Action]) -> str:
    """The wire text of actions, one line each; `parse_actions(format_actions(a)) == a`."""
    return "\n".join(format_action(a) for a in actions)


def _section(model: type[_Action]) -> str:
    lines = [model.description, "", f"    {model.syntax}", ""]
    documented = [(name, f.description) for name, f in model.model_fields.items()
                  if name != "kind" and f.description and name != "relative"]
    if documented:
        lines.append("where " + "\n  and ".join(f"`{name}` = {doc}" for name, doc in documented))
        lines.append("")
    for utterance, reply in model.examples:
        lines.append(f'User: "{utterance}"')
        lines.append("Reply:")
        lines.extend(f"    {r}" for r in reply.splitlines())
    return "\n".join(lines)


def instructions(vocabulary: Sequence[str] | None = None) -> str:
    """The system instruction text for an LLM, generated from the action models.

    Parameters
    ----------
    vocabulary : sequence of str, optional
        Anatomy prompts the segmentation model knows well (e.g. `fluorotwin.anatomy.known_prompts()`);
        listed as preferred wordings when given.

    Returns
    -------
    str
        Instructions stating `PROTOCOL_VERSION`, the rules, one section per action with its syntax,
        fields and examples, and multi-action examples.
    """
    parts = [
        f"You control a robotic X-ray C-arm through a text protocol (version {PROTOCOL_VERSION}). "
        "The user speaks to you during an image-guided procedure; their words reach you through speech "
        "recognition and may contain transcription errors (e.g. 'column 8' for 'collimate'). Translate "
        "each utterance into machine-readable actions.",
        "Rules:\n"
        "- Reply ONLY with action lines, one action per line, in the order they should be executed.\n"
        "- Every line starts with `action;` and separates fields with `;`. Never put `;` inside a field.\n"
        "- If the utterance is not a command for you, reply with the single line `action;none`.\n"
        "- Never guess a direction, an axis or an amount: when the user's sign or axis is ambiguous (e.g. "
        "both LAO and RAO said), reply with the single line `action;none;<short question>`.\n"
        "- Anatomy prompts are short lowercase descriptions such as `liver`, `right lung`, "
        "`lower lumbar vertebrae`, `l4 vertebra`.",
    ]
    parts.extend(f"## {model.model_fields['kind'].default}\n\n{_section(model)}" for model in ACTION_MODELS)
    examples = ["## Several actions in one utterance"]
    for utterance, reply in _SEQUENCE_EXAMPLES:
        examples.append(f'User: "{utterance}"\nReply:\n' + "\n".join(f"    {r}" for r in reply.splitlines()))
    parts.append("\n\n".join(examples))
    if vocabulary:
        known = ", ".join(sorted(set(vocabulary)))
        parts.append(f"Known anatomy prompts (prefer these wordings): {known}.")
    return "\n\n".join(parts) + "\n"

"""Interpreters: text (a typed or transcribed utterance) + session context -> actions.

This module holds what every interpreter shares: the `Interpreter` protocol, the session `Context` and
`InterpreterError`. The interpreters themselves live beside it and are re-exported here:

* `RuleInterpreter` (`fluorotwin.command.rules`) — the embedded default: no network, no model;
* `OpenAIInterpreter` (`fluorotwin.command.llm`) — any server that speaks the OpenAI chat-completions
  API (OpenAI, vLLM, llama.cpp server, Ollama), with the instruction text of
  `fluorotwin.command.protocol`.

An interpreter never decides alone whether the device stops: the assistant's own check
(`fluorotwin.command.text.says_stop`) runs on every utterance before any interpreter does.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from .actions import CURRENT, Action, Move, ViewAction

if TYPE_CHECKING:
    from .llm import OpenAIInterpreter
    from .rules import RuleInterpreter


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

    ``__call__(text, context=None) -> list[Action]``: at least one action; ``[NoAction()]`` for speech
    that is not a command, ``[NoAction(question=...)]`` for a command too ambiguous to run ("LAO or
    RAO?"). An interpreter that cannot produce a valid reply raises `InterpreterError` (and so causes
    no device action other than a stop).
    """

    def __call__(self, text: str, context: Context | None = None) -> list[Action]: ...


class InterpreterError(RuntimeError):
    """An interpreter could not produce a valid reply (network failure, timeout, malformed replies)."""


# The interpreters import this module (Context, InterpreterError), so they are re-exported lazily
# (PEP 562): `from fluorotwin.command.interpreters import RuleInterpreter` keeps working.
_LAZY = {"RuleInterpreter": ".rules", "OpenAIInterpreter": ".llm"}


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Context", "Interpreter", "InterpreterError", "OpenAIInterpreter", "RuleInterpreter"]

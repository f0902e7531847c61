"""The assistant: text command -> actions -> digital-twin queries -> device calls -> a readable result.

Safety rules (the issue's, enforced here for every device):

* every action that moves the device or emits radiation (`move`, `view`, `reset`, `acquire`) first
  passes the `confirm` hook; a refusal skips it and the rest of the command;
* a command asking for more than `max_exposures` acquisitions is refused as a whole, before anything runs;
* `stop` always wins: a command containing it only stops the device (no confirmation needed), whatever
  else it asks for;
* an interpreter failure (malformed or unknown LLM reply, timeout) performs no device action at all;
* after a failed step the remaining steps of the command are skipped (no exposure after a failed move).

High-level actions (the paper's): `highlight` = the segmentation of the prompt on the current image
(`Step.overlay`); `collimate` = the twin's 3D box of the prompt, sent as a `Box3D` to devices that
collimate in patient space and as its projection (`Rect`) to the others — re-projected before every
later exposure so the field follows the C-arm — or, with one view only, the 2D rectangle of the
current image (the paper's 2D fallback); `view` = the twin's viewfinding pose (AP, lateral, or the
device's current angles), centred on the prompt.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..geometry.carm import CArmPose
from ..reconstruction import Box3D, Rect
from ..views import View
from .actions import (
    ACTION_MODELS,
    CURRENT,
    DEVICE_KINDS,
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
from .device import CArmDevice, MoveResult
from .interpreters import Context, Interpreter, InterpreterError, RuleInterpreter
from .protocol import ProtocolError, format_action

#: A confirmation hook: (action, description) -> True to go ahead.
Confirm = Callable[[Action, str], bool]


def auto_confirm(action: Action, description: str) -> bool:
    """The simulation's confirmation hook: confirms everything."""
    return True


@dataclass(frozen=True)
class Step:
    """What one action did.

    Attributes
    ----------
    action : Action
        The action as executed (``current`` prompts resolved).
    ok : bool
    message : str
        One readable sentence.
    view : View or None
        The image an `acquire` produced.
    overlay : (H, W) bool tensor or None
        A `highlight`'s segmentation mask on the current image (its pixels).
    pose : CArmPose or None
        The pose after a move/view/reset.
    field : Rect, Box3D or None
        The field sent to the device by a `collimate`.
    """

    action: Action
    ok: bool
    message: str
    view: View | None = None
    overlay: torch.Tensor | None = None
    pose: CArmPose | None = None
    field: Rect | Box3D | None = None


@dataclass(frozen=True)
class Result:
    """The outcome of one command.

    Attributes
    ----------
    text : str
        The command as given.
    actions : tuple of Action
        What the interpreter returned (empty when it failed).
    steps : tuple of Step
        One per executed (or refused) action, in order.
    error : str or None
        Why nothing ran (interpreter failure, exposure budget), else None.
    """

    text: str
    actions: tuple[Action, ...] = ()
    steps: tuple[Step, ...] = ()
    error: str | None = None

    @property
    def ok(self) -> bool:
        """True when the command was understood and every step succeeded."""
        return self.error is None and all(step.ok for step in self.steps)

    @property
    def message(self) -> str:
        """The readable summary: the error, or the steps' messages."""
        if self.error is not None:
            return self.error
        return " ".join(step.message for step in self.steps)

    @property
    def views(self) -> list[View]:
        """Images acquired by this command."""
        return [s.view for s in self.steps if s.view is not None]

    def __str__(self) -> str:
        return self.message


def _angles(pose: CArmPose) -> str:
    alpha = f"{'LAO' if pose.alpha >= 0 else 'RAO'} {abs(pose.alpha):.0f}°"
    beta = f"{'cranial' if pose.beta >= 0 else 'caudal'} {abs(pose.beta):.0f}°"
    return f"{alpha}, {beta}"


@dataclass
class _Collimation:
    prompt: str
    box: Box3D | None  # 3D mode
    views: int


class Assistant:
    """Runs text commands on a digital twin and a C-arm.

    Parameters
    ----------
    interpreter : Interpreter, optional
        Default `RuleInterpreter()`.
    twin : DigitalTwin-like
        ``add(view)``, ``history``, ``current``, ``segment(view, prompts)``, ``localize(prompt)``,
        ``collimation(prompt, camera)``, ``viewfinder(prompt, orientation, preset)``, ``min_separation``.
    device : CArmDevice
    confirm : callable (action, description) -> bool
        Asked before each move/view/reset/acquire; default `auto_confirm` (simulation). A device with a
        physical confirmation button (Loop-X) additionally confirms on its side.
    max_exposures : int
        Most acquisitions one command may trigger.
    margin_mm : float, mm
        Margin added around a structure's 3D box when collimating.
    context : Context, optional
        Session history (a fresh one by default); `Assistant.context` is updated after each command.
    """

    def __init__(self, interpreter: Interpreter | None, twin: Any, device: CArmDevice, *,
                 confirm: Confirm = auto_confirm, max_exposures: int = 1, margin_mm: float = 5.0,
                 context: Context | None = None) -> None:
        self.interpreter = interpreter if interpreter is not None else RuleInterpreter()
        if not callable(self.interpreter):
            raise TypeError(f"interpreter: expected an Interpreter, got {type(interpreter).__name__}")
        for name in ("add", "localize", "collimation", "viewfinder", "segment"):
            if not callable(getattr(twin, name, None)):
                raise TypeError(f"twin: expected a DigitalTwin (missing {name}()), got {type(twin).__name__}")
        if not isinstance(device, CArmDevice):
            raise TypeError(f"device: expected a CArmDevice, got {type(device).__name__}")
        if not callable(confirm):
            raise TypeError(f"confirm: expected a callable (action, description) -> bool, got {confirm!r}")
        if not isinstance(max_exposures, int) or isinstance(max_exposures, bool) or max_exposures < 0:
            raise ValueError(f"max_exposures: expected an int >= 0, got {max_exposures!r}")
        if not (isinstance(margin_mm, int | float) and math.isfinite(margin_mm) and margin_mm >= 0):
            raise ValueError(f"margin_mm: expected a finite length >= 0 mm, got {margin_mm!r}")
        self.twin = twin
        self.device = device
        self.confirm = confirm
        self.max_exposures = max_exposures
        self.margin_mm = float(margin_mm)
        self.context = context if context is not None else Context()
        self._collimation: _Collimation | None = None

    def __repr__(self) -> str:
        return f"Assistant(interpreter={self.interpreter!r}, device={self.device!r})"

    # ------------------------------------------------------------------------------- entry point
    def __call__(self, text: str) -> Result:
        """Interpret and run one command; never raises for a bad command (see `Result.error`)."""
        if not isinstance(text, str):
            raise TypeError(f"text: expected a str command, got {type(text).__name__}")
        try:
            actions = list(self.interpreter(text, self.context))
        except (InterpreterError, ProtocolError) as error:
            return Result(text, error=f"Not understood, nothing done: {error}")
        if not actions or not all(isinstance(a, ACTION_MODELS) for a in actions):
            return Result(text, error="Not understood, nothing done: the interpreter returned no valid "
                                      f"action ({actions!r})")
        if any(isinstance(a, Stop) for a in actions):
            self.device.stop()
            return Result(text, tuple(actions), (Step(Stop(), True, "Stopped."),))
        exposures = sum(isinstance(a, Acquire) for a in actions)
        if exposures > self.max_exposures:
            return Result(text, tuple(actions), error=(
                f"Refused, nothing done: the command asks for {exposures} exposures and one command may "
                f"trigger at most {self.max_exposures}."))
        steps: list[Step] = []
        done: list[Action] = []
        taken = 0
        for i, action in enumerate(actions):
            if isinstance(action, Acquire) and taken >= self.max_exposures:
                steps.append(Step(action, False,
                                  f"Refused: at most {self.max_exposures} exposure(s) per command."))
                break
            step = self._run(action)
            steps.append(step)
            if step.view is not None:
                taken += 1
            if not step.ok:
                if i + 1 < len(actions):
                    skipped = ", ".join(format_action(a) for a in actions[i + 1:])
                    steps.append(Step(actions[i + 1], False, f"Skipped the rest ({skipped})."))
                break
            done.append(step.action)
        self.context.record(done)
        return Result(text, tuple(actions), tuple(steps))

    # ------------------------------------------------------------------------------- steps
    def _confirmed(self, action: Action, description: str) -> bool:
        return action.kind not in DEVICE_KINDS or bool(self.confirm(action, description))

    def _prompt(self, action: Action) -> str | None:
        prompt = action.prompt  # type: ignore[union-attr]
        return self.context.current_prompt if prompt == CURRENT else prompt

    def _run(self, action: Action) -> Step:
        description = format_action(action)
        if not self._confirmed(action, description):
            return Step(action, False, f"Not confirmed: {description} not done.")
        try:
            if isinstance(action, Move):
                return self._move(action)
            if isinstance(action, Acquire):
                return self._acquire(action)
            if isinstance(action, Reset):
                self._collimation = None
                self.device.collimate(None)
                return self._moved(action, self.device.move_to(self.device.home), "Back to the home position")
            if isinstance(action, OpenCollimation):
                self._collimation = None
                self.device.collimate(None)
                return Step(action, True, "Collimation opened to the full field.")
            if isinstance(action, NoAction):
                return Step(action, True, "Not a command; nothing done.")
            if isinstance(action, Highlight | Collimate | ViewAction):
                prompt = self._prompt(action)
                if prompt is None and not isinstance(action, ViewAction):
                    return Step(action, False, "No anatomy named yet: say which structure.")
                if isinstance(action, Highlight):
                    return self._highlight(action.model_copy(update={"prompt": prompt}))
                if isinstance(action, Collimate):
                    return self._collimate(action.model_copy(update={"prompt": prompt}))
                return self._view(action if prompt is None else action.model_copy(update={"prompt": prompt}))
        except ValueError as error:  # unknown anatomy, nothing found, empty reconstruction, bad pose
            return Step(action, False, f"Could not {action.kind}: {error}")
        raise TypeError(f"action: expected an Action model, got {type(action).__name__}")

    def _moved(self, action: Action, result: MoveResult, what: str) -> Step:
        if result.refused:
            return Step(action, False, f"Move {result.reason}.", pose=result.pose)
        note = f" (limit reached, {result.reason})" if result.clipped else ""
        return Step(action, True, f"{what}: {_angles(result.pose)}{note}.", pose=result.pose)

    def _move(self, action: Move) -> Step:
        result = self.device.move(action.axis, action.amount, action.relative)
        unit = "°" if action.unit == "deg" else " mm"
        how = f"by {action.amount:+g}{unit}" if action.relative else f"to {action.amount:g}{unit}"
        return self._moved(action, result, f"Moved {action.axis} {how}")

    def _acquire(self, action: Acquire) -> Step:
        if self._collimation is not None:
            # Keep the field on the structure wherever the C-arm went since `collimate`.
            self.device.collimate(self._field(self._collimation))
        view = self.device.acquire()
        self.twin.add(view)
        pose = view.pose if view.pose is not None else self.device.pose
        dap = view.metadata.get("dap_mgy_cm2")
        dose = f", DAP {dap:.2f} mGy·cm²" if isinstance(dap, float) else ""
        message = f"Acquired image {len(self.twin.history)} at {_angles(pose)}{dose}."
        return Step(action, True, message, view=view, pose=pose)

    def _field(self, collimation: _Collimation) -> Rect | Box3D:
        if collimation.box is not None:
            if self.device.collimation_space == "patient":
                return collimation.box
            return collimation.box.project(self.device.camera)
        return self.twin.collimation(collimation.prompt, self.device.camera)

    def _no_image(self) -> bool:
        return not getattr(self.twin, "history", None)

    def _highlight(self, action: Highlight) -> Step:
        if self._no_image():
            return Step(action, False, "No image yet: take a shot first.")
        view = self.twin.current
        mask = self.twin.segment(view, [action.prompt])[0] > 0
        share = float(mask.float().mean())
        if share == 0:
            return Step(action, False, f"{action.prompt.capitalize()} not found on the current image.",
                        overlay=mask)
        message = f"Highlighted {action.prompt} on the current image ({100 * share:.1f}% of it)."
        return Step(action, True, message, overlay=mask)

    def _collimate(self, action: Collimate) -> Step:
        if self._no_image():
            return Step(action, False, "No image yet: take a shot first.")
        loc = self.twin.localize(action.prompt)
        if not loc.found:
            return Step(action, False, f"{action.prompt.capitalize()} not found: collimation unchanged.")
        box = loc.bbox.expand(self.margin_mm) if loc.mode == "3d" and loc.bbox is not None else None
        collimation = _Collimation(action.prompt, box, len(loc.views))
        field = self._field(collimation)
        if isinstance(field, Rect) and field.is_empty:
            return Step(action, False, f"{action.prompt.capitalize()} is outside the next image: "
                                       "collimation unchanged.")
        self.device.collimate(field)
        self._collimation = collimation
        if box is not None:
            message = f"Collimated to {action.prompt} from {len(loc.views)} views."
            return Step(action, True, message, field=field)
        separation = getattr(self.twin, "min_separation", 30.0)
        advice = f"collimating in 2D; take a view at least {separation:g}° away for 3D."
        if len(self.twin.history) < 2:
            why = f"Only one view so far: {advice}"
        elif "second view" in loc.reason:
            why = f"No earlier view at least {separation:g}° from the current one: {advice}"
        else:
            why = f"Collimating in 2D ({loc.reason})."
        return Step(action, True, f"{why} Collimated to {action.prompt}.", field=field)

    def _view(self, action: ViewAction) -> Step:
        pose = self.device.pose
        orientation = action.view_name
        if action.prompt == CURRENT:
            # No anatomy: turn to the orientation about the current isocentre.
            angles = {"ap": (0.0, 0.0), "lateral": (90.0, 0.0),
                      "current": (pose.alpha, pose.beta)}[orientation]
            target = pose.replace(alpha=angles[0], beta=angles[1])
            name = {"ap": "AP view", "lateral": "Lateral view", "current": "Current view kept"}[orientation]
            return self._moved(action, self.device.move_to(target), name)
        if self._no_image():
            return Step(action, False, "No image yet: take a shot first.")
        loc = self.twin.localize(action.prompt)
        if not loc.found:
            return Step(action, False, f"{action.prompt.capitalize()} not found: not moved.")
        target = self.twin.viewfinder(action.prompt, "ap" if orientation == "current" else orientation,
                                      preset=pose)
        if orientation == "current":
            target = target.replace(alpha=pose.alpha, beta=pose.beta)
        if self._collimation is not None and self._collimation.prompt != action.prompt:
            self._collimation = None
            self.device.collimate(None)  # the old field would cut off the new target
        name = {"ap": "AP view", "lateral": "Lateral view", "current": "View"}[orientation]
        how = f"3D, {len(loc.views)} views" if loc.mode == "3d" else "2D: depth kept"
        return self._moved(action, self.device.move_to(target), f"{name} centred on {action.prompt} ({how})")


__all__ = ["Assistant", "Confirm", "Result", "Step", "auto_confirm"]

"""Assistant logic on a stand-in twin and the simulated C-arm on a flat phantom (fast, no fusion)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from fluorotwin.command.actions import Acquire, Move
from fluorotwin.command.assistant import Assistant
from fluorotwin.command.device import SimulatedCArm
from fluorotwin.command.interpreters import InterpreterError
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.reconstruction import Box3D, Rect

from .test_device import FlatPhantom

TARGET = (30.0, 0.0, -50.0)  # where the stand-in twin "finds" every known structure


class FakeTwin:
    """Finds 'liver' and 'sacrum' in a 40 mm box at TARGET: 3D once two views are 30+ degrees apart."""

    min_separation = 30.0

    def __init__(self):
        self.history = []
        self.calls = []

    @property
    def current(self):
        return self.history[-1]

    def add(self, view):
        self.history.append(view)

    def _three_d(self):
        alphas = {v.pose.alpha for v in self.history}
        return max(alphas) - min(alphas) >= 30

    def segment(self, view, prompts):
        logits = -torch.ones(len(prompts), *view.camera.image_size)
        for i, p in enumerate(prompts):
            if p in ("liver", "sacrum"):
                logits[i, :8, :8] = 1.0
        return logits

    def localize(self, prompt):
        self.calls.append(("localize", prompt))
        if prompt not in ("liver", "sacrum"):
            raise ValueError(f"prompt: unknown anatomy {prompt!r}")
        t = torch.tensor(TARGET, dtype=torch.float64)
        if self._three_d():
            return SimpleNamespace(found=True, mode="3d", views=tuple(range(len(self.history))),
                                   bbox=Box3D(t - 20, t + 20), reason="")
        return SimpleNamespace(found=True, mode="2d", views=(0,), bbox=None,
                               reason=f"no second view >= {self.min_separation:g}° from the current one")

    def collimation(self, prompt, camera):
        self.calls.append(("collimation", prompt))
        return Rect(4, 4, 20, 20)

    def viewfinder(self, prompt, orientation="ap", preset=None):
        self.calls.append(("viewfinder", prompt, orientation))
        angles = {"ap": (0.0, 0.0), "lateral": (90.0, 0.0)}[orientation]
        return preset.replace(alpha=angles[0], beta=angles[1], isocenter=TARGET)


@pytest.fixture
def parts():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32))
    twin = FakeTwin()
    return Assistant(None, twin, device), twin, device


def test_acquire_adds_to_the_twin(parts):
    assistant, twin, device = parts
    result = assistant("take a shot")
    assert result.ok and len(twin.history) == 1 and device.exposures == 1
    assert result.views == [twin.history[0]]
    assert result.message.startswith("Acquired image 1 at LAO 0°, cranial 0°, DAP")


def test_high_level_actions_need_an_image(parts):
    assistant, _, device = parts
    for text in ("show me the liver", "collimate to the liver", "lateral view of the liver"):
        result = assistant(text)
        assert not result.ok and "No image yet" in result.message
    assert device.exposures == 0 and device.pose == device.home


def test_collimation_2d_then_3d_messages_and_fields(parts):
    assistant, _, device = parts
    assistant("take a shot")
    two_d = assistant("collimate to the liver")
    assert two_d.ok
    assert two_d.message == ("Only one view so far: collimating in 2D; take a view at least 30° away for 3D. "
                             "Collimated to liver.")
    assert device.field == Rect(4, 4, 20, 20)
    assistant("roll over 40 degrees and take a shot")
    three_d = assistant("now collimate to it")
    assert three_d.message == "Collimated to liver from 2 views."
    # 3D: the box, grown by the margin, projected into the device's current camera.
    t = torch.tensor(TARGET, dtype=torch.float64)
    assert device.field == Box3D(t - 25, t + 25).project(device.camera)


def test_field_follows_the_carm_after_3d_collimation(parts):
    assistant, _, _ = parts
    assistant("take a shot")
    assistant("roll over 40 degrees and take a shot")
    assistant("collimate to the sacrum")
    assistant("roll over 30 degrees RAO")
    view = assistant("take a shot").views[0]
    t = torch.tensor(TARGET, dtype=torch.float64)
    assert view.metadata["field"] == Box3D(t - 25, t + 25).project(view.camera).clip((32, 32))


def test_view_moves_to_the_viewfinder_pose_and_current_keeps_angles(parts):
    assistant, twin, device = parts
    assistant("take a shot")
    result = assistant("give me a lateral view of the sacrum")
    assert result.ok and device.pose.alpha == 90 and device.pose.isocenter == TARGET
    assert ("viewfinder", "sacrum", "lateral") in twin.calls
    assistant("rotate to 20 degrees LAO")
    assistant("center on the liver")
    assert device.pose.alpha == 20 and device.pose.isocenter == TARGET


def test_view_without_anatomy_turns_about_the_isocentre(parts):
    assistant, _, device = parts
    result = assistant("give me a lateral")
    assert result.ok and device.pose.alpha == 90 and device.pose.isocenter == device.home.isocenter


def test_stop_wins(parts):
    assistant, _, device = parts
    result = assistant("roll over 30 degrees and take a shot, stop!")
    assert result.ok and result.message == "Stopped."
    assert device.exposures == 0 and device.pose == device.home and device.log == ["stop"]


class Scripted:
    """An interpreter that returns fixed actions (or raises)."""

    def __init__(self, reply):
        self.reply = reply

    def __call__(self, text, context=None):
        if isinstance(self.reply, Exception):
            raise self.reply
        return list(self.reply)


def test_interpreter_failure_means_no_device_action():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32))
    assistant = Assistant(Scripted(InterpreterError("LLM reply malformed twice")), FakeTwin(), device)
    result = assistant("roll over 30 and shoot")
    assert not result.ok and result.error.startswith("Not understood, nothing done")
    assert device.log == [] and device.exposures == 0
    garbage = Assistant(Scripted(["action;acquire"]), FakeTwin(), device)("shoot")
    assert not garbage.ok and device.exposures == 0


def test_exposure_budget_refuses_the_whole_command():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32))
    reply = [Acquire(), Move(axis="primary", amount=10), Acquire()]
    result = Assistant(Scripted(reply), FakeTwin(), device, max_exposures=1)("shoot twice")
    assert not result.ok and "asks for 2 exposures" in result.error
    assert device.exposures == 0 and device.pose == device.home
    ok = Assistant(Scripted(reply), FakeTwin(), device, max_exposures=2)("shoot twice")
    assert ok.ok and device.exposures == 2


def test_refused_confirmation_skips_the_rest():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32))
    asked = []

    def deny_moves(action, description):
        asked.append(description)
        return action.kind != "move"

    result = Assistant(None, FakeTwin(), device, confirm=deny_moves)("roll over 30 degrees and take a shot")
    # The hook hears the move in clinical words, sign and target included (issue 17).
    assert not result.ok and asked == ["Rotating 30° toward LAO, to LAO 30."]
    assert result.steps[0].message == "Not confirmed: action;move;primary;30 not done."
    assert result.steps[1].message == "Skipped the rest (action;acquire)."
    assert device.exposures == 0 and device.pose == device.home


def test_unknown_anatomy_is_reported_and_nothing_moves(parts):
    assistant, _, device = parts
    assistant("take a shot")
    result = assistant("give me a lateral view of the spleen and take a shot")
    assert not result.ok and "unknown anatomy 'spleen'" in result.message and "Skipped" in result.message
    assert device.exposures == 1 and device.pose == device.home


def test_highlight_returns_the_overlay(parts):
    assistant, _, _ = parts
    assistant("take a shot")
    result = assistant("highlight the liver")
    overlay = result.steps[0].overlay
    assert result.ok and overlay.shape == (32, 32) and int(overlay.sum()) == 64
    assert result.message == "Highlighted liver on the current image (6.2% of it)."


def test_reset_opens_and_returns_home(parts):
    assistant, _, device = parts
    assistant("take a shot")
    assistant("collimate to the liver")
    assistant("roll over 30 degrees")
    assert assistant("reset").ok and device.pose == device.home and device.field is None


def test_context_records_resolved_prompts(parts):
    assistant, _, _ = parts
    assistant("take a shot")
    assistant("show me the sacrum")
    assistant("collimate to it")
    assert assistant.context.current_prompt == "sacrum"
    assert [a.kind for a in assistant.context.history] == ["acquire", "highlight", "collimate"]


def test_constructor_checks():
    device = SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(32, 32))
    with pytest.raises(TypeError, match="twin: expected a DigitalTwin"):
        Assistant(None, object(), device)
    with pytest.raises(TypeError, match="device: expected a CArmDevice"):
        Assistant(None, FakeTwin(), object())
    with pytest.raises(ValueError, match="max_exposures"):
        Assistant(None, FakeTwin(), device, max_exposures=-1)

"""A scripted assistant session on the simulated C-arm and the torso phantom, checked against ground truth.

Each entry is (command, check); a check receives the command's `Result`, the assistant and the phantom,
and returns None when the outcome is right or a string saying what is wrong. A command succeeds when its
result is ok and its check passes. The session is run by tests/command/test_end_to_end.py.
"""

from __future__ import annotations

import torch

from fluorotwin.command.actions import NoAction
from fluorotwin.command.assistant import Assistant
from fluorotwin.command.device import LOOP_X_LIMITS, SimulatedCArm
from fluorotwin.geometry.carm import LOOP_X
from fluorotwin.phantom import torso
from fluorotwin.reconstruction import Rect
from fluorotwin.segment.oracle import OracleSegmenter
from fluorotwin.twin import DigitalTwin

IMAGE_SIZE = (96, 96)


def build(interpreter=None) -> tuple[Assistant, object]:
    """(assistant, phantom): Loop-X 2x binned geometry at 96 x 96, isocentre at the L3/L4 disc (origin)."""
    phantom = torso(seed=0, spacing_mm=4.0)
    device = SimulatedCArm(phantom, LOOP_X.binned(2), isocenter=(0.0, 0.0, 0.0), image_size=IMAGE_SIZE,
                           limits=LOOP_X_LIMITS)
    twin = DigitalTwin(OracleSegmenter(phantom), spacing_mm=4.0)
    return Assistant(interpreter, twin, device), phantom


# ------------------------------------------------------------------------------------- checks
def pose(alpha=None, beta=None):
    def check(result, assistant, phantom):
        p = assistant.device.pose
        if alpha is not None and abs(p.alpha - alpha) > 1e-6:
            return f"alpha {p.alpha} != {alpha}"
        if beta is not None and abs(p.beta - beta) > 1e-6:
            return f"beta {p.beta} != {beta}"
        return None
    return check


def acquired(field_of=None, share=0.95):
    """One image came back; with `field_of`, its field holds >= `share` of that structure's true pixels."""
    def check(result, assistant, phantom):
        if len(result.views) != 1:
            return f"{len(result.views)} images acquired"
        view = result.views[0]
        field = view.metadata["field"]
        if field_of is None:
            return None
        truth = phantom.project_mask(field_of, view.camera)
        rows, cols = field.to_slices(view.camera.image_size)
        inside = int(truth[rows, cols].sum())
        if truth.sum() == 0 or inside < share * int(truth.sum()):
            return f"field {field.as_tuple()} holds {inside}/{int(truth.sum())} pixels of {field_of}"
        if field.area > 0.6 * Rect.image(view.camera.image_size).area:
            return f"field {field.as_tuple()} barely collimates"
        return None
    return check


def centred(prompt, tolerance=0.1):
    """The structure's true centroid projects within `tolerance` x width of the next image's centre."""
    def check(result, assistant, phantom):
        camera = assistant.device.camera
        uv, _ = camera.project(phantom.centroid(prompt).to(torch.float64))
        h, w = camera.image_size
        off = float(torch.linalg.norm(uv - torch.tensor([w / 2, h / 2], dtype=torch.float64)))
        return None if off <= tolerance * w else f"{prompt} centroid {off:.1f} px from the centre"
    return check


def overlay(prompt, dice=0.8):
    """The highlight overlay matches the true projected mask of the structure on the current image."""
    def check(result, assistant, phantom):
        masks = [s.overlay for s in result.steps if s.overlay is not None]
        if not masks:
            return "no overlay"
        mask = masks[0]
        truth = phantom.project_mask(prompt, assistant.twin.current.camera)
        score = 2 * float((mask & truth).sum()) / max(1.0, float(mask.sum() + truth.sum()))
        return None if score >= dice else f"overlay dice {score:.2f} for {prompt}"
    return check


def collimated(three_d=False):
    def check(result, assistant, phantom):
        if assistant.device.field is None:
            return "no collimation set"
        if three_d and " views." not in result.message:
            return "expected a 3D collimation (from several views)"
        return None
    return check


def opened(result, assistant, phantom):
    return None if assistant.device.field is None else "collimation still set"


def nothing(result, assistant, phantom):
    return None if list(result.actions) == [NoAction()] else f"acted on small talk: {result.actions}"


def stopped(result, assistant, phantom):
    return None if assistant.device.log[-1] == "stop" else "no stop reached the device"


def home(result, assistant, phantom):
    return None if assistant.device.pose == assistant.device.home else "not at home"


def isocenter(x, y, z):
    def check(result, assistant, phantom):
        got = assistant.device.pose.isocenter
        return None if max(abs(a - b) for a, b in zip(got, (x, y, z))) < 1e-6 else f"isocentre {got}"
    return check


def both(*checks):
    def check(result, assistant, phantom):
        for c in checks:
            problem = c(result, assistant, phantom)
            if problem:
                return problem
        return None
    return check


SESSION = (
    ("take a shot", both(acquired(), pose(0, 0))),
    ("roll over 90 degrees and take a shot", both(acquired(), pose(90, 0))),
    ("focus in on the lower lumbar vertebrae", collimated(three_d=True)),
    ("take a shot", acquired(field_of="lower lumbar vertebrae")),
    ("give me a lateral view of the sacrum", both(pose(90, 0), centred("sacrum"), opened)),
    ("take a shot", acquired()),
    ("highlight the sacrum", overlay("sacrum")),
    ("roll over 30 degrees and take a shot", both(acquired(), pose(120, 0))),
    ("give me an AP view of L3", both(pose(0, 0), centred("l3 vertebra"))),
    ("take a shot", acquired()),
    ("column 8 to the L3 vertebra", collimated(three_d=True)),
    ("take a shot", acquired(field_of="l3 vertebra")),
    ("open the collimator", opened),
    ("show me the liver", overlay("liver")),
    ("center on the liver", centred("liver")),
    ("fluoro", acquired()),
    ("collimate to it", collimated()),
    ("take a shot", acquired(field_of="liver")),
    ("full field please", opened),
    ("tilt fifteen degrees cranial", pose(0, 15)),
    ("take an x-ray", acquired()),
    ("straighten the tilt", pose(0, 0)),
    ("rotate 20 degrees RAO", pose(-20, 0)),
    ("shoot", acquired()),
    ("where is the right kidney", overlay("right kidney")),
    ("same view of the left one", both(pose(-20, 0), centred("left kidney"))),
    ("take a shot", acquired()),
    ("give me a lateral view of it", both(pose(90, 0), centred("left kidney"))),
    ("take a shot", acquired()),
    ("the patient looks stable", nothing),
    ("thanks", nothing),
    ("go to AP", pose(0, 0)),
    ("take a picture", acquired()),
    ("move 2 cm toward the head", pose(0, 0)),
    ("move left 10 mm", pose(0, 0)),
    ("take a shot", acquired()),
    ("stop", stopped),
    ("reset", both(home, opened)),
    ("take a shot", both(acquired(), pose(0, 0))),
    ("roll over to the left 45 degrees and take a shot", both(acquired(), pose(45, 0))),
    ("focus on the sacrum", collimated(three_d=True)),
    ("take a shot", acquired(field_of="sacrum")),
    ("center on the heart", centred("heart")),
    ("take a shot", acquired()),
    ("highlight the pelvis", overlay("pelvis")),
    ("collimate to the pelvis", collimated()),
    ("take a shot", acquired(field_of="pelvis")),
    ("open it up", opened),
    ("tilt 10 degrees caudal and shoot", both(acquired(), pose(45, -10))),
    ("show me the lumber spine", overlay("lumbar vertebrae")),
    ("rotate to zero and straighten the tilt", pose(0, 0)),
    ("take a shot and show me the spleen", both(acquired(), overlay("spleen"))),
    ("go home", home),
    ("halt", stopped),
    ("can you pass me the drill", nothing),
)


def run(assistant, phantom, session=SESSION):
    """[(command, ok, problem or None, message)] for each command, in order."""
    outcomes = []
    for command, check in session:
        result = assistant(command)
        problem = None if result.ok else "not ok"
        if problem is None:
            problem = check(result, assistant, phantom)
        outcomes.append((command, problem is None, problem, result.message))
    return outcomes

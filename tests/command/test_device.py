"""SimulatedCArm on a stand-in phantom whose DRR is all ones (so blanking and dose are checkable by hand)."""

from __future__ import annotations

import math

import pytest
import torch

from fluorotwin.command.device import LOOP_X_LIMITS, CArmDevice, JointLimits, SimulatedCArm
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import Box3D, Rect


class FlatPhantom:
    """drr(camera) = ones; a grid centred at (10, 20, 30) mm."""

    def __init__(self):
        self.grid = VoxelGrid((11, 21, 31), torch.tensor([[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, 2.0, 0],
                                                          [0, 0, 0, 1]], dtype=torch.float64))
        self.cameras = []

    def drr(self, camera):
        self.cameras.append(camera)
        return torch.ones(camera.image_size)


@pytest.fixture
def carm():
    return SimulatedCArm(FlatPhantom(), MOBILE_CARM, image_size=(64, 48))


def test_is_a_device_and_home_is_the_grid_centre(carm):
    assert isinstance(carm, CArmDevice)
    # Centre of index (5, 10, 15) at 2 mm spacing.
    assert carm.home.isocenter == (10.0, 20.0, 30.0) and carm.pose == carm.home


def test_camera_is_the_pose_camera_resized(carm):
    assert carm.camera.image_size == (64, 48)
    uv, _ = carm.camera.project(torch.tensor(carm.pose.isocenter, dtype=torch.float64))
    assert torch.allclose(uv, torch.tensor([24.0, 32.0], dtype=torch.float64), atol=1e-9)


def test_relative_and_absolute_moves_and_signs(carm):
    assert carm.move("primary", 30).ok and carm.pose.alpha == 30
    carm.move("primary", -10)
    assert carm.pose.alpha == 20
    carm.move("secondary", 15, relative=False)
    assert carm.pose.beta == 15
    carm.move("lateral", 5)        # patient's left = +x
    carm.move("longitudinal", -7)  # toward the feet = -z
    carm.move("vertical", 3)       # up = anterior = -y
    assert carm.pose.isocenter == pytest.approx((15.0, 17.0, 23.0))
    carm.move("lateral", 0, relative=False)  # absolute translations are offsets from home
    assert carm.pose.isocenter == pytest.approx((10.0, 17.0, 23.0))


def test_limits_clip_or_refuse():
    clip = SimulatedCArm(FlatPhantom(), LOOP_X, limits=LOOP_X_LIMITS)
    result = clip.move("secondary", 75)
    assert result.clipped and not result.refused and clip.pose.beta == 60
    assert "secondary 75 outside [-30, 60] deg" in result.reason
    strict = LOOP_X_LIMITS.model_copy(update={"policy": "refuse"})
    refuse = SimulatedCArm(FlatPhantom(), LOOP_X, limits=strict)
    result = refuse.move("secondary", -40)
    assert result.refused and refuse.pose.beta == 0 and "refused" in result.reason
    assert refuse.move_to(LOOP_X.replace(alpha=170, beta=-5, isocenter=(0, 0, 0))).ok


def test_bad_limits_and_arguments(carm):
    with pytest.raises(ValueError, match="secondary: expected a range within"):
        JointLimits(secondary=(-100, 10))
    with pytest.raises(ValueError, match="lateral: expected a finite"):
        JointLimits(lateral=(5, -5))
    with pytest.raises(ValueError, match="axis: expected one of"):
        carm.move("yaw", 3)
    with pytest.raises(ValueError, match="amount: expected a finite"):
        carm.move("primary", math.nan)
    with pytest.raises(TypeError, match="field: expected a Rect"):
        carm.collimate((0, 0, 1, 1))
    with pytest.raises(TypeError, match="phantom: expected an object with a drr"):
        SimulatedCArm(object())


def test_acquisition_blanks_outside_the_field_and_counts_dose(carm):
    full = carm.acquire()
    assert full.image.shape == (64, 48) and bool((full.image == 1).all())
    # Full-field DAP by hand: detector area / magnification^2 at 1 mGy, in cm^2.
    side = 1536 * 0.194
    expected_full = side * side / (1020 / 530) ** 2 / 100
    assert full.metadata["dap_mgy_cm2"] == pytest.approx(expected_full)
    carm.collimate(Rect(12, 16, 36, 48))  # a quarter of the 48 x 64 image
    view = carm.acquire()
    inside = view.image[16:48, 12:36]
    assert bool((inside == 1).all()) and float(view.image.sum()) == inside.numel()
    assert view.metadata["dap_mgy_cm2"] == pytest.approx(expected_full / 4)
    assert carm.exposures == 2 and carm.dap_mgy_cm2 == pytest.approx(1.25 * expected_full)
    assert view.view_id == "exposure-2" and view.pose == carm.pose and view.camera.allclose(carm.camera)
    carm.collimate(None)
    assert bool((carm.acquire().image == 1).all())


def test_box_collimation_is_reprojected_at_each_pose(carm):
    box = Box3D(torch.tensor([0.0, 10.0, 20.0], dtype=torch.float64),
                torch.tensor([20.0, 30.0, 40.0], dtype=torch.float64))
    carm.collimate(box)
    for alpha in (0, 60):
        carm.move("primary", alpha, relative=False)
        view = carm.acquire()
        expected = box.project(carm.camera).intersection(Rect.image((64, 48)))
        assert view.metadata["field"] == expected
        rows, cols = expected.to_slices((64, 48))
        assert float(view.image.sum()) == float(view.image[rows, cols].numel())


def test_stop_and_log(carm):
    carm.move("primary", 10)
    carm.stop()
    assert carm.log[-1] == "stop" and "move to alpha=10" in carm.log[0]

"""CArmPose: frozen reference views, presets, binning, from_camera, validation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pydantic
import pytest
import torch
from hypothesis import given, settings

from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM, CArmPose, angles_from_direction, detector_direction
from tests.strategies import carm_poses, unit_vectors

F64 = torch.float64
REFERENCE = json.loads((Path(__file__).parents[1] / "data" / "geometry_reference.json").read_text())
POSE = CArmPose(sid=600.0, sdd=1000.0, detector_size=(300.0, 400.0), pixels=(30, 40))


def view_id(case: dict) -> str:
    return f"alpha{case['pose']['alpha']:g}_beta{case['pose']['beta']:g}"


@pytest.mark.parametrize("case", REFERENCE["carm_views"], ids=view_id)
def test_projection_matches_frozen_ray_plane_reference(case: dict) -> None:
    # tests/data/geometry_make_reference.py intersects rays with the detector plane in plain numpy.
    cam = CArmPose(**case["pose"]).camera()
    uv, depth = cam.project(torch.tensor(case["points"], dtype=F64))
    torch.testing.assert_close(uv, torch.tensor(case["uv"], dtype=F64), rtol=0, atol=1e-9)
    assert bool((depth > 0).all())


@settings(max_examples=40, deadline=None)
@given(carm_poses())
def test_camera_geometry_of_random_poses(pose: CArmPose) -> None:
    cam = pose.camera()
    iso = torch.tensor(pose.isocenter, dtype=F64)
    direction = torch.tensor(pose.direction, dtype=F64)
    torch.testing.assert_close(cam.center, iso - pose.sid * direction)
    torch.testing.assert_close(cam.principal_axis, direction)
    torch.testing.assert_close(torch.linalg.norm(direction), torch.tensor(1.0, dtype=F64))
    # The detector centre (W/2, H/2) sits `detector_offset` from the principal ray's foot, on the detector.
    h, w = pose.pixels
    center = cam.unproject(torch.tensor([w / 2, h / 2], dtype=F64), pose.sdd)
    foot = cam.center + pose.sdd * direction
    offset = torch.stack([(center - foot) @ cam.rotation[0], (center - foot) @ cam.rotation[1]])
    torch.testing.assert_close(offset, torch.tensor(pose.detector_offset, dtype=F64), rtol=0, atol=1e-8)
    # The four detector corners are detector_size apart.
    corners = cam.unproject(torch.tensor([[0.0, 0.0], [w, 0.0], [0.0, h]], dtype=F64), pose.sdd)
    assert float(torch.linalg.norm(corners[1] - corners[0])) == pytest.approx(pose.detector_size[1])
    assert float(torch.linalg.norm(corners[2] - corners[0])) == pytest.approx(pose.detector_size[0])


@settings(max_examples=40, deadline=None)
@given(carm_poses())
def test_from_camera_round_trip(pose: CArmPose) -> None:
    cam = pose.camera()
    for back in (CArmPose.from_camera(cam, sid=pose.sid, detector_size=pose.detector_size),
                 CArmPose.from_camera(cam, sid=pose.sid, sdd=pose.sdd)):
        assert back.camera().allclose(cam, rtol=1e-9, atol=1e-7)
        assert back.sdd == pytest.approx(pose.sdd)
        for a, b in zip(back.detector_offset, pose.detector_offset):
            assert a == pytest.approx(b, abs=1e-7)


@pytest.mark.parametrize("alpha", [-135.0, 0.0, 45.0, 170.0])
@pytest.mark.parametrize("beta", [-90.0, 90.0])
def test_from_camera_round_trip_straight_up_or_down(alpha: float, beta: float) -> None:
    """At beta = ±90 the viewing direction holds no alpha; the detector's x axis still does."""
    pose = MOBILE_CARM.replace(pixels=(64, 64), alpha=alpha, beta=beta, isocenter=(5.0, -3.0, 20.0))
    back = CArmPose.from_camera(pose.camera(), sid=pose.sid, sdd=pose.sdd)
    assert back.camera().allclose(pose.camera(), rtol=1e-9, atol=1e-7)


def test_from_camera_refuses_a_detector_size_k_does_not_fit() -> None:
    cam = MOBILE_CARM.replace(pixels=(64, 64)).camera()
    height, width = MOBILE_CARM.detector_size
    with pytest.raises(ValueError, match=r"detector_size: .* K's aspect is not this detector's"):
        CArmPose.from_camera(cam, sid=MOBILE_CARM.sid, detector_size=(height * 1.5, width))


@settings(max_examples=60, deadline=None)
@given(unit_vectors())
def test_angles_from_direction_inverts_detector_direction(direction: torch.Tensor) -> None:
    alpha, beta = angles_from_direction(direction)
    assert -180.0 <= alpha <= 180.0 and -90.0 <= beta <= 90.0
    torch.testing.assert_close(torch.tensor(detector_direction(alpha, beta), dtype=F64), direction,
                               rtol=0, atol=1e-9)


def test_angles_from_direction_hand_values() -> None:
    assert angles_from_direction((0.0, -1.0, 0.0)) == pytest.approx((0.0, 0.0))
    assert angles_from_direction((1.0, 0.0, 0.0)) == pytest.approx((90.0, 0.0))
    assert angles_from_direction((0.0, 1.0, 0.0)) == pytest.approx((180.0, 0.0))
    assert angles_from_direction((0.0, 0.0, 2.0)) == pytest.approx((0.0, 90.0))


def test_presets_match_their_sources() -> None:
    assert (MOBILE_CARM.sdd, MOBILE_CARM.sid, MOBILE_CARM.pixels) == (1020.0, 530.0, (1536, 1536))
    assert MOBILE_CARM.pixel_spacing == pytest.approx((0.194, 0.194))
    assert (LOOP_X.sdd, LOOP_X.sid, LOOP_X.pixels, LOOP_X.detector_size) == (1247.36, 747.09, (2880, 2880),
                                                                              (432.0, 432.0))
    assert LOOP_X.pixel_spacing == pytest.approx((0.15, 0.15))
    binned = LOOP_X.binned(2)
    assert binned.pixels == (1440, 1440) and binned.pixel_spacing == pytest.approx((0.3, 0.3))
    assert binned.detector_size == LOOP_X.detector_size
    assert MOBILE_CARM.magnification == pytest.approx(1020.0 / 530.0)
    # DeepFluoro's intrinsics (1536² at 0.194 mm, SDD 1020) have f = 1020 / 0.194 pixels.
    assert float(MOBILE_CARM.camera().intrinsic[0, 0]) == pytest.approx(1020.0 / 0.194)


def test_binned_keeps_rays_through_detector_points() -> None:
    pose = LOOP_X.replace(alpha=20.0, detector_offset=(30.0, 10.0))
    full, half = pose.camera(), pose.binned(2).camera()
    uv = torch.tensor([[0.0, 0.0], [1234.5, 77.25], [2880.0, 2880.0]], dtype=F64)
    torch.testing.assert_close(half.rays(uv / 2)[1], full.rays(uv)[1], rtol=0, atol=1e-12)


def test_replace_is_validated_and_model_frozen() -> None:
    moved = POSE.replace(alpha=30.0, isocenter=(0.0, 0.0, 100.0))
    assert moved.alpha == 30.0 and POSE.alpha == 0.0
    with pytest.raises(pydantic.ValidationError):
        POSE.alpha = 10.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="beta"):
        POSE.replace(beta=91.0)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"alpha": 180.5}, "alpha"),
        ({"alpha": -181.0}, "alpha"),
        ({"beta": -90.5}, "beta"),
        ({"alpha": float("nan")}, "alpha"),
        ({"sid": 1000.0}, "sid"),
        ({"sid": 1200.0}, "sid"),
        ({"sid": -5.0}, "sid"),
        ({"sdd": 0.0}, "sdd"),
        ({"detector_size": (0.0, 10.0)}, "detector_size"),
        ({"detector_size": (10.0,)}, "detector_size"),
        ({"pixels": (0, 10)}, "pixels"),
        ({"pixels": (10.5, 10)}, "pixels"),
        ({"isocenter": (0.0, float("inf"), 0.0)}, "isocenter"),
        ({"detector_offset": (float("nan"), 0.0)}, "detector_offset"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_pose_rejects_bad_input(changes: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        POSE.replace(**changes)


def test_methods_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="factor"):
        POSE.binned(0)
    with pytest.raises(ValueError, match="factor"):
        POSE.binned(7)
    with pytest.raises(ValueError, match="factor"):
        POSE.binned(2.0)  # type: ignore[arg-type]
    cam = POSE.camera()
    with pytest.raises(TypeError, match="camera"):
        CArmPose.from_camera(Camera.stack([cam, cam]), sid=600.0, sdd=1000.0)
    with pytest.raises(ValueError, match="camera: expected a non-mirrored"):
        CArmPose.from_camera(cam.flip_u(), sid=600.0, sdd=1000.0)
    with pytest.raises(ValueError, match="detector_size, sdd"):
        CArmPose.from_camera(cam, sid=600.0)
    with pytest.raises(ValueError, match="direction"):
        angles_from_direction((0.0, 0.0, 0.0))


def test_camera_dtype_and_rays_of_preset() -> None:
    cam = MOBILE_CARM.camera(dtype=torch.float32)
    assert cam.dtype == torch.float32
    _, direction = cam.rays(torch.tensor([768.0, 768.0]))
    torch.testing.assert_close(direction, torch.tensor([0.0, -1.0, 0.0]), rtol=0, atol=1e-6)
    assert math.isclose(float(torch.linalg.norm(cam.center.double())), 530.0, rel_tol=1e-6)

"""Each convention of docs/conventions.md, pinned by a hand-derived case (names: test_convention_*)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from fluorotwin.geometry.camera import Camera, angle_between
from fluorotwin.geometry.carm import CArmPose
from fluorotwin.grid import VoxelGrid

F64 = torch.float64
POSE = CArmPose(sid=600.0, sdd=1000.0, detector_size=(300.0, 400.0), pixels=(30, 40))


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


@pytest.mark.parametrize(("alpha", "beta"), [(0, 0), (90, 0), (-35, 20), (170, -80), (-180, 90)])
def test_convention_iso_projects_to_principal_point(alpha: float, beta: float) -> None:
    pose = POSE.replace(alpha=alpha, beta=beta, isocenter=(12.0, -7.0, 40.0))
    uv, depth = pose.camera().project(t(12.0, -7.0, 40.0))
    torch.testing.assert_close(uv, t(20.0, 15.0))  # (W/2, H/2) for the 40 x 30 detector
    torch.testing.assert_close(depth, t(600.0).squeeze())  # depth = camera z = SID


def test_convention_ap_source_posterior_detector_anterior() -> None:
    cam = POSE.camera()
    # LPS: +y is posterior. At AP the source sits SID behind the isocentre, the detector in front.
    torch.testing.assert_close(cam.center, t(0.0, 600.0, 0.0))
    detector_center = cam.unproject(cam.image_center, 1000.0)
    torch.testing.assert_close(detector_center, t(0.0, -400.0, 0.0))


def test_convention_lao90_detector_on_patient_left() -> None:
    cam = POSE.replace(alpha=90.0).camera()
    torch.testing.assert_close(cam.center, t(-600.0, 0.0, 0.0), atol=1e-9, rtol=0)  # source on the right
    torch.testing.assert_close(cam.unproject(cam.image_center, 1000.0), t(400.0, 0.0, 0.0), atol=1e-9, rtol=0)


def test_convention_rao_is_negative_alpha() -> None:
    cam = POSE.replace(alpha=-90.0).camera()
    assert float(cam.unproject(cam.image_center, 1000.0)[0]) == pytest.approx(-400.0)


def test_convention_cranial_tilt_moves_detector_superior() -> None:
    for beta in (10.0, 45.0, 89.0):
        cam = POSE.replace(beta=beta).camera()
        detector = cam.unproject(cam.image_center, 1000.0)
        assert float(detector[2]) == pytest.approx(400.0 * math.sin(math.radians(beta)))
        assert float(cam.center[2]) < 0  # the source goes caudal
    cam = POSE.replace(beta=-30.0).camera()
    assert float(cam.unproject(cam.image_center, 1000.0)[2]) < 0


def test_convention_detector_direction_formula() -> None:
    a, b = math.radians(30.0), math.radians(-20.0)
    cam = POSE.replace(alpha=30.0, beta=-20.0).camera()
    expected = t(math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b), math.sin(b))
    torch.testing.assert_close(cam.principal_axis, expected)
    torch.testing.assert_close(cam.rotation[0], t(-math.cos(a), -math.sin(a), 0.0))
    torch.testing.assert_close(cam.rotation[1], torch.linalg.cross(expected, cam.rotation[0]))


def test_convention_magnification_at_isocenter() -> None:
    # A 10 mm segment through the isocentre, parallel to the detector rows, images SDD/SID times longer.
    cam = POSE.camera()
    x_axis = cam.rotation[0]
    uv, _ = cam.project(torch.stack([-5.0 * x_axis, 5.0 * x_axis]))
    length_mm = float((uv[1, 0] - uv[0, 0]) * POSE.pixel_spacing[1])
    assert length_mm == pytest.approx(10.0 * 1000.0 / 600.0)
    assert POSE.magnification == pytest.approx(1000.0 / 600.0)


def test_convention_pixel_centers_and_grid_sample_alignment() -> None:
    # Pixel (r, c) is centred at (c + 0.5, r + 0.5); grid_sample(align_corners=False) with
    # u_norm = 2u/W - 1 reads exactly image[r, c] there.
    h, w = 5, 7
    image = torch.arange(h * w, dtype=F64).reshape(1, 1, h, w)
    rows, cols = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64), indexing="ij")
    u, v = cols + 0.5, rows + 0.5
    grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], dim=-1).unsqueeze(0)
    sampled = F.grid_sample(image, grid, align_corners=False)
    torch.testing.assert_close(sampled, image)
    # The image area is [0, W) x [0, H): the principal point of a centred detector is (W/2, H/2).
    cam = Camera.look_at((0, 0, -500), (0, 0, 0), (0, 1, 0), image_size=(h, w), sdd=1000.0, pixel_spacing=1.0)
    torch.testing.assert_close(cam.principal_point, t(w / 2, h / 2))
    assert bool(cam.contains(t(0.0, 0.0))) and not bool(cam.contains(t(w, 0.0)))
    assert not bool(cam.contains(t(float("nan"), 1.0)))


def test_convention_ap_image_orientation_as_seen_from_source() -> None:
    # At AP the head (+z) is toward row 0 and the patient's right (-x) toward larger u: the image as the
    # source sees it (from behind the patient). flip_u gives the radiological display.
    cam = POSE.camera()
    uv, _ = cam.project(torch.stack([t(0.0, 0.0, 50.0), t(-50.0, 0.0, 0.0)]))
    assert float(uv[0, 1]) < 15.0 and float(uv[0, 0]) == pytest.approx(20.0)
    assert float(uv[1, 0]) > 20.0 and float(uv[1, 1]) == pytest.approx(15.0)
    assert float(cam.flip_u().project(t(-50.0, 0.0, 0.0))[0][0]) < 20.0


def test_convention_camera_axes_right_handed() -> None:
    for alpha, beta in [(0, 0), (90, 0), (-120, 35), (180, -90)]:
        r = POSE.replace(alpha=alpha, beta=beta).camera().rotation
        torch.testing.assert_close(torch.linalg.cross(r[0], r[1]), r[2])
        assert float(torch.linalg.det(r)) == pytest.approx(1.0)
    r = Camera.look_at((100, 200, 300), (0, 0, 0), image_size=(8, 8), sdd=1000, pixel_spacing=1.0).rotation
    torch.testing.assert_close(torch.linalg.cross(r[0], r[1]), r[2])


def test_convention_depth_positive_in_front_nan_behind() -> None:
    cam = POSE.camera()
    uv, depth = cam.project(torch.stack([t(0.0, 0.0, 0.0), t(0.0, 700.0, 0.0), t(0.0, 600.0, 0.0)]))
    torch.testing.assert_close(depth, t(600.0, -100.0, 0.0))
    assert bool(torch.isfinite(uv[0]).all()) and bool(torch.isnan(uv[1:]).all())


def test_convention_transform_names_cancel() -> None:
    # camera_from_index = camera_from_world @ world_from_index: projecting voxel indices with
    # K [R|t] @ world_from_index equals projecting the world centres.
    grid = VoxelGrid.around((10.0, -5.0, 20.0), 30.0, 10.0)
    cam = POSE.replace(alpha=25.0, beta=10.0).camera()
    camera_from_index = cam.camera_from_world @ grid.world_from_index
    index = torch.tensor([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]], dtype=F64)
    cam_points = index @ camera_from_index[:3, :3].T + camera_from_index[:3, 3]
    uv_index = (cam_points @ cam.intrinsic.T)[:, :2] / cam_points[:, 2:]
    uv_world, _ = cam.project(grid.index_to_world(index))
    torch.testing.assert_close(uv_index, uv_world)


def test_convention_mirrored_image_negates_a_focal_length() -> None:
    cam = POSE.replace(alpha=40.0).camera()
    flipped = cam.flip_u()
    assert float(flipped.intrinsic[0, 0]) < 0 and float(flipped.intrinsic[1, 1]) > 0
    torch.testing.assert_close(flipped.camera_from_world, cam.camera_from_world)  # R is unchanged
    decomposed = Camera.from_projection_matrix(flipped.projection_matrix, flipped.image_size)
    assert float(decomposed.intrinsic[0, 0]) < 0  # the canonical form keeps the mirror in K[0, 0]
    # A v-mirror decomposes to the same P with the mirror moved to K[0, 0] (and R turned 180° about z).
    decomposed = Camera.from_projection_matrix(cam.flip_v().projection_matrix, cam.image_size)
    assert float(decomposed.intrinsic[0, 0]) < 0 and float(decomposed.intrinsic[1, 1]) > 0


def test_convention_viewing_direction_vs_principal_axis() -> None:
    centred = POSE.replace(alpha=20.0).camera()
    torch.testing.assert_close(centred.viewing_direction(), centred.principal_axis)
    slid = POSE.replace(alpha=20.0, detector_offset=(100.0, 0.0)).camera()
    # The ray through the image centre points at the detector centre, 100 mm beside the principal ray.
    expected = slid.unproject(slid.image_center, 1000.0) - slid.center
    torch.testing.assert_close(slid.viewing_direction("center"), expected / torch.linalg.norm(expected))
    assert float(angle_between(slid, slid, direction="principal")) == pytest.approx(0.0, abs=1e-6)
    tilt = math.degrees(math.atan(100.0 / 1000.0))
    assert float(angle_between(slid, centred, direction="center")) == pytest.approx(tilt)
    assert float(angle_between(slid, centred, direction="principal")) == pytest.approx(0.0, abs=1e-6)


def test_convention_angles_between_lines_are_acute() -> None:
    def cam(alpha: float) -> Camera:
        return POSE.replace(alpha=alpha).camera()

    assert float(angle_between(cam(0), cam(180))) == pytest.approx(0.0, abs=1e-6)  # AP and PA: one line
    assert float(angle_between(cam(0), cam(90))) == pytest.approx(90.0)
    assert float(angle_between(cam(0), cam(120))) == pytest.approx(60.0)
    assert float(angle_between(cam(-30), cam(30))) == pytest.approx(60.0)


def test_convention_voxel_index_is_voxel_center() -> None:
    grid = VoxelGrid.around((0.0, 0.0, 0.0), (30.0, 30.0, 30.0), 10.0)
    assert grid.shape == (3, 3, 3)
    torch.testing.assert_close(grid.index_to_world(t(1.0, 1.0, 1.0)), t(0.0, 0.0, 0.0))
    lo, hi = grid.bounds()
    torch.testing.assert_close(lo, t(-15.0, -15.0, -15.0))  # voxels span index +- 1/2
    torch.testing.assert_close(hi, t(15.0, 15.0, 15.0))


def test_convention_docs_name_only_existing_tests() -> None:
    # docs/conventions.md links each rule to the test that pins it: a renamed or deleted test must not
    # leave the page pointing at nothing.
    root = Path(__file__).parents[2]
    text = (root / "docs" / "conventions.md").read_text()
    named = set(re.findall(r"\b(test_[a-z0-9_]+)\b", text)) - {"test_interop", "test_camera", "test_carm",
                                                               "test_conventions", "test_grid"}
    sources = "".join(p.read_text() for p in [*(root / "tests").rglob("test_*.py")])
    defined = set(re.findall(r"^def (test_[a-z0-9_]+)", sources, flags=re.M))
    assert named, "docs/conventions.md names no tests"
    assert named <= defined, f"docs/conventions.md names missing tests: {sorted(named - defined)}"

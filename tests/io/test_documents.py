"""fluorotwin.io.documents: exact JSON round trips, sessions, archives."""

from __future__ import annotations

import json
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin import io
from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.views import View

angles = st.floats(-180, 180, allow_nan=False)
tilts = st.floats(-90, 90, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)


# ---------------------------------------------------------------------------------------------- JSON
@settings(max_examples=40, deadline=None)
@given(angles, tilts, coords, coords, coords, st.floats(-40, 40), st.floats(-40, 40))
def test_camera_json_round_trip_is_bit_exact(alpha, beta, x, y, z, du, dv):
    pose = LOOP_X.binned(8).replace(alpha=alpha, beta=beta, isocenter=(x, y, z), detector_offset=(du, dv))
    camera = pose.camera()
    loaded = io.camera_from_json(io.camera_to_json(camera))
    assert loaded.image_size == camera.image_size
    assert loaded.dtype == torch.float64
    assert torch.equal(loaded.projection_matrix, camera.projection_matrix)
    assert torch.equal(loaded.camera_from_world, camera.camera_from_world)


def test_camera_json_layout_is_row_major_with_hand_values():
    camera = MOBILE_CARM.camera()
    document = json.loads(io.camera_to_json(camera))
    assert document["format"] == "fluorotwin/1"
    data = document["data"]
    assert data["kind"] == "camera" and data["batch_shape"] == [] and data["image_size"] == [1536, 1536]
    k = data["intrinsic"][0]
    assert k[0][0] == pytest.approx(1020 / 0.194) and k[0][2] == 768.0 and k[1][2] == 768.0
    assert k[2] == [0.0, 0.0, 1.0]
    # AP: the source is 530 mm posterior of the isocentre, so t = -R @ source has z = +530.
    assert data["camera_from_world"][0][2][3] == pytest.approx(530.0)


def test_batched_float32_camera_keeps_batch_shape_and_dtype():
    poses = [MOBILE_CARM.binned(16).replace(alpha=a, beta=b) for a in (-60, 0, 45) for b in (-20, 10)]
    camera = Camera.stack([p.camera(dtype=torch.float32) for p in poses])
    camera = Camera(camera.intrinsic.reshape(3, 2, 3, 3), camera.camera_from_world.reshape(3, 2, 4, 4),
                    camera.image_size)
    loaded = io.from_json(io.to_json(camera, indent=None))
    assert loaded.batch_shape == (3, 2) and loaded.dtype == torch.float32
    assert torch.equal(loaded.intrinsic, camera.intrinsic)
    assert torch.equal(loaded.camera_from_world, camera.camera_from_world)


def test_pose_and_grid_round_trip(tmp_path):
    pose = LOOP_X.replace(alpha=-33.3, beta=12.5, isocenter=(1.5, -2.25, 1e-7), detector_offset=(10.0, -3.0))
    assert io.load_json(io.save_json(pose, tmp_path / "pose.json")) == pose
    affine = torch.tensor([[0.0, 2.0, 0.0, -10.1], [3.0, 0.0, 0.0, 5.5], [0.0, 0.0, -1.5, 100.0],
                           [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    grid = VoxelGrid((4, 5, 6), affine)
    loaded = io.from_json(io.to_json(grid))
    assert loaded.shape == (4, 5, 6) and torch.equal(loaded.world_from_index, affine)


def _history() -> list[View]:
    views = []
    for i, alpha in enumerate((0.0, 90.0, 30.0)):
        pose = MOBILE_CARM.binned(64).replace(alpha=alpha)
        generator = torch.Generator().manual_seed(i)
        image = torch.rand(1, *pose.image_size, generator=generator) if i != 1 else None
        metadata = {"dose_mGy": 0.1 * i, "labels": ["a", "b"], "nested": {"ok": True}}
        views.append(View(image, pose.camera(), timestamp=10.0 * i, view_id=f"v{i}", pose=pose,
                          metadata=metadata))
    return views


def test_view_history_with_images_reloads_identically(tmp_path):
    views = _history()
    path = io.save_json(views, tmp_path / "session.json")
    assert (tmp_path / "session.json.npz").exists()
    loaded = io.load_json(path)
    assert len(loaded) == 3
    for a, b in zip(views, loaded):
        assert b.view_id == a.view_id and b.timestamp == a.timestamp and b.pose == a.pose
        assert b.metadata == a.metadata
        assert torch.equal(b.camera.projection_matrix, a.camera.projection_matrix)
        if a.image is None:
            assert b.image is None
        else:
            assert b.image.dtype == a.image.dtype and torch.equal(b.image, a.image)


def test_image_dtype_from_the_file_must_be_a_torch_dtype(tmp_path):
    view = View(torch.zeros(4, 6), MOBILE_CARM.replace(pixels=(4, 6)).camera(), view_id="a")
    path = io.save_json(view, tmp_path / "v.json")
    document = json.loads(path.read_text())
    document["data"]["image"]["dtype"] = "torch.load"
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError, match="expected a torch dtype name"):
        io.load_json(path)


def test_view_images_need_a_file_or_geometry_only(tmp_path):
    views = _history()
    with pytest.raises(ValueError, match="save_json"):
        io.to_json(views)
    text = io.to_json(views, geometry_only=True)
    assert all(v.image is None for v in io.from_json(text))
    io.save_json(views, tmp_path / "geometry.json", geometry_only=True)
    assert not (tmp_path / "geometry.json.npz").exists()


def test_image_archive_must_stay_beside_the_json(tmp_path):
    path = io.save_json(_history(), tmp_path / "s.json")
    (tmp_path / "s.json.npz").unlink()
    with pytest.raises(FileNotFoundError, match="beside"):
        io.load_json(path)


def test_bad_inputs_name_the_problem(tmp_path):
    view = View(None, MOBILE_CARM.binned(64).camera(), metadata={"tensor": torch.zeros(2)})
    with pytest.raises(ValueError, match="metadata"):
        io.to_json(view)
    with pytest.raises(TypeError, match="obj: expected a Camera"):
        io.to_json(object())
    with pytest.raises(ValueError, match="not a fluorotwin/1 JSON document"):
        io.from_json('{"format": "fluorotwin/1", "data": {"kind": "camera", "image_size": [0, 3]}}')
    with pytest.raises(ValueError, match="expected a camera document"):
        io.camera_from_json(io.to_json(MOBILE_CARM))
    with pytest.raises(FileNotFoundError, match="no such file"):
        io.load_json(tmp_path / "missing.json")
    broken = json.loads(io.camera_to_json(MOBILE_CARM.camera()))
    broken["data"]["batch_shape"] = [2]
    with pytest.raises(ValueError, match="needs 2 matrices"):
        io.from_json(json.dumps(broken))


# ---------------------------------------------------------------------------------------------- sessions
def _sphere_segmenter(view, prompts):
    """Logits of a 30 mm ball at the origin: +6 where the pixel's ray passes within 30 mm, else -6."""
    camera = view.camera
    h, w = camera.image_size
    rows = torch.arange(h, dtype=torch.float64) + 0.5
    v, u = torch.meshgrid(rows, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    origins, directions = camera.rays(torch.stack([u, v], -1))
    closest = origins - (origins * directions).sum(-1, keepdim=True) * directions
    inside = torch.linalg.norm(closest, dim=-1) < 30.0
    logits = torch.where(inside, 6.0, -6.0).to(torch.float32)
    return logits.expand(len(prompts), h, w).clone()


def test_session_reloads_to_identical_localizations(tmp_path):
    from fluorotwin.twin import DigitalTwin

    twin = DigitalTwin(_sphere_segmenter, spacing_mm=4.0, depth_mm=80.0)
    for i, alpha in enumerate((0.0, 90.0, 45.0)):
        pose = MOBILE_CARM.binned(24).replace(alpha=alpha)
        image = torch.rand(*pose.image_size, generator=torch.Generator().manual_seed(i))
        twin.add(View(image, pose.camera(), timestamp=float(i), view_id=f"view-{i}", pose=pose))
    before = twin.localize("liver")
    assert before.mode == "3d" and before.found
    path = io.save_session(twin, tmp_path / "session.json")
    again = io.load_session(path, _sphere_segmenter)
    assert len(again.history) == 3 and again.config == twin.config
    after = again.localize("liver")
    assert after.views == before.views
    assert torch.equal(after.centroid, before.centroid)
    assert torch.equal(after.reconstruction.voxels, before.reconstruction.voxels)
    assert torch.equal(after.bbox.lo, before.bbox.lo) and torch.equal(after.bbox.hi, before.bbox.hi)
    # The ball's centre is at the origin: the localization is right, not only reproducible.
    assert float(torch.linalg.norm(before.centroid)) < 2 * 4.0  # within two voxels
    # A localization result round-trips as data, bit for bit.
    loaded = io.from_json(io.to_json(before))
    assert loaded.mode == "3d" and loaded.views == before.views and loaded.rect == before.rect
    assert torch.equal(loaded.centroid, before.centroid.to(torch.float64))
    assert torch.equal(loaded.reconstruction.values, before.reconstruction.values)
    assert loaded.config == before.config
    # ...and so does its uncertainty (JSON floats are float64: exact).
    assert torch.equal(loaded.uncertainty.sigmas, before.uncertainty.sigmas)
    assert torch.equal(loaded.uncertainty.axes, before.uncertainty.axes)
    assert loaded.box_confidence == before.box_confidence
    with pytest.raises(ValueError, match="session document"):
        io.load_session(io.save_json(before, tmp_path / "loc.json"), _sphere_segmenter)


def test_a_2d_fallback_result_round_trips_bit_for_bit():
    from fluorotwin.twin import DigitalTwin

    twin = DigitalTwin(_sphere_segmenter, spacing_mm=4.0, depth_mm=80.0)
    pose = MOBILE_CARM.binned(24).replace(alpha=20.0)
    twin.add(View(torch.zeros(pose.image_size), pose.camera(), view_id="only", pose=pose))
    before = twin.localize("liver")
    assert before.mode == "2d" and before.fallback is not None and before.fallback.count > 0
    after = io.from_json(io.to_json(before))
    assert after.mode == "2d" and after.views == before.views and after.rect == before.rect
    assert after.reconstruction is None and after.fallback.count == before.fallback.count
    for name in ("centroid_uv", "point", "isocenter"):
        assert torch.equal(getattr(after.fallback, name), getattr(before.fallback, name).to(torch.float64))
    # The unknown depth survives the round trip as an infinite sigma (null in the file).
    assert torch.equal(after.uncertainty.sigmas, before.uncertainty.sigmas)
    assert math.isinf(float(after.uncertainty.sigmas[2])) and '"sigmas_mm"' in io.to_json(before)
    assert torch.equal(after.fallback.camera.projection_matrix, before.fallback.camera.projection_matrix)
    assert torch.equal(after.centroid, before.centroid.to(torch.float64))

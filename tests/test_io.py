"""fluorotwin.io: exact JSON round trips, DICOM import, meshes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin import io
from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM, CArmPose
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
    assert (tmp_path / "session.npz").exists()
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
    assert not (tmp_path / "geometry.npz").exists()


def test_image_archive_must_stay_beside_the_json(tmp_path):
    path = io.save_json(_history(), tmp_path / "s.json")
    (tmp_path / "s.npz").unlink()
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


# ---------------------------------------------------------------------------------------------- DICOM
def _dicom(tmp_path, name="x.dcm", *, drop=(), rows=6, columns=8, **attributes):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.1"  # X-Ray Angiographic Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "XA"
    ds.Rows, ds.Columns = rows, columns
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    pixels = np.arange(rows * columns, dtype=np.uint16).reshape(rows, columns)
    ds.PixelData = pixels.tobytes()
    ds.PositionerPrimaryAngle = 30.0
    ds.PositionerSecondaryAngle = -10.0
    ds.DistanceSourceToDetector = 1000.0
    ds.DistanceSourceToPatient = 380.0  # to the table: must never be used as the isocentre distance
    ds.ImagerPixelSpacing = [0.5, 0.4]
    ds.AcquisitionTime = "101502.5"
    for key, value in attributes.items():
        setattr(ds, key, value)
    for key in drop:
        delattr(ds, key)
    path = tmp_path / name
    ds.save_as(path, enforce_file_format=True)
    return path, pixels


def test_dicom_geometry_matches_hand_derived_camera(tmp_path):
    path, pixels = _dicom(tmp_path)
    view = io.view_from_dicom(path, sid=600.0, isocenter=(10.0, 20.0, 30.0))
    assert torch.equal(view.image, torch.from_numpy(pixels.astype(np.float32)))
    assert view.timestamp == pytest.approx(10 * 3600 + 15 * 60 + 2.5)
    camera = view.camera
    a, b = math.radians(30.0), math.radians(-10.0)
    to_detector = torch.tensor([math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b), math.sin(b)],
                               dtype=torch.float64)
    iso = torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64)
    assert torch.allclose(camera.center, iso - 600.0 * to_detector, atol=1e-9)
    uv, depth = camera.project(iso)
    assert torch.allclose(uv, torch.tensor([4.0, 3.0], dtype=torch.float64), atol=1e-9)
    assert float(depth) == pytest.approx(600.0)
    # K from SDD over the imager pixel spacing, row spacing 0.5 (v) and column spacing 0.4 (u).
    assert float(camera.intrinsic[0, 0]) == pytest.approx(1000 / 0.4)
    assert float(camera.intrinsic[1, 1]) == pytest.approx(1000 / 0.5)
    assert view.metadata["distance_source_to_isocenter"] == 600.0
    assert view.pose is not None and view.pose.alpha == 30.0


def test_dicom_isocenter_distance_from_enhanced_attribute(tmp_path):
    path, _ = _dicom(tmp_path, DistanceSourceToIsocenter=700.0)
    assert io.view_from_dicom(path).pose.sid == 700.0


def test_dicom_without_geometry_is_refused(tmp_path):
    path, _ = _dicom(tmp_path, drop=("PositionerPrimaryAngle", "ImagerPixelSpacing"))
    with pytest.raises(ValueError, match=r"PositionerPrimaryAngle \(0018,1510\).*ImagerPixelSpacing"):
        io.view_from_dicom(path, sid=600.0)
    path, _ = _dicom(tmp_path, "nosid.dcm")
    with pytest.raises(ValueError, match=r"sid=.*to the table"):
        io.view_from_dicom(path)


def test_enhanced_multi_frame_reads_each_frames_own_angle(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    from pydicom.sequence import Sequence as DicomSequence

    path, pixels = _dicom(tmp_path, "enhanced.dcm", drop=("PositionerPrimaryAngle",))
    ds = pydicom.dcmread(path)
    ds.NumberOfFrames = 2
    ds.PixelData = np.stack([pixels, pixels + 1]).tobytes()
    frames = []
    for angle in (10.0, 40.0):
        positioner = pydicom.Dataset()
        positioner.PositionerPrimaryAngle = angle
        item = pydicom.Dataset()
        item.FrameContentSequence = DicomSequence([positioner])
        frames.append(item)
    ds.PerFrameFunctionalGroupsSequence = DicomSequence(frames)
    ds.save_as(path)
    first, second = (io.view_from_dicom(path, sid=600.0, frame=k) for k in (0, 1))
    assert (first.pose.alpha, second.pose.alpha) == (10.0, 40.0)
    assert torch.equal(second.image, torch.from_numpy((pixels + 1).astype(np.float32)))
    with pytest.raises(ValueError, match=r"frame: expected an index in \[0, 2\)"):
        io.view_from_dicom(path, sid=600.0, frame=2)


def test_loop_x_file_hint_is_a_working_recipe(tmp_path):
    from fluorotwin.geometry import interop

    pose = LOOP_X.binned(16).replace(alpha=20.0, beta=-5.0)
    camera = pose.camera()
    spacing = (pose.detector_size[0] / pose.pixels[0], pose.detector_size[1] / pose.pixels[1])
    p3 = interop.to_projection(camera, units="mm", pixel_spacing=spacing)
    # Loop-X's 4x4 layout: the 3x4 rows in rows 0, 1 and 3, a depth row in row 2.
    p4 = np.stack([p3[0], p3[1], [0.0, 0.0, 1.0, 0.0], p3[2]])
    path, _ = _dicom(tmp_path, "loopx.dcm", drop=("PositionerPrimaryAngle", "PositionerSecondaryAngle"))
    pydicom = pytest.importorskip("pydicom")
    ds = pydicom.dcmread(path)
    ds.add_new((0x30BB, 0x0020), "LO", "BrainLAB")
    ds.add_new((0x30BB, 0x2073), "FD", p4.reshape(-1).tolist())
    ds.save_as(path)
    hint = r'interop\.from_projection\(P, image_size, units="mm", pixel_spacing='
    with pytest.raises(ValueError, match=r"PositionerPrimaryAngle.*Loop-X.*\(30BB,2073\).*" + hint):
        io.view_from_dicom(path, sid=600.0)
    # Following the hint gives back the camera that made the matrix.
    stored = np.asarray(pydicom.dcmread(path)[0x30BB, 0x2073].value, dtype=np.float64).reshape(4, 4)
    rebuilt = interop.from_projection(stored, camera.image_size, units="mm", pixel_spacing=spacing)
    point = torch.tensor([12.0, -30.0, 45.0], dtype=torch.float64)
    assert torch.allclose(rebuilt.project(point)[0], camera.project(point)[0], atol=1e-6)


def test_dicom_field_of_view_flip_and_rotation_change_the_camera(tmp_path):
    plain = io.view_from_dicom(_dicom(tmp_path)[0], sid=600.0).camera
    point = torch.tensor([30.0, -15.0, 8.0], dtype=torch.float64)
    u, v = plain.project(point)[0].tolist()
    flipped = io.view_from_dicom(_dicom(tmp_path, "f.dcm", FieldOfViewHorizontalFlip="YES")[0], sid=600.0)
    assert flipped.pose is None  # the camera is no longer the pose's own
    assert torch.allclose(flipped.camera.project(point)[0], torch.tensor([8 - u, v], dtype=torch.float64))


def test_dicom_rotation_matches_a_clockwise_turn(tmp_path):
    path, pixels = _dicom(tmp_path, FieldOfViewRotation=90, rows=8, columns=6)
    view = io.view_from_dicom(path, sid=600.0)
    assert view.camera.image_size == (8, 6)
    assert torch.equal(view.image, torch.from_numpy(pixels.astype(np.float32)))
    raw_rows, raw_columns = 6, 8  # detector before the clockwise turn: (H, W) = (6, 8)
    # Imager Pixel Spacing (0.5, 0.4) is for the stored rows and columns: the detector's are swapped.
    raw = CArmPose(alpha=30.0, beta=-10.0, sid=600.0, sdd=1000.0,
                   detector_size=(raw_rows * 0.4, raw_columns * 0.5), pixels=(raw_rows, raw_columns))
    point = torch.tensor([3.0, 4.0, -5.0], dtype=torch.float64)
    u, v = raw.camera().project(point)[0].tolist()
    assert torch.allclose(view.camera.project(point)[0], torch.tensor([raw_rows - v, u], dtype=torch.float64))


# ---------------------------------------------------------------------------------------------- meshes
def _sphere_grid(flip: bool = False):
    spacing = torch.tensor([2.0, 3.0, 2.5], dtype=torch.float64)
    affine = torch.eye(4, dtype=torch.float64)
    signs = torch.tensor([1.0, -1.0 if flip else 1.0, 1.0], dtype=torch.float64)
    affine[:3, :3] = torch.diag(spacing * signs)
    affine[:3, 3] = torch.tensor([-40.0, 50.0 if flip else -40.0, 60.0], dtype=torch.float64)
    grid = VoxelGrid((41, 28, 33), affine)
    center = torch.tensor([0.0, 5.0, 100.0], dtype=torch.float64)
    inside = torch.linalg.norm(grid.centers(dtype=torch.float64) - center, dim=-1) <= 20.0
    return grid, inside, center


@pytest.mark.parametrize("flip", [False, True])
def test_marching_cubes_surface_is_in_world_mm(flip):
    pytest.importorskip("skimage")
    grid, inside, center = _sphere_grid(flip)
    mesh = io.reconstruction_mesh(inside, grid)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * 20.0**3, rel=0.08)
    assert np.allclose(mesh.vertices.mean(0), center.numpy(), atol=1.0)
    radii = np.linalg.norm(mesh.vertices - center.numpy(), axis=1)
    assert radii.max() < 20.0 + 3.0 and radii.min() > 20.0 - 3.0


def test_mesh_errors():
    pytest.importorskip("skimage")
    grid, inside, _ = _sphere_grid()
    with pytest.raises(ValueError, match="empty"):
        io.reconstruction_mesh(torch.zeros_like(inside), grid)
    with pytest.raises(ValueError, match=r"grid\.shape"):
        io.reconstruction_mesh(inside[1:], grid)
    with pytest.raises(TypeError, match="grid"):
        io.reconstruction_mesh(inside)


class _Box:
    def __init__(self, lo, hi):
        self.lo, self.hi = torch.tensor(lo), torch.tensor(hi)


@pytest.mark.parametrize("suffix", ["ply", "stl", "glb", "obj"])
def test_box_and_surface_export_reload(tmp_path, suffix):
    trimesh = pytest.importorskip("trimesh")
    box = io.box_mesh(_Box([-10.0, 0.0, 5.0], [20.0, 4.0, 12.0]))
    assert box.volume == pytest.approx(30 * 4 * 7)
    assert np.allclose(box.bounds, [[-10, 0, 5], [20, 4, 12]])
    path = io.export_mesh(box, tmp_path / f"box.{suffix}")
    loaded = trimesh.load(path, force="mesh")
    assert np.allclose(loaded.bounds, box.bounds, atol=1e-5)
    assert loaded.volume == pytest.approx(box.volume, rel=1e-5)


def test_export_rejects_unknown_format(tmp_path):
    with pytest.raises(ValueError, match=r"\.ply, \.stl"):
        io.export_mesh(io.box_mesh(_Box([0.0, 0, 0], [1.0, 1, 1])), tmp_path / "x.vtk")
    with pytest.raises(ValueError, match="lo < hi"):
        io.box_mesh(_Box([0.0, 0, 0], [0.0, 1, 1]))


# ------------------------------------------------------------------------------------------ reconstructions
def test_reconstruction_round_trip_and_surface(tmp_path):
    pytest.importorskip("skimage")
    from fluorotwin.reconstruction import Reconstruction

    grid, inside, center = _sphere_grid()
    score = torch.rand(grid.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float32)
    reconstruction = Reconstruction.from_mask(grid, inside, score, prompt="liver", view_ids=("a", 2))
    loaded = io.load_json(io.save_json(reconstruction, tmp_path / "r.json"))
    assert loaded.prompt == "liver" and loaded.view_ids == ("a", 2)
    assert torch.equal(loaded.voxels, reconstruction.voxels)
    assert torch.equal(loaded.values, reconstruction.values)
    assert torch.equal(loaded.grid.world_from_index, grid.world_from_index)
    assert torch.equal(loaded.centroid, reconstruction.centroid)
    mesh = io.reconstruction_mesh(loaded)
    assert np.allclose(mesh.vertices.mean(0), center.numpy(), atol=1.0)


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
    with pytest.raises(ValueError, match="session document"):
        io.load_session(io.save_json(before, tmp_path / "loc.json"), _sphere_segmenter)


# ---------------------------------------------------------------------------------------------- NIfTI
def test_nifti_of_a_reconstruction_overlays_in_ras(tmp_path):
    nibabel = pytest.importorskip("nibabel")
    from fluorotwin.reconstruction import Reconstruction

    grid, inside, _ = _sphere_grid(flip=True)
    score = torch.full(grid.shape, 0.75, dtype=torch.float32)
    reconstruction = Reconstruction.from_mask(grid, inside, score)
    image = nibabel.load(io.save_nifti(reconstruction, tmp_path / "mask.nii.gz"))
    assert np.array_equal(np.asarray(image.dataobj), inside.numpy().astype(np.uint8))
    # A voxel index maps to RAS = (-x, -y, z) of its LPS world centre.
    index = torch.tensor([7.0, 3.0, 20.0], dtype=torch.float64)
    lps = grid.index_to_world(index).numpy()
    ras = image.affine @ np.r_[index.numpy(), 1.0]
    assert np.allclose(ras[:3], [-lps[0], -lps[1], lps[2]])
    scores = nibabel.load(io.save_nifti(reconstruction, tmp_path / "score.nii", score=True))
    assert np.allclose(np.asarray(scores.dataobj), np.where(inside.numpy(), 0.75, 0.0))
    with pytest.raises(ValueError, match=r"grid\.shape"):
        io.save_nifti(inside[1:], tmp_path / "bad.nii", grid)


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
    assert torch.equal(after.fallback.camera.projection_matrix, before.fallback.camera.projection_matrix)
    assert torch.equal(after.centroid, before.centroid.to(torch.float64))

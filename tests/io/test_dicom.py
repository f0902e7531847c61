"""fluorotwin.io.dicom: standard XA/RF/DX geometry and the Loop-X private geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import strategies as st

from fluorotwin import io
from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import LOOP_X, CArmPose
from fluorotwin.io.dicom import _monochrome_dataset

angles = st.floats(-180, 180, allow_nan=False)
tilts = st.floats(-90, 90, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)
_XA_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.12.1"  # X-Ray Angiographic Image Storage


# ---------------------------------------------------------------------------------------------- DICOM
def _dicom(tmp_path, name="x.dcm", *, drop=(), rows=6, columns=8, **attributes):
    pytest.importorskip("pydicom")
    pixels = np.arange(rows * columns, dtype=np.uint16).reshape(rows, columns)
    ds = _monochrome_dataset(_XA_IMAGE_STORAGE, "XA", pixels)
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



# ---------------------------------------------------------------------------------------------- Loop-X
def _loopx_camera(rows=1365, columns=1385, sdd=1219.4, mirrored=True, alpha=25.0, beta=-10.0):
    """A Loop-X-like camera: off-centre principal point ((704, 1051) scaled to the size), SDD as given,
    0.3 mm pixels, the image mirrored (K[0, 0] < 0) as the device stores it."""
    pose = LOOP_X.replace(alpha=alpha, beta=beta, sid=747.09, isocenter=(5.0, -12.0, 30.0))
    f = sdd / 0.3
    k = torch.tensor([[-f if mirrored else f, 0.0, 704.0 * columns / 1385], [0.0, f, 1051.0 * rows / 1365],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    return Camera(k, pose.camera().camera_from_world, (rows, columns))


def _points(n=200):
    generator = torch.Generator().manual_seed(7)
    return (torch.rand(n, 3, generator=generator, dtype=torch.float64) - 0.5) * 200.0


def test_loopx_real_size_round_trip_is_exact(tmp_path):
    pytest.importorskip("pydicom")
    camera = _loopx_camera()
    path = io.write_loopx_dicom(tmp_path / "pa.dcm", camera, acquisition_time="101502.250000",
                                view_label="OBLIQUE", source_angle=175.020058, detector_angle=355.026187,
                                source_direction="CCW", gantry_tilt=12.5, gantry_tilt_direction="BW")
    view = io.view_from_dicom(path)  # no argument: the file holds the whole camera
    assert view.camera.image_size == (1365, 1385) and view.image.shape == (1365, 1385)
    uv, depth = view.camera.project(_points())
    reference_uv, reference_depth = camera.project(_points())
    assert float((uv - reference_uv).abs().max()) <= 1e-6
    assert torch.allclose(depth, reference_depth, atol=1e-6)
    assert float(view.camera.intrinsic[0, 0]) < 0 and view.metadata["mirrored"] is True
    assert view.metadata["distance_source_to_detector"] == pytest.approx(1219.4, abs=1e-6)
    assert view.metadata["principal_point"] == pytest.approx([704.0, 1051.0], abs=1e-6)
    assert view.pose is None and view.metadata["geometry"] == "loopx"
    # 2024-01-01 (the writer's default date) is 19723 days after 1970-01-01.
    assert view.timestamp == pytest.approx(19723 * 86400 + 10 * 3600 + 15 * 60 + 2.25, abs=1e-6)
    assert view.metadata["loopx_source_angle"] == pytest.approx(175.020058)
    assert view.metadata["loopx_detector_angle"] == pytest.approx(355.026187)
    directions = (view.metadata["loopx_source_direction"], view.metadata["loopx_gantry_tilt_direction"])
    assert directions == ("CCW", "BW")
    assert view.metadata["loopx_gantry_tilt"] == 12.5 and view.metadata["loopx_view_label"] == "OBLIQUE"
    expected = np.arange(1365 * 1385).reshape(1365, 1385) % 65536
    assert torch.equal(view.image, torch.from_numpy(expected.astype(np.float32)))


def _private(ds, offset):
    return ds[0x30BB, 0x2000 | offset]


@pytest.mark.parametrize("sdd, mirrored", [(1247.5, True), (1247.2, False)])
def test_loopx_private_values_are_stored_as_the_device_stores_them(tmp_path, sdd, mirrored):
    pydicom = pytest.importorskip("pydicom")
    camera = _loopx_camera(45, 47, sdd, mirrored)
    path = io.write_loopx_dicom(tmp_path / "x.dcm", camera)
    ds = pydicom.dcmread(path)
    assert ds[0x30BB, 0x0010].value == "medPhoton 1.0" and ds[0x30BB, 0x0020].value == io.LOOPX_CREATOR
    assert all(_private(ds, o).VR == "UN" for o in (0x73, 0x80, 0x81, 0x82, 0x83, 0x84))
    p4 = np.frombuffer(_private(ds, 0x73).value, "<f8").reshape(4, 4)
    # The origin of the patient frame projects at a depth of about the source-isocentre distance.
    assert 700 < p4[3, 3] < 800
    # Independent check of the vector encoding: origin + x col + y row projects to (x, y) detector mm.
    device = {o: np.frombuffer(_private(ds, o).value, "<f8") for o in (0x81, 0x82, 0x83)}
    to_patient = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])  # (x, y, z)_device = (-x, -z, -y)_patient
    point = to_patient @ (device[0x81] + 30.0 * device[0x82] + 7.5 * device[0x83])
    projected = p4[[0, 1, 3]] @ np.r_[point, 1.0]
    assert projected[:2] / projected[2] == pytest.approx([30.0, 7.5], abs=1e-9)
    view = io.view_from_dicom(path)
    assert float((view.camera.project(_points())[0] - camera.project(_points())[0]).abs().max()) <= 1e-6
    assert view.metadata["mirrored"] is mirrored
    assert view.metadata["distance_source_to_detector"] == pytest.approx(sdd, abs=1e-6)


@pytest.mark.parametrize("offset", [0x73, 0x80, 0x81, 0x82, 0x83])
def test_loopx_missing_or_corrupt_geometry_names_file_and_tag(tmp_path, offset):
    pydicom = pytest.importorskip("pydicom")
    path = io.write_loopx_dicom(tmp_path / "x.dcm", _loopx_camera(30, 32))
    tag = rf"\(30BB,20{offset:02X}\)"
    ds = pydicom.dcmread(path)
    del ds[0x30BB, 0x2000 | offset]
    ds.save_as(tmp_path / "missing.dcm")
    with pytest.raises(ValueError, match=rf"missing\.dcm: {tag} .*missing"):
        io.view_from_dicom(tmp_path / "missing.dcm")
    ds = pydicom.dcmread(path)
    _private(ds, offset).value = _private(ds, offset).value[:-8]
    ds.save_as(tmp_path / "short.dcm")
    with pytest.raises(ValueError, match=rf"short\.dcm: {tag} .*bytes"):
        io.view_from_dicom(tmp_path / "short.dcm")
    ds = pydicom.dcmread(path)
    values = np.frombuffer(_private(ds, offset).value, "<f8").copy()
    values[0] = np.nan
    _private(ds, offset).value = values.tobytes()
    ds.save_as(tmp_path / "nan.dcm")
    with pytest.raises(ValueError, match=rf"nan\.dcm: {tag} .*finite"):
        io.view_from_dicom(tmp_path / "nan.dcm")


@pytest.mark.parametrize("offset, text", [(0x84, "abc"), (0x85, "LEFT"), (0x88, "nan"), (0x89, "UP")])
def test_loopx_corrupt_descriptive_element_names_the_tag(tmp_path, offset, text):
    pydicom = pytest.importorskip("pydicom")
    path = io.write_loopx_dicom(tmp_path / "x.dcm", _loopx_camera(30, 32))
    ds = pydicom.dcmread(path)
    _private(ds, offset).value = text.encode() + b" " * (len(text) % 2)
    ds.save_as(path)
    with pytest.raises(ValueError, match=rf"x\.dcm: \(30BB,20{offset:02X}\)"):
        io.view_from_dicom(path)


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("source_angle", math.nan, "source_angle: expected a finite number of degrees"),
        ("gantry_tilt", math.inf, "gantry_tilt: expected a finite number of degrees"),
        ("detector_angle", "90", "detector_angle: expected a finite number of degrees"),
        ("source_direction", "clockwise", "source_direction: expected one of CW or CCW"),
        ("gantry_tilt_direction", "forward", "gantry_tilt_direction: expected one of FW or BW"),
        ("view_label", "PA \u2013 links", "view_label: expected ASCII text"),
        ("acquisition_time", "10:15", "acquisition_time: expected DICOM TM"),
        ("acquisition_date", "2024-01-01", "acquisition_date: expected DICOM DA"),
    ],
)
def test_loopx_writer_refuses_what_its_reader_would(tmp_path, option, value, message):
    """Every file `write_loopx_dicom` writes reads back: a value the reader refuses is refused by name
    before anything is written."""
    pytest.importorskip("pydicom")
    with pytest.raises(ValueError, match=message):
        io.write_loopx_dicom(tmp_path / "x.dcm", _loopx_camera(30, 32), **{option: value})
    assert not (tmp_path / "x.dcm").exists()
    written = io.write_loopx_dicom(tmp_path / "y.dcm", _loopx_camera(30, 32), source_direction="ccw",
                                   source_angle=np.float32(12.5), acquisition_time="1015")
    metadata = io.view_from_dicom(written).metadata
    assert metadata["loopx_source_direction"] == "CCW" and metadata["loopx_source_angle"] == 12.5


def test_loopx_encodings_that_disagree_are_refused(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    path = io.write_loopx_dicom(tmp_path / "x.dcm", _loopx_camera(30, 32))
    ds = pydicom.dcmread(path)
    source = np.frombuffer(_private(ds, 0x80).value, "<f8").copy()
    source[0] += 5.0  # 5 mm: several pixels at the detector
    _private(ds, 0x80).value = source.tobytes()
    ds.save_as(tmp_path / "moved.dcm")
    message = (r"moved\.dcm: the projection matrix \(30BB,2073\) and the source and detector vectors "
               r"\(30BB,2080\)-\(30BB,2083\).*different cameras")
    with pytest.raises(ValueError, match=message):
        io.view_from_dicom(tmp_path / "moved.dcm")
    ds = pydicom.dcmread(path)
    _private(ds, 0x73).value = (-np.frombuffer(_private(ds, 0x73).value, "<f8")).tobytes()  # sign flipped
    ds.save_as(tmp_path / "negated.dcm")
    with pytest.raises(ValueError, match=r"negated\.dcm: .*behind the other"):
        io.view_from_dicom(tmp_path / "negated.dcm")


def test_loopx_elements_are_found_through_their_creator(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    camera = _loopx_camera(30, 32)
    path = io.write_loopx_dicom(tmp_path / "x.dcm", camera)
    ds = pydicom.dcmread(path)
    # The same elements in the block of a creator at (30BB,0021): (30BB,21xx).
    moved = pydicom.Dataset()
    for element in ds:
        if element.tag.group == 0x30BB and element.tag.element >> 8 == 0x20:
            moved.add_new((0x30BB, 0x2100 | (element.tag.element & 0xFF)), "UN", element.value)
    for element in list(ds):
        if element.tag.group == 0x30BB and (element.tag.element >> 8 == 0x20 or element.tag.element == 0x20):
            del ds[element.tag]
    ds.add_new((0x30BB, 0x0021), "LO", io.LOOPX_CREATOR)
    ds.update(moved)
    ds.save_as(tmp_path / "moved.dcm")
    view = io.view_from_dicom(tmp_path / "moved.dcm")
    assert view.metadata["private_block"] == "(30BB,21xx)"
    assert float((view.camera.project(_points())[0] - camera.project(_points())[0]).abs().max()) <= 1e-6
    # No creator at all: the raw tags of a medPhoton file are read.
    ds = pydicom.dcmread(path)
    del ds[0x30BB, 0x0020]
    ds.save_as(tmp_path / "anonymized.dcm")
    assert io.view_from_dicom(tmp_path / "anonymized.dcm").metadata["private_block"] == "(30BB,20xx)"
    # Another creator owns the block: not read as Loop-X (the standard reader then names what is missing).
    ds.add_new((0x30BB, 0x0020), "LO", "Somebody Else 1.0")
    ds.save_as(tmp_path / "foreign.dcm")
    message = r"foreign\.dcm: cannot build the X-ray geometry.*no private creator"
    with pytest.raises(ValueError, match=message):
        io.view_from_dicom(tmp_path / "foreign.dcm")


def test_views_from_dicom_sorts_by_time_and_never_mixes_frames_of_reference(tmp_path):
    pytest.importorskip("pydicom")
    folder = tmp_path / "session"
    folder.mkdir()
    (folder / "README.txt").write_text("not DICOM")  # skipped in a folder
    times = {"b.dcm": "101500.5", "a.dcm": "101700.0", "c.dcm": "101400.0"}
    cameras = {}
    for i, (name, time) in enumerate(times.items()):
        cameras[name] = _loopx_camera(30, 32, alpha=30.0 * i)
        io.write_loopx_dicom(folder / name, cameras[name], acquisition_time=time,
                             frame_of_reference_uid="1.2.3", study_instance_uid="1.2")
    views = io.views_from_dicom(folder)
    assert [v.timestamp for v in views] == sorted(v.timestamp for v in views)
    assert [v.metadata["frame_of_reference_uid"] for v in views] == ["1.2.3"] * 3
    assert torch.allclose(views[-1].camera.projection_matrix, cameras["a.dcm"].projection_matrix, atol=1e-9)
    io.write_loopx_dicom(folder / "d.dcm", _loopx_camera(30, 32), frame_of_reference_uid="9.9.9")
    with pytest.raises(ValueError, match=r"2 Frames of Reference.*frame_of_reference=.*'1\.2\.3'.*'9\.9\.9'"):
        io.views_from_dicom(folder)
    assert len(io.views_from_dicom(folder, frame_of_reference="9.9.9")) == 1
    assert len(io.views_from_dicom(sorted(folder.glob("*.dcm")), frame_of_reference="1.2.3")) == 3
    with pytest.raises(ValueError, match=r"frame_of_reference: expected one of"):
        io.views_from_dicom(folder, frame_of_reference="1.2.4")


def test_views_from_dicom_cine_gives_a_view_per_frame_and_needs_times(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    path, pixels = _dicom(tmp_path, "cine.dcm")
    ds = pydicom.dcmread(path)
    ds.NumberOfFrames = 3
    ds.FrameTime = 100.0  # ms
    ds.PositionerPrimaryAngleIncrement = [0.0, 5.0, 10.0]
    ds.PixelData = np.stack([pixels, pixels + 1, pixels + 2]).tobytes()
    ds.save_as(path)
    views = io.views_from_dicom([path], sid=600.0)
    assert [v.pose.alpha for v in views] == [30.0, 35.0, 40.0]
    start = 10 * 3600 + 15 * 60 + 2.5
    assert [v.timestamp for v in views] == pytest.approx([start, start + 0.1, start + 0.2])
    assert [v.view_id for v in views] == [f"{ds.SOPInstanceUID}#{k}" for k in range(3)]
    untimed, _ = _dicom(tmp_path, "untimed.dcm", drop=("AcquisitionTime",))
    with pytest.raises(ValueError, match=r"no AcquisitionTime \(0008,0032\), AcquisitionDateTime "
                                         r"\(0008,002A\) or FrameAcquisitionDateTime \(0018,9074\) in "
                                         r".*untimed\.dcm"):
        io.views_from_dicom([path, untimed], sid=600.0)


@pytest.mark.filterwarnings("ignore:Invalid value for VR TM")  # the malformed time written on purpose
def test_standard_attribute_errors_name_file_and_tag(tmp_path):
    path, _ = _dicom(tmp_path, ImagerPixelSpacing=[0.5])
    with pytest.raises(ValueError, match=r"x\.dcm: ImagerPixelSpacing \(0018,1164\): expected 2"):
        io.view_from_dicom(path, sid=600.0)
    path, _ = _dicom(tmp_path, "sdd.dcm", DistanceSourceToDetector=500.0)  # before: a raw pydantic error
    message = r"sdd\.dcm: the geometry of .*DistanceSourceToDetector \(0018,1110\)"
    with pytest.raises(ValueError, match=message):
        io.view_from_dicom(path, sid=600.0)
    path, _ = _dicom(tmp_path, "time.dcm", AcquisitionTime="99")
    with pytest.raises(ValueError, match=r"time\.dcm: AcquisitionTime \(0008,0032\)"):
        io.view_from_dicom(path, sid=600.0)
    path, _ = _dicom(tmp_path, "flip.dcm", FieldOfViewHorizontalFlip="MAYBE")
    with pytest.raises(ValueError, match=r"flip\.dcm: FieldOfViewHorizontalFlip \(0018,7034\)"):
        io.view_from_dicom(path, sid=600.0)
    (tmp_path / "junk.dcm").write_bytes(b"\x00" * 10)
    with pytest.raises(ValueError, match=r"junk\.dcm: not a readable DICOM file"):
        io.view_from_dicom(tmp_path / "junk.dcm")


def test_an_integer_dtype_too_narrow_for_the_pixels_is_refused(tmp_path):
    pytest.importorskip("pydicom")
    camera = _loopx_camera().resized((60, 62))
    image = np.full((60, 62), 40000, dtype=np.uint16)  # 16-bit raw, as the device stores it
    path = io.write_loopx_dicom(tmp_path / "hot.dcm", camera, image,
                                pixel_spacing=(0.3 * 1365 / 60, 0.3 * 1385 / 62))
    with pytest.raises(ValueError, match=r"dtype: torch.int8 cannot hold the pixel values .* 40000"):
        io.view_from_dicom(path, dtype=torch.int8)
    assert int(io.view_from_dicom(path, dtype=torch.int32).image.max()) == 40000
    assert float(io.view_from_dicom(path).image.max()) == 40000.0


def test_enhanced_field_of_view_flip_in_a_functional_group_is_read(tmp_path):
    """Enhanced XA keeps Field of View Rotation and Horizontal Flip in a functional group (Field of View
    Sequence (0018,9432)): the flip found there mirrors the camera exactly as a top-level one does."""
    pydicom = pytest.importorskip("pydicom")
    top_path, _ = _dicom(tmp_path, "top.dcm", DistanceSourceToIsocenter=600.0, FieldOfViewRotation=0,
                         FieldOfViewHorizontalFlip="YES")
    nested_path, _ = _dicom(tmp_path, "nested.dcm", DistanceSourceToIsocenter=600.0)
    ds = pydicom.dcmread(nested_path)
    fov = pydicom.Dataset()
    fov.FieldOfViewRotation = 0
    fov.FieldOfViewHorizontalFlip = "YES"
    shared = pydicom.Dataset()
    shared.FieldOfViewSequence = pydicom.sequence.Sequence([fov])
    ds.SharedFunctionalGroupsSequence = pydicom.sequence.Sequence([shared])
    ds.save_as(nested_path)
    top, nested = io.view_from_dicom(top_path), io.view_from_dicom(nested_path)
    plain = io.view_from_dicom(_dicom(tmp_path, "plain.dcm", DistanceSourceToIsocenter=600.0)[0])
    assert nested.metadata["field_of_view_horizontal_flip"] and nested.pose is None
    assert torch.allclose(nested.camera.projection_matrix, top.camera.projection_matrix)
    assert torch.allclose(nested.camera.projection_matrix, plain.camera.flip_u().projection_matrix)


def test_cine_angle_increments_shorter_than_the_frames_are_refused(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    path, pixels = _dicom(tmp_path, "cine.dcm", DistanceSourceToIsocenter=600.0)
    ds = pydicom.dcmread(path)
    ds.NumberOfFrames = 3
    ds.PixelData = np.stack([pixels] * 3).tobytes()
    ds.PositionerPrimaryAngleIncrement = [0.0, 30.0]
    ds.save_as(path)
    with pytest.raises(ValueError, match=r"PositionerPrimaryAngleIncrement \(0018,1520\): expected a value "
                                         r"per frame \(3\), got 2"):
        io.views_from_dicom(path)
    ds.PositionerPrimaryAngleIncrement = [0.0, 30.0, 60.0]
    ds.save_as(path)
    assert [v.pose.alpha for v in io.views_from_dicom(path)] == [30.0, 60.0, 90.0]


@pytest.mark.filterwarnings("ignore:Invalid value for VR TM")
def test_reduced_precision_times_and_acquisition_datetime_order_the_session(tmp_path):
    """TM may leave out its trailing components (PS3.5: "1015" is 10:15); Enhanced XA files may carry
    only Acquisition DateTime (0008,002A). Both order the session; a malformed TM is still refused."""
    early, _ = _dicom(tmp_path, "early.dcm", AcquisitionTime="1015", AcquisitionDate="20261217")
    late, _ = _dicom(tmp_path, "late.dcm", drop=("AcquisitionTime",), AcquisitionDateTime="20261217101600.5")
    hour, _ = _dicom(tmp_path, "hour.dcm", AcquisitionTime="09", AcquisitionDate="20261217")
    views = io.views_from_dicom([late, early, hour], sid=600.0)
    day = 20804 * 86400.0  # 2026-12-17, days after 1970-01-01
    expected = [9 * 3600.0, 10 * 3600 + 15 * 60.0, 10 * 3600 + 16 * 60 + 0.5]
    assert [v.timestamp - day for v in views] == expected
    for bad in ("101", "10:15", "1015.5", "256000"):
        path, _ = _dicom(tmp_path, "bad.dcm", AcquisitionTime=bad)
        with pytest.raises(ValueError, match=r"AcquisitionTime \(0008,0032\)"):
            io.view_from_dicom(path, sid=600.0)


def test_dated_and_undated_images_are_not_ordered_by_guess(tmp_path):
    """An undated image would sort before every dated one and could become the current image unseen."""
    dated, _ = _dicom(tmp_path, "dated.dcm", AcquisitionDate="20261217", AcquisitionTime="090000")
    undated, _ = _dicom(tmp_path, "undated.dcm", AcquisitionTime="170000")
    with pytest.raises(ValueError, match=r"undated\.dcm have none"):
        io.views_from_dicom([dated, undated], sid=600.0)


def test_a_folder_skips_its_dicomdir_and_objects_without_pixels(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    folder = tmp_path / "session"
    folder.mkdir()
    _dicom(folder, "a.dcm", AcquisitionTime="100000")
    _dicom(folder, "b.dcm", AcquisitionTime="100100", PositionerPrimaryAngle=90.0)
    report, _ = _dicom(folder, "dose.dcm", drop=("AcquisitionTime",))
    ds = pydicom.dcmread(report)
    del ds.PixelData
    ds.save_as(report)
    from pydicom.fileset import FileSet

    listed = pydicom.dcmread(folder / "a.dcm")
    listed.PatientID, listed.PatientName, listed.StudyID = "P1", "X", "1"
    listed.StudyInstanceUID, listed.SeriesInstanceUID = "1.2.3", "1.2.3.1"
    listed.StudyDate, listed.StudyTime = "20261217", "100000"
    listed.SeriesNumber = listed.InstanceNumber = 1
    directory = FileSet()
    directory.add(listed)
    directory.write(tmp_path / "export")
    (tmp_path / "export" / "DICOMDIR").rename(folder / "DICOMDIR")
    views = io.views_from_dicom(folder, sid=600.0)
    assert [v.pose.alpha for v in views] == [30.0, 90.0]
    with pytest.raises(ValueError, match=r"dose\.dcm"):  # a file named explicitly is read, and refused
        io.views_from_dicom([folder / "a.dcm", report], sid=600.0)


def test_half_precision_that_would_change_pixels_is_refused(tmp_path):
    path, pixels = _dicom(tmp_path, rows=4, columns=4)
    assert torch.equal(io.view_from_dicom(path, sid=600.0, dtype=torch.float16).image,
                       torch.from_numpy(pixels.astype(np.float16)))  # 0..15: exact
    pydicom = pytest.importorskip("pydicom")
    ds = pydicom.dcmread(path)
    ds.PixelData = np.full((4, 4), 65535, np.uint16).tobytes()  # inf in float16
    ds.save_as(path)
    for dtype in (torch.float16, torch.bfloat16):
        with pytest.raises(ValueError, match=f"dtype: {dtype} cannot hold the pixel values"):
            io.view_from_dicom(path, sid=600.0, dtype=dtype)
    assert float(io.view_from_dicom(path, sid=600.0).image.max()) == 65535.0


def test_reader_options_take_any_point_type(tmp_path):
    path, _ = _dicom(tmp_path)
    points = [(1.0, 2.0, 3.0), [1, 2, 3], np.array([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 3.0])]
    centres = [io.view_from_dicom(path, sid=600.0, isocenter=p).pose.isocenter for p in points]
    assert all(c == (1.0, 2.0, 3.0) for c in centres)


@pytest.mark.parametrize(
    ("options", "error", "message"),
    [
        (dict(isocenter=(0.0, 0.0)), ValueError, "isocenter: expected 3 finite coordinates"),
        (dict(isocenter=(math.nan, 0.0, 0.0)), ValueError, "isocenter: expected 3 finite coordinates"),
        (dict(isocenter="abc"), ValueError, "isocenter: expected 3 finite coordinates"),
        (dict(sid="600mm"), ValueError, "sid: expected a positive source-isocentre distance"),
        (dict(sid=math.nan), ValueError, "sid: expected a positive source-isocentre distance"),
        (dict(sid=-5.0), ValueError, "sid: expected a positive source-isocentre distance"),
        (dict(dtype=np.float32), TypeError, "dtype: expected a real torch dtype"),
        (dict(dtype=torch.complex64), TypeError, "dtype: expected a real torch dtype"),
    ],
)
def test_reader_options_are_refused_by_name(tmp_path, options, error, message):
    """The caller's own bad option is named, not blamed on the file's attributes."""
    path, _ = _dicom(tmp_path)
    for read in (io.view_from_dicom, io.views_from_dicom):
        with pytest.raises(error, match=message):
            read(path, **({"sid": 600.0} | options))


@pytest.mark.parametrize("alpha", [0.0, 30.0, -90.0])
def test_patient_orientation_mirrors_the_camera_to_the_stored_pixels(tmp_path, alpha):
    """The positioner geometry puts the image as seen from the source. Patient Orientation (0020,0020)
    says where the patient's directions run in the stored pixels: letters that agree leave the camera
    (and its pose) as it is; the opposite row letter (a PA image stored facing the patient, as the Loop-X
    stores its own) flips u; the opposite column letter flips v; a perpendicular direction is refused."""
    plain = io.view_from_dicom(_dicom(tmp_path, "plain.dcm", PositionerPrimaryAngle=alpha)[0], sid=600.0)
    # Independently: LPS +x is the patient's left, +y posterior; at LAO alpha the camera's +u runs toward
    # the patient's right and anterior (as seen from the source, the detector anterior at alpha = 0).
    a = math.radians(alpha)
    row = np.array([-math.cos(a), -math.sin(a)])
    axis = int(abs(row[1]) > abs(row[0]))
    letter = ("L" if row[0] > 0 else "R") if axis == 0 else ("P" if row[1] > 0 else "A")
    opposite = {"L": "R", "R": "L", "A": "P", "P": "A"}[letter]

    def read(name, orientation):
        path, _ = _dicom(tmp_path, name, PositionerPrimaryAngle=alpha, PatientOrientation=orientation)
        return io.view_from_dicom(path, sid=600.0)

    view = read("agree.dcm", [letter, "F"])
    assert torch.allclose(view.camera.projection_matrix, plain.camera.projection_matrix)
    assert view.pose is not None and not view.metadata["patient_orientation_mirrored"]
    view = read("mirrored.dcm", [opposite, "F"])
    assert torch.allclose(view.camera.projection_matrix, plain.camera.flip_u().projection_matrix)
    assert view.pose is None and view.metadata["patient_orientation_mirrored"]
    view = read("upside.dcm", [letter, "H"])
    assert torch.allclose(view.camera.projection_matrix, plain.camera.flip_v().projection_matrix)
    crossed, _ = _dicom(tmp_path, "crossed.dcm", PositionerPrimaryAngle=alpha, PatientOrientation=["F", "L"])
    with pytest.raises(ValueError, match=r"crossed\.dcm: PatientOrientation \(0020,0020\) = "
                                         r"'F\\\\L' does not"):
        io.view_from_dicom(crossed, sid=600.0)
    bad, _ = _dicom(tmp_path, "bad.dcm", PatientOrientation=["X", "F"])
    with pytest.raises(ValueError, match=r"PatientOrientation \(0020,0020\): expected two values"):
        io.view_from_dicom(bad, sid=600.0)


@pytest.mark.parametrize("mirrored", [True, False])
def test_loopx_writer_labels_the_patient_orientation_of_its_camera(tmp_path, mirrored):
    """A real Loop-X PA image (mirrored, FACTS) says "L\\F"; the writer derives the letters from the
    camera, so an unmirrored one says "R\\F"; each letter agrees with where the camera moves the patient."""
    pydicom = pytest.importorskip("pydicom")
    camera = _loopx_camera(30, 32, mirrored=mirrored, alpha=0.0, beta=0.0)
    ds = pydicom.dcmread(io.write_loopx_dicom(tmp_path / "x.dcm", camera))
    assert list(ds.PatientOrientation) == (["L", "F"] if mirrored else ["R", "F"])
    oblique = _loopx_camera(30, 32, alpha=60.0, beta=0.0)
    row, column = pydicom.dcmread(io.write_loopx_dicom(tmp_path / "o.dcm", oblique)).PatientOrientation
    iso = torch.tensor([5.0, -12.0, 30.0], dtype=torch.float64)
    unit = {"L": (1, 0, 0), "R": (-1, 0, 0), "P": (0, 1, 0), "A": (0, -1, 0), "H": (0, 0, 1), "F": (0, 0, -1)}
    step = float(oblique.project(iso + 10.0 * torch.tensor(unit[row[0]], dtype=torch.float64))[0][0]
                 - oblique.project(iso)[0][0])
    assert len(row) == 2 and step > 0  # an oblique view: two letters, the first one's way is +u
    assert column == "F"


@pytest.mark.filterwarnings("ignore:Invalid value for VR DA")  # pydicom warns as the test writes its bad date
def test_a_session_crossing_midnight_stays_in_order(tmp_path):
    """With the date known the timestamp counts from 1970-01-01, so 23:59 comes before 00:01 of the next
    day for the twin too (it orders views by timestamp); without a date it is the second of the day."""
    late, _ = _dicom(tmp_path, "late.dcm", AcquisitionDate="20261217", AcquisitionTime="235900")
    early, _ = _dicom(tmp_path, "early.dcm", AcquisitionDate="20261218", AcquisitionTime="000100",
                      PositionerPrimaryAngle=90.0)
    views = io.views_from_dicom([early, late], sid=600.0)
    assert [v.pose.alpha for v in views] == [30.0, 90.0]
    assert views[1].timestamp - views[0].timestamp == pytest.approx(120.0)
    assert io.view_from_dicom(_dicom(tmp_path, "undated.dcm")[0], sid=600.0).timestamp == pytest.approx(
        10 * 3600 + 15 * 60 + 2.5)
    bad, _ = _dicom(tmp_path, "bad.dcm", AcquisitionDate="20261341")
    with pytest.raises(ValueError, match=r"AcquisitionDate \(0008,0022\): expected YYYYMMDD"):
        io.view_from_dicom(bad, sid=600.0)



def _datetime_file(tmp_path, keyword, value):
    """A standard file timed only by `keyword` = `value`: Acquisition DateTime (0008,002A) at the top
    level, or Frame Acquisition DateTime (0018,9074) in frame 0's Frame Content Sequence (Enhanced XA)."""
    pydicom = pytest.importorskip("pydicom")
    path, _ = _dicom(tmp_path, "dt.dcm", drop=("AcquisitionTime",))
    ds = pydicom.dcmread(path)
    if keyword == "AcquisitionDateTime":
        ds.AcquisitionDateTime = value
    else:
        content = pydicom.Dataset()
        content.FrameAcquisitionDateTime = value
        frame = pydicom.Dataset()
        frame.FrameContentSequence = pydicom.sequence.Sequence([content])
        ds.PerFrameFunctionalGroupsSequence = pydicom.sequence.Sequence([frame])
    ds.save_as(path)
    return path


@pytest.mark.filterwarnings("ignore:Invalid value for VR DT")  # the malformed dates written on purpose
@pytest.mark.parametrize("keyword, tag", [("AcquisitionDateTime", "(0008,002A)"),
                                          ("FrameAcquisitionDateTime", "(0018,9074)")])
def test_a_bad_date_is_reported_under_the_attribute_it_came_from(tmp_path, keyword, tag):
    """A DateTime's date part (month 13 here; its time is fine) is refused under that DateTime's own
    keyword and tag, not under Acquisition Date (0008,0022), which the file does not hold."""
    path = _datetime_file(tmp_path, keyword, "20261317101600.5")
    for read in (io.view_from_dicom, lambda p, **options: io.views_from_dicom([p], **options)):
        with pytest.raises(ValueError) as caught:
            read(path, sid=600.0)
        message = str(caught.value)
        assert f"dt.dcm: {keyword} {tag}: expected YYYYMMDDHH" in message and "'20261317101600.5'" in message
        assert "(0008,0022)" not in message and "AcquisitionDate " not in message
    day = 20804 * 86400.0  # 2026-12-17, days after 1970-01-01
    good = _datetime_file(tmp_path, keyword, "20261217101600.5")
    assert io.view_from_dicom(good, sid=600.0).timestamp == day + 10 * 3600 + 16 * 60 + 0.5


def test_a_cine_frame_without_its_own_time_is_refused_by_name(tmp_path):
    """Enhanced XA: frame 0 timed by its own Frame Acquisition DateTime, frame 1 by nothing. The session's
    order cannot be known, and the refusal names the frame and the file (not an unpacking error)."""
    pydicom = pytest.importorskip("pydicom")
    path, pixels = _dicom(tmp_path, "cine.dcm", drop=("AcquisitionTime",))
    ds = pydicom.dcmread(path)
    ds.NumberOfFrames = 2
    ds.PixelData = np.stack([pixels, pixels]).tobytes()
    content = pydicom.Dataset()
    content.FrameAcquisitionDateTime = "20261217101600"
    timed, untimed = pydicom.Dataset(), pydicom.Dataset()
    timed.FrameContentSequence = pydicom.sequence.Sequence([content])
    ds.PerFrameFunctionalGroupsSequence = pydicom.sequence.Sequence([timed, untimed])
    ds.save_as(path)
    with pytest.raises(ValueError, match=r"frame 1 of .*cine\.dcm has no FrameAcquisitionDateTime "
                                         r"\(0018,9074\)"):
        io.views_from_dicom(path, sid=600.0)
    content = pydicom.Dataset()
    content.FrameAcquisitionDateTime = "20261217101500"  # frame 1 acquired first: it sorts first
    untimed.FrameContentSequence = pydicom.sequence.Sequence([content])
    ds.save_as(path)
    day = 20804 * 86400.0  # 2026-12-17, days after 1970-01-01
    views = io.views_from_dicom(path, sid=600.0)
    assert [(v.metadata["frame"], v.timestamp - day) for v in views] == [(1, 36900.0), (0, 36960.0)]


@pytest.mark.filterwarnings("ignore:Invalid value for VR DA")  # the malformed dates written on purpose
@pytest.mark.parametrize("date", ["2026121", "202612170", "2026-12-17"])
def test_an_acquisition_date_that_is_not_eight_digits_is_refused(tmp_path, date):
    """DA is exactly YYYYMMDD (PS3.5 6.2): a date with a digit missing ("2026121", once read as 2026-12-01)
    or one too many is refused, not read as some day."""
    path, _ = _dicom(tmp_path, "date.dcm", AcquisitionDate=date)
    with pytest.raises(ValueError, match=rf"date\.dcm: AcquisitionDate \(0008,0022\): expected YYYYMMDD, got "
                                         rf"'{date}'"):
        io.view_from_dicom(path, sid=600.0)


def test_a_cine_run_past_midnight_sorts_by_its_frames_times(tmp_path):
    """A cine frame whose offset carries it into the next day comes after that day's earlier images:
    the session is ordered by timestamp, not by (date, seconds of the acquisition's day)."""
    pydicom = pytest.importorskip("pydicom")
    path, pixels = _dicom(tmp_path, "cine.dcm", AcquisitionDate="20261217", AcquisitionTime="235959.5")
    ds = pydicom.dcmread(path)
    ds.NumberOfFrames = 3
    ds.FrameTime = 1000.0  # ms: the frames at 23:59:59.5, 00:00:00.5 and 00:00:01.5
    ds.PositionerPrimaryAngleIncrement = [0.0, 5.0, 10.0]
    ds.PixelData = np.stack([pixels, pixels + 1, pixels + 2]).tobytes()
    ds.save_as(path)
    single, _ = _dicom(tmp_path, "next_day.dcm", AcquisitionDate="20261218", AcquisitionTime="000001")
    views = io.views_from_dicom([path, single], sid=600.0)
    assert [v.pose.alpha for v in views] == [30.0, 35.0, 30.0, 40.0]  # the single image is at 00:00:01
    stamps = [v.timestamp for v in views]
    assert stamps == sorted(stamps) and stamps[2] - stamps[0] == pytest.approx(1.5)

"""Files to a 3D answer: a synthetic Loop-X series through `localize_files` and `fluorotwin localize`."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from fluorotwin import cli
from fluorotwin.io import write_loopx_dicom
from fluorotwin.pipeline import localize_files, segmenter_from_spec
from fluorotwin.segment import OracleSegmenter
from fluorotwin.twin import DigitalTwin
from tests.segment.spheres import SPHERES, GridSpheres, make_views

SEGMENTER_MODULE = textwrap.dedent('''
    from fluorotwin.segment import OracleSegmenter
    from tests.segment.spheres import GridSpheres

    _oracle = OracleSegmenter(GridSpheres())


    def segment(view, prompts):
        return _oracle(view, prompts)
''')


@pytest.fixture()
def series(tmp_path, monkeypatch):
    """Three Loop-X files (mirrored images, as the device stores them) and an importable segmenter."""
    (tmp_path / "sphere_segmenter.py").write_text(SEGMENTER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    folder = tmp_path / "series"
    folder.mkdir()
    for i, view in enumerate(make_views(3, 64)):
        write_loopx_dicom(folder / f"img{i}.dcm", view.camera.flip_u(), np.zeros((64, 64), np.uint16),
                          pixel_spacing=1536 * 0.194 / 64, acquisition_time=f"1015{10 + i:02d}.000000",
                          frame_of_reference_uid="1.2.826.0.1.3680043.8.498.1")
    return folder


def test_localize_files_from_a_loopx_series(series, tmp_path):
    out = tmp_path / "out"
    result = localize_files([series], ["L4", "liver"], "sphere_segmenter:segment", output=out)
    assert [v.pose for v in result.views] == [None] * 3  # Loop-X files carry cameras, not poses
    assert result.current is result.views[-1]
    # The same views given to a twin directly, with their poses: the files lose nothing that matters.
    twin = DigitalTwin(OracleSegmenter(GridSpheres()))
    for view in make_views(3, 64):
        twin.add(view)
    for prompt in ("L4", "liver"):
        loc, direct = result.localizations[prompt], twin.localize(prompt)
        assert loc.mode == direct.mode == "3d" and len(loc.views) == 3
        assert np.allclose(loc.centroid.numpy(), direct.centroid.numpy(), atol=1e-3)
    centre, radius = SPHERES["vertebrae_L4"]  # well inside every field of view
    assert np.linalg.norm(result.localizations["L4"].centroid.numpy() - np.array(centre)) < 0.25 * radius
    document = json.loads((out / "results.json").read_text())
    record = document["localizations"][0]
    assert record["prompt"] == "L4" and record["mode"] == "3d" and len(record["rects_px"]) == 3
    assert np.allclose(record["centroid_mm"], result.localizations["L4"].centroid.numpy())
    radii = record["uncertainty"]["radii90_mm"]
    assert len(radii) == 3 and all(r is not None and r > 0 for r in radii)
    assert np.allclose(record["uncertainty"]["mean_mm"], record["centroid_mm"])
    assert 0.0 <= record["box_confidence"] <= 1.0
    names = {p.name for p in result.files}
    assert {"results.json", "L4.nii.gz", "L4.ply", "liver.nii.gz", "liver.ply"} <= names
    assert sum(name.startswith("overlay_") and name.endswith(".png") for name in names) == 3
    assert all(p.stat().st_size > 0 for p in result.files)


def test_the_localize_command(series, tmp_path, capsys):
    out = tmp_path / "cli"
    status = cli.main(["localize", str(series), "--prompt", "L4", "--segmenter", "sphere_segmenter:segment",
                       "--output", str(out), "--no-figure", "--current", str(series / "img1.dcm")])
    printed = capsys.readouterr().out
    assert status == 0
    assert "3 views read" in printed and "L4" in printed and "3d" in printed
    document = json.loads((out / "results.json").read_text())
    assert document["current_view"] == document["views"][1]["view_id"]


def test_bad_segmenter_specs_are_one_readable_line(series, capsys):
    with pytest.raises(ValueError, match="segmenter: expected 'fluorosam:CHECKPOINT' or 'module:function'"):
        segmenter_from_spec("nothing")
    with pytest.raises(ImportError, match="cannot import module 'no_such_module_here'"):
        segmenter_from_spec("no_such_module_here:f")
    status = cli.main(["localize", str(series), "--prompt", "L4", "--segmenter", "sphere_segmenter:missing"])
    assert status == 1
    assert "has no callable 'missing'" in capsys.readouterr().err


def test_standard_xa_files_take_the_sid_option_and_get_one_overlay_each(tmp_path, monkeypatch):
    """Standard XA files without Distance Source to Isocenter (0018,9402) need `sid=` (the CLI's --sid):
    it reaches the reader, and the views equal the poses written. Their 64-character SOP Instance UIDs
    differ in the last digits only: each view still gets its own overlay file."""
    pytest.importorskip("pydicom")
    from fluorotwin.io.dicom import _monochrome_dataset

    (tmp_path / "sphere_segmenter.py").write_text(SEGMENTER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    folder = tmp_path / "xa"
    folder.mkdir()
    views = make_views(3, 64)
    for i, view in enumerate(views):
        ds = _monochrome_dataset("1.2.840.10008.5.1.4.1.1.12.1", "XA", np.zeros((64, 64), np.uint16))
        uid = "1.2.826.0.1.3680043.8.498." + "1" * 37 + str(i)  # 64 characters
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = uid
        ds.PositionerPrimaryAngle, ds.PositionerSecondaryAngle = view.pose.alpha, view.pose.beta
        ds.DistanceSourceToDetector = view.pose.sdd
        ds.ImagerPixelSpacing = [view.pose.detector_size[0] / 64, view.pose.detector_size[1] / 64]
        ds.AcquisitionTime = f"1015{10 + i:02d}"
        ds.save_as(folder / f"img{i}.dcm", enforce_file_format=True)
    with pytest.raises(ValueError, match=r"DistanceSourceToIsocenter \(0018,9402\) or the sid= argument"):
        localize_files([folder], ["L4"], "sphere_segmenter:segment", figures=False)
    result = localize_files([folder], ["L4"], "sphere_segmenter:segment", output=tmp_path / "out",
                            sid=views[0].pose.sid)
    for read, written in zip(result.views, views):
        assert np.allclose(read.camera.projection_matrix.numpy(), written.camera.projection_matrix.numpy(),
                           atol=1e-6)
    assert result.localizations["L4"].mode == "3d"
    overlays = [p for p in result.files if p.name.startswith("overlay_")]
    assert len(overlays) == len(set(overlays)) == 3 and all(p.exists() for p in overlays)
    status = cli.main(["localize", str(folder), "--prompt", "L4", "--segmenter", "sphere_segmenter:segment",
                       "--sid", str(views[0].pose.sid), "--no-figure", "--output", str(tmp_path / "cli")])
    assert status == 0

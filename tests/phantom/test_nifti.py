"""Tests of NIfTI import/export: orientation (RAS <-> LPS), label tables, folders, resampling."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

nib = pytest.importorskip("nibabel")

from fluorotwin.phantom.nifti import TOTALSEGMENTATOR_TOTAL, load_ct_and_labels, save_nifti  # noqa: E402

# An oblique RAS affine: rotated 20 degrees about z, anisotropic, offset.
_C, _S = np.cos(np.radians(20)), np.sin(np.radians(20))
RAS = np.array([[0.8 * _C, -0.9 * _S, 0.0, -50.0], [0.8 * _S, 0.9 * _C, 0.0, 30.0], [0.0, 0.0, 2.0, -100.0],
                [0.0, 0.0, 0.0, 1.0]])
SHAPE = (12, 10, 8)


def write(path, data, affine=RAS, extension: bytes | None = None):
    img = nib.Nifti1Image(data, affine)
    if extension is not None:
        img.header.extensions.append(nib.nifti1.Nifti1Extension(0, extension))
    nib.save(img, str(path))
    return path


def ct_and_labels():
    ct = np.full(SHAPE, -1000.0, dtype=np.float32)
    ct[3, 4, 5] = 1000.0
    labels = np.zeros(SHAPE, dtype=np.uint8)
    labels[2:5, 3:6, 4:7] = 1
    labels[7:10, 1:4, 1:3] = 2
    return ct, labels


def caret_xml(table: dict[int, str]) -> bytes:
    """A label table in TotalSegmentator's header-extension layout (CaretExtension XML)."""
    labels = "".join(f'<Label Key="{k}" Red="1" Green="0" Blue="0" Alpha="1"><![CDATA[{v}]]></Label>\n'
                     for k, v in table.items())
    xml = ('<?xml version="1.0" encoding="UTF-8"?> <CaretExtension> <VolumeInformation Index="0">'
           f" <LabelTable>\n{labels}</LabelTable> <VolumeType><![CDATA[Label]]></VolumeType>"
           " </VolumeInformation></CaretExtension>\n")
    return xml.encode("utf-8")


def test_orientation_voxel_lands_at_its_lps_position(tmp_path):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    write(tmp_path / "labels.nii.gz", labels, extension=caret_xml({1: "liver", 2: "spleen"}))
    vol, lab, world_from_index, names = load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz")
    assert vol.dtype == torch.float32 and lab.dtype == torch.int32 and world_from_index.dtype == torch.float64
    assert tuple(vol.shape) == SHAPE and tuple(lab.shape) == SHAPE
    assert names == {1: "liver", 2: "spleen"}
    # The bright voxel, in RAS by the file's affine, then negated in x and y for LPS.
    ras = RAS @ np.array([3, 4, 5, 1.0])
    lps = np.array([-ras[0], -ras[1], ras[2]])
    bright = torch.nonzero(vol == 1000.0)[0].double()
    np.testing.assert_allclose((world_from_index[:3, :3] @ bright + world_from_index[:3, 3]).numpy(), lps,
                               atol=1e-9)
    assert np.array_equal(lab.numpy(), labels.astype(np.int32))


def test_save_nifti_writes_ras_and_round_trips(tmp_path):
    # An LPS grid whose voxel (1, 2, 3) sits at LPS (10, 20, 30) mm.
    world_from_index = np.eye(4)
    world_from_index[:3, :3] = np.diag([2.0, 1.5, 3.0])
    world_from_index[:3, 3] = np.array([10.0, 20.0, 30.0]) - np.array([2.0, 3.0, 9.0])
    volume = np.zeros(SHAPE, dtype=np.float32)
    volume[1, 2, 3] = 5.0
    path = save_nifti(torch.from_numpy(volume), torch.from_numpy(world_from_index), tmp_path / "v.nii.gz")
    raw = nib.load(str(path))
    np.testing.assert_allclose(raw.affine @ np.array([1, 2, 3, 1.0]), [-10.0, -20.0, 30.0, 1.0], atol=1e-5)
    assert int(raw.header["sform_code"]) == 1 and int(raw.header["qform_code"]) == 1
    save_nifti(volume > 0, world_from_index, tmp_path / "m.nii.gz")
    ct, lab, affine, names = load_ct_and_labels(path, tmp_path / "m.nii.gz", names={1: "bead"})
    np.testing.assert_allclose(affine.numpy(), world_from_index, atol=1e-5)
    assert torch.equal(ct, torch.from_numpy(volume))
    assert lab[1, 2, 3] == 1 and int(lab.sum()) == 1 and names == {1: "bead"}
    assert nib.load(str(tmp_path / "m.nii.gz")).get_data_dtype() == np.uint8


def test_name_tables_dict_total_json_and_text(tmp_path):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii", ct)
    write(tmp_path / "labels.nii", labels)
    ct_path, labels_path = tmp_path / "ct.nii", tmp_path / "labels.nii"
    assert load_ct_and_labels(ct_path, labels_path, {1: "femur_left", 2: "sacrum"})[3] == {
        1: "femur_left", 2: "sacrum"}
    assert load_ct_and_labels(ct_path, labels_path, "total")[3][25] == "sacrum"
    (tmp_path / "a.json").write_text(json.dumps({"1": "heart", "2": "aorta"}))
    (tmp_path / "b.json").write_text(json.dumps({"heart": 1, "aorta": 2}))
    (tmp_path / "c.txt").write_text("# Slicer colour table\n0 background 0 0 0 0\n1 heart 255 0 0 255\n"
                                    "2 aorta 1 2 3 4  # comment\n")
    for sidecar in ("a.json", "b.json", "c.txt"):
        assert load_ct_and_labels(ct_path, labels_path, tmp_path / sidecar)[3] == {1: "heart", 2: "aorta"}
    # No table anywhere: the ids stay unnamed (Phantom numbers them).
    assert load_ct_and_labels(ct_path, labels_path)[3] == {}
    with pytest.raises(ValueError, match="names: expected positive integer label ids"):
        load_ct_and_labels(ct_path, labels_path, {0: "background"})
    with pytest.raises(TypeError, match="names: expected a dict"):
        load_ct_and_labels(ct_path, labels_path, ["heart"])


def test_folder_of_binary_masks(tmp_path):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    folder = tmp_path / "segmentations"
    folder.mkdir()
    write(folder / "spleen.nii.gz", (labels == 2).astype(np.uint8))
    write(folder / "liver.nii.gz", (labels == 1).astype(np.uint8))
    _, lab, _, names = load_ct_and_labels(tmp_path / "ct.nii.gz", folder)
    assert names == {1: "liver", 2: "spleen"}  # sorted by name
    assert np.array_equal(lab.numpy(), labels.astype(np.int32))
    _, lab, _, names = load_ct_and_labels(tmp_path / "ct.nii.gz", folder, names={5: "spleen"})
    assert names == {5: "spleen"}
    assert np.array_equal(lab.numpy(), np.where(labels == 2, 5, 0))
    _, lab, _, names = load_ct_and_labels(tmp_path / "ct.nii.gz", folder, names="total")
    assert names == {1: "spleen", 5: "liver"}
    with pytest.raises(FileNotFoundError, match=r"no kidney_left\.nii\.gz"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", folder, names={1: "kidney_left"})


def test_labels_on_another_grid_are_resampled_nearest(tmp_path):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    # The same labels stored with i reversed (and the affine that keeps each voxel in place) ...
    flip = np.eye(4)
    flip[0, 0], flip[0, 3] = -1.0, SHAPE[0] - 1
    write(tmp_path / "flipped.nii.gz", labels[::-1].copy(), RAS @ flip)
    _, lab, _, _ = load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "flipped.nii.gz", {1: "a", 2: "b"})
    assert np.array_equal(lab.numpy(), labels.astype(np.int32))
    # ... and on a grid twice as coarse in j: CT voxel (i, j, k) lies in coarse voxel (i, j // 2, k).
    coarse_affine = RAS @ np.diag([1.0, 2.0, 1.0, 1.0]) @ np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0.25], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    coarse = np.random.default_rng(0).integers(0, 4, size=(12, 5, 8)).astype(np.int16)
    write(tmp_path / "coarse.nii.gz", coarse, coarse_affine)
    _, lab, _, _ = load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "coarse.nii.gz",
                                      {1: "a", 2: "b", 3: "c"})
    assert np.array_equal(lab.numpy(), np.repeat(coarse, 2, axis=1))
    with pytest.raises(ValueError, match="labels_path: expected the CT's grid"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "coarse.nii.gz", {1: "a"}, resample=False)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int32, np.float32, np.float64])
def test_label_file_dtypes_and_4d_singleton(tmp_path, dtype):
    from fluorotwin.phantom import Phantom

    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct[..., None])  # (I, J, K, 1)
    write(tmp_path / "labels.nii.gz", labels.astype(dtype)[..., None],
          extension=caret_xml({1: "tibia", 2: "my_roi"}))
    with pytest.warns(UserWarning, match="'my_roi'"):
        phantom = Phantom.from_nifti(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz")
    assert np.array_equal(phantom.labels.numpy(), labels)
    assert phantom.structures == {"my_roi": (2,), "tibia": (1,)}
    assert torch.equal(phantom.mask("my roi"), torch.from_numpy(labels == 2))


def test_label_file_without_a_table_is_numbered(tmp_path):
    from fluorotwin.phantom import Phantom

    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    write(tmp_path / "labels.nii.gz", labels)
    with pytest.warns(UserWarning, match="2 label id"):
        phantom = Phantom.from_nifti(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz")
    assert phantom.structures == {"label_1": (1,), "label_2": (2,)}


def test_refused_label_files_name_the_argument(tmp_path):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    write(tmp_path / "nan.nii.gz", np.where(labels > 0, np.nan, 0).astype(np.float32))
    write(tmp_path / "negative.nii.gz", -labels.astype(np.int16))
    with pytest.raises(ValueError, match="labels_path: expected integer label ids, got NaN"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "nan.nii.gz", {1: "a"})
    with pytest.raises(ValueError, match=r"labels_path: expected label ids in \[0, 2\^31\)"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "negative.nii.gz", {1: "a"})


def test_bad_files(tmp_path, monkeypatch):
    ct, labels = ct_and_labels()
    write(tmp_path / "ct.nii.gz", ct)
    write(tmp_path / "frac.nii.gz", labels + np.float32(0.5))
    write(tmp_path / "four.nii.gz", np.zeros((*SHAPE, 2), dtype=np.uint8))
    with pytest.raises(ValueError, match="labels_path: expected integer label ids"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "frac.nii.gz", {1: "a"})
    with pytest.raises(ValueError, match="labels_path: expected a 3D volume"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "four.nii.gz", {1: "a"})
    with pytest.raises(FileNotFoundError, match="ct_path: no such NIfTI file"):
        load_ct_and_labels(tmp_path / "missing.nii.gz", tmp_path / "frac.nii.gz", {1: "a"})
    with pytest.raises(ValueError, match="volume: expected shape"):
        save_nifti(np.zeros((2, 2)), np.eye(4), tmp_path / "x.nii")
    with pytest.raises(ValueError, match="world_from_index: expected an invertible"):
        save_nifti(np.zeros((2, 2, 2)), np.zeros((4, 4)), tmp_path / "x.nii")
    monkeypatch.setitem(sys.modules, "nibabel", None)
    with pytest.raises(ImportError, match=r"pip install fluorotwin\[io\]"):
        load_ct_and_labels(tmp_path / "ct.nii.gz", tmp_path / "frac.nii.gz", {1: "a"})


def test_totalsegmentator_total_class_map():
    # Spot checks against TotalSegmentator v2's class_map["total"] (map_to_binary.py).
    assert len(TOTALSEGMENTATOR_TOTAL) == 117 and sorted(TOTALSEGMENTATOR_TOTAL) == list(range(1, 118))
    expected = {1: "spleen", 5: "liver", 21: "urinary_bladder", 25: "sacrum", 26: "vertebrae_S1",
                27: "vertebrae_L5", 31: "vertebrae_L1", 32: "vertebrae_T12", 43: "vertebrae_T1",
                44: "vertebrae_C7", 50: "vertebrae_C1", 51: "heart", 75: "femur_left", 79: "spinal_cord",
                86: "autochthon_left", 92: "rib_left_1", 103: "rib_left_12", 104: "rib_right_1",
                115: "rib_right_12", 116: "sternum", 117: "costal_cartilages"}
    assert {k: TOTALSEGMENTATOR_TOTAL[k] for k in expected} == expected


def test_totalsegmentator_v1_class_map():
    # Spot checks against TotalSegmentator v1's class_map["total_v1"] (map_to_binary.py), one per run of
    # its order (organs, lobes, spine from L5 up, heart parts, vessels, bowel, ribs, limbs, muscles).
    from fluorotwin.phantom.nifti import NAMED_TABLES

    table = NAMED_TABLES["total_v1"]
    assert len(table) == 104 and sorted(table) == list(range(1, 105))
    expected = {1: "spleen", 7: "aorta", 8: "inferior_vena_cava", 10: "pancreas", 12: "adrenal_gland_left",
                13: "lung_upper_lobe_left", 17: "lung_lower_lobe_right", 18: "vertebrae_L5",
                22: "vertebrae_L1", 23: "vertebrae_T12", 34: "vertebrae_T1", 35: "vertebrae_C7",
                41: "vertebrae_C1", 42: "esophagus", 44: "heart_myocardium", 48: "heart_ventricle_right",
                49: "pulmonary_artery", 50: "brain", 54: "iliac_vena_right", 55: "small_bowel", 57: "colon",
                58: "rib_left_1", 69: "rib_left_12", 70: "rib_right_1", 81: "rib_right_12",
                82: "humerus_left", 88: "femur_left", 91: "hip_right", 92: "sacrum", 93: "face",
                94: "gluteus_maximus_left", 99: "gluteus_minimus_right", 100: "autochthon_left",
                103: "iliopsoas_right", 104: "urinary_bladder"}
    assert {k: table[k] for k in expected} == expected


def test_a_totalsegmentator_version_the_file_contradicts_is_refused(tmp_path):
    """v1 and v2 number their classes differently: names="total_v1" on a file with v2-only ids, or a
    named version whose names differ from the file's own header table, is refused by name; the version
    that fits loads, and a v1 map's heart is its myocardium and chambers for a "heart" prompt."""
    from fluorotwin.phantom import Phantom

    ct, _ = ct_and_labels()
    labels = np.zeros(SHAPE, dtype=np.uint8)
    labels[2:5, 3:6, 4:7] = 7  # v1: aorta; v2: pancreas
    labels[7:10, 1:4, 1:3] = 44  # v1: heart_myocardium; v2: vertebrae_C7
    labels[7:10, 6:9, 1:3] = 47  # v1: heart_atrium_right; v2: vertebrae_C4
    write(tmp_path / "ct.nii.gz", ct)
    v1_header = {7: "aorta", 44: "heart_myocardium", 47: "heart_atrium_right"}
    write(tmp_path / "v1.nii.gz", labels, extension=caret_xml(v1_header))
    ct_path, v1 = tmp_path / "ct.nii.gz", tmp_path / "v1.nii.gz"
    assert load_ct_and_labels(ct_path, v1, "total_v1")[3][44] == "heart_myocardium"
    assert load_ct_and_labels(ct_path, v1)[3] == v1_header
    with pytest.raises(ValueError, match=r"names id 7 'aorta', where names='total' says 'pancreas' \(3 ids "
                                         r"differ\)"):
        load_ct_and_labels(ct_path, v1, "total")
    v2_only = labels.copy()
    v2_only[0, 0, 0], v2_only[0, 0, 1], v2_only[0, 0, 2] = 116, 117, 200  # sternum, costal cartilages, own
    write(tmp_path / "v2.nii.gz", v2_only)
    with pytest.raises(ValueError, match=r"ids \[116, 117\] of .* are not in TotalSegmentator's 'total_v1' "
                                         r"table \(ids 1\.\.104\) but are in its 'total' table.* try "
                                         r"names='total'"):
        load_ct_and_labels(ct_path, tmp_path / "v2.nii.gz", "total_v1")
    # A user's own extra id (200) stays unnamed under either table, as with any table.
    _, lab, _, table = load_ct_and_labels(ct_path, tmp_path / "v2.nii.gz", "total")
    assert table[116] == "sternum" and 200 not in table and int((lab == 200).sum()) == 1
    own = labels.copy()
    own[0, 0, 0] = 200
    write(tmp_path / "v1_own.nii.gz", own)
    assert 200 not in load_ct_and_labels(ct_path, tmp_path / "v1_own.nii.gz", "total_v1")[3]
    # A malformed header table does not stop a load that names its table.
    write(tmp_path / "bad_header.nii.gz", labels, extension=caret_xml({"x": "aorta"}))
    assert load_ct_and_labels(ct_path, tmp_path / "bad_header.nii.gz", "total_v1")[3][7] == "aorta"
    with pytest.raises(FileNotFoundError, match="the named tables are 'total', 'total_v1'"):
        load_ct_and_labels(ct_path, v1, "total_mr")
    phantom = Phantom.from_nifti(ct_path, v1, names="total_v1")
    assert sorted(phantom.label_ids("heart")) == [44, 47]
    assert phantom.label_ids("aorta") == (7,)


def test_a_volume_without_spatial_information_is_refused(tmp_path):
    """sform_code = qform_code = 0: nibabel would make up an affine from the voxel sizes, and the labels
    resampled onto it would all but vanish; the file is refused by name instead. One code set is enough."""
    ras = np.array([[-1.5, 0, 0, 100.0], [0, -1.5, 0, 80.0], [0, 0, 2.0, -300.0], [0, 0, 0, 1]])
    for target, (sform, qform), refused in (("ct", (0, 0), True), ("labels", (0, 0), True),
                                             ("ct", (0, 1), False), ("labels", (2, 0), False)):
        paths = {}
        volumes = (("ct", np.zeros((8, 9, 10), np.float32)), ("labels", np.ones((8, 9, 10), np.uint8)))
        for key, data in volumes:
            img = nib.Nifti1Image(data, ras)
            codes = (sform, qform) if key == target else (1, 1)
            img.set_sform(ras, code=codes[0])
            img.set_qform(ras, code=codes[1])
            paths[key] = tmp_path / f"{key}_{target}{sform}{qform}.nii.gz"
            nib.save(img, paths[key])
        if refused:
            with pytest.raises(ValueError, match=rf"{target}_path: .* has no spatial information "
                                                 r"\(sform_code = qform_code = 0\)"):
                load_ct_and_labels(paths["ct"], paths["labels"], {1: "liver"})
        else:
            _, labels, world_from_index, _ = load_ct_and_labels(paths["ct"], paths["labels"], {1: "liver"})
            assert int(labels.sum()) == 8 * 9 * 10
            assert np.allclose(world_from_index.numpy(), np.diag([-1.0, -1.0, 1.0, 1.0]) @ ras)


def test_save_nifti_writes_no_qform_for_a_sheared_grid(tmp_path):
    """A gantry-tilted CT's grid is sheared: no qform (rotation and voxel sizes) can hold it, so none is
    written (code 0) and every reader takes the sform; an orthogonal grid gets both."""
    tilt = np.deg2rad(20)
    sheared = np.array([[0.8, 0, 0, -100], [0, 0.8, 2.5 * np.sin(tilt), -50],
                        [0, 0, 2.5 * np.cos(tilt), -300], [0, 0, 0, 1.0]])
    volume = np.zeros((6, 7, 8), np.int16)
    volume[1:3, 2:4, 3:6] = 1
    img = nib.load(save_nifti(volume, sheared, tmp_path / "sheared.nii.gz"))
    assert int(img.header["qform_code"]) == 0 and int(img.header["sform_code"]) == 1
    assert np.allclose(img.affine, np.diag([-1.0, -1.0, 1.0, 1.0]) @ sheared, atol=1e-4)
    rotated = np.eye(4)
    quarter_turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotated[:3, :3] = quarter_turn @ np.diag([0.8, 0.8, 2.5])
    img = nib.load(save_nifti(volume, rotated, tmp_path / "rotated.nii.gz"))
    assert int(img.header["qform_code"]) == int(img.header["sform_code"]) == 1
    assert np.allclose(img.get_qform(), img.get_sform(), atol=1e-5)

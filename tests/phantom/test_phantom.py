"""Tests for the Phantom class: construction and validation, prompts, geometry of masks, rendering."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fluorotwin.anatomy import TOTALSEGMENTATOR_V2_LABELS, UnknownPromptError
from fluorotwin.geometry.camera import Camera
from fluorotwin.grid import VoxelGrid
from fluorotwin.phantom import Phantom
from fluorotwin.phantom.render import MU_WATER

ID = {name: i for i, name in TOTALSEGMENTATOR_V2_LABELS.items()}


def _affine(spacing=(1.0, 2.0, 3.0), origin=(-10.0, 5.0, 20.0)) -> torch.Tensor:
    a = torch.eye(4, dtype=torch.float64)
    a[:3, :3] = torch.diag(torch.tensor(spacing, dtype=torch.float64))
    a[:3, 3] = torch.tensor(origin, dtype=torch.float64)
    return a


def _toy() -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """A 20 x 12 x 10 volume: L3, L4 and L5 as boxes, the left femur as another box, a liver id unused."""
    labels = np.zeros((20, 12, 10), dtype=np.int32)
    labels[2:6, 3:7, 1:3] = ID["vertebrae_L5"]
    labels[2:6, 3:7, 4:6] = ID["vertebrae_L4"]
    labels[2:6, 3:7, 7:9] = ID["vertebrae_L3"]
    labels[10:14, 2:10, 0:10] = ID["femur_left"]
    ct = np.where(labels > 0, 700.0, 0.0).astype(np.float32)
    names = {ID[n]: n for n in ("vertebrae_L3", "vertebrae_L4", "vertebrae_L5", "femur_left", "liver")}
    return ct, labels, names


@pytest.fixture
def toy() -> Phantom:
    ct, labels, names = _toy()
    return Phantom.from_volumes(ct, labels, _affine(), names)


def test_from_volumes_tables_and_dtypes(toy):
    assert toy.labels.dtype == torch.int16 and toy.ct.dtype == torch.float32
    assert toy.grid.shape == (20, 12, 10)
    # Absent ids (liver) are dropped; structures map names to their ids.
    assert toy.names == {ID["vertebrae_L3"]: "vertebrae_L3", ID["vertebrae_L4"]: "vertebrae_L4",
                         ID["vertebrae_L5"]: "vertebrae_L5", ID["femur_left"]: "femur_left"}
    assert toy.structures["femur_left"] == (ID["femur_left"],)
    assert "liver" not in toy.structures


def test_inputs_are_not_modified_and_not_shared():
    ct, labels, names = _toy()
    ct_t, labels_t = torch.from_numpy(ct.copy()), torch.from_numpy(labels.copy())
    phantom = Phantom.from_volumes(ct_t, labels_t, _affine(), names)
    phantom.ct.fill_(5.0)
    assert np.array_equal(ct_t.numpy(), ct) and np.array_equal(labels_t.numpy(), labels)


def test_group_mask_is_the_union_of_its_members(toy):
    union = toy.mask("vertebrae_L3") | toy.mask("vertebrae_L4") | toy.mask("vertebrae_L5")
    assert torch.equal(toy.mask("lower lumbar vertebrae"), union)
    # "lumbar vertebrae" names L1..L5; L1 and L2 are absent here, the present part is returned.
    assert torch.equal(toy.mask("Lumbar vertebrae"), union)
    assert int(toy.mask("L4 vertebra bone").sum()) == 4 * 4 * 2
    assert torch.equal(toy.mask("the left thigh bone"), torch.from_numpy(_toy()[1] == ID["femur_left"]))


def test_absent_and_unknown_prompts(toy):
    with pytest.raises(ValueError, match="none of which is in this phantom"):
        toy.mask("liver")  # in the name table, but not in the volume
    with pytest.raises(ValueError, match="none of which"):
        toy.mask("right femur")
    with pytest.raises(UnknownPromptError, match="closest known prompts"):
        toy.mask("lefft femurr bonez")
    with pytest.raises(TypeError, match="prompt"):
        toy.mask(4)  # type: ignore[arg-type]


def test_centroid_volume_and_bbox_in_world_mm(toy):
    # Femur box: i in [10, 13], j in [2, 9], k in [0, 9]; x = -10 + 1 i, y = 5 + 2 j, z = 20 + 3 k.
    c = toy.centroid("left femur")
    assert torch.allclose(c, torch.tensor([-10 + 11.5, 5 + 2 * 5.5, 20 + 3 * 4.5], dtype=torch.float64))
    lo, hi = toy.bbox("left femur")
    assert torch.allclose(lo, torch.tensor([-10 + 9.5, 5 + 2 * 1.5, 20 - 1.5], dtype=torch.float64))
    assert torch.allclose(hi, torch.tensor([-10 + 13.5, 5 + 2 * 9.5, 20 + 3 * 9.5], dtype=torch.float64))
    assert toy.volume("left femur") == pytest.approx(4 * 8 * 10 * 6 / 1000)


def test_bbox_on_an_oblique_grid_covers_the_rotated_voxels():
    labels = np.zeros((3, 3, 3), dtype=np.int16)
    labels[1, 1, 1] = ID["liver"]
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    affine = np.eye(4)
    affine[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) * 2.0  # 2 mm voxels, 45 deg about z
    phantom = Phantom.from_volumes(np.zeros((3, 3, 3), np.float32), labels, affine, {ID["liver"]: "liver"})
    lo, hi = phantom.bbox("liver")
    centre = affine[:3, :3] @ np.ones(3)
    half = np.array([np.sqrt(2), np.sqrt(2), 1.0])  # a 2 mm square turned 45 deg: 2 sqrt(2) mm wide
    assert np.allclose(lo.numpy(), centre - half) and np.allclose(hi.numpy(), centre + half)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (lambda ct, lab, a, n: (ct[..., 0], lab, a, n), ValueError, r"ct: expected shape \(I, J, K\)"),
        (lambda ct, lab, a, n: (ct[:-1], lab, a, n), ValueError, "ct: expected shape"),
        (lambda ct, lab, a, n: (ct, lab + np.float32(0.25), a, n), ValueError, "labels: expected integer"),
        (lambda ct, lab, a, n: (ct, np.where(lab > 0, np.nan, 0.0), a, n), ValueError, "labels: .*NaN"),
        (lambda ct, lab, a, n: (ct, lab.astype(np.complex64), a, n), TypeError, "labels: expected an int"),
        (lambda ct, lab, a, n: (ct, np.stack([lab, lab], axis=-1), a, n), ValueError,
         r"labels: expected shape \(I, J, K\) or \(I, J, K, 1\)"),
        (lambda ct, lab, a, n: (ct.astype(np.int32), lab, a, n), TypeError, "ct: expected floating"),
        (lambda ct, lab, a, n: (np.where(lab > 0, np.nan, ct), lab, a, n), ValueError, "ct: expected finite"),
        (lambda ct, lab, a, n: (ct, -lab, a, n), ValueError, "labels: expected non-negative"),
        (lambda ct, lab, a, n: (ct, lab, a, {**n, 5: " "}), ValueError, "non-empty structure name for id 5"),
        (lambda ct, lab, a, n: (ct, lab, a, {**n, 5: 5}), TypeError, "str structure name for id 5"),
        (lambda ct, lab, a, n: (ct, lab, a, {0: "liver"}), ValueError, "positive integer label ids"),
        (lambda ct, lab, a, n: (ct, lab, a, ["liver"]), TypeError, "names: expected a mapping"),
        (lambda ct, lab, a, n: (ct, lab, np.zeros((4, 4)), n), ValueError, "world_from_index"),
        (lambda ct, lab, a, n: (list(ct), lab, a, n), TypeError, "ct: expected a tensor"),
    ],
)
def test_from_volumes_validation(change, error, match):
    ct, labels, names = _toy()
    args = change(ct, labels, _affine().numpy(), names)
    with pytest.raises(error, match=match):
        Phantom.from_volumes(*args)


@pytest.mark.parametrize(
    "variant",
    [
        lambda lab: lab.astype(np.uint8),
        lambda lab: lab.astype(np.uint16),
        lambda lab: lab.astype(np.int64),
        lambda lab: lab.astype(np.float32),  # whole numbers stored as floats
        lambda lab: lab.astype(np.float64) + 1e-4,  # ... within the scaled-data tolerance
        lambda lab: lab[..., None],  # a 4-D file with one volume
        lambda lab: torch.from_numpy(lab.astype(np.int16)),
    ],
    ids=["uint8", "uint16", "int64", "float32", "float64-rounding", "4d-singleton", "torch-int16"],
)
def test_on_disk_label_variants_load_like_int32(variant):
    ct, labels, names = _toy()
    reference = Phantom.from_volumes(ct, labels, _affine(), names)
    phantom = Phantom.from_volumes(ct[..., None], variant(labels), _affine(), names)
    assert torch.equal(phantom.labels, reference.labels) and phantom.labels.dtype == torch.int16
    assert torch.equal(phantom.ct, reference.ct)
    assert phantom.structures == reference.structures


def test_bool_labels_are_one_structure():
    ct, labels, _ = _toy()
    with pytest.warns(UserWarning, match="'bones'") as record:
        phantom = Phantom.from_volumes(ct, labels > 0, _affine(), {1: "bones"})
    assert record[0].filename == __file__  # the warning points at the caller
    assert phantom.structures == {"bones": (1,)}
    assert torch.equal(phantom.mask("bones"), torch.from_numpy(labels > 0))


def test_names_outside_the_vocabulary_are_kept_with_one_warning():
    # The appendicular-bones task's "carpal" is in the vocabulary now; "My ROI" and "lesion_2" are not.
    ct, labels, _ = _toy()
    names = {ID["femur_left"]: "carpal", ID["vertebrae_L3"]: "My ROI", ID["vertebrae_L4"]: "lesion_2",
             ID["vertebrae_L5"]: "vertebrae_L5"}
    with pytest.warns(UserWarning, match="outside the anatomy vocabulary") as record:
        phantom = Phantom.from_volumes(ct, labels, _affine(), names)
    assert len(record) == 1
    message = str(record[0].message)
    assert "'My ROI'" in message and "'lesion_2'" in message and "carpal" not in message
    assert set(phantom.structures) == set(names.values())
    for label_id, name in names.items():
        expected = torch.from_numpy(labels == label_id)
        assert torch.equal(phantom.mask(name), expected)  # the exact name
    # Normalized words find a kept name where no vocabulary prompt has them.
    assert torch.equal(phantom.mask("my roi"), torch.from_numpy(labels == ID["vertebrae_L3"]))
    assert torch.equal(phantom.mask("Lesion 2"), torch.from_numpy(labels == ID["vertebrae_L4"]))
    assert torch.equal(phantom.mask("carpal bones"), torch.from_numpy(labels == ID["femur_left"]))
    both = phantom.mask("my ROI and L5")
    assert torch.equal(both, torch.from_numpy(np.isin(labels, [ID["vertebrae_L3"], ID["vertebrae_L5"]])))
    with pytest.raises(UnknownPromptError):
        phantom.mask("your roi")


def test_label_ids_without_names_are_numbered():
    ct, labels, names = _toy()
    partial = {k: v for k, v in names.items() if v != "femur_left"}
    femur = ID["femur_left"]
    with pytest.warns(UserWarning, match=rf"1 label id\(s\) without a name, called label_<id>: {femur}"):
        phantom = Phantom.from_volumes(ct, labels, _affine(), partial)
    assert phantom.names[ID["femur_left"]] == f"label_{ID['femur_left']}"
    assert torch.equal(phantom.mask(f"label_{femur}"), torch.from_numpy(labels == femur))
    with pytest.warns(UserWarning, match="4 label id"):
        unnamed = Phantom.from_volumes(ct, labels, _affine())
    present = ("vertebrae_L3", "vertebrae_L4", "vertebrae_L5", "femur_left")
    assert sorted(unnamed.structures) == sorted(f"label_{ID[n]}" for n in present)


def test_every_totalsegmentator_task_table_loads_silently_and_resolves_by_name():
    import warnings

    from fluorotwin import anatomy

    for task, classes in anatomy.TOTALSEGMENTATOR_V2_TASKS.items():
        shape = (len(classes), 2, 2)
        labels = np.repeat(np.arange(1, len(classes) + 1, dtype=np.uint8), 4).reshape(shape)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            phantom = Phantom.from_volumes(np.zeros(shape, np.float32), labels, np.eye(4),
                                           dict(enumerate(classes, start=1)))
        for label_id, name in enumerate(classes, start=1):
            assert anatomy.resolve(name) >= {name}, (task, name)
            assert torch.equal(phantom.mask(name), torch.from_numpy(labels == label_id)), (task, name)


def test_constructor_checks_the_grid():
    ct, labels, names = _toy()
    with pytest.raises(TypeError, match="grid: expected a VoxelGrid"):
        Phantom(torch.from_numpy(ct), torch.from_numpy(labels), "grid", names)  # type: ignore[arg-type]
    wrong = VoxelGrid((20, 12, 11), _affine())
    with pytest.raises(ValueError, match="the grid's"):
        Phantom(torch.from_numpy(ct), torch.from_numpy(labels), wrong, names)


def _side_camera(size: int = 64) -> Camera:
    """A camera 1000 mm along -x from the toy's femur box, looking +x, 1 px = 0.5 mm at the box."""
    k = torch.tensor([[2000.0, 0, size / 2], [0, 2000.0, size / 2], [0, 0, 1]], dtype=torch.float64)
    centre = torch.tensor([1.5, 16.0, 33.5], dtype=torch.float64)  # the femur box centre (see above)
    source = centre - torch.tensor([1000.0, 0, 0], dtype=torch.float64)
    rot = torch.tensor([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]], dtype=torch.float64)  # rows: x, y, z axes
    e = torch.eye(4, dtype=torch.float64)
    e[:3, :3] = rot
    e[:3, 3] = -rot @ source
    return Camera(k, e, (size, size))


def test_project_mask_and_drr(toy):
    camera = _side_camera()
    mask = toy.project_mask("left femur", camera)
    assert mask.shape == (64, 64) and mask.dtype == torch.bool
    assert bool(mask[32, 32]) and not bool(mask[0, 0])
    # The central ray runs along +x (y = 16, z = 33.5) through a row of 20 voxels of 1 mm: the femur
    # box and the L4 box (4 voxels each, HU 700) and 12 voxels of water (HU 0), its neighbours in y and
    # z being alike: line integral = mu_water (12 x 1 + 8 x 1.7) mm (the chord through the voxels' union).
    line = toy.drr(camera, output="line_integral")
    assert float(line[32, 32]) == pytest.approx(MU_WATER * (12 + 8 * 1.7), rel=1e-4)
    image = toy.drr(camera)
    assert image.shape == (64, 64) and float(image.min()) >= 0.0 and float(image.max()) <= 1.0
    assert float(image[32, 32]) > float(image[0, 0])
    with pytest.raises(ValueError, match="output"):
        toy.drr(camera, output="raw")  # type: ignore[arg-type]


def test_attenuation_is_cached_and_non_negative(toy):
    mu = toy.attenuation()
    assert mu is toy.attenuation()
    assert float(mu.min()) >= 0.0
    assert float(mu.max()) == pytest.approx(MU_WATER * 1.7)


def test_from_nifti_reads_ras_files_into_lps(tmp_path):
    nib = pytest.importorskip("nibabel")
    ct, labels, names = _toy()
    lps = _affine().numpy()
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps
    nib.save(nib.Nifti1Image(ct, ras), str(tmp_path / "ct.nii.gz"))
    nib.save(nib.Nifti1Image(labels.astype(np.int16), ras), str(tmp_path / "labels.nii.gz"))
    phantom = Phantom.from_nifti(tmp_path / "ct.nii.gz", tmp_path / "labels.nii.gz", names="total")
    reference = Phantom.from_volumes(ct, labels, lps, names)
    assert torch.allclose(phantom.grid.world_from_index, reference.grid.world_from_index)
    assert torch.equal(phantom.labels, reference.labels) and torch.equal(phantom.ct, reference.ct)
    assert torch.allclose(phantom.centroid("left femur"), reference.centroid("left femur"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_rendering_matches_cpu(toy):
    camera = _side_camera()
    cpu = toy.drr(camera, output="line_integral")
    gpu = toy.drr(camera, device="cuda", output="line_integral")
    assert gpu.device.type == "cuda"
    assert torch.allclose(gpu.cpu(), cpu, rtol=1e-4, atol=1e-5)
    mask = toy.project_mask("femurs", camera, device="cuda")
    assert torch.equal(mask.cpu(), toy.project_mask("femurs", camera))

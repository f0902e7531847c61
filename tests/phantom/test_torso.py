"""Tests for the parametric torso phantom: determinism, anatomy placement, sizes and CT values."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

import fluorotwin
from fluorotwin import anatomy
from fluorotwin.phantom import LABEL_IDS, Phantom, torso

REFERENCE = Path(fluorotwin.__file__).parent / "data"  # the paper's two tables, shipped as package data
SPACING = 4.0  # coarse enough for fast tests, fine enough to resolve vertebral bodies and discs


@pytest.fixture(scope="module")
def body() -> Phantom:
    return torso(seed=0, spacing_mm=SPACING)


@pytest.fixture(scope="module")
def other() -> Phantom:
    return torso(seed=7, spacing_mm=SPACING)


def _world_z(phantom: Phantom, mask: torch.Tensor) -> np.ndarray:
    k = torch.nonzero(mask)[:, 2].double()
    return (phantom.grid.world_from_index[2, 2] * k + phantom.grid.world_from_index[2, 3]).numpy()


def test_same_seed_is_bit_identical_and_different_seed_differs(body, other):
    again = torso(seed=0, spacing_mm=SPACING, cache=False)
    assert torch.equal(again.labels, body.labels)
    assert torch.equal(again.ct, body.ct)
    assert torch.equal(again.grid.world_from_index, body.grid.world_from_index)
    assert body.grid.shape != other.grid.shape or not torch.equal(body.labels, other.labels)
    assert abs(body.volume("liver") - other.volume("liver")) > 1.0


def test_zero_variation_is_the_same_body_for_every_seed():
    a = torso(seed=1, spacing_mm=8.0, variation=0.0, cache=False)
    b = torso(seed=2, spacing_mm=8.0, variation=0.0, cache=False)
    assert torch.equal(a.labels, b.labels)
    assert torch.equal(a.ct, b.ct)


def test_returned_volumes_are_independent_copies():
    a = torso(seed=0, spacing_mm=SPACING)
    a.ct.fill_(0.0)
    b = torso(seed=0, spacing_mm=SPACING)
    assert float(b.ct.min()) == -1000.0


def test_grid_is_axis_aligned_lps_with_origin_at_the_l3_l4_disc(body):
    affine = body.grid.world_from_index
    assert torch.allclose(affine[:3, :3], SPACING * torch.eye(3, dtype=torch.float64))
    l3 = _world_z(body, body.mask("L3"))
    l4 = _world_z(body, body.mask("L4"))
    # The disc between L3 and L4 straddles z = 0; the lumbar spine is on the midline.
    assert np.median(l3) > 0 > np.median(l4)
    assert abs(float(body.centroid("lumbar vertebrae")[0])) < 2.0
    lo, hi = body.grid.bounds()
    assert float(lo[2]) < float(body.centroid("left femur")[2]) - 100
    assert float(hi[2]) > float(body.centroid("T1")[2])


def _table_prompts() -> list[str]:
    prompts = []
    for path in sorted(REFERENCE.glob("*.csv")):
        with path.open() as handle:
            prompts += [row["prompt"] for row in csv.DictReader(handle) if row["prompt"] != "Avg."]
    return sorted(set(prompts))


def test_every_paper_prompt_is_fully_present(body):
    for prompt in _table_prompts():
        wanted = anatomy.resolve(prompt)
        # Every structure of the prompt exists, except the cervical vertebrae above C7 ("vertebrae").
        absent = {name for name in wanted if name not in body.structures}
        assert absent <= {f"vertebrae_C{n}" for n in range(1, 7)}, (prompt, absent)
        assert bool(body.mask(prompt).any()), prompt


@pytest.mark.parametrize(
    ("prompt", "lo_ml", "hi_ml"),
    [
        ("liver", 1000, 2500),
        ("spleen", 80, 500),
        ("heart", 400, 1000),
        ("lungs", 2000, 6500),
        ("left kidney", 80, 300),
        ("right kidney", 80, 300),
        ("urinary bladder", 40, 600),
        ("small bowel", 400, 2500),
        ("left femur", 120, 600),
        ("L4", 25, 110),
    ],
)
def test_structure_volumes_are_plausible(body, other, prompt, lo_ml, hi_ml):
    for phantom in (body, other):
        assert lo_ml <= phantom.volume(prompt) <= hi_ml, (prompt, phantom.volume(prompt))


def _body_height(phantom: Phantom, level: str) -> float:
    """z extent (mm) of the vertebral body: the vertebra's voxels in the anterior, midline column."""
    mask = phantom.mask(level)
    index = torch.nonzero(mask)
    i_mid = int(torch.round(phantom.grid.world_to_index(torch.zeros(3, dtype=torch.float64))[0]))
    front = int(index[:, 1].min()) + 2  # 2 voxels (8 mm) behind the anterior surface
    column = mask[i_mid, front, :]
    k = torch.nonzero(column)[:, 0]
    return float(k.max() - k.min() + 1) * SPACING


@pytest.mark.parametrize("level", ["L1", "L2", "L3", "L4", "L5"])
def test_lumbar_vertebral_body_heights(body, other, level):
    for phantom in (body, other):
        assert 20.0 <= _body_height(phantom, level) <= 35.0


@pytest.mark.parametrize("level", ["T4", "T8", "T12"])
def test_thoracic_vertebral_body_heights(body, level):
    assert 12.0 <= _body_height(body, level) <= 30.0


def test_vertebrae_are_stacked_with_discs(body):
    order = ["L5", "L4", "L3", "L2", "L1", "T12", "T11", "T10", "T9", "T8", "T7", "T6", "T5", "T4", "T3",
             "T2", "T1", "C7"]
    z = [float(body.centroid(level)[2]) for level in order]
    gaps = np.diff(z)
    assert np.all(gaps > 0)
    assert np.all((gaps > 12) & (gaps < 45)), gaps
    # The sacrum sits below L5, the pelvis around it, the femoral heads below the sacral promontory.
    assert float(body.centroid("sacrum")[2]) < z[0]
    assert float(body.centroid("femurs")[2]) < float(body.centroid("sacrum")[2])


def test_kidneys_lie_at_t12_to_l3(body, other):
    for phantom in (body, other):
        t11, t12 = (float(phantom.centroid(lv)[2]) for lv in ("T11", "T12"))
        l3, l4 = (float(phantom.centroid(lv)[2]) for lv in ("L3", "L4"))
        for side in ("left kidney", "right kidney"):
            c = float(phantom.centroid(side)[2])
            assert l3 < c < t12, side
            z = _world_z(phantom, phantom.mask(side))
            assert l4 < z.min() and z.max() < t11 + 15, side


def test_left_structures_are_at_positive_x(body):
    pairs = [name for name in body.structures if name in anatomy.LATERAL_PAIRS]
    assert len(pairs) >= 2 * 24  # 12 rib pairs, 10 paired bones, muscles and kidneys, 2 lobe pairs
    for name in pairs:
        x = float(body.centroid(name)[0])
        assert (x > 10) if ("left" in name) else (x < -10), (name, x)


def test_organ_placement(body, other):
    for phantom in (body, other):
        z = {p: float(phantom.centroid(p)[2]) for p in
             ("heart", "liver", "spleen", "stomach", "kidneys", "small bowel", "colon", "urinary bladder")}
        # Heart above the diaphragm: above the liver dome, which is above the liver's centroid.
        heart_z = _world_z(phantom, phantom.mask("heart"))
        liver_z = _world_z(phantom, phantom.mask("liver"))
        assert np.median(heart_z) > liver_z.max() - 10
        assert z["heart"] > z["liver"] + 60
        # The bladder is the lowest organ; the liver is on the right, spleen and stomach on the left.
        assert z["urinary bladder"] == min(z.values())
        assert float(phantom.centroid("liver")[0]) < 0 < float(phantom.centroid("spleen")[0])
        assert float(phantom.centroid("stomach")[0]) > 0
        # Lungs above the liver; the heart anterior to the spine; the aorta left of the midline.
        assert float(phantom.centroid("lungs")[2]) > z["liver"]
        assert float(phantom.centroid("heart")[1]) < float(phantom.centroid("T8")[1])
        assert float(phantom.centroid("aorta")[0]) > 0


def test_lung_lobes_are_split_by_fissures(body):
    upper = body.centroid("left upper lobe")
    lower = body.centroid("left lower lobe")
    # The oblique fissure: the upper lobe is anterior-superior of the lower lobe.
    assert float(upper[2]) > float(lower[2]) and float(upper[1]) < float(lower[1])
    middle = body.centroid("right middle lobe")
    assert float(middle[1]) < float(body.centroid("right lower lobe")[1])
    assert float(middle[2]) < float(body.centroid("right upper lobe")[2])


def test_ribs_descend_anteriorly_and_pair_with_thoracic_vertebrae(body):
    for n in (3, 6, 9):
        for side in ("left", "right"):
            rib = body.mask(f"{side} rib {n}")
            vert_z = float(body.centroid(f"T{n}")[2])
            z = _world_z(body, rib)
            y = torch.nonzero(rib)[:, 1].double() * SPACING + body.grid.world_from_index[1, 3]
            assert abs(z.max() - vert_z) < 30  # the rib head at its vertebra
            assert z[y.numpy() < np.percentile(y.numpy(), 10)].mean() < vert_z - 20  # anterior end lower


def test_femoral_heads_sit_in_the_acetabula(body):
    for side in ("left", "right"):
        femur = body.mask(f"{side} femur")
        hip = body.mask(f"{side} half of the pelvis")
        top = _world_z(body, femur).max()
        # The head's top is covered by the acetabular roof: pelvis voxels just above it, nearby in x.
        head_x = float(body.centroid(f"{side} femur")[0])
        index = torch.nonzero(hip)
        hip_z = index[:, 2].double() * SPACING + body.grid.world_from_index[2, 3]
        hip_x = index[:, 0].double() * SPACING + body.grid.world_from_index[0, 3]
        near = (hip_z > top) & (hip_z < top + 25) & ((hip_x - head_x).abs() < 50)
        assert int(near.sum()) > 10


def test_labels_only_inside_the_body_and_hu_ranges(body):
    ct, labels = body.ct, body.labels
    assert float(ct.min()) == -1000.0 and float(ct.max()) <= 1500.0
    assert labels.dtype == torch.int16
    # Air outside the body (the grid corners), and labelled voxels inside it (only the trachea is air).
    assert float(ct[0, 0, 0]) == -1000.0 and int(labels[0, 0, 0]) == 0
    air_labels = set(torch.unique(labels[(labels > 0) & (ct <= -999.5)]).tolist())
    assert air_labels <= {LABEL_IDS["trachea"]}
    prompts = ("lungs", "liver", "L3", "left femur", "heart")
    median = {p: float(body.ct[body.mask(p)].median()) for p in prompts}
    assert -900 < median["lungs"] < -700
    assert 30 < median["liver"] < 80 and 20 < median["heart"] < 70
    assert median["L3"] > 200 and median["left femur"] > 200
    # Fat and muscle exist between skin and organs.
    values = body.ct[(labels == 0) & (ct > -500)]
    assert float((values == -100.0).float().mean()) > 0.05
    assert float((values == 45.0).float().mean()) > 0.05


def test_left_and_right_are_mirror_images_in_size(body):
    for name in ("femur", "hip", "kidney", "autochthon", "gluteus_maximus", "rib_{}_7"):
        left = name.format("left") if "{}" in name else f"{name}_left"
        right = name.format("right") if "{}" in name else f"{name}_right"
        vl, vr = body.volume(left), body.volume(right)
        assert abs(vl - vr) / max(vl, vr) < 0.25, (name, vl, vr)


def test_argument_validation():
    with pytest.raises(ValueError, match="seed"):
        torso(seed=-1)
    with pytest.raises(ValueError, match="seed"):
        torso(seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="spacing_mm"):
        torso(spacing_mm=0.1)
    with pytest.raises(ValueError, match="variation"):
        torso(variation=3.0)

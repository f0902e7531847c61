"""Tests for the prompt vocabulary (fluorotwin.anatomy)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

import fluorotwin
from fluorotwin import anatomy
from fluorotwin.anatomy import STRUCTURES, TOTALSEGMENTATOR_V2_LABELS, UnknownPromptError, Vocabulary

REFERENCE = Path(fluorotwin.__file__).parent / "data"  # the paper's two tables, shipped as package data


def _lumbar(*levels: int) -> set[str]:
    return {f"vertebrae_L{n}" for n in levels}


def _thoracic(*levels: int) -> set[str]:
    return {f"vertebrae_T{n}" for n in levels}


# Every prompt of the paper's two tables, with the set written out by hand.
PAPER_PROMPTS: dict[str, set[str]] = {
    "Right femur bone": {"femur_right"},
    "Left femur bone": {"femur_left"},
    "Femurs": {"femur_left", "femur_right"},
    "Right gluteus medius": {"gluteus_medius_right"},
    "Left gluteus medius": {"gluteus_medius_left"},
    "Left gluteus minimus": {"gluteus_minimus_left"},
    "Right gluteus minimus": {"gluteus_minimus_right"},
    "Right gluteus maximus": {"gluteus_maximus_right"},
    "Left gluteus maximus": {"gluteus_maximus_left"},
    "Lumbar vertebrae": _lumbar(1, 2, 3, 4, 5),
    "Lower lumbar vertebrae": _lumbar(3, 4, 5),
    "Upper lumbar vertebrae": _lumbar(1, 2),
    "Thoracic vertebrae": _thoracic(*range(1, 13)),
    "Upper thoracic vertebrae": _thoracic(1, 2, 3, 4, 5, 6),
    "Lower thoracic vertebrae": _thoracic(7, 8, 9, 10, 11, 12),
    "Vertebrae": {f"vertebrae_C{n}" for n in range(1, 8)} | _thoracic(*range(1, 13)) | _lumbar(1, 2, 3, 4, 5),
    "L3 vertebra bone": {"vertebrae_L3"},
    "L4 vertebra bone": {"vertebrae_L4"},
    "L5 vertebra bone": {"vertebrae_L5"},
    "Urinary bladder": {"urinary_bladder"},
    "Spinal cord": {"spinal_cord"},
    "Heart": {"heart"},
    "Liver": {"liver"},
    "Sacrum": {"sacrum", "vertebrae_S1"},
    "Pelvis": {"hip_left", "hip_right", "sacrum", "vertebrae_S1"},
    "Left half of the pelvis": {"hip_left"},
    "Right half of the pelvis": {"hip_right"},
    "Right lung": {"lung_upper_lobe_right", "lung_middle_lobe_right", "lung_lower_lobe_right"},
    "Left lung": {"lung_upper_lobe_left", "lung_lower_lobe_left"},
    "Lungs": {"lung_upper_lobe_right", "lung_middle_lobe_right", "lung_lower_lobe_right",
              "lung_upper_lobe_left", "lung_lower_lobe_left"},
    "Small bowel": {"small_bowel"},
    "Colon": {"colon"},
    "Left autochthon": {"autochthon_left"},
    "Right autochthon": {"autochthon_right"},
    "Ribs": {f"rib_{s}_{n}" for s in ("left", "right") for n in range(1, 13)},
    "Left ribs": {f"rib_left_{n}" for n in range(1, 13)},
    "Right ribs": {f"rib_right_{n}" for n in range(1, 13)},
    "Left scapula bone": {"scapula_left"},
    "Right scapula bone": {"scapula_right"},
    "Left clavicle bone": {"clavicula_left"},
    "Right clavicle bone": {"clavicula_right"},
    "Sternum bone": {"sternum"},
    "Right kidney": {"kidney_right"},
    "Kidneys": {"kidney_left", "kidney_right"},
}


def _table_prompts() -> list[str]:
    prompts = []
    for path in sorted(REFERENCE.glob("*.csv")):
        with path.open() as handle:
            prompts += [row["prompt"] for row in csv.DictReader(handle) if row["prompt"] != "Avg."]
    return prompts


def test_every_table_prompt_is_listed_here():
    # Guards the hand-written table above against drifting from the paper's CSVs.
    assert set(_table_prompts()) <= set(PAPER_PROMPTS)
    assert len(_table_prompts()) == 35 + 41


@pytest.mark.parametrize("prompt", sorted(PAPER_PROMPTS))
def test_paper_prompt_resolves_to_intended_set(prompt):
    assert anatomy.resolve(prompt) == PAPER_PROMPTS[prompt]


def test_structures_are_the_117_totalsegmentator_classes():
    assert len(STRUCTURES) == 117
    assert sorted(TOTALSEGMENTATOR_V2_LABELS) == list(range(1, 118))
    assert TOTALSEGMENTATOR_V2_LABELS[1] == "spleen"
    assert TOTALSEGMENTATOR_V2_LABELS[29] == "vertebrae_L3"
    assert TOTALSEGMENTATOR_V2_LABELS[51] == "heart"
    assert TOTALSEGMENTATOR_V2_LABELS[92] == "rib_left_1"
    assert TOTALSEGMENTATOR_V2_LABELS[117] == "costal_cartilages"


def test_every_structure_name_is_its_own_prompt():
    for name in STRUCTURES:
        assert anatomy.resolve(name) >= {name}


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("left femur", {"femur_left"}),
        ("the left thigh bone", {"femur_left"}),
        ("LEFT FEMUR BONE!!", {"femur_left"}),
        ("femur, left", {"femur_left"}),
        ("femur_left", {"femur_left"}),
        ("left thighbone", {"femur_left"}),
        ("both femora", {"femur_left", "femur_right"}),
        ("femur", {"femur_left", "femur_right"}),
        ("left collarbone", {"clavicula_left"}),
        ("clavicles", {"clavicula_left", "clavicula_right"}),
        ("scapulae", {"scapula_left", "scapula_right"}),
        ("right shoulder blade", {"scapula_right"}),
        ("T12", {"vertebrae_T12"}),
        ("t-12 vertebra", {"vertebrae_T12"}),
        ("L 4", {"vertebrae_L4"}),
        ("fourth lumbar vertebra", {"vertebrae_L4"}),
        ("the 4th lumbar vertebra", {"vertebrae_L4"}),
        ("vertebrae_L3", {"vertebrae_L3"}),
        ("L3-L5", _lumbar(3, 4, 5)),
        ("T1 to T3", _thoracic(1, 2, 3)),
        ("rib 5", {"rib_left_5", "rib_right_5"}),
        ("fifth rib", {"rib_left_5", "rib_right_5"}),
        ("left 5th rib", {"rib_left_5"}),
        ("rib_right_12", {"rib_right_12"}),
        ("right middle lobe", {"lung_middle_lobe_right"}),
        ("upper lobe of the left lung", {"lung_upper_lobe_left"}),
        ("RML", {"lung_middle_lobe_right"}),
        ("bladder", {"urinary_bladder"}),
        ("small intestine", {"small_bowel"}),
        ("erector spinae", {"autochthon_left", "autochthon_right"}),
        ("left paraspinal muscles", {"autochthon_left"}),
        ("psoas", {"iliopsoas_left", "iliopsoas_right"}),
        ("left gluteal muscles", {"gluteus_maximus_left", "gluteus_medius_left", "gluteus_minimus_left"}),
        ("left hemipelvis", {"hip_left"}),
        ("patient's left kidney", {"kidney_left"}),
        ("liver and spleen", {"liver", "spleen"}),
        ("spine", PAPER_PROMPTS["Vertebrae"]),
        ("lumbar spine", _lumbar(1, 2, 3, 4, 5)),
        ("upper lumbar", _lumbar(1, 2)),
        ("oesophagus", {"esophagus"}),
        ("portal_vein_and_splenic_vein", {"portal_vein_and_splenic_vein"}),
    ],
)
def test_synonyms_plurals_and_noise_words(prompt, expected):
    assert anatomy.resolve(prompt) == expected


def test_every_paired_structure_has_left_right_and_both_prompts():
    # 18 paired classes (hip, femur, kidney, ...), two paired lung lobes, 12 rib pairs.
    assert len(anatomy.LATERAL_PAIRS) == 2 * (18 + 2 + 12)
    for name, mirror in anatomy.LATERAL_PAIRS.items():
        side, other = ("left", "right") if "left" in name else ("right", "left")
        phrase = anatomy.canonical(name)
        assert phrase.startswith(f"{side} "), phrase
        assert anatomy.resolve(phrase.replace(side, other, 1)) == {mirror}
        unsided = name.replace(f"_{side}", "").replace("_", " ")  # "hip", "lung upper lobe", "rib 5"
        assert anatomy.resolve(unsided) == {name, mirror}, unsided


def test_canonical_round_trips():
    for phrase in anatomy.known_prompts():
        assert anatomy.canonical(phrase) == phrase
    assert anatomy.canonical("The left thigh bone") == "left femur"
    assert anatomy.canonical("Lower lumbar vertebrae") == "lower lumbar vertebrae"


def test_known_prompts_include_the_paper_canonicals():
    known = set(anatomy.known_prompts())
    assert {"lower lumbar vertebrae", "left half of the pelvis", "kidneys", "lungs", "ribs"} <= known
    assert known == set(Vocabulary().known_prompts())


@pytest.mark.parametrize("prompt", ["livr", "lower lumbr vertebrae", "left femr"])
def test_unknown_prompt_raises_with_suggestions(prompt):
    with pytest.raises(UnknownPromptError, match="closest known prompts") as info:
        anatomy.resolve(prompt)
    assert isinstance(info.value, ValueError)
    assert info.value.prompt == prompt
    first = {"livr": "liver", "lower lumbr vertebrae": "lower lumbar vertebrae", "left femr": "left femur"}
    assert info.value.suggestions[0] == first[prompt]
    assert first[prompt] in str(info.value)


def test_noise_only_and_bad_types():
    with pytest.raises(UnknownPromptError, match="no anatomical words"):
        anatomy.resolve("the bone")
    with pytest.raises(TypeError, match="prompt"):
        anatomy.resolve(3)  # type: ignore[arg-type]
    with pytest.raises(UnknownPromptError):
        anatomy.resolve("L3-L9")  # there is no L9
    with pytest.raises(ValueError, match="n:"):
        anatomy.suggest("liver", n=0)


def test_suggest_returns_canonical_phrases():
    out = anatomy.suggest("kidny", n=3)
    assert out[0] == "kidneys"
    assert len(out) <= 3
    assert all(p in anatomy.known_prompts() for p in out)


def test_register_on_a_private_vocabulary_does_not_leak():
    vocab = Vocabulary()
    vocab.register("Lumbosacral junction", ["vertebrae_L5", "vertebrae_S1"])
    assert vocab.resolve("lumbosacral junction") == {"vertebrae_L5", "vertebrae_S1"}
    assert "lumbosacral junction" in vocab.known_prompts()
    assert "lumbosacral junction" in vocab.registered
    assert "lumbosacral junction" not in anatomy.default_vocabulary()
    copy = vocab.copy()
    vocab.unregister("lumbosacral junction")
    assert "lumbosacral junction" not in vocab
    assert copy.resolve("Lumbosacral Junction!") == {"vertebrae_L5", "vertebrae_S1"}


def test_register_validation():
    vocab = Vocabulary()
    with pytest.raises(ValueError, match=r"unknown TotalSegmentator names.*vertebra_L3"):
        vocab.register("my group", ["vertebra_L3"])
    with pytest.raises(TypeError, match="not a str"):
        vocab.register("my group", "liver")
    with pytest.raises(ValueError, match="at least one"):
        vocab.register("my group", [])
    with pytest.raises(ValueError, match="built-in"):
        vocab.register("The Liver", ["spleen"])
    vocab.register("my group", ["liver"])
    with pytest.raises(ValueError, match="replace=True"):
        vocab.register("my group", ["spleen"])
    vocab.register("my group", ["spleen"], replace=True)
    assert vocab.resolve("my group") == {"spleen"}
    with pytest.raises(ValueError, match="not a registered"):
        vocab.unregister("liver")


def test_module_register_and_unregister_act_on_default():
    anatomy.register("hepatosplenic", ["liver", "spleen"])
    try:
        assert anatomy.resolve("hepatosplenic") == {"liver", "spleen"}
    finally:
        anatomy.unregister("hepatosplenic")
    assert "hepatosplenic" not in anatomy.default_vocabulary()


def test_normalize():
    assert anatomy.normalize("The Left Thigh-Bone!") == "left thigh"
    assert anatomy.normalize("L-4 vertebrae") == "l4 vertebra"
    assert anatomy.normalize("Fifth ribs") == "5 rib"


def test_known_structures_hold_the_other_tasks_classes():
    assert anatomy.STRUCTURES < anatomy.KNOWN_STRUCTURES
    for task, classes in anatomy.TOTALSEGMENTATOR_V2_TASKS.items():
        assert set(classes) <= anatomy.KNOWN_STRUCTURES, task
    # Facts of TotalSegmentator v2's class maps (map_to_binary.py).
    assert anatomy.TOTALSEGMENTATOR_V2_TASKS["appendicular_bones"][8] == "carpal"  # id 9
    assert anatomy.TOTALSEGMENTATOR_V2_TASKS["tissue_types"] == ("subcutaneous_fat", "torso_fat",
                                                                 "skeletal_muscle")
    assert anatomy.TOTALSEGMENTATOR_V2_TASKS["vertebrae_body"] == ("vertebrae_body", "intervertebral_discs")


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("carpal bones", {"carpal"}),
        ("wrist", {"carpal"}),
        ("left eye", {"eye_left"}),
        ("eyes", {"eye_left", "eye_right"}),
        ("right lenses", {"eye_lens_right"}),
        ("the left ventricle", {"heart_ventricle_left"}),
        ("intervertebral disks", {"intervertebral_discs"}),
        ("vertebral bodies", {"vertebrae_body"}),
        ("forearm", {"radius", "ulna"}),
        ("tibia and fibula", {"tibia", "fibula"}),
        ("fingers", {"phalanges_hand"}),
        ("liver tumour", {"liver_tumor"}),
        ("zygomatic arches", {"zygomatic_arch_left", "zygomatic_arch_right"}),
        ("pulmonary vessels", {"lung_vessels"}),
        ("liver segment 4", {"liver_segment_4"}),
    ],
)
def test_other_task_prompts(prompt, expected):
    assert anatomy.resolve(prompt) == expected


def test_resolve_with_structures_outside_the_vocabulary():
    present = ["liver", "My ROI 3", "lesion_2", "vertebrae"]  # "vertebrae": TotalSegmentator MR's one class
    assert anatomy.resolve("My ROI 3", present) == {"My ROI 3"}  # the exact name
    assert anatomy.resolve("my roi 3", present) == {"My ROI 3"}  # its normalized words
    assert anatomy.resolve("Lesion 2 and liver", present) == {"lesion_2", "liver"}
    assert anatomy.resolve("vertebrae", present) == {"vertebrae"}  # exact wins over the group
    assert anatomy.resolve("spine", present) == anatomy.resolve("spine")  # the vocabulary comes first
    with pytest.raises(UnknownPromptError):
        anatomy.resolve("my roi 3")  # only where the structure exists
    with pytest.raises(TypeError, match="structures: expected an iterable"):
        anatomy.resolve("liver", "liver")


def test_a_huge_prompt_gives_a_short_message():
    with pytest.raises(UnknownPromptError) as caught:
        anatomy.resolve("x" * 300_000)
    assert len(str(caught.value)) < 600 and "(300002 characters)" in str(caught.value)

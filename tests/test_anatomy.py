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


def test_a_whole_or_its_parts_is_what_the_label_map_holds():
    """A prompt for a whole a label map splits (the heart of TotalSegmentator v1: myocardium and four
    chambers) gives its parts there, and parts a map keeps whole (the MR task's lungs) give the whole;
    where the map has the prompt's own form, or only part of the parts, nothing is traded."""
    v1 = set(anatomy.TOTALSEGMENTATOR_V1_LABELS.values())
    chambers = {"heart_myocardium", "heart_atrium_left", "heart_atrium_right", "heart_ventricle_left",
                "heart_ventricle_right"}
    assert anatomy.resolve("heart", v1) == chambers
    assert anatomy.resolve("heart and aorta", v1) == chambers | {"aorta"}
    assert anatomy.resolve("heart", STRUCTURES) == {"heart"}
    assert anatomy.resolve("heart") == {"heart"}
    assert anatomy.resolve("heart", {"heart_atrium_left", "liver"}) == {"heart_atrium_left"}
    mr = {"lung_left", "lung_right", "heart", "liver", "vertebrae"}
    assert anatomy.resolve("left lung", mr) == {"lung_left"}
    assert anatomy.resolve("lungs", mr) == {"lung_left", "lung_right"}
    assert anatomy.resolve("left upper lobe", mr) == {"lung_upper_lobe_left"}  # not the whole lung
    assert anatomy.resolve("lungs", v1) == anatomy.resolve("lungs")
    # v1's ids are not v2's: the same id names another structure.
    assert anatomy.TOTALSEGMENTATOR_V1_LABELS[7] == "aorta" != TOTALSEGMENTATOR_V2_LABELS[7]
    assert v1 <= anatomy.KNOWN_STRUCTURES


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


# ----------------------------------------------------------------------------------------- frozen prompts
# Every prompt the evaluation and the benchmarks send (both paper tables, the speech and demo prompts,
# benchmarks/bench_latency.py): prompt -> (canonical phrase, the PAPER_PROMPTS entry with the same set or
# the set itself). Computed with the vocabulary before the list/range parsing was rewritten and frozen
# here, so that no published evaluation number can move with a vocabulary change.
EVALUATION_PROMPTS: dict[str, tuple[str, str | set[str]]] = {
    "Vertebrae": ("vertebrae", "Vertebrae"),
    "Lumbar vertebrae": ("lumbar vertebrae", "Lumbar vertebrae"),
    "Lower lumbar vertebrae": ("lower lumbar vertebrae", "Lower lumbar vertebrae"),
    "Right lung": ("right lung", "Right lung"),
    "Femurs": ("femurs", "Femurs"),
    "Thoracic vertebrae": ("thoracic vertebrae", "Thoracic vertebrae"),
    "Left femur bone": ("left femur", "Left femur bone"),
    "Lungs": ("lungs", "Lungs"),
    "Spinal cord": ("spinal cord", "Spinal cord"),
    "Left lung": ("left lung", "Left lung"),
    "Ribs": ("ribs", "Ribs"),
    "Pelvis": ("pelvis", "Pelvis"),
    "Left ribs": ("left ribs", "Left ribs"),
    "Left scapula bone": ("left scapula", "Left scapula bone"),
    "Right femur bone": ("right femur", "Right femur bone"),
    "Left half of the pelvis": ("left half of the pelvis", "Left half of the pelvis"),
    "Right half of the pelvis": ("right half of the pelvis", "Right half of the pelvis"),
    "Right scapula bone": ("right scapula", "Right scapula bone"),
    "Right ribs": ("right ribs", "Right ribs"),
    "Left autochthon": ("left autochthon", "Left autochthon"),
    "Small bowel": ("small bowel", "Small bowel"),
    "Right autochthon": ("right autochthon", "Right autochthon"),
    "Upper lumbar vertebrae": ("upper lumbar vertebrae", "Upper lumbar vertebrae"),
    "Right gluteus maximus": ("right gluteus maximus", "Right gluteus maximus"),
    "Left gluteus minimus": ("left gluteus minimus", "Left gluteus minimus"),
    "Left gluteus maximus": ("left gluteus maximus", "Left gluteus maximus"),
    "Sacrum": ("sacrum", "Sacrum"),
    "Upper thoracic vertebrae": ("upper thoracic vertebrae", "Upper thoracic vertebrae"),
    "Urinary bladder": ("urinary bladder", "Urinary bladder"),
    "Heart": ("heart", "Heart"),
    "Left gluteus medius": ("left gluteus medius", "Left gluteus medius"),
    "Lower thoracic vertebrae": ("lower thoracic vertebrae", "Lower thoracic vertebrae"),
    "L5 vertebra bone": ("l5 vertebra", "L5 vertebra bone"),
    "Right clavicle bone": ("right clavicle", "Right clavicle bone"),
    "L3 vertebra bone": ("l3 vertebra", "L3 vertebra bone"),
    "Right kidney": ("right kidney", "Right kidney"),
    "Right gluteus minimus": ("right gluteus minimus", "Right gluteus minimus"),
    "Left clavicle bone": ("left clavicle", "Left clavicle bone"),
    "Sternum bone": ("sternum", "Sternum bone"),
    "L4 vertebra bone": ("l4 vertebra", "L4 vertebra bone"),
    "Kidneys": ("kidneys", "Kidneys"),
    "Right gluteus medius": ("right gluteus medius", "Right gluteus medius"),
    "Colon": ("colon", "Colon"),
    "Liver": ("liver", "Liver"),
    "liver": ("liver", "Liver"),
    "spleen": ("spleen", {"spleen"}),
    "heart": ("heart", "Heart"),
    "stomach": ("stomach", {"stomach"}),
    "pancreas": ("pancreas", {"pancreas"}),
    "gallbladder": ("gallbladder", {"gallbladder"}),
    "urinary bladder": ("urinary bladder", "Urinary bladder"),
    "colon": ("colon", "Colon"),
    "aorta": ("aorta", {"aorta"}),
    "esophagus": ("esophagus", {"esophagus"}),
    "trachea": ("trachea", {"trachea"}),
    "sternum": ("sternum", "Sternum bone"),
    "sacrum": ("sacrum", "Sacrum"),
    "pelvis": ("pelvis", "Pelvis"),
    "spinal cord": ("spinal cord", "Spinal cord"),
    "lungs": ("lungs", "Lungs"),
    "left lung": ("left lung", "Left lung"),
    "right lung": ("right lung", "Right lung"),
    "kidneys": ("kidneys", "Kidneys"),
    "left kidney": ("left kidney", {"kidney_left"}),
    "right kidney": ("right kidney", "Right kidney"),
    "ribs": ("ribs", "Ribs"),
    "left ribs": ("left ribs", "Left ribs"),
    "right ribs": ("right ribs", "Right ribs"),
    "vertebrae": ("vertebrae", "Vertebrae"),
    "cervical vertebrae": ("cervical vertebrae", {f"vertebrae_C{n}" for n in range(1, 8)}),
    "thoracic vertebrae": ("thoracic vertebrae", "Thoracic vertebrae"),
    "lumbar vertebrae": ("lumbar vertebrae", "Lumbar vertebrae"),
    "upper thoracic vertebrae": ("upper thoracic vertebrae", "Upper thoracic vertebrae"),
    "lower thoracic vertebrae": ("lower thoracic vertebrae", "Lower thoracic vertebrae"),
    "upper lumbar vertebrae": ("upper lumbar vertebrae", "Upper lumbar vertebrae"),
    "lower lumbar vertebrae": ("lower lumbar vertebrae", "Lower lumbar vertebrae"),
    "l1 vertebra": ("l1 vertebra", {"vertebrae_L1"}),
    "l2 vertebra": ("l2 vertebra", {"vertebrae_L2"}),
    "l3 vertebra": ("l3 vertebra", "L3 vertebra bone"),
    "l4 vertebra": ("l4 vertebra", "L4 vertebra bone"),
    "l5 vertebra": ("l5 vertebra", "L5 vertebra bone"),
    "t11 vertebra": ("t11 vertebra", {"vertebrae_T11"}),
    "t12 vertebra": ("t12 vertebra", {"vertebrae_T12"}),
    "left femur": ("left femur", "Left femur bone"),
    "right femur": ("right femur", "Right femur bone"),
    "left hip": ("left half of the pelvis", "Left half of the pelvis"),
    "right hip": ("right half of the pelvis", "Right half of the pelvis"),
    "left scapula": ("left scapula", "Left scapula bone"),
    "right scapula": ("right scapula", "Right scapula bone"),
    "left clavicle": ("left clavicle", "Left clavicle bone"),
    "right clavicle": ("right clavicle", "Right clavicle bone"),
    "left lower lobe": ("left lower lobe", {"lung_lower_lobe_left"}),
    "right lower lobe": ("right lower lobe", {"lung_lower_lobe_right"}),
    "L3": ("l3 vertebra", "L3 vertebra bone"),
}


def test_evaluation_prompts_cover_the_tables_and_benchmarks():
    from fluorotwin.command.speech import SPEECH_PROMPTS
    from fluorotwin.demo import DEFAULT_PROMPTS
    from fluorotwin.evaluate.tables import PAPER_TABLE1, PAPER_TABLE2

    sent = {*PAPER_TABLE1, *PAPER_TABLE2, *SPEECH_PROMPTS, *DEFAULT_PROMPTS}
    assert sent <= set(EVALUATION_PROMPTS), sorted(sent - set(EVALUATION_PROMPTS))


@pytest.mark.parametrize("prompt", sorted(EVALUATION_PROMPTS))
def test_evaluation_prompt_resolves_as_frozen(prompt):
    phrase, same = EVALUATION_PROMPTS[prompt]
    expected = PAPER_PROMPTS[same] if isinstance(same, str) else same
    assert anatomy.canonical(prompt) == phrase
    assert anatomy.resolve(prompt) == expected
    # With a TotalSegmentator v2 label map's names, as the torso phantom and a real CT's labels give
    # them: only the exact class name "sacrum" means that one class.
    assert anatomy.resolve(prompt, STRUCTURES) == ({"sacrum"} if prompt == "sacrum" else expected)


# ----------------------------------------------------------------------------------------- lists and ranges
@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("L3, L5", _lumbar(3, 5)),
        ("L3 L5", _lumbar(3, 5)),
        ("T10 T12", _thoracic(10, 12)),
        ("L3 and L5", _lumbar(3, 5)),
        ("L3; L5", _lumbar(3, 5)),
    ],
)
def test_a_list_of_levels_is_not_a_range(prompt, expected):
    assert anatomy.resolve(prompt) == expected


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("L4-5", _lumbar(4, 5)),
        ("L5-S1", _lumbar(5) | {"vertebrae_S1"}),
        ("L5/S1", _lumbar(5) | {"vertebrae_S1"}),  # a disc level: its two vertebrae
        ("T12-L1", _thoracic(12) | _lumbar(1)),
        ("T12/L1", _thoracic(12) | _lumbar(1)),
        ("C7-T1", {"vertebrae_C7", "vertebrae_T1"}),
        ("C5-6", {"vertebrae_C5", "vertebrae_C6"}),
        ("T10 to L2", _thoracic(10, 11, 12) | _lumbar(1, 2)),
        ("L5 to L3", _lumbar(3, 4, 5)),
        ("L3\u2013L5", _lumbar(3, 4, 5)),  # en dash
        ("L3 through L5", _lumbar(3, 4, 5)),
        ("L3 thru L5", _lumbar(3, 4, 5)),
        ("vertebrae L-3 to L-5", _lumbar(3, 4, 5)),
    ],
)
def test_clinical_level_notation(prompt, expected):
    assert anatomy.resolve(prompt) == expected


@pytest.mark.parametrize("prompt", ["L3/L5", "L5-3", "T12-1", "L5 to S3", "L3-L9", "L3 to"])
def test_level_notation_that_is_refused(prompt):
    # A slash names a disc level (two adjacent vertebrae); a bare second number counts down the spine.
    with pytest.raises(UnknownPromptError):
        anatomy.resolve(prompt)


def test_a_range_is_canonical_in_spine_order():
    assert anatomy.canonical("T12-L1") == "t12 vertebra and l1 vertebra"
    assert anatomy.canonical("L5/S1") == "l5 vertebra and s1 vertebra"


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("L3, L4 and L5", _lumbar(3, 4, 5)),
        ("liver, spleen", {"liver", "spleen"}),
        ("liver, spleen, and the left kidney", {"liver", "spleen", "kidney_left"}),
        ("left and right femur", {"femur_left", "femur_right"}),
        ("left and right kidneys", {"kidney_left", "kidney_right"}),
        ("upper and lower lumbar vertebrae", _lumbar(1, 2, 3, 4, 5)),
        ("L1-L2 and L4", _lumbar(1, 2, 4)),
    ],
)
def test_comma_lists_and_shared_nouns_give_the_union(prompt, expected):
    assert anatomy.resolve(prompt) == expected


def test_side_words_alone_are_no_list():
    with pytest.raises(UnknownPromptError):
        anatomy.resolve("left and right")


# ----------------------------------------------------------------------------------------- aliases
def test_heart_muscle_is_the_myocardium():
    assert anatomy.resolve("heart muscle") == {"heart_myocardium"}
    assert anatomy.resolve("the heart muscles") == {"heart_myocardium"}
    assert anatomy.resolve("heart") == {"heart"}


def test_a_builtin_alias_that_shadows_another_set_raises(monkeypatch):
    # "heart bone" normalizes to "heart" ("bone" is a noise word), which already means another set.
    groups = {"heart": frozenset({"heart"}), "myocardium": frozenset({"heart_myocardium"})}
    monkeypatch.setattr(anatomy, "_builtin_groups", lambda: (groups, {"heart bone": "myocardium"}))
    with pytest.raises(RuntimeError, match=r"'heart bone'.*'heart'"):
        Vocabulary()


def test_an_exact_name_outside_the_vocabulary_ignores_case():
    present = ["lung_left", "lung_right", "vertebrae"]  # TotalSegmentator MR's names
    assert anatomy.resolve("Vertebrae", present) == {"vertebrae"}
    assert anatomy.resolve(" VERTEBRAE ", present) == {"vertebrae"}
    # A vocabulary name keeps the vocabulary's meaning when its case differs (the paper's "Sacrum").
    assert anatomy.resolve("Sacrum", ["sacrum", "vertebrae_S1"]) == {"sacrum", "vertebrae_S1"}


# ----------------------------------------------------------------------------------------- hints
@pytest.mark.parametrize(("prompt", "expected"),
                         [("left side ribs", {f"rib_left_{n}" for n in range(1, 13)}),
                          ("left-sided ribs", {f"rib_left_{n}" for n in range(1, 13)}),
                          ("left side of the pelvis", {"hip_left"})])
def test_side_words_are_noise(prompt, expected):
    assert anatomy.resolve(prompt) == expected


def test_numbered_siblings_are_suggested_once_as_their_group():
    out = anatomy.suggest("left rib 13")
    assert out[0] == "left ribs"
    assert not any(p.startswith("left rib ") for p in out), out
    assert anatomy.suggest("gluteus maximum")[0] == "gluteus maximus"

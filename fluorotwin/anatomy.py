"""Anatomy vocabulary: TotalSegmentator structure names and the prompts that name them.

A *structure* is one TotalSegmentator v2 class name (``vertebrae_L3``, ``femur_left``,
``lung_upper_lobe_right``, ...): the 117 classes of its ``total`` task (`STRUCTURES`) and the classes of
its other CT tasks a surgeon would prompt (`TOTALSEGMENTATOR_V2_TASKS`: appendicular bones, tissue types,
vertebral bodies, heart chambers, head glands and cavities, head and neck bones and vessels, lung and
liver vessels, ...); `KNOWN_STRUCTURES` is their union with TotalSegmentator v1's classes (its ids in
`TOTALSEGMENTATOR_V1_LABELS`). A *prompt* is free text naming one structure
or a group of them ("lower lumbar vertebrae", "the left thigh bone", "L4", "rib 5", "kidneys").
`resolve` turns a prompt into the frozenset of structure names it denotes.

Matching
--------
A prompt is normalized before lookup: lower case; punctuation dropped; ordinals and number words become
digits ("fifth", "5th" -> "5"); a level letter followed by a number is joined ("L-4", "l 4" -> "l4");
plurals become singular ("vertebrae" -> "vertebra", "ribs" -> "rib"); a few word synonyms are mapped
("clavicula" -> "clavicle", "thighbone" -> "femur", "heart muscle" -> "myocardium"); noise words are
dropped ("the", "a", "of", "bone", "muscle", "all", "both", ...). The normalized phrase is looked up as
is, then as an unordered bag of words ("femur left" = "left femur") when that bag names one set only.
An unsided name of a paired structure means both sides ("femur" = "femurs" = both femurs).

Failing that, the prompt is a list: its parts, split at commas, semicolons, "&" and "and" of the raw
text, resolve to the union ("liver, spleen", "L3, L4 and L5"). A part that names nothing alone takes the
trailing words of the list's last part ("left and right femur" = left femur + right femur, "upper and
lower lumbar vertebrae"). A part may be a level range, which needs a marker between its ends: a dash or
en dash, "to", "through", "thru" or "until" ("L3-L5", "T10 to L2", "L5 to L3": the levels between,
inclusive, over the one order C1..C7, T1..T12, L1..L5, S1). A bare number at the end takes the first
level's letter and counts down the spine ("L4-5"). A slash names a disc level, i.e. its two adjacent
vertebrae ("L5/S1" = L5 + S1; "L3/L5" is refused). Levels with no marker are a list ("L3 L5" = L3 + L5).

Structures outside the vocabulary (a label map's own names, e.g. a phantom's): ``resolve(prompt,
structures=names)`` also takes each of ``names`` as a prompt for itself, exactly, in any case, or
normalized ("Vertebrae" = ``vertebrae``, "Lung vessels" = ``lung_vessels``), so a name that a label
table brings can always be prompted. A vocabulary name present in ``names`` is met only exactly
("sacrum" is that class; "Sacrum" stays the group sacrum + S1, as the paper's tables mean it). Where
``names`` holds another form of a whole (`WHOLE_PARTS`: v1's heart is its myocardium and chambers, an
MR map's lungs are whole), the prompt's structures are given in that form.

Group decisions (the paper's tables do not define them)
-------------------------------------------------------
- "vertebrae" = C1..L5, the 24 presacral vertebrae; ``vertebrae_S1`` belongs to the sacrum.
- "sacrum" = ``sacrum`` + ``vertebrae_S1`` (TotalSegmentator labels the first sacral segment apart).
- "upper thoracic vertebrae" = T1..T6, "lower thoracic vertebrae" = T7..T12 (the two halves);
  "upper lumbar vertebrae" = L1..L2, "lower lumbar vertebrae" = L3..L5.
- "pelvis" = both hip bones + sacrum (+ S1); "left half of the pelvis" = ``hip_left`` (the sacrum is
  a midline bone and belongs to neither half).
- "lungs" = the five lobes; "right lung" = its three lobes, "left lung" = its two.
- "rib 5" = both fifth ribs; "ribs" = all 24.

State
-----
The vocabulary lives in a `Vocabulary` object. The module functions (`resolve`, `register`, ...) act on
one default instance (`default_vocabulary()`); code that wants private groups, or tests that must not
leak registrations, build their own ``Vocabulary()`` or take ``default_vocabulary().copy()``.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable, Mapping

from ._checks import clip_text

__all__ = [
    "KNOWN_STRUCTURES",
    "LATERAL_PAIRS",
    "STRUCTURES",
    "TOTALSEGMENTATOR_V1_LABELS",
    "TOTALSEGMENTATOR_V2_LABELS",
    "TOTALSEGMENTATOR_V2_TASKS",
    "WHOLE_PARTS",
    "UnknownPromptError",
    "Vocabulary",
    "canonical",
    "default_vocabulary",
    "known_prompts",
    "normalize",
    "register",
    "resolve",
    "suggest",
    "unregister",
]

# ----------------------------------------------------------------------------------------- structures
_LEVELS: dict[str, int] = {"c": 7, "t": 12, "l": 5}
_REGION_WORD = {"c": "cervical", "t": "thoracic", "l": "lumbar", "s": "sacral"}


def _v(level: str) -> str:
    return f"vertebrae_{level}"


def _totalsegmentator_v2() -> dict[int, str]:
    # The label order of TotalSegmentator v2's "total" task (its multi-label output): ids 1..117.
    names = [
        "spleen", "kidney_right", "kidney_left", "gallbladder", "liver", "stomach", "pancreas",
        "adrenal_gland_right", "adrenal_gland_left", "lung_upper_lobe_left", "lung_lower_lobe_left",
        "lung_upper_lobe_right", "lung_middle_lobe_right", "lung_lower_lobe_right", "esophagus", "trachea",
        "thyroid_gland", "small_bowel", "duodenum", "colon", "urinary_bladder", "prostate",
        "kidney_cyst_left", "kidney_cyst_right", "sacrum", "vertebrae_S1",
    ]
    names += [_v(f"L{n}") for n in range(5, 0, -1)]
    names += [_v(f"T{n}") for n in range(12, 0, -1)]
    names += [_v(f"C{n}") for n in range(7, 0, -1)]
    names += [
        "heart", "aorta", "pulmonary_vein", "brachiocephalic_trunk", "subclavian_artery_right",
        "subclavian_artery_left", "common_carotid_artery_right", "common_carotid_artery_left",
        "brachiocephalic_vein_left", "brachiocephalic_vein_right", "atrial_appendage_left",
        "superior_vena_cava", "inferior_vena_cava", "portal_vein_and_splenic_vein", "iliac_artery_left",
        "iliac_artery_right", "iliac_vena_left", "iliac_vena_right", "humerus_left", "humerus_right",
        "scapula_left", "scapula_right", "clavicula_left", "clavicula_right", "femur_left", "femur_right",
        "hip_left", "hip_right", "spinal_cord", "gluteus_maximus_left", "gluteus_maximus_right",
        "gluteus_medius_left", "gluteus_medius_right", "gluteus_minimus_left", "gluteus_minimus_right",
        "autochthon_left", "autochthon_right", "iliopsoas_left", "iliopsoas_right", "brain", "skull",
    ]
    names += [f"rib_left_{n}" for n in range(1, 13)]
    names += [f"rib_right_{n}" for n in range(1, 13)]
    names += ["sternum", "costal_cartilages"]
    return {i + 1: name for i, name in enumerate(names)}


TOTALSEGMENTATOR_V2_LABELS: Mapping[int, str] = _totalsegmentator_v2()
"""Label id -> structure name of TotalSegmentator v2's multi-label "total" output (ids 1..117)."""


def _totalsegmentator_v1() -> dict[int, str]:
    # The label order of TotalSegmentator v1's task (`class_map["total_v1"]` of its map_to_binary.py):
    # ids 1..104. The heart is five classes there (myocardium, four chambers), the spine has no S1.
    names = [
        "spleen", "kidney_right", "kidney_left", "gallbladder", "liver", "stomach", "aorta",
        "inferior_vena_cava", "portal_vein_and_splenic_vein", "pancreas", "adrenal_gland_right",
        "adrenal_gland_left", "lung_upper_lobe_left", "lung_lower_lobe_left", "lung_upper_lobe_right",
        "lung_middle_lobe_right", "lung_lower_lobe_right",
    ]
    names += [_v(f"L{n}") for n in range(5, 0, -1)]
    names += [_v(f"T{n}") for n in range(12, 0, -1)]
    names += [_v(f"C{n}") for n in range(7, 0, -1)]
    names += [
        "esophagus", "trachea", "heart_myocardium", "heart_atrium_left", "heart_ventricle_left",
        "heart_atrium_right", "heart_ventricle_right", "pulmonary_artery", "brain", "iliac_artery_left",
        "iliac_artery_right", "iliac_vena_left", "iliac_vena_right", "small_bowel", "duodenum", "colon",
    ]
    names += [f"rib_left_{n}" for n in range(1, 13)]
    names += [f"rib_right_{n}" for n in range(1, 13)]
    names += [
        "humerus_left", "humerus_right", "scapula_left", "scapula_right", "clavicula_left",
        "clavicula_right", "femur_left", "femur_right", "hip_left", "hip_right", "sacrum", "face",
        "gluteus_maximus_left", "gluteus_maximus_right", "gluteus_medius_left", "gluteus_medius_right",
        "gluteus_minimus_left", "gluteus_minimus_right", "autochthon_left", "autochthon_right",
        "iliopsoas_left", "iliopsoas_right", "urinary_bladder",
    ]
    return {i + 1: name for i, name in enumerate(names)}


TOTALSEGMENTATOR_V1_LABELS: Mapping[int, str] = _totalsegmentator_v1()
"""Label id -> structure name of TotalSegmentator v1's multi-label output (ids 1..104). Its ids differ
from v2's (v1's 7 is the aorta, v2's the pancreas): a v1 file must be read with this table."""

STRUCTURES: frozenset[str] = frozenset(TOTALSEGMENTATOR_V2_LABELS.values())
"""The 117 TotalSegmentator v2 "total" classes (the names of `TOTALSEGMENTATOR_V2_LABELS`)."""


def _paired(*bases: str) -> list[str]:
    return [f"{base}_{side}" for base in bases for side in ("left", "right")]


TOTALSEGMENTATOR_V2_TASKS: Mapping[str, tuple[str, ...]] = {
    # Class names of TotalSegmentator v2's other CT tasks, in its label order (ids 1, 2, ... for most;
    # source: totalsegmentator/map_to_binary.py, github.com/wasserth/TotalSegmentator). Only names are
    # used here: ids of a label file come from its own table.
    "appendicular_bones": ("patella", "tibia", "fibula", "tarsal", "metatarsal", "phalanges_feet", "ulna",
                           "radius", "carpal", "metacarpal", "phalanges_hand"),
    "tissue_types": ("subcutaneous_fat", "torso_fat", "skeletal_muscle"),
    "tissue_4_types": ("subcutaneous_fat", "torso_fat", "skeletal_muscle", "intermuscular_fat"),
    "vertebrae_body": ("vertebrae_body", "intervertebral_discs"),
    "heartchambers_highres": ("heart_myocardium", "heart_atrium_left", "heart_ventricle_left",
                              "heart_atrium_right", "heart_ventricle_right", "aorta", "pulmonary_artery"),
    "head_glands_cavities": (*_paired("eye", "eye_lens", "optic_nerve", "parotid_gland",
                                      "submandibular_gland"),
                             "nasopharynx", "oropharynx", "hypopharynx",
                             *_paired("nasal_cavity", "auditory_canal"), "soft_palate", "hard_palate"),
    "headneck_bones_vessels": ("larynx_air", "thyroid_cartilage", "hyoid", "cricoid_cartilage",
                               *_paired("zygomatic_arch", "styloid_process", "internal_carotid_artery",
                                        "internal_jugular_vein")),
    "lung_vessels": ("lung_vessels", "lung_trachea_bronchia"),
    "liver_vessels": ("liver_vessels", "liver_tumor"),
    "liver_segments": tuple(f"liver_segment_{n}" for n in range(1, 9)),
    "pleural_pericard_effusion": ("pleural_effusion", "pericardial_effusion"),
    "coronary_arteries": ("coronary_arteries",),
    "hip_implant": ("hip_implant",),
    "kidney_cysts": ("kidney_cyst_left", "kidney_cyst_right"),
    "breasts": ("breast",),
}
"""TotalSegmentator v2 task -> its class names (left/right order within a pair may differ from the tool's)."""

KNOWN_STRUCTURES: frozenset[str] = STRUCTURES.union(*TOTALSEGMENTATOR_V2_TASKS.values(),
                                                   TOTALSEGMENTATOR_V1_LABELS.values())
"""Every structure name the vocabulary knows: `STRUCTURES`, the classes of `TOTALSEGMENTATOR_V2_TASKS`
and those of TotalSegmentator v1 (`TOTALSEGMENTATOR_V1_LABELS`)."""

#: Whole structures that other label maps split into parts, or keep whole where v2 splits them: v1 and
#: the heart-chambers task label the heart as its myocardium and four chambers, TotalSegmentator's MR
#: task labels each lung whole (``lung_left``, ``lung_right``) where v2 labels its lobes. `resolve`
#: with a label map's `structures` trades one form for the other when only that one is present.
WHOLE_PARTS: Mapping[str, tuple[str, ...]] = {
    "heart": ("heart_myocardium", "heart_atrium_left", "heart_ventricle_left", "heart_atrium_right",
              "heart_ventricle_right"),
    "lung_left": ("lung_upper_lobe_left", "lung_lower_lobe_left"),
    "lung_right": ("lung_upper_lobe_right", "lung_middle_lobe_right", "lung_lower_lobe_right"),
}

LATERAL_PAIRS: Mapping[str, str] = {
    name: name[: -len(side)] + other
    for name in STRUCTURES
    for side, other in (("_left", "_right"), ("_right", "_left"))
    if name.endswith(side) and name[: -len(side)] + other in STRUCTURES
} | {
    f"rib_{side}_{n}": f"rib_{other}_{n}"
    for side, other in (("left", "right"), ("right", "left"))
    for n in range(1, 13)
}
"""Structure name -> its mirror image across the midsagittal plane (``femur_left`` <-> ``femur_right``),
for the paired classes of the ``total`` task."""

# ----------------------------------------------------------------------------------------- normalizing
_ORDINALS = {
    "first": "1", "second": "2", "third": "3", "fourth": "4", "fifth": "5", "sixth": "6",
    "seventh": "7", "eighth": "8", "ninth": "9", "tenth": "10", "eleventh": "11", "twelfth": "12",
    "one": "1", "two": "2", "three": "3", "four": "4", "five": "5", "six": "6", "seven": "7",
    "eight": "8", "nine": "9", "ten": "10", "eleven": "11", "twelve": "12",
}
_PLURALS = {
    "vertebrae": "vertebra", "vertebras": "vertebra", "scapulae": "scapula", "scapulas": "scapula",
    "femora": "femur", "humeri": "humerus", "glutei": "gluteus", "arteries": "artery", "halves": "half",
    "ribs": "rib", "lungs": "lung", "kidneys": "kidney", "femurs": "femur", "clavicles": "clavicle",
    "claviculae": "clavicle", "hips": "hip", "lobes": "lobe", "bones": "bone", "muscles": "muscle",
    "glutes": "glute", "cartilages": "cartilage", "veins": "vein", "glands": "gland", "bowels": "bowel",
    "intestines": "intestine", "autochthons": "autochthon", "cysts": "cyst", "sides": "side",
    "iliopsoases": "iliopsoas", "psoases": "psoas", "thighs": "thigh", "blades": "blade",
    "lens": "lens", "lenses": "lens", "arches": "arch", "cavities": "cavity", "atria": "atrium",
    "tibiae": "tibia", "fibulae": "fibula", "ulnae": "ulna", "radii": "radius", "patellae": "patella",
    "phalanx": "phalange", "processes": "process", "disks": "disc", "discs": "disc",
}
# Words ending in "s" that are singular already: the generic "strip a final s" rule must not touch them.
_SINGULAR_ENDINGS = ("us", "is", "ss", "as", "os")
_WORD_SYNONYMS = {
    "clavicula": "clavicle", "collarbone": "clavicle", "thighbone": "femur", "femoral": "femur",
    "breastbone": "sternum", "oesophagus": "esophagus", "windpipe": "trachea", "glute": "gluteal",
    "backbone": "spine", "lt": "left", "rt": "right", "sinister": "left",
    "dexter": "right", "lumbal": "lumbar", "dorsal": "thoracic", "disk": "disc", "tumour": "tumor",
    "kneecap": "patella",
}
_NOISE = frozenset({
    "the", "a", "an", "of", "bone", "muscle", "all", "both", "whole", "entire", "patient", "s", "my",
    "structure", "organ", "please", "side", "sided",
})
# Two words that mean one structure, joined before the noise words go ("muscle" is one of them).
_COMPOUNDS = {("heart", "muscle"): "myocardium"}
_LEVEL_LETTERS = frozenset({"c", "t", "l", "s"})


def normalize(prompt: str) -> str:
    """The normalized form of a prompt (see the module docstring): lower case, singular, noise dropped.

    Parameters
    ----------
    prompt : str

    Returns
    -------
    str
        Space-separated normalized words, e.g. ``normalize("The Left Thigh-Bone!") == "left thigh"``.
    """
    if not isinstance(prompt, str):
        raise TypeError(f"prompt: expected a str, got {type(prompt).__name__}")
    return " ".join(_tokens(prompt))


def _tokens(text: str) -> list[str]:
    raw = re.findall(r"[a-z0-9]+", text.lower().replace("'s", ""))
    words: list[str] = []
    for word in raw:
        ordinal = re.fullmatch(r"(\d+)(?:st|nd|rd|th)", word)
        word = ordinal.group(1) if ordinal else _ORDINALS.get(word, word)
        if words and words[-1] in _LEVEL_LETTERS and word.isdigit():
            words[-1] = words[-1] + word  # "l 4" / "L-4" -> "l4"
            continue
        words.append(word)
    out = []
    for word in words:
        if word in _PLURALS:
            word = _PLURALS[word]
        elif len(word) > 3 and word.endswith("s") and not word.endswith(_SINGULAR_ENDINGS):
            word = word[:-1]
        word = _WORD_SYNONYMS.get(word, word)
        if out and (out[-1], word) in _COMPOUNDS:
            out[-1] = _COMPOUNDS[out[-1], word]
        elif word not in _NOISE:
            out.append(word)
    return out


def _bag(key: str) -> tuple[str, ...]:
    return tuple(sorted(key.split()))


# ----------------------------------------------------------------------------------------- lists, levels
# A list part ends at a comma, semicolon, ampersand or "and" ("L3, L4 and L5" = three parts).
_LIST_SEPARATOR = re.compile(r"\s*(?:[,;&]|\band\b)\s*", re.IGNORECASE)
_LEVEL = re.compile(r"([ctls])(\d+)")
# The vertebral levels in cranio-caudal order: a range may cross regions ("T12-L1", "L5-S1").
_SPINE: tuple[str, ...] = (*(f"{letter}{n}" for letter, count in _LEVELS.items()
                             for n in range(1, count + 1)), "s1")
_RANGE_WORDS = frozenset({"to", "through", "thru", "until"})
_DASHES = "-\u2013\u2014"  # hyphen, en dash, em dash
_RANGE_FILLERS = frozenset({"vertebra", "from", "level"})


def _level_tokens(part: str) -> list[str]:
    """Normalized words of `part` with its dashes and slashes kept as the tokens "-" and "/"."""
    out: list[str] = []
    for chunk in re.split(f"([{_DASHES}/])", part):
        if chunk == "/" or (len(chunk) == 1 and chunk in _DASHES):
            out.append("/" if chunk == "/" else "-")
            continue
        words = _tokens(chunk)
        if len(out) >= 2 and out[-1] == "-" and out[-2] in _LEVEL_LETTERS and words and words[0].isdigit():
            out[-2:] = [out[-2] + words.pop(0)]  # "L-4" is the level l4, not a range
        out += words
    return out


def _level_range(part: str) -> list[str] | None:
    """Canonical phrases of a level range ("L3-L5", "T10 to L2", "L4-5", "L5/S1"), or None.

    A range needs a marker between its two ends: a dash, "to", "through", "thru", "until" (all levels
    between, inclusive, either order), or a slash, which names a disc level, so its two vertebrae must
    be adjacent. A bare number at the end takes the first level's letter and must be below it ("L4-5");
    "L5-3" is not standard notation and is refused.
    """
    words = [w for w in _level_tokens(part) if w not in _RANGE_FILLERS]
    if len(words) != 3 or not (words[1] in _RANGE_WORDS or words[1] in ("-", "/")):
        return None
    first, mark, last = words
    if _LEVEL.fullmatch(first) is None:
        return None
    bare = last.isdigit()
    if bare:
        last = first[0] + last
    if first not in _SPINE or last not in _SPINE:
        return None
    lo, hi = _SPINE.index(first), _SPINE.index(last)
    if (bare and hi <= lo) or (mark == "/" and abs(hi - lo) != 1):
        return None
    lo, hi = min(lo, hi), max(lo, hi)
    return [f"{level} vertebra" for level in _SPINE[lo:hi + 1]]


# ----------------------------------------------------------------------------------------- built-ins
def _builtin_groups() -> tuple[dict[str, frozenset[str]], dict[str, str]]:
    """(canonical phrase -> structures, alias phrase -> canonical phrase) of the built-in vocabulary."""
    groups: dict[str, frozenset[str]] = {}
    aliases: dict[str, str] = {}

    def add(phrase: str, structures: Iterable[str], *alias: str) -> None:
        groups[phrase] = frozenset(structures)
        for a in alias:
            aliases[a] = phrase

    # Vertebrae: single levels, regions, halves of regions.
    for letter, count in _LEVELS.items():
        region = _REGION_WORD[letter]
        for n in range(1, count + 1):
            level = f"{letter}{n}"
            add(f"{level} vertebra", [_v(level.upper())], level, f"vertebra {level}",
                f"{region} vertebra {n}", f"{n} {region} vertebra", f"{level} vertebral body")
    add("s1 vertebra", [_v("S1")], "s1", "1 sacral vertebra", "sacral vertebra 1")

    def levels(letter: str, lo: int, hi: int) -> list[str]:
        return [_v(f"{letter.upper()}{n}") for n in range(lo, hi + 1)]

    add("cervical vertebrae", levels("c", 1, 7), "cervical spine", "c spine", "neck vertebrae")
    add("thoracic vertebrae", levels("t", 1, 12), "thoracic spine", "t spine", "dorsal spine")
    add("lumbar vertebrae", levels("l", 1, 5), "lumbar spine", "l spine", "lumbar")
    add("upper thoracic vertebrae", levels("t", 1, 6), "upper thoracic", "upper thoracic spine")
    add("lower thoracic vertebrae", levels("t", 7, 12), "lower thoracic", "lower thoracic spine")
    add("upper lumbar vertebrae", levels("l", 1, 2), "upper lumbar", "upper lumbar spine")
    add("lower lumbar vertebrae", levels("l", 3, 5), "lower lumbar", "lower lumbar spine")
    add("vertebrae", levels("c", 1, 7) + levels("t", 1, 12) + levels("l", 1, 5),
        "spine", "spinal column", "vertebral column")
    add("sacrum", ["sacrum", _v("S1")], "sacral", "os sacrum")

    # Pelvis.
    add("pelvis", ["hip_left", "hip_right", "sacrum", _v("S1")], "bony pelvis", "pelvic ring")
    for side in ("left", "right"):
        add(f"{side} half of the pelvis", [f"hip_{side}"], f"{side} hip", f"{side} hemipelvis",
            f"{side} pelvis", f"{side} innominate", f"{side} os coxae", f"{side} coxal",
            f"{side} pelvic half", f"{side} half pelvis")
    add("hip bones", ["hip_left", "hip_right"], "hip", "innominate", "os coxae", "coxal")

    # Paired structures: left, right, both.
    paired = {
        "femur": ("femurs", "femur", ("thigh",)),
        "scapula": ("scapulae", "scapula", ("shoulder blade",)),
        "clavicula": ("clavicles", "clavicle", ("collar",)),
        "humerus": ("humeri", "humerus", ("upper arm",)),
        "kidney": ("kidneys", "kidney", ("renal",)),
        "autochthon": ("autochthons", "autochthon",
                       ("erector spinae", "paraspinal", "paravertebral", "back")),
        "iliopsoas": ("iliopsoas", "iliopsoas", ("psoas", "iliopsoas muscle")),
        "gluteus_maximus": ("gluteus maximus", "gluteus maximus", ()),
        "gluteus_medius": ("gluteus medius", "gluteus medius", ()),
        "gluteus_minimus": ("gluteus minimus", "gluteus minimus", ()),
        "adrenal_gland": ("adrenal glands", "adrenal gland", ("adrenal", "suprarenal gland")),
        "kidney_cyst": ("kidney cysts", "kidney cyst", ("renal cyst",)),
        "iliac_artery": ("iliac arteries", "iliac artery", ()),
        "iliac_vena": ("iliac veins", "iliac vein", ("iliac vena",)),
        "common_carotid_artery": ("common carotid arteries", "common carotid artery", ("carotid",)),
        "subclavian_artery": ("subclavian arteries", "subclavian artery", ()),
        "brachiocephalic_vein": ("brachiocephalic veins", "brachiocephalic vein", ()),
    }
    for base, (both, single, synonyms) in paired.items():
        add(both, [f"{base}_left", f"{base}_right"], single, *synonyms)
        for side in ("left", "right"):
            add(f"{side} {single}", [f"{base}_{side}"], *(f"{side} {s}" for s in synonyms))
    for side in ("left", "right"):
        add(f"{side} gluteal muscles", [f"gluteus_{m}_{side}" for m in ("maximus", "medius", "minimus")],
            f"{side} gluteal", f"{side} gluteus", f"{side} buttock")
    add("gluteal muscles", [f"gluteus_{m}_{s}" for m in ("maximus", "medius", "minimus")
                            for s in ("left", "right")], "gluteal", "gluteus", "buttock")

    # Ribs.
    add("ribs", [f"rib_{s}_{n}" for s in ("left", "right") for n in range(1, 13)],
        "rib cage", "ribcage", "thoracic cage")
    for side in ("left", "right"):
        add(f"{side} ribs", [f"rib_{side}_{n}" for n in range(1, 13)], f"{side} rib cage")
        for n in range(1, 13):
            add(f"{side} rib {n}", [f"rib_{side}_{n}"], f"{side} {n} rib")
    for n in range(1, 13):
        add(f"rib {n}", [f"rib_left_{n}", f"rib_right_{n}"], f"{n} rib")
    add("costal cartilages", ["costal_cartilages"], "costal cartilage", "rib cartilage")

    # Lungs.
    lobes = {
        ("left", "upper"): "lung_upper_lobe_left", ("left", "lower"): "lung_lower_lobe_left",
        ("right", "upper"): "lung_upper_lobe_right", ("right", "middle"): "lung_middle_lobe_right",
        ("right", "lower"): "lung_lower_lobe_right",
    }
    add("lungs", lobes.values(), "pulmonary")
    for side in ("left", "right"):
        add(f"{side} lung", [s for (sd, _), s in lobes.items() if sd == side])
    for part in ("upper", "lower"):
        add(f"{part} lobes", [lobes["left", part], lobes["right", part]], f"{part} lobe", f"{part} lung lobe")
    for (side, part), name in lobes.items():
        abbreviation = f"{side[0]}{part[0]}l"
        add(f"{side} {part} lobe", [name], f"{side} lung {part} lobe", f"{part} lobe {side} lung",
            abbreviation)

    # Single structures with synonyms.
    singles = {
        "heart": ("heart", "cardiac"), "aorta": ("aorta", "aortic"), "liver": ("liver", "hepatic"),
        "spleen": ("spleen", "splenic"), "stomach": ("stomach", "gastric"), "pancreas": ("pancreas",),
        "gallbladder": ("gallbladder", "gall bladder"), "duodenum": ("duodenum",),
        "small_bowel": ("small bowel", "small intestine", "ileum", "jejunum"),
        "colon": ("colon", "large bowel", "large intestine"),
        "urinary_bladder": ("urinary bladder", "bladder"), "prostate": ("prostate", "prostate gland"),
        "esophagus": ("esophagus", "gullet"), "trachea": ("trachea", "airway"),
        "thyroid_gland": ("thyroid gland", "thyroid"), "spinal_cord": ("spinal cord", "cord"),
        "sternum": ("sternum",), "brain": ("brain",), "skull": ("skull", "cranium"),
        "pulmonary_vein": ("pulmonary vein",), "brachiocephalic_trunk": ("brachiocephalic trunk",),
        "atrial_appendage_left": ("left atrial appendage", "atrial appendage"),
        "superior_vena_cava": ("superior vena cava", "svc"),
        "inferior_vena_cava": ("inferior vena cava", "ivc"),
        "portal_vein_and_splenic_vein": ("portal and splenic veins", "portal vein", "portal vein and "
                                         "splenic vein"),
    }
    for name, (phrase, *alias) in singles.items():
        add(phrase, [name], *alias)
    add("bowel", ["small_bowel", "duodenum", "colon"], "intestine", "gut")

    # The other tasks' classes (TOTALSEGMENTATOR_V2_TASKS): paired ones get left, right and both prompts;
    # every class is also its own prompt (Vocabulary.__init__). Groups a surgeon names as a whole:
    head_pairs = {
        "eye": ("eyeball",), "eye_lens": ("lens",), "optic_nerve": (), "parotid_gland": ("parotid",),
        "submandibular_gland": (), "nasal_cavity": (), "auditory_canal": ("ear canal",),
        "zygomatic_arch": (), "styloid_process": (), "internal_carotid_artery": (),
        "internal_jugular_vein": ("jugular vein", "jugular"),
    }
    for base, synonyms in head_pairs.items():
        words = base.replace("_", " ")
        add(words, [f"{base}_left", f"{base}_right"], *synonyms)
        for side in ("left", "right"):
            add(f"{side} {words}", [f"{base}_{side}"], *(f"{side} {s}" for s in synonyms))
    for side in ("left", "right"):
        add(f"{side} atrium", [f"heart_atrium_{side}"], f"{side} heart atrium")
        add(f"{side} ventricle", [f"heart_ventricle_{side}"], f"{side} heart ventricle")
    add("heart chambers", ["heart_atrium_left", "heart_atrium_right", "heart_ventricle_left",
                           "heart_ventricle_right"], "cardiac chambers")
    add("myocardium", ["heart_myocardium"], "heart muscle", "heart myocardium")
    add("pulmonary artery", ["pulmonary_artery"], "pulmonary trunk")
    add("forearm", ["radius", "ulna"], "forearm bones")
    add("lower leg", ["tibia", "fibula"], "lower leg bones", "shank", "crus")
    add("patella", ["patella"], "kneecap")
    add("carpal", ["carpal"], "carpus", "carpal bones", "wrist")
    add("tarsal", ["tarsal"], "tarsus", "tarsal bones")
    add("hand phalanges", ["phalanges_hand"], "fingers", "finger", "phalanges hand")
    add("foot phalanges", ["phalanges_feet"], "toes", "toe", "phalanges feet")
    add("hand", ["carpal", "metacarpal", "phalanges_hand"], "hand bones")
    add("foot", ["tarsal", "metatarsal", "phalanges_feet"], "feet", "foot bones")
    add("intervertebral discs", ["intervertebral_discs"], "intervertebral disc", "disc", "spinal discs")
    add("vertebral bodies", ["vertebrae_body"], "vertebral body", "vertebrae body")
    add("subcutaneous fat", ["subcutaneous_fat"], "subcutaneous tissue")
    add("skeletal muscle", ["skeletal_muscle"], "skeletal muscles")
    add("lung vessels", ["lung_vessels"], "pulmonary vessels", "pulmonary vasculature")
    add("bronchi", ["lung_trachea_bronchia"], "bronchial tree", "bronchus", "lung trachea bronchia")
    add("liver vessels", ["liver_vessels"], "hepatic vessels")
    add("liver segments", [f"liver_segment_{n}" for n in range(1, 9)], "couinaud segments")
    add("larynx", ["larynx_air"], "laryngeal airway", "larynx air")
    add("hyoid", ["hyoid"], "hyoid bone", "os hyoideum")
    add("cricoid cartilage", ["cricoid_cartilage"], "cricoid")
    add("coronary arteries", ["coronary_arteries"], "coronaries", "coronary artery")
    return groups, aliases


# ----------------------------------------------------------------------------------------- vocabulary
class UnknownPromptError(ValueError):
    """A prompt that names no known structure or group.

    Attributes
    ----------
    prompt : str
        The prompt as given.
    suggestions : list of str
        The closest known canonical prompts, best first.
    """

    def __init__(self, prompt: str, suggestions: list[str], reason: str = "unknown anatomy") -> None:
        self.prompt = prompt
        self.suggestions = list(suggestions)
        closest = ", ".join(repr(s) for s in self.suggestions) or "none"
        # The prompt is echoed cut to about 200 characters: a message stays readable whatever was sent.
        super().__init__(f"prompt: {reason} {clip_text(repr(prompt))}; closest known prompts: {closest}")


class Vocabulary:
    """Prompts -> TotalSegmentator structure sets, with user-registered groups.

    ``Vocabulary()`` holds the built-in prompts (see the module docstring). Instances are independent:
    `register` on one never changes another; `copy` snapshots one.
    """

    def __init__(self) -> None:
        groups, aliases = _builtin_groups()
        self._groups: dict[str, frozenset[str]] = {}
        self._keys: dict[str, str] = {}  # normalized phrase -> canonical phrase
        self._builtin: frozenset[str] = frozenset(groups)
        self._registered: set[str] = set()
        for phrase, structures in groups.items():
            unknown = structures - KNOWN_STRUCTURES
            if unknown:  # a bug in the tables above, not a user error
                raise RuntimeError(f"built-in prompt {phrase!r} names unknown structures {sorted(unknown)}")
            self._groups[phrase] = structures
            self._claim(normalize(phrase), phrase, phrase)
        for alias, phrase in aliases.items():
            self._claim(normalize(alias), phrase, alias)
        # Every structure name is a prompt for itself ("vertebrae_L3", "femur_left"), unless a phrase
        # with the same words already means a group (e.g. "sacrum" = sacrum + S1).
        by_set: dict[frozenset[str], str] = {}
        for phrase, structures in self._groups.items():
            by_set.setdefault(structures, phrase)
        for name in sorted(KNOWN_STRUCTURES):
            key = normalize(name.replace("_", " "))
            if key in self._keys:
                continue
            phrase = by_set.get(frozenset({name}))
            if phrase is None:
                phrase = name.replace("_", " ")
                self._groups[phrase] = frozenset({name})
            self._keys[key] = phrase
        self._bags = self._build_bags()

    def _claim(self, key: str, phrase: str, text: str) -> None:
        # Two built-in phrases whose words normalize alike must mean the same set: otherwise one would
        # silently shadow the other (as "heart muscle" once became "heart", "muscle" being noise).
        taken = self._keys.setdefault(key, phrase)
        if self._groups[taken] != self._groups[phrase]:  # a bug in the tables above, not a user error
            raise RuntimeError(f"built-in prompt {text!r} (of {phrase!r}) normalizes to {key!r}, which "
                               f"already means {taken!r}, a different set")

    def copy(self) -> Vocabulary:
        """An independent copy (same built-ins and registrations)."""
        new = Vocabulary.__new__(Vocabulary)
        new._groups = dict(self._groups)
        new._keys = dict(self._keys)
        new._builtin = self._builtin
        new._registered = set(self._registered)
        new._bags = dict(self._bags)
        return new

    def _build_bags(self) -> dict[tuple[str, ...], str | None]:
        bags: dict[tuple[str, ...], str | None] = {}
        for key, phrase in self._keys.items():
            bag = _bag(key)
            if bag in bags and bags[bag] is not None and self._groups[bags[bag]] != self._groups[phrase]:
                bags[bag] = None  # two different sets share these words: word order matters here
            else:
                bags.setdefault(bag, phrase)
        return bags

    # ------------------------------------------------------------------ lookup
    def _lookup(self, key: str, own: Mapping[str, str]) -> str | None:
        if key in self._keys:
            return self._keys[key]
        phrase = self._bags.get(_bag(key))
        return phrase if phrase is not None else own.get(key)

    def _canonical_parts(self, prompt: str, own: Mapping[str, str] | None = None) -> list[str]:
        """Canonical phrases of a prompt's parts; `own` maps normalized key -> extra structure name."""
        own = own or {}
        key = normalize(prompt)
        if not key:
            raise UnknownPromptError(prompt, self.suggest(prompt), "no anatomical words in")
        phrase = self._lookup(key, own)
        if phrase is not None:
            return [phrase]
        # A list: "liver, spleen", "L3, L4 and L5", "left and right femur". Parts are split on the raw
        # text, before punctuation is dropped, so that "L3, L5" (a list) stays apart from "L3-L5" (a range).
        parts = [part for part in _LIST_SEPARATOR.split(prompt) if normalize(part)]
        keys = [normalize(part) for part in parts]
        found: list[str] = []
        for i, (part, part_key) in enumerate(zip(parts, keys)):
            phrases = self._part(part, part_key, keys[-1] if i < len(keys) - 1 else None, own)
            if phrases is None:
                raise UnknownPromptError(prompt, self.suggest(prompt))
            found += [f for f in phrases if f not in found]
        return found

    def _part(self, part: str, key: str, last: str | None, own: Mapping[str, str]) -> list[str] | None:
        """Canonical phrases of one list part (raw text `part`, normalized `key`), or None.

        `last` is the normalized last part of the list (None for the last part itself): a part that
        names nothing alone borrows its trailing words ("left" + "right femur" -> "left femur").
        """
        phrase = self._lookup(key, own)
        if phrase is not None:
            return [phrase]
        levels = _level_range(part)
        if levels is not None:
            return levels
        words = key.split()
        # "L3 L5": two levels, not the range L3..L5. "L3/L5" is neither: a slash marks a disc level.
        if (all(_LEVEL.fullmatch(w) and w in self._keys for w in words)
                and not re.search(f"[{_DASHES}/]", part)):
            return [self._keys[w] for w in words]
        if last is not None:
            tail = last.split()
            for k in range(1, len(tail)):
                phrase = self._lookup(" ".join([*words, *tail[k:]]), own)
                if phrase is not None:
                    return [phrase]
        return None

    def resolve(self, prompt: str, structures: Iterable[str] = ()) -> frozenset[str]:
        """The structures a prompt names.

        Parameters
        ----------
        prompt : str
            Free text, case- and punctuation-insensitive ("Lower lumbar vertebrae", "the left thigh bone",
            "L4 vertebra bone", "rib 5", "liver, spleen", "L3-L5", "L5/S1").
        structures : iterable of str, optional
            Structure names that exist where the prompt is asked (a label map's, e.g.
            ``phantom.structures``), known or not. A prompt equal to one of them gives that name alone
            (ignoring case and surrounding spaces for a name outside `KNOWN_STRUCTURES`); such a name
            is also a prompt for itself after normalization
            ("Lung vessels" for ``lung_vessels``, "carpal and liver") where no vocabulary prompt has its
            words. A whole of `WHOLE_PARTS` that they lack is given as its parts they hold ("heart" on
            a TotalSegmentator v1 map: its myocardium and chambers), and parts they lack, all of one
            whole they hold, as that whole ("left lung" on an MR map: ``lung_left``).

        Returns
        -------
        frozenset of str
            Structure names (of `KNOWN_STRUCTURES` or `structures`), never empty.

        Raises
        ------
        UnknownPromptError
            (a ValueError) when nothing matches; its message lists the closest known prompts.
        """
        if not isinstance(prompt, str):
            raise TypeError(f"prompt: expected a str, got {type(prompt).__name__}")
        if isinstance(structures, str) or not isinstance(structures, Iterable):
            raise TypeError(f"structures: expected an iterable of structure names (not a str), "
                            f"got {type(structures).__name__}")
        names = [n for n in structures if isinstance(n, str)]
        if prompt in names:
            return frozenset({prompt})
        # A name outside the vocabulary ("vertebrae", TotalSegmentator MR's one spine class) is also met
        # whatever its case ("Vertebrae"). A known name is not: "Sacrum" stays the group sacrum + S1, as
        # the paper's tables mean it, where the exact "sacrum" is the one class.
        folded = prompt.strip().casefold()
        for name in names:
            if name not in KNOWN_STRUCTURES and name.strip().casefold() == folded:
                return frozenset({name})
        own: dict[str, str] = {}
        for name in names:
            key = normalize(name.replace("_", " ")) if name not in KNOWN_STRUCTURES else ""
            if key:
                own.setdefault(key, name)
        out: frozenset[str] = frozenset()
        for phrase in self._canonical_parts(prompt, own):
            out |= self._groups[phrase] if phrase in self._groups else {phrase}
        return _present_form(out, frozenset(names)) if names else out

    def canonical(self, prompt: str) -> str:
        """The canonical (lower-case) phrase of a prompt.

        ``canonical("The left thigh bone") == "left femur"``.

        A list or level range gives its parts joined by " and " (a range in spine order, a part named
        twice once). Raises `UnknownPromptError` like `resolve`.
        """
        return " and ".join(self._canonical_parts(prompt))

    def suggest(self, prompt: str, n: int = 5) -> list[str]:
        """Up to `n` canonical prompts closest to `prompt`, best first.

        Ranked by the share of normalized words in common (Jaccard) plus difflib's ratio; numbered
        siblings ("left rib 8", "left rib 9") appear once, as their group ("left ribs") where one exists.
        """
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n: expected a positive int, got {n!r}")
        # No prompt is longer than 200 characters: a longer one is compared by its start (bounded work).
        key = normalize(prompt[:200])
        words = set(key.split())
        matcher = difflib.SequenceMatcher(b=key)
        scored = []
        for candidate in self._keys:
            matcher.set_seq1(candidate)
            shared = words & set(candidate.split())
            ratio = matcher.ratio()
            if shared or ratio >= 0.3:
                # Shared words count besides spelling: "left side ribs" is nearer "left ribs" than "liver".
                scored.append((len(shared) / len(words | set(candidate.split())) + ratio, candidate))
        scored.sort(key=lambda item: (-item[0], item[1]))
        out: list[str] = []
        stems: set[tuple[str, ...]] = set()
        for _, candidate in scored:
            # Numbered siblings ("left rib 9", "left rib 8") count once, as their group where one has
            # their words ("left ribs"), else as the best of them.
            stem = _bag(re.sub(r"\d+", " ", candidate))  # "rib left 9" and "left rib 8": one stem
            numbered = stem != _bag(candidate)
            if numbered and stem in stems:
                continue
            stems.add(stem)
            phrase = (self._bags.get(stem) if numbered else None) or self._keys[candidate]
            if phrase not in out:
                out.append(phrase)
            if len(out) == n:
                break
        return out

    def known_prompts(self) -> list[str]:
        """Every canonical phrase (built-in and registered), sorted."""
        return sorted(self._groups)

    # ------------------------------------------------------------------ user groups
    def register(self, name: str, structures: Iterable[str], *, replace: bool = False) -> None:
        """Add a user group: prompt `name` will resolve to `structures`.

        Parameters
        ----------
        name : str
            The prompt; matched after normalization like the built-ins. It may not shadow a built-in
            prompt or alias; an earlier registration under the same normalized name needs ``replace=True``.
        structures : iterable of str
            TotalSegmentator structure names (each in `KNOWN_STRUCTURES`), at least one. A single str is
            rejected (it would be read as characters): pass ``[name]``.
        """
        if not isinstance(name, str):
            raise TypeError(f"name: expected a str, got {type(name).__name__}")
        key = normalize(name)
        if not key:
            raise ValueError(f"name: expected a prompt with anatomical words, got {name!r}")
        if isinstance(structures, str) or not isinstance(structures, Iterable):
            raise TypeError(
                f"structures: expected an iterable of structure names (not a str), got {structures!r}"
            )
        members = list(structures)
        bad = [s for s in members if not isinstance(s, str) or s not in KNOWN_STRUCTURES]
        if bad:
            hints = {str(b): difflib.get_close_matches(str(b), sorted(KNOWN_STRUCTURES), n=3) for b in bad}
            raise ValueError(f"structures: unknown TotalSegmentator names {bad!r} (closest: {hints})")
        if not members:
            raise ValueError("structures: expected at least one structure name, got none")
        existing = self._keys.get(key)
        if existing is not None and (existing not in self._registered or not replace):
            kind = "a registered" if existing in self._registered else "a built-in"
            hint = " (pass replace=True)" if existing in self._registered else ""
            raise ValueError(f"name: {name!r} is already {kind} prompt ({existing!r}){hint}")
        if existing is not None:
            self.unregister(existing)
        phrase = key
        self._groups[phrase] = frozenset(members)
        self._keys[key] = phrase
        self._registered.add(phrase)
        self._bags = self._build_bags()

    def unregister(self, name: str) -> None:
        """Remove a group added by `register` (built-in prompts cannot be removed)."""
        key = normalize(name)
        phrase = self._keys.get(key)
        if phrase is None or phrase not in self._registered:
            raise ValueError(f"name: {name!r} is not a registered user group")
        del self._groups[phrase]
        del self._keys[key]
        self._registered.discard(phrase)
        self._bags = self._build_bags()

    @property
    def registered(self) -> frozenset[str]:
        """The canonical phrases of the user-registered groups."""
        return frozenset(self._registered)

    def __contains__(self, prompt: object) -> bool:
        if not isinstance(prompt, str):
            return False
        try:
            self._canonical_parts(prompt)
        except UnknownPromptError:
            return False
        return True

    def __repr__(self) -> str:
        return f"Vocabulary({len(self._groups)} prompts, {len(self._registered)} registered)"


_DEFAULT = Vocabulary()


def _present_form(wanted: frozenset[str], present: frozenset[str]) -> frozenset[str]:
    """`wanted` with each `WHOLE_PARTS` whole that `present` lacks replaced by its present parts, and
    each complete set of parts that `present` lacks replaced by their present whole."""
    out = set(wanted)
    for whole, parts in WHOLE_PARTS.items():
        held = [p for p in parts if p in present]
        if whole in out and whole not in present and held:
            out.discard(whole)
            out.update(held)
        elif whole in present and set(parts) <= out and not held:
            out.difference_update(parts)
            out.add(whole)
    return frozenset(out)


def default_vocabulary() -> Vocabulary:
    """The instance the module-level functions use."""
    return _DEFAULT


def resolve(prompt: str, structures: Iterable[str] = ()) -> frozenset[str]:
    """`Vocabulary.resolve` on the default vocabulary."""
    return _DEFAULT.resolve(prompt, structures)


def canonical(prompt: str) -> str:
    """`Vocabulary.canonical` on the default vocabulary."""
    return _DEFAULT.canonical(prompt)


def suggest(prompt: str, n: int = 5) -> list[str]:
    """`Vocabulary.suggest` on the default vocabulary."""
    return _DEFAULT.suggest(prompt, n)


def known_prompts() -> list[str]:
    """`Vocabulary.known_prompts` on the default vocabulary."""
    return _DEFAULT.known_prompts()


def register(name: str, structures: Iterable[str], *, replace: bool = False) -> None:
    """`Vocabulary.register` on the default vocabulary (undo with `unregister`)."""
    _DEFAULT.register(name, structures, replace=replace)


def unregister(name: str) -> None:
    """`Vocabulary.unregister` on the default vocabulary."""
    _DEFAULT.unregister(name)

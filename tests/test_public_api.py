"""The public contract of DESIGN.md §3: every name exists where users look for it, with its keywords.

Other projects import these names; a rename must fail here first, not in a user's code.
"""

import inspect

import pytest

import fluorotwin as ft

TOP_LEVEL = [
    "Camera", "CArmPose", "View", "VoxelGrid", "Reconstruction", "Box3D", "Rect", "DigitalTwin",
    "Localization", "angle_between", "select_views", "backproject",
]


@pytest.mark.parametrize("name", TOP_LEVEL)
def test_top_level_names_exist_and_are_listed(name):
    assert hasattr(ft, name)
    assert name in ft.__all__


def test_every_listed_name_resolves():
    for name in ft.__all__:
        assert getattr(ft, name) is not None, name


@pytest.mark.parametrize(
    ("obj", "keywords"),
    [
        (ft.select_views, ["history", "current", "min_separation", "dedupe", "max_views", "direction"]),
        (ft.backproject, ["logits", "cameras", "grid", "min_views", "rule", "quorum", "device", "method"]),
        (ft.angle_between, ["a", "b", "direction"]),
        (ft.VoxelGrid.around, ["center", "extent_mm", "spacing_mm"]),
        (ft.Camera.from_projection_matrix, ["projection", "image_size"]),
        (ft.DigitalTwin, ["segmenter", "grid", "rule"]),
        (ft.phantom.torso, ["seed"]),
        (ft.phantom.Phantom.from_volumes, ["ct", "labels", "world_from_index", "names"]),
        (ft.segment.OracleSegmenter, ["phantom", "severity", "seed"]),
    ],
)
def test_signatures_keep_the_contract_keywords(obj, keywords):
    parameters = inspect.signature(obj).parameters
    missing = [k for k in keywords if k not in parameters]
    assert not missing, f"{obj.__qualname__} lost keywords {missing}"


def test_default_values_of_view_selection_and_fusion():
    sv = inspect.signature(ft.select_views).parameters
    assert (sv["min_separation"].default, sv["dedupe"].default, sv["max_views"].default) == (30, 10, 5)
    assert sv["direction"].default == "center"
    bp = inspect.signature(ft.backproject).parameters
    assert (bp["min_views"].default, bp["rule"].default, bp["quorum"].default) == (2, "paper", 0.5)
    assert bp["method"].default == "auto"


@pytest.mark.parametrize(
    ("owner", "attributes"),
    [
        (ft.Camera, ["projection_matrix", "project", "rays", "center", "principal_axis", "to", "flip_u",
                     "flip_v", "scaled", "look_at", "from_projection_matrix"]),
        (ft.CArmPose, ["camera"]),
        (ft.VoxelGrid, ["around", "centers", "index_from_world"]),
        (ft.Reconstruction, ["grid", "mask", "score", "points", "count", "centroid", "bbox",
                             "largest_component"]),
        (ft.Box3D, ["volume", "contains", "corners", "project", "expand"]),
        (ft.DigitalTwin, ["add", "localize", "collimation", "viewfinder", "localize_many"]),
        (ft.phantom.Phantom, ["labels", "structures", "mask", "project_mask", "drr", "from_volumes",
                              "from_nifti"]),
    ],
)
def test_members_exist(owner, attributes):
    fields = getattr(owner, "__dataclass_fields__", {}) | getattr(owner, "model_fields", {})
    missing = [a for a in attributes if not hasattr(owner, a) and a not in fields]
    assert not missing, f"{owner.__name__} lacks {missing}"


def test_presets_and_modules():
    assert ft.carm.MOBILE_CARM.sdd == pytest.approx(1020.0)
    assert ft.carm.MOBILE_CARM.sid == pytest.approx(530.0)
    assert ft.carm.MOBILE_CARM.pixels == (1536, 1536)
    assert ft.carm.LOOP_X.sdd == pytest.approx(1247.4, abs=0.05)
    assert ft.carm.LOOP_X.sid == pytest.approx(747.1, abs=0.05)
    assert ft.carm.LOOP_X.detector_size == pytest.approx((432.0, 432.0))
    for module, names in [
        (ft.anatomy, ["resolve"]),
        (ft.segment, ["Segmenter", "OracleSegmenter", "check_segmenter", "CallableSegmenter"]),
        (ft.metrics, ["dice", "centroid_error", "bbox_precision_recall"]),
        (ft.evaluate, ["paper_protocol"]),
        (ft.phantom, ["torso", "Phantom", "random_views"]),
        (ft.command, ["Action", "parse_actions", "format_actions", "Interpreter", "RuleInterpreter",
                      "OpenAIInterpreter", "Assistant", "CArmDevice", "SimulatedCArm"]),
    ]:
        missing = [n for n in names if not hasattr(module, n)]
        assert not missing, f"{module.__name__} lacks {missing}"


def test_wire_format_examples_of_the_design_parse_and_round_trip():
    lines = [
        "action;move;primary;20", "action;acquire", "action;highlight;liver",
        "action;collimate;lower lumbar vertebrae", "action;view;lateral;sacrum", "action;view;ap;current",
    ]
    actions = ft.command.parse_actions("\n".join(lines))
    assert [a.kind for a in actions] == ["move", "acquire", "highlight", "collimate", "view", "view"]
    assert ft.command.parse_actions(ft.command.format_actions(actions)) == actions


def test_lower_lumbar_vertebrae_is_l3_to_l5():
    assert ft.anatomy.resolve("Lower lumbar vertebrae") == frozenset(
        {"vertebrae_L3", "vertebrae_L4", "vertebrae_L5"}
    )


@pytest.mark.parametrize("package", ["fluorotwin", "fluorotwin.geometry", "fluorotwin.segment",
                                     "fluorotwin.io", "fluorotwin.phantom", "fluorotwin.command"])
def test_every_listed_name_imports_in_a_fresh_interpreter(package):
    """`from <package> import <name>` for each name of its __all__, first thing in a new process: a lazy
    loader (PEP 562) must not depend on another import having loaded the submodule first (the geometry
    package's once recursed without end)."""
    import subprocess
    import sys

    code = (f"import importlib; m = importlib.import_module({package!r}); names = list(m.__all__); "
            f"exec('from {package} import ' + ', '.join(names)); print(len(names))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout) > 0

"""fluorotwin.viz: figures carry the right geometry and never call show()."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")

from matplotlib.figure import Figure

from fluorotwin import viz
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.reconstruction import Box3D, Rect
from fluorotwin.views import View


@pytest.fixture(autouse=True)
def _no_show(monkeypatch):
    import matplotlib.pyplot as plt

    def refuse(*args, **kwargs):
        raise AssertionError("viz called show()")

    monkeypatch.setattr(plt, "show", refuse)


def _camera():
    return MOBILE_CARM.binned(16).replace(alpha=20.0, beta=5.0).camera()  # 96 x 96 pixels


def _project_by_hand(camera, points):
    """Pixels of world points from P = K [R | t], written out in numpy."""
    p = camera.projection_matrix.numpy()
    homogeneous = np.c_[points, np.ones(len(points))] @ p.T
    return homogeneous[:, :2] / homogeneous[:, 2:]


def test_overlay_draws_image_box_and_rectangle_in_pixels():
    camera = _camera()
    image = torch.rand(96, 96, generator=torch.Generator().manual_seed(0))
    box = Box3D(torch.tensor([-30.0, -20.0, -40.0], dtype=torch.float64),
                torch.tensor([25.0, 30.0, 35.0], dtype=torch.float64))
    fig = viz.overlay(View(image, camera), rect=Rect(10.0, 20.0, 50.0, 70.0), box=box, title="t")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    picture = ax.images[0]
    assert picture.get_extent() == [0.0, 96.0, 96.0, 0.0]  # continuous pixels, row 0 at the top
    assert ax.get_ylim() == (96.0, 0.0)
    assert ax.get_xlabel().startswith("u") and ax.get_ylabel().startswith("v")
    rectangle = ax.patches[0]
    drawn_rect = (rectangle.get_x(), rectangle.get_y(), rectangle.get_width(), rectangle.get_height())
    assert drawn_rect == (10, 20, 40, 50)
    drawn = {tuple(np.round(np.ravel(line.get_xydata()), 6)) for line in ax.lines}
    corners = viz.box_corners(box)
    expected = _project_by_hand(camera, corners)
    assert len(ax.lines) == 12
    for a, b in ((0, 1), (0, 4), (3, 7)):  # pairs differing in one bit are edges
        assert tuple(np.round(np.r_[expected[a], expected[b]], 6)) in drawn


def test_overlay_logits_alpha_follows_the_sigmoid():
    logits = torch.linspace(-4.0, 4.0, 48 * 48).reshape(48, 48)
    fig = viz.overlay(torch.zeros(96, 96), {"liver": logits})
    rgba = fig.axes[0].images[1].get_array()
    value = float(logits[10, 20])
    assert float(rgba[10, 20, 3]) == pytest.approx(0.55 / (1 + math.exp(-value)), rel=1e-6)
    assert fig.axes[0].get_legend().get_texts()[0].get_text() == "liver"
    mask = torch.zeros(96, 96, dtype=torch.bool)
    mask[30:40, 50:60] = True
    rgba = viz.overlay(torch.zeros(96, 96), mask).axes[0].images[1].get_array()
    assert float(rgba[35, 55, 3]) == pytest.approx(0.55) and float(rgba[0, 0, 3]) == 0.0


def test_overlay_errors():
    camera = _camera()
    box = Box3D(torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="camera"):
        viz.overlay(torch.zeros(96, 96), box=box)
    with pytest.raises(ValueError, match="no image"):
        viz.overlay(View(None, camera))
    with pytest.raises(ValueError, match="kind"):
        viz.overlay(torch.zeros(4, 4), torch.zeros(4, 4), kind="heat")
    with pytest.raises(ValueError, match="image"):
        viz.overlay(torch.zeros(4))


def test_scene_frusta_reach_the_image_corners():
    cameras = [MOBILE_CARM.binned(32).replace(alpha=a).camera() for a in (0.0, 90.0)]
    points = torch.randn(50, 3, generator=torch.Generator().manual_seed(1)) * 10
    box = Box3D(points.min(0).values, points.max(0).values)
    fig = viz.plot_scene(cameras, points=points, truth=points + 1, box=box, truth_box=box,
                         labels=["AP", "LAO"])
    ax = fig.axes[0]
    assert "patient left" in ax.get_xlabel() and "head" in ax.get_zlabel()
    # 12 edges per box, and per camera 4 frustum edges, the far rectangle and the thick top edge.
    assert len(ax.lines) == 2 * 12 + 2 * 6
    for i, camera in enumerate(cameras):
        frustum = ax.lines[24 + 6 * i: 24 + 6 * i + 4]
        far = np.array([line.get_data_3d() for line in frustum])[:, :, 1]  # (4, 3): each edge's far end
        uv = _project_by_hand(camera, far)
        h, w = camera.image_size
        assert np.allclose(uv, [[0, 0], [w, 0], [w, h], [0, h]], atol=1e-6)
        # The far ends lie at the depth of the points' centroid along the principal axis.
        depth = (far - camera.center.numpy()) @ camera.principal_axis.numpy()
        centroid = torch.cat([points, points + 1]).mean(0).double()
        assert np.allclose(depth, float((centroid - camera.center) @ camera.principal_axis))
    spans = [np.ptp(lim) for lim in (ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d())]
    assert np.allclose(spans, spans[0])  # equal millimetres per unit on every axis


def test_scene_errors():
    with pytest.raises(ValueError, match="nothing"):
        viz.plot_scene(None)
    with pytest.raises(ValueError, match="labels"):
        viz.plot_scene([_camera()], labels=["a", "b"])
    with pytest.raises(TypeError, match=r"cameras\[0\]"):
        viz.plot_scene([object()])


def test_paper_tables_hold_the_printed_values():
    table = viz.paper_table("3d")
    assert table["Liver"]["centroid_error_mm_mean"] == 89.05
    assert table["Avg."]["bbox_recall_mean"] == 0.70
    assert viz.paper_table("2d")["Vertebrae"]["dice_mean"] == 0.78
    with pytest.raises(ValueError, match="which"):
        viz.paper_table("4d")


def test_per_prompt_bars_are_means_and_paper_values():
    results = {"liver": [80.0, 100.0], "heart": (40.0, 5.0), "made up": [1.0, float("nan"), 3.0]}
    fig = viz.plot_per_prompt(results)
    ax = fig.axes[0]
    from matplotlib.container import BarContainer

    ours, paper = [c for c in ax.containers if isinstance(c, BarContainer)]
    widths = {label.get_text(): bar.get_width() for label, bar in zip(ax.get_yticklabels(), ours)}
    assert widths == {"made up": 2.0, "heart": 40.0, "liver": 90.0}  # sorted by our mean, NaN trial dropped
    paper_widths = [bar.get_width() for bar in paper]
    assert paper_widths[1:] == [45.40, 89.05] and math.isnan(paper_widths[0])
    assert "(mm)" in ax.get_xlabel()
    assert viz.plot_per_prompt({"liver": [0.2, 0.4]}, metric="bbox_precision").axes[0].get_xlim() == (0, 1.05)
    with pytest.raises(ValueError, match="results"):
        viz.plot_per_prompt({})


def test_overlay_labels_keep_one_colour_across_layers():
    from matplotlib.colors import to_rgba

    mask = torch.zeros(32, 32, dtype=torch.bool)
    mask[4:10, 4:10] = True
    fig = viz.overlay(torch.zeros(32, 32), {"liver": mask, "heart": mask.flip(0)},
                      rect={"heart": Rect(1.0, 2.0, 5.0, 6.0)})
    ax = fig.axes[0]
    assert ax.patches[0].get_edgecolor() == to_rgba(viz.PALETTE[1])  # heart came second
    heart_fill = ax.images[2].get_array()
    assert tuple(heart_fill[25, 5, :3]) == pytest.approx(to_rgba(viz.PALETTE[1])[:3])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["liver", "heart", "collimation"]

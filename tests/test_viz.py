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


def _png_size(data):
    from io import BytesIO

    import matplotlib.image

    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return matplotlib.image.imread(BytesIO(data), format="png").shape


def test_view_png_is_a_png_of_the_asked_size_captioned_with_id_time_and_angles(monkeypatch):
    pose = MOBILE_CARM.binned(16).replace(alpha=20.0, beta=5.0)
    view = View(torch.rand(96, 96, generator=torch.Generator().manual_seed(0)), pose.camera(), 12.5, "v3",
                pose=pose)
    captions = []
    real = viz.overlay
    monkeypatch.setattr(viz, "overlay", lambda *a, **k: captions.append(k["title"]) or real(*a, **k))
    assert _png_size(viz.view_png(view, max_size=300))[:2] == (300, 300)
    # Without a pose the angles come from the camera's principal axis; without an image, a black detector.
    geometry_only = View(None, pose.camera(), view_id=7)
    assert _png_size(viz.view_png(geometry_only))[:2] == (512, 512)
    assert captions == ["view v3 · t = 12.5 s · α +20.0°, β +5.0°", "view 7 · α +20.0°, β +5.0° · no image"]
    with pytest.raises(ValueError, match="max_size"):
        viz.view_png(view, max_size=10)
    with pytest.raises(TypeError, match="view"):
        viz.view_png(torch.zeros(4, 4))


def test_localization_png_draws_rect_box_and_the_projected_centroid(monkeypatch):
    from fluorotwin.estimators import PAPER
    from fluorotwin.twin import Localization

    camera = _camera()
    box = Box3D(torch.tensor([-30.0, -20.0, -40.0], dtype=torch.float64),
                torch.tensor([25.0, 30.0, 35.0], dtype=torch.float64))
    loc = Localization("liver", "3d", ("v3", "v1"), PAPER, None, box.center, box, box.project(camera))
    figures = []
    real = viz._png
    monkeypatch.setattr(viz, "_png", lambda fig, size: figures.append(fig) or real(fig, size))
    mask = torch.zeros(96, 96, dtype=torch.bool)
    mask[30:50, 40:60] = True
    assert _png_size(viz.localization_png(loc, View(torch.zeros(96, 96), camera, view_id="v3"), scores=mask,
                                          max_size=256))[:2] == (256, 256)
    ax = figures[-1].axes[0]
    assert ax.get_title().startswith("liver: 3D from 2 view(s)")
    marker = ax.lines[-1]
    np.testing.assert_allclose(marker.get_xydata()[0], _project_by_hand(camera, box.center[None].numpy())[0])
    assert len(ax.lines) == 12 + 1 and len(ax.patches) == 1 and len(ax.images) == 2  # box, centroid, rect
    assert [t.get_text() for t in ax.get_legend().get_texts()][-1] == "centroid"
    nothing = Localization("liver", "2d", ("v3",), PAPER, None, None, None, Rect.empty(), reason="no views")
    viz.localization_png(nothing, View(None, camera))
    ax = figures[-1].axes[0]
    assert ax.get_title().startswith("liver: not found (no views)") and not ax.lines and not ax.patches


def test_scene_html_embeds_the_frusta_box_and_points():
    import base64
    import html
    import re
    from io import BytesIO

    import trimesh
    cameras = [MOBILE_CARM.binned(32).replace(alpha=a).camera() for a in (0.0, 90.0)]
    box = Box3D(torch.tensor([-10.0, -20.0, -30.0]), torch.tensor([10.0, 20.0, 30.0]))
    points = torch.randn(40, 3, generator=torch.Generator().manual_seed(3))
    page = viz.scene_html(cameras, box, points=points, frustum_depth=600.0, height=320)
    assert page.startswith("<div><iframe srcdoc=") and 'height="320px"' in page
    document = html.unescape(re.search(r'srcdoc="([^"]*)"', page).group(1))
    glb = base64.b64decode(max(re.findall(r"[A-Za-z0-9+/=]{1000,}", document), key=len))
    scene = trimesh.load(BytesIO(glb), file_type="glb")
    assert set(scene.geometry) == {"camera 0", "camera 1", "box", "points"}
    nodes = [node for node in scene.graph.to_flattened().values() if node["geometry"] is not None]
    assert len(nodes) == 4 and all(np.allclose(node["transform"], np.eye(4)) for node in nodes)  # world mm
    assert len(scene.geometry["points"].vertices) == 40 and len(scene.geometry["box"].vertices) == 24
    for i, camera in enumerate(cameras):
        vertices = scene.geometry[f"camera {i}"].vertices  # float32 world mm
        # The far ends of the frustum: the image corners, at camera depth 600 mm.
        depth = (vertices - camera.center.numpy()) @ camera.principal_axis.numpy()
        far = vertices[np.abs(depth - 600.0) < 1e-3]
        assert np.allclose(vertices[np.abs(depth - 600.0) >= 1e-3], camera.center.numpy(), atol=1e-3)
        uv = _project_by_hand(camera, far)
        h, w = camera.image_size
        assert {tuple(c) for c in np.round(uv).astype(int)} == {(0, 0), (w, 0), (w, h), (0, h)}
    with pytest.raises(TypeError, match="mesh"):
        viz.scene_html(cameras, mesh="not a mesh")


def test_uncertainty_ellipse_holds_the_projected_probability():
    # Sample the 3D Gaussian, project the samples, and count those inside the drawn 90% ellipse: about 90%.
    from fluorotwin.uncertainty import Uncertainty
    from fluorotwin.viz import uncertainty_ellipse

    camera = MOBILE_CARM.replace(pixels=(200, 200), alpha=25.0, beta=-10.0).camera(dtype=torch.float64)
    axes = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(0),
                                       dtype=torch.float64))[0]
    unc = Uncertainty(torch.tensor([10.0, -5.0, 20.0], dtype=torch.float64), axes,
                      torch.tensor([3.0, 6.0, 15.0], dtype=torch.float64))
    ax = Figure().add_subplot()
    patch = uncertainty_ellipse(ax, unc, camera, level=0.9)
    rng = np.random.default_rng(1)
    samples = unc.mean.numpy() + (rng.standard_normal((4000, 3)) * unc.sigmas.numpy()) @ axes.numpy().T
    uv, _ = camera.project(torch.from_numpy(samples))
    inside = patch.contains_points(ax.transData.transform(uv.numpy()))
    assert 0.87 < inside.mean() < 0.93
    # An unknown depth is left out: a 2D answer's region is its lateral error only, and still drawn.
    lateral = Uncertainty(unc.mean, axes, torch.tensor([3.0, 6.0, math.inf], dtype=torch.float64))
    assert uncertainty_ellipse(ax, lateral, camera) is not None


def test_localization_png_finds_the_current_view_without_view_ids(monkeypatch):
    """Views without a view_id (the README's example) all compare equal by id: the current view is the
    localization's own `current`, so another view gets the box projected into it, not the rectangle."""
    from fluorotwin.segment import OracleSegmenter
    from fluorotwin.twin import DigitalTwin
    from tests.segment.spheres import GridSpheres, make_views

    views = [View(None, v.camera, pose=v.pose) for v in make_views(3, 64)]
    twin = DigitalTwin(OracleSegmenter(GridSpheres()))
    for view in views:
        twin.add(view)
    loc = twin.localize("liver")
    assert loc.views == (None, None, None) and loc.current is views[-1]
    drawn = {}
    real = viz.overlay

    def spy(*args, **kwargs):
        drawn.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(viz, "overlay", spy)
    for view, expected in ((views[0], loc.bbox.project(views[0].camera)), (views[-1], loc.rect)):
        viz.localization_png(loc, view)
        assert drawn["rect"]["liver"] == expected
    assert loc.bbox.project(views[0].camera) != loc.rect

"""DigitalTwin on a sphere phantom with an exact oracle: geometry checked against the known spheres."""

import math

import numpy as np
import pytest
import torch

from fluorotwin.backproject import backproject
from fluorotwin.estimators import (
    BEST,
    PAPER,
    FusionConfig,
    config_from,
    postprocess,
    postprocess_many,
    triangulate,
    weighted_box,
)
from fluorotwin.fallback import localize_2d
from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import EmptyReconstructionError, Reconstruction
from fluorotwin.segment import CallableSegmenter, OracleSegmenter
from fluorotwin.twin import DigitalTwin
from fluorotwin.views import View
from tests.segment.spheres import SPHERES, GridSpheres, make_views

L4 = np.array(SPHERES["vertebrae_L4"][0])
LIVER = np.array(SPHERES["liver"][0])


@pytest.fixture(scope="module")
def phantom():
    return GridSpheres()


@pytest.fixture(scope="module")
def views():
    return make_views(5, 64)


def counting(oracle):
    calls = []

    def fn(view, prompts):
        calls.append((view.view_id, tuple(prompts)))
        return oracle(view, prompts)

    return CallableSegmenter(fn), calls


def test_single_view_falls_back_to_2d(phantom, views):
    oracle = OracleSegmenter(phantom)
    twin = DigitalTwin(oracle)
    twin.add(views[2])
    loc = twin.localize("L4")
    assert loc.mode == "2d" and "second view" in loc.reason and loc.views == ("v2",)
    expected = localize_2d(oracle(views[2], ["L4"])[0], views[2].camera, views[2].pose.isocenter)
    assert torch.allclose(loc.centroid, expected.point)
    assert loc.rect == expected.rect
    assert twin.collimation("L4") == expected.rect
    with pytest.raises(EmptyReconstructionError, match="2d mode"):
        twin.collimation_box("L4")
    # 2D viewfinding translates the isocentre parallel to the detector only.
    pose = twin.viewfinder("L4", "current")
    delta = np.array(pose.isocenter) - np.array(views[2].pose.isocenter)
    assert abs(float(delta @ views[2].camera.principal_axis.numpy())) < 1e-6
    assert (pose.alpha, pose.beta) == (views[2].pose.alpha, views[2].pose.beta)


def test_fewer_selected_views_than_the_rule_needs_fall_back_to_2d(phantom, views):
    # A vote of >= 3 views cannot run on two: the answer is the current view's 2D one, with the reason,
    # not an error from deep inside backproject.
    oracle = OracleSegmenter(phantom)
    twin = DigitalTwin(oracle, rule=FusionConfig("vote3", rule="vote", min_views=3))
    twin.add(views[0])
    twin.add(views[2])
    loc = twin.localize("L4")
    assert loc.mode == "2d" and "min_views = 3" in loc.reason and loc.views == ("v2",)
    expected = localize_2d(oracle(views[2], ["L4"])[0], views[2].camera, twin.isocenter(views[2]))
    assert torch.allclose(loc.centroid, expected.point)
    twin.add(views[4])
    assert twin.localize("L4").mode == "3d"


@pytest.mark.parametrize("rule", ["paper", "best"])
def test_exact_masks_localize_the_spheres(phantom, views, rule):
    twin = DigitalTwin(OracleSegmenter(phantom), grid=phantom.grid, rule=rule)
    for v in views:
        twin.add(v)
    l4, liver = twin.localize_many(["L4", "liver"])
    assert l4.mode == liver.mode == "3d"
    assert l4.views[0] == "v4" and len(l4.views) >= 3
    # Within two voxels (6 mm grid) for the small sphere; the big one ghosts more under the paper rule.
    assert np.linalg.norm(l4.centroid.numpy() - L4) < 12
    assert np.linalg.norm(liver.centroid.numpy() - LIVER) < (30 if rule == "paper" else 20)
    assert bool(l4.bbox.contains(torch.tensor(L4)))
    assert set(l4.timings) == {"segment", "fuse", "postprocess", "total"}


def test_best_is_tighter_than_paper_on_exact_masks(phantom, views):
    boxes = {}
    for rule in ("paper", "best"):
        twin = DigitalTwin(OracleSegmenter(phantom), grid=phantom.grid, rule=rule)
        for v in views:
            twin.add(v)
        boxes[rule] = twin.localize("liver").bbox.volume
    # The mean rule keeps a subset of the paper rule's voxels.
    assert boxes["best"] <= boxes["paper"]


def test_localize_many_equals_localize(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom), grid=phantom.grid, rule="paper")
    for v in views:
        twin.add(v)
    many = twin.localize_many(["L4", "liver"])
    for loc in many:
        one = twin.localize(loc.prompt)
        assert torch.allclose(one.centroid, loc.centroid)
        assert torch.equal(one.reconstruction.voxels, loc.reconstruction.voxels)


def test_segmentation_cache_one_call_per_view_and_bounded(phantom, views):
    seg, calls = counting(OracleSegmenter(phantom))
    twin = DigitalTwin(seg, grid=phantom.grid, cache_size=10)
    for v in views:
        twin.add(v)
    twin.localize_many(["L4", "liver"])
    first = len(calls)
    assert all(p == ("L4", "liver") for _, p in calls)
    assert first == len({vid for vid, _ in calls})  # one call per view for both prompts
    twin.localize("L4")
    assert len(calls) == first  # cached
    assert len(twin._cache) == 10
    twin.localize("lower lumbar vertebrae")
    assert all(p == ("lower lumbar vertebrae",) for _, p in calls[first:])
    v4 = next(v for v in views if v.view_id == "v4")
    assert len(twin._cache) == 10 and (twin._key(v4), "lower lumbar vertebrae") in twin._cache


def test_cache_of_views_without_id_is_not_served_to_a_later_view(phantom, views):
    # Unnamed views are keyed by object identity: a freed view's id can be reused by the next one, which
    # must still get its own segmentation (the exact oracle's, from its own camera).
    oracle = OracleSegmenter(phantom)
    twin = DigitalTwin(oracle)

    def unnamed(i):
        return View(None, views[i].camera, pose=views[i].pose)

    twin.segment(unnamed(0), ["L4"])
    got = twin.segment(unnamed(3), ["L4"])
    assert torch.equal(got, oracle(views[3], ["L4"]))
    assert not torch.equal(got, oracle(views[0], ["L4"]))


def test_collimation_and_viewfinder_in_3d(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom), grid=phantom.grid)
    for v in views:
        twin.add(v)
    loc = twin.localize("L4")
    other = views[0].camera
    assert twin.collimation("L4", other) == loc.bbox.project(other)
    box = twin.collimation_box("L4", margin_mm=5.0)
    assert torch.allclose(box.lo, loc.bbox.lo - 5.0) and torch.allclose(box.hi, loc.bbox.hi + 5.0)
    ap = twin.viewfinder("L4", "ap")
    assert (ap.alpha, ap.beta) == (0.0, 0.0)
    assert np.allclose(ap.isocenter, loc.centroid.numpy())
    lateral = twin.viewfinder("L4", "lateral")
    assert lateral.alpha == 90.0 and lateral.sid == views[-1].pose.sid
    # The anatomy is centred: its centroid projects to the image centre of the new pose.
    uv, _ = lateral.camera().project(loc.centroid)
    assert torch.allclose(uv, lateral.camera().image_center.to(uv), atol=1e-6)
    with pytest.raises(ValueError, match="orientation"):
        twin.viewfinder("L4", "oblique")


def test_viewfinder_centres_the_anatomy_with_a_slid_detector(phantom, views):
    # A detector slid by (40, -25) mm moves the principal point off the image centre: a pose whose
    # isocentre is the centroid would show it 40 / 25 mm-worth of pixels off-centre.
    slid = [View(None, v.pose.replace(detector_offset=(40.0, -25.0)).camera(), view_id=v.view_id,
                 pose=v.pose.replace(detector_offset=(40.0, -25.0))) for v in views]
    twin = DigitalTwin(OracleSegmenter(phantom), grid=phantom.grid)
    for v in slid:
        twin.add(v)
    centroid = twin.localize("L4").centroid
    h, w = slid[0].camera.image_size
    for orientation in ("ap", "lateral", "current"):
        pose = twin.viewfinder("L4", orientation)
        assert pose.detector_offset == (40.0, -25.0)
        uv, _ = pose.camera().project(centroid[None])
        assert torch.allclose(uv[0], torch.tensor([w / 2, h / 2], dtype=uv.dtype), atol=1e-6), orientation
    # "current" keeps the current isocentre as it is.
    assert twin.viewfinder("current", "ap").isocenter == slid[-1].pose.isocenter


def test_default_grid_is_isocentric_3mm_and_within_the_common_fov(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom))
    grid = twin.default_grid(views[:3])
    assert torch.allclose(grid.spacing, torch.full((3,), 3.0, dtype=torch.float64))
    lo, hi = grid.bounds()
    iso = torch.tensor(views[0].pose.isocenter, dtype=torch.float64)
    assert bool((lo <= iso).all() and (iso <= hi).all())
    # Narrower than the current view's frustum alone (the other views cut it).
    lo0, hi0 = twin.default_grid(views[:1]).bounds()
    assert bool(((hi - lo) <= (hi0 - lo0) + 3.0).all())
    assert float(torch.prod(hi - lo)) < float(torch.prod(hi0 - lo0))


def test_triangulate_exact_weighted_and_with_a_depth_prior():
    x = np.array([10.0, -20.0, 30.0])
    origins = np.array([[0.0, -500.0, 0.0], [500.0, 0.0, 0.0], [0.0, 0.0, 600.0], [-400.0, -300.0, 0.0]])
    dirs = x - origins
    assert np.allclose(triangulate(origins, dirs), x)
    # Two perpendicular rays that miss each other by 10 mm along z: the weighted point divides the gap
    # in the inverse ratio of the weights (minimize w1 (z - 0)^2 + w2 (z - 10)^2).
    o = np.array([[0.0, -500.0, 0.0], [500.0, 0.0, 10.0]])
    d = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    assert np.allclose(triangulate(o, d), [0.0, 0.0, 5.0])
    assert np.allclose(triangulate(o, d, np.array([3.0, 1.0])), [0.0, 0.0, 2.5])
    # One ray alone fixes no point; a depth prior along the ray picks the point at the prior's depth.
    assert triangulate(o[:1], d[:1]) is None
    prior = (np.array([40.0, 25.0, 70.0]), np.array([0.0, 1.0, 0.0]), 0.5)
    assert np.allclose(triangulate(o[:1], d[:1], prior=prior), [0.0, 25.0, 0.0])
    # With a crossing second ray, the prior pulls the depth by w_p / (w_p + w_ray) of the offset.
    o2 = np.array([[0.0, -500.0, 0.0], [500.0, 0.0, 0.0]])
    got = triangulate(o2, d, prior=(np.array([0.0, 30.0, 0.0]), np.array([0.0, 1.0, 0.0]), 1.0))
    assert np.allclose(got, [0.0, 15.0, 0.0])


def _ap_and_lateral(size: int = 96):
    """An AP and a lateral camera looking at the world origin along world axes (depth = y and x)."""
    from fluorotwin.geometry.carm import MOBILE_CARM

    pose = MOBILE_CARM.replace(pixels=(size, size))
    return [View(None, pose.replace(alpha=a, beta=0.0).camera(), view_id=f"a{a:g}",
                 pose=pose.replace(alpha=a, beta=0.0)) for a in (0.0, 90.0)]


def test_pairwise_centroid_and_window_box_on_a_sphere(phantom):
    """Exact masks of one sphere: the pairwise centroid lands on its centre; the window box's depth range is
    the 10-90% depth quantiles of the voxels both views see positive, and its cross-section covers the
    current view's positive pixels."""
    views = _ap_and_lateral()
    oracle = OracleSegmenter(phantom)
    logits = [oracle(v, ["L4"])[0] for v in views]
    cameras = [v.camera for v in views]
    grid = VoxelGrid.around(L4, 90.0, 2.0)
    from fluorotwin.backproject import backproject

    rec = backproject(logits, cameras, grid)
    iso = torch.tensor(views[0].pose.isocenter, dtype=torch.float64)
    exact = postprocess(rec, FusionConfig("pw", centroid="pairwise", prior_weight=0.0), logits, cameras, iso)
    assert float(torch.linalg.norm(exact.centroid - torch.from_numpy(L4))) < 1.5
    # The isocentre prior (the origin; weight 0.2 against the lateral ray's 1, which alone fixes the AP
    # depth) moves the depth by 0.2 / 1.2 of the offset, and nothing across the current rays.
    est = postprocess(rec, FusionConfig("pw", centroid="pairwise", box="window"), logits, cameras, iso)
    assert abs(float(est.centroid[1]) - L4[1] / 1.2) < 1.0
    assert abs(float(est.centroid[0]) - L4[0]) < 1.5 and abs(float(est.centroid[2]) - L4[2]) < 1.5
    # Independent depth range: voxel centres projected with the 3x4 matrices, positive in both masks.
    x = rec.points.numpy()
    positive = np.ones(len(x), dtype=bool)
    for lg, cam in zip(logits, cameras):
        q = np.c_[x, np.ones(len(x))] @ cam.projection_matrix.numpy().T
        u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        h, w = cam.image_size
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        col = np.clip(np.floor(u - 0.5), 0, w - 2).astype(int)
        row = np.clip(np.floor(v - 0.5), 0, h - 2).astype(int)
        fu, fv = np.clip(u - 0.5 - col, 0, 1), np.clip(v - 0.5 - row, 0, 1)
        img = lg.numpy().astype(np.float64)
        val = ((1 - fv) * ((1 - fu) * img[row, col] + fu * img[row, col + 1])
               + fv * ((1 - fu) * img[row + 1, col] + fu * img[row + 1, col + 1]))
        positive &= inside & (val > 0)
    axis = cameras[0].principal_axis.numpy()
    depth = (x[positive] - cameras[0].center.numpy()) @ axis
    lo, hi = np.quantile(depth, [0.1, 0.9])
    along = int(np.argmax(np.abs(axis)))
    source = float(cameras[0].center[along])
    extent = sorted([source + np.sign(axis[along]) * lo, source + np.sign(axis[along]) * hi])
    assert np.allclose([float(est.bbox.lo[along]) + 1.0, float(est.bbox.hi[along]) - 1.0], extent, atol=0.05)
    # The box covers the current view's positive pixels (its projection contains their rectangle).
    from fluorotwin.boxes import Rect

    pixels = Rect.from_mask(logits[0] > 0)
    shown = est.bbox.project(cameras[0])
    assert shown.u0 <= pixels.u0 + 1e-6 and shown.v0 <= pixels.v0 + 1e-6
    assert shown.u1 >= pixels.u1 - 1e-6 and shown.v1 >= pixels.v1 - 1e-6
    # "intersection": inside both the window box and the kept voxels' box, and equal to their overlap.
    both = postprocess(rec, FusionConfig("i", centroid="pairwise", box="intersection"), logits, cameras, iso)
    voxels = postprocess(rec, PAPER).bbox
    assert bool((both.bbox.lo >= est.bbox.lo - 1e-9).all() and (both.bbox.hi <= est.bbox.hi + 1e-9).all())
    assert bool((both.bbox.lo >= voxels.lo - 1e-9).all() and (both.bbox.hi <= voxels.hi + 1e-9).all())
    assert np.isclose(both.bbox.volume, est.bbox.intersection(voxels).volume)
    assert both.bbox.volume < min(est.bbox.volume, voxels.volume)
    # Independent cross-section: every positive pixel's centre unprojected at both depths, plus half a voxel.
    rows, cols = torch.nonzero(logits[0] > 0, as_tuple=True)
    uv = torch.stack([cols, rows], -1).to(torch.float64) + 0.5
    ones = torch.ones(uv.shape[0], dtype=torch.float64)
    ends = torch.cat([cameras[0].unproject(uv, ones * lo), cameras[0].unproject(uv, ones * hi)])
    bounds = grid.bounds()
    want_lo = torch.maximum(ends.min(0).values - 1.0, bounds[0])
    want_hi = torch.minimum(ends.max(0).values + 1.0, bounds[1])
    assert torch.allclose(est.bbox.lo, want_lo, atol=1e-6) and torch.allclose(est.bbox.hi, want_hi, atol=1e-6)
    # Without a view >= wide_deg away, the window is the centroid's depth +- window_mm (clipped to the grid).
    oblique = views[1].pose.replace(alpha=40.0)
    cams2 = [cameras[0], oblique.camera()]
    logits2 = [logits[0], oracle(View(None, cams2[1], view_id="o", pose=oblique), ["L4"])[0]]
    rec2 = backproject(logits2, cams2, grid)
    narrow = postprocess(rec2, FusionConfig("n", centroid="pairwise", box="window", window_mm=10.0),
                         logits2, cams2, iso)
    middle = float((narrow.centroid - cameras[0].center) @ cameras[0].principal_axis)
    got = sorted([float(narrow.bbox.lo[along]) + 1.0, float(narrow.bbox.hi[along]) - 1.0])
    sign = np.sign(axis[along])
    want = sorted([source + sign * (middle - 10.0), source + sign * (middle + 10.0)])
    assert np.allclose(got, want, atol=1e-6)


_EVERY_OPTION = FusionConfig("c", component="consistent", weight="consensus", trim=0.05, centroid="rays",
                             box="intersection")


@pytest.mark.parametrize("config", [BEST, _EVERY_OPTION])
def test_postprocess_is_the_same_with_and_without_the_compiled_statistics(phantom, config, monkeypatch):
    """Where numba is not ready, post-processing computes the voxels' points and the pairs' moments in
    torch: the same estimates to float64 rounding."""
    import fluorotwin.estimators as estimators
    from fluorotwin.backproject import backproject, numba_available

    if not numba_available():
        pytest.skip("needs numba")
    views = _ap_and_lateral(64)
    prompts = ["L4", "liver"]
    logits = [torch.stack(list(OracleSegmenter(phantom)(v, prompts))) for v in views]
    cameras = [v.camera for v in views]
    recs = backproject(logits, cameras, VoxelGrid.around(L4, 150.0, 4.0), rule="mean")
    iso = torch.tensor(views[0].pose.isocenter, dtype=torch.float64)
    compiled = postprocess_many(recs, config, logits, cameras, iso)
    assert estimators._compiled() is not None
    monkeypatch.setattr(estimators, "_compiled", lambda: None)
    plain = postprocess_many(recs, config, logits, cameras, iso)
    for a, b in zip(compiled, plain):
        assert torch.equal(a.reconstruction.voxels, b.reconstruction.voxels)
        torch.testing.assert_close(a.centroid, b.centroid, rtol=0, atol=1e-9)
        torch.testing.assert_close(a.bbox.lo, b.bbox.lo, rtol=0, atol=1e-9)
        torch.testing.assert_close(a.bbox.hi, b.bbox.hi, rtol=0, atol=1e-9)
        torch.testing.assert_close(a.uncertainty.sigmas, b.uncertainty.sigmas, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("config", [BEST, PAPER, _EVERY_OPTION])
def test_postprocess_many_is_postprocess_per_prompt_bit_for_bit(phantom, config):
    """Post-processing C prompts fused together equals C calls of `postprocess` (geometry read once), an
    empty reconstruction and a prompt the current view does not show included."""
    from fluorotwin.backproject import backproject

    views = _ap_and_lateral(64)
    prompts = ["L4", "liver", "spleen", "left kidney"]
    logits = [torch.stack(list(OracleSegmenter(phantom)(v, prompts))) for v in views]
    logits[0][3] = -4.0  # the current view shows no left kidney
    cameras = [v.camera for v in views]
    recs = backproject(logits, cameras, VoxelGrid.around(L4, 150.0, 4.0), rule="mean")
    recs[2] = recs[2].filter(torch.zeros(recs[2].count, dtype=torch.bool))
    iso = torch.tensor(views[0].pose.isocenter, dtype=torch.float64)
    confidences = [[0.9, 0.5, None, 0.7], [0.8, 0.6, 0.4, None]]
    many = postprocess_many(recs, config, logits, cameras, iso, confidences=confidences)
    assert len(many) == len(prompts)
    for i, (rec, got) in enumerate(zip(recs, many)):
        one = postprocess(rec, config, [lg[i] for lg in logits], cameras, iso,
                          confidences=[c[i] for c in confidences])
        assert torch.equal(got.reconstruction.voxels, one.reconstruction.voxels)
        if one.centroid is None:
            assert got.centroid is None and got.bbox is None
            continue
        assert torch.equal(got.centroid, one.centroid)
        assert torch.equal(got.bbox.lo, one.bbox.lo) and torch.equal(got.bbox.hi, one.bbox.hi)
        assert (got.uncertainty is None) == (one.uncertainty is None)
        if one.uncertainty is not None:
            assert torch.equal(got.uncertainty.sigmas, one.uncertainty.sigmas)
    assert many[2].centroid is None and many[0].centroid is not None
    with pytest.raises(ValueError, match=r"logits\[0\]"):
        postprocess_many(recs[:2], config, logits, cameras, iso)
    with pytest.raises(ValueError, match="confidences"):
        postprocess_many(recs, config, logits, cameras, iso, confidences=[[0.5] * 4])
    with pytest.raises(TypeError, match="recs"):
        postprocess_many([], config, logits, cameras, iso)
    other = backproject([lg[:1] for lg in logits], cameras, VoxelGrid.around(L4, 150.0, 5.0), rule="mean")
    with pytest.raises(ValueError, match="one grid"):
        postprocess_many([recs[0], other[0]], config, [lg[:2] for lg in logits], cameras, iso)
    # Without the views (the paper rule needs none): the plain voxel centroids and boxes, as one at a time.
    for got, rec in zip(postprocess_many(recs, PAPER), recs):
        one = postprocess(rec, PAPER)
        assert (got.centroid is None and one.centroid is None) or torch.equal(got.centroid, one.centroid)
        assert got.uncertainty is None


def test_pairwise_centroid_prior_and_fallback(phantom):
    views = _ap_and_lateral()
    oracle = OracleSegmenter(phantom)
    logits = [oracle(v, ["L4"])[0] for v in views]
    cameras = [v.camera for v in views]
    from fluorotwin.backproject import backproject

    rec = backproject(logits, cameras, VoxelGrid.around(L4, 90.0, 3.0))
    # An overwhelming prior and current ray put the point on the current 2D centroid's ray at the isocentre's
    # depth (the lateral view's ray, tilted 3 degrees from the x axis, would otherwise trade some x for y).
    iso = torch.tensor([5.0, 7.0, -3.0], dtype=torch.float64)
    config = FusionConfig("p", centroid="pairwise", prior_weight=1e5, current_weight=1e5)
    est = postprocess(rec, config, logits, cameras, iso)
    axis, source = cameras[0].principal_axis, cameras[0].center
    assert abs(float((est.centroid - source) @ axis) - float((iso - source) @ axis)) < 1e-3
    uv, _ = cameras[0].project(est.centroid)
    from fluorotwin.pixels import pixel_centroid

    assert torch.allclose(uv, pixel_centroid(logits[0]), atol=1e-4)
    # A current view with no positive pixel: the voxel centroid.
    blank = [torch.full_like(logits[0], -5.0), logits[1]]
    plain = postprocess(rec, PAPER, logits, cameras)
    got = postprocess(rec, FusionConfig("p", centroid="pairwise"), blank, cameras, iso)
    assert torch.allclose(got.centroid, plain.centroid)
    with pytest.raises(ValueError, match="logits"):
        postprocess(rec, FusionConfig("p", centroid="pairwise"))
    with pytest.raises(ValueError, match="isocenter"):
        postprocess(rec, FusionConfig("p", centroid="pairwise"), logits, cameras, torch.zeros(2))
    for bad in (dict(box="hull"), dict(centroid="triangulate"), dict(current_weight=0.0),
                dict(prior_weight=-1.0), dict(wide_deg=95.0), dict(window_mm=0.0)):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=name):
            FusionConfig("x", **bad)


def test_weighted_box_trims_quantiles():
    points = torch.tensor([[float(i), 0.0, 0.0] for i in range(100)], dtype=torch.float64)
    half = torch.zeros(3, dtype=torch.float64)
    full = weighted_box(points, torch.ones(100, dtype=torch.float64), None, half)
    assert full.lo[0] == 0 and full.hi[0] == 99
    trimmed = weighted_box(points, torch.ones(100, dtype=torch.float64), 0.05, half)
    # 5% of the weight off each end: the 5 points x = 0..4 below and x = 95..99 above.
    assert trimmed.lo[0] == 5 and trimmed.hi[0] == 94
    # Mirrored points give the mirrored box, for uneven weights too.
    weights = torch.rand(100, generator=torch.Generator().manual_seed(3), dtype=torch.float64) + 0.5
    box = weighted_box(points, weights, 0.1, half)
    mirrored = weighted_box(-points, weights, 0.1, half)
    assert mirrored.lo[0] == -box.hi[0] and mirrored.hi[0] == -box.lo[0]


def test_postprocess_components():
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 60.0, 3.0)
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[2:6, 2:6, 2:6] = True  # 64 voxels
    mask[12:14, 12:14, 12:14] = True  # 8 voxels, apart
    rec = Reconstruction.from_mask(grid, mask)
    est = postprocess(rec, FusionConfig("largest", component="largest"))
    assert est.reconstruction.count == 64
    middle = grid.index_to_world(torch.tensor([3.5, 3.5, 3.5], dtype=torch.float64))
    assert torch.allclose(est.centroid, middle)
    # "consistent": a view positive only on the small blob makes it the best-supported component.
    cam = make_views(1, 32)[0].camera
    small = grid.index_to_world(torch.tensor([12.5, 12.5, 12.5], dtype=torch.float64))
    uv, _ = cam.project(small)
    logits = torch.full((32, 32), -5.0)
    logits[int(uv[1]) - 1:int(uv[1]) + 2, int(uv[0]) - 1:int(uv[0]) + 2] = 5.0
    est = postprocess(rec, FusionConfig("consistent", component="consistent"), [logits], [cam])
    assert est.reconstruction.count == 8
    with pytest.raises(ValueError, match="needs the views"):
        postprocess(rec, FusionConfig("c", component="consistent"))
    assert postprocess(rec.filter(torch.zeros(rec.count, dtype=torch.bool)), PAPER).centroid is None


def test_config_validation():
    assert config_from("paper") is PAPER and config_from(BEST) is BEST
    assert config_from("mean").rule == "mean" and config_from("vote").rule == "vote"
    assert config_from("pairwise") is BEST and BEST.centroid == "pairwise" and BEST.box == "window"
    assert config_from("best") is BEST
    with pytest.raises(ValueError, match="rule"):
        config_from("median")
    with pytest.raises(ValueError, match="quorum"):
        FusionConfig("x", rule="vote", quorum=0.0)
    with pytest.raises(ValueError, match="trim"):
        FusionConfig("x", trim=0.5)
    with pytest.raises(ValueError, match="no view yet"):
        DigitalTwin(CallableSegmenter(lambda v, p: None)).localize("liver")
    with pytest.raises(TypeError, match="segmenter"):
        DigitalTwin(42)


# ==================================================================================== safety (issue 13)
def test_a_reused_view_id_with_another_camera_is_refused_and_never_shares_logits(phantom, views):
    oracle = OracleSegmenter(phantom)
    twin = DigitalTwin(oracle)
    twin.add(views[0])
    impostor = View(None, views[3].camera, view_id=views[0].view_id, pose=views[3].pose)
    with pytest.raises(ValueError, match="view_id 'v0' is already in the history with another camera"):
        twin.add(impostor)
    twin.add(views[0])  # the same view again is fine
    # Even outside the history (segment() on any view) the cache cannot serve one camera's logits to another.
    first = twin.segment(views[0], ["L4"])
    second = twin.segment(impostor, ["L4"])
    assert torch.equal(second, oracle(views[3], ["L4"]))
    assert not torch.equal(first, second)


def test_bad_selection_settings_fail_at_construction(phantom):
    with pytest.raises(ValueError, match="max_views: expected an integer >= 1, got 0"):
        DigitalTwin(OracleSegmenter(phantom), max_views=0)
    with pytest.raises(ValueError, match="min_separation"):
        DigitalTwin(OracleSegmenter(phantom), min_separation=120)
    with pytest.raises(ValueError, match="sid: expected a positive length"):
        DigitalTwin(OracleSegmenter(phantom), sid=-5.0)


def test_one_writer_and_concurrent_readers(phantom, views):
    import sys
    import threading

    twin = DigitalTwin(OracleSegmenter(phantom), cache_size=3)
    twin.add(views[0])
    twin.add(views[1])
    errors = []

    def reader():
        try:
            for _ in range(4):
                loc = twin.localize("L4")
                assert loc.found
        except Exception as exc:  # collected and re-raised in the main thread
            errors.append(exc)

    def writer():
        try:
            for v in views[2:]:
                twin.add(v)
        except Exception as exc:
            errors.append(exc)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=reader) for _ in range(3)] + [threading.Thread(target=writer)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert not errors, errors
    assert [v.view_id for v in twin.history] == [v.view_id for v in views]


# ================================================================================== views without poses
def test_views_without_poses_localize_like_the_same_views_with_poses(phantom, views):
    # The poses share the world origin as isocentre, so the principal rays meet there: the least-squares
    # point the twin derives from the cameras alone is that isocentre, and the answers must agree.
    bare = [View(None, v.camera, view_id=v.view_id) for v in views]
    posed, unposed = DigitalTwin(OracleSegmenter(phantom)), DigitalTwin(OracleSegmenter(phantom))
    for v, b in zip(views, bare):
        posed.add(v)
        unposed.add(b)
    assert torch.allclose(unposed.isocenter(bare[-1]), torch.zeros(3, dtype=torch.float64), atol=1e-6)
    for prompt in ("L4", "liver"):
        a, b = posed.localize(prompt), unposed.localize(prompt)
        assert a.mode == b.mode == "3d"
        assert torch.allclose(a.centroid, b.centroid, atol=1e-6)
        assert torch.allclose(a.bbox.lo, b.bbox.lo) and torch.allclose(a.bbox.hi, b.bbox.hi)


def test_a_given_sid_wins_over_the_derived_isocentre(views):
    bare = View(None, views[0].camera, view_id="x")
    twin = DigitalTwin(lambda view, prompts: torch.zeros(len(prompts), 64, 64), sid=400.0)
    twin.add(bare)
    expected = views[0].camera.center + 400.0 * views[0].camera.principal_axis
    assert torch.allclose(twin.isocenter(bare), expected.to(torch.float64))


def test_one_view_without_a_pose_reports_its_depth_as_unknown(phantom, views):
    oracle = OracleSegmenter(phantom)
    twin = DigitalTwin(oracle)
    twin.add(View(None, views[2].camera, view_id="only"))
    loc = twin.localize("L4")
    assert loc.mode == "2d" and loc.centroid is None and "depth unknown" in loc.reason
    expected = localize_2d(oracle(views[2], ["L4"])[0], views[2].camera, views[2].pose.isocenter)
    assert loc.rect == expected.rect and torch.allclose(loc.fallback.centroid_uv, expected.centroid_uv)


# ======================================================================== uncertainty and next-view advice
def _sphere_views(alphas, size=64):
    from fluorotwin.geometry.carm import MOBILE_CARM

    pose = MOBILE_CARM.replace(pixels=(size, size))
    return [View(None, p.camera(), view_id=f"a{a:g}", pose=p)
            for a, p in ((a, pose.replace(alpha=float(a))) for a in alphas)]


def test_the_default_grid_is_rebuilt_only_when_the_views_or_settings_change(phantom):
    """Questions between two shots reuse the default grid; a new shot or a new spacing rebuilds it, and
    the reused grid is the one `default_grid` gives."""
    twin = DigitalTwin(OracleSegmenter(phantom))
    views = _sphere_views([0, 60, 100])
    for v in views[:2]:
        twin.add(v)
    first = twin.localize("L4").reconstruction.grid
    assert twin.localize("liver").reconstruction.grid is first
    fresh = twin.default_grid(twin._selected(None))
    assert fresh.shape == first.shape and torch.equal(fresh.world_from_index, first.world_from_index)
    twin.add(views[2])
    third = twin.localize("L4").reconstruction.grid
    assert third is not first
    twin.spacing_mm = 6.0
    coarse = twin.localize("L4").reconstruction.grid
    assert coarse is not third and float(coarse.world_from_index[0, :3].norm()) == pytest.approx(6.0)


def test_image_rays_of_a_stack_are_each_maps_own_ray_and_spread():
    """`image_rays` of C maps at once: each map's ray runs from the source through its probability-weighted
    2D centroid, and its spread is the weighted RMS distance of its positive pixels (written out here);
    a map without a positive pixel gives NaN."""
    from fluorotwin.geometry.carm import MOBILE_CARM
    from fluorotwin.uncertainty import image_ray, image_rays

    camera = MOBILE_CARM.replace(pixels=(40, 48)).camera()
    gen = torch.Generator().manual_seed(3)
    maps = torch.randn(3, 40, 48, generator=gen) * 3 - 2
    maps[2] = -1.0
    origins, directions, spread = image_rays(maps, camera)
    for c in range(2):
        rows, cols = torch.nonzero(maps[c] > 0, as_tuple=True)
        w = torch.sigmoid(maps[c][rows, cols].double())
        rows, cols = rows.double(), cols.double()
        u = float((w * (cols + 0.5)).sum() / w.sum())
        v = float((w * (rows + 0.5)).sum() / w.sum())
        rms = math.sqrt(float((w * ((cols + 0.5 - u) ** 2 + (rows + 0.5 - v) ** 2)).sum() / w.sum()))
        assert math.isclose(spread[c], rms, rel_tol=1e-12)
        assert np.allclose(origins[c], camera.center.double().numpy())
        uv, _ = camera.to(dtype=torch.float64).project(torch.from_numpy(origins[c] + 500.0 * directions[c]))
        assert np.allclose(uv.numpy(), [u, v], atol=1e-9)
        one = image_ray(maps[c], camera, 800.0)
        assert np.array_equal(one[0], origins[c]) and np.array_equal(one[1], directions[c])
    assert np.isnan(spread[2]) and np.isnan(directions[2]).all()
    assert image_ray(maps[2], camera, 800.0) is None
    with pytest.raises(ValueError, match="logits"):
        image_rays(maps[0], camera)
    with pytest.raises(ValueError, match="logits"):
        image_rays(maps[:, :20], camera)


def test_uncertainty_grows_along_the_depth_of_narrow_views(phantom):
    narrow = DigitalTwin(OracleSegmenter(phantom), min_separation=10)
    wide = DigitalTwin(OracleSegmenter(phantom))
    for v in _sphere_views([30, 0]):
        wide.add(v)
    for v in _sphere_views([15, 0]):
        narrow.add(v)
    a, b = wide.localize("L4").uncertainty, narrow.localize("L4").uncertainty
    # The worst-constrained direction is close to the current view's principal axis (the depth), and a
    # pair half as wide constrains it about half as well (the 1 / sin(theta) growth).
    axis = _sphere_views([0])[0].camera.principal_axis.to(torch.float64)
    assert abs(float(a.axes[:, 2] @ axis)) > 0.95 and abs(float(b.axes[:, 2] @ axis)) > 0.95
    ratio = float(b.sigmas[2] / a.sigmas[2])
    assert 1.6 < ratio < 2.4
    assert a.depth_known and a.covariance is not None and a.radii(0.9)[2] > a.sigmas[2]
    # The covariance is exactly symmetric and has the sigmas' squares as eigenvalues.
    cov = a.covariance
    assert torch.equal(cov, cov.T)
    assert torch.allclose(torch.linalg.eigvalsh(cov), torch.sort(a.sigmas**2).values, rtol=1e-12)


def test_the_2d_fallback_reports_an_unknown_depth(phantom):
    twin = DigitalTwin(OracleSegmenter(phantom))
    twin.add(_sphere_views([0])[0])
    loc = twin.localize("L4")
    assert loc.mode == "2d" and not loc.uncertainty.depth_known and loc.uncertainty.covariance is None
    assert math.isinf(float(loc.uncertainty.sigmas[2])) and math.isnan(loc.box_confidence)


def test_suggest_view_picks_the_view_that_pins_the_depth(phantom):
    twin = DigitalTwin(OracleSegmenter(phantom), min_separation=10)
    for v in _sphere_views([15, 0]):
        twin.add(v)
    suggestion = twin.suggest_view("L4", limits={"primary": (-90, 90), "secondary": (-10, 10)}, step_deg=15)
    assert abs(suggestion.pose.alpha) >= 60  # across the narrow pair's common depth axis
    assert suggestion.separation_deg >= 10 and 0 < suggestion.improvement < 1
    assert -10 <= suggestion.pose.beta <= 10
    before = twin.localize("L4").uncertainty
    pose = suggestion.pose
    twin.add(View(None, pose.camera(), view_id="suggested", pose=pose))
    after = twin.localize("L4").uncertainty
    assert float((after.sigmas**2).sum()) < 0.5 * float((before.sigmas**2).sum())
    with pytest.raises(ValueError, match=r"limits\.primary: expected lo <= hi"):
        twin.suggest_view("L4", limits={"primary": (50, 10), "secondary": (0, 0)})


def test_views_localizations_and_twins_show_themselves_in_a_notebook(phantom, views):
    pytest.importorskip("matplotlib")
    twin = DigitalTwin(OracleSegmenter(phantom))
    for v in views[:3]:
        twin.add(v)
    loc = twin.localize("L4")
    assert loc.current is views[2]
    for png in (views[0]._repr_png_(), loc._repr_png_()):
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    html = twin._repr_html_()
    assert "<iframe" in html and len(html) > 1000
    assert DigitalTwin(OracleSegmenter(phantom))._repr_html_() is None  # nothing to draw yet


def _with_image(view: View, fill: float, **changes) -> View:
    import dataclasses

    image = torch.full(view.camera.image_size, fill)
    return dataclasses.replace(view, image=image, **changes)


def test_a_current_view_with_another_image_under_a_cached_id_is_refused(phantom, views):
    """The cache key is (view_id, camera): a view outside the history with a history view's id and camera
    but another image must not be served that image's logits (`add` refuses it for the history)."""
    twin = DigitalTwin(OracleSegmenter(phantom))
    history = [_with_image(v, 1.0) for v in views[:2]]
    for view in history:
        twin.add(view)
    assert twin.localize("liver").mode == "3d"
    same = _with_image(views[1], 1.0)  # another object, the same pixels: served from the cache
    assert twin.localize("liver", current=same).mode == "3d"
    other = _with_image(views[1], 0.0)
    with pytest.raises(ValueError, match=r"view: view_id 'v1' with this camera was segmented for another "
                                         r"image"):
        twin.localize("liver", current=other)
    with pytest.raises(ValueError, match="segmented for another image"):
        twin.segment(other, ["liver"])
    assert torch.equal(twin.segment(history[1], ["liver"]), twin.segment(same, ["liver"]))


def test_collimation_viewfinder_and_box_hold_the_twin_lock(phantom, views, monkeypatch):
    """Each action localizes and reads the current view (the viewfinder before localizing, collimation
    after): under one hold of the lock, so a view added by another thread in between cannot pair one
    view's rectangle with another's camera. `localize` and `current` take the lock themselves, so the test
    asks another thread whether the lock is held as the action calls them and as `localize` returns to it
    (the action's own code, between the two)."""
    import threading

    twin = DigitalTwin(OracleSegmenter(phantom))
    for view in views[:3]:
        twin.add(view)

    def held() -> bool:
        """Whether a thread holds the twin's lock: a probe thread cannot take it then."""
        took: list[bool] = []

        def probe() -> None:
            took.append(twin._lock.acquire(blocking=False))
            if took[0]:
                twin._lock.release()

        thread = threading.Thread(target=probe)
        thread.start()
        thread.join()
        return not took[0]

    checks: list[tuple[str, bool]] = []
    localize, current = twin.localize, DigitalTwin.current.fget

    def checked_localize(*args, **kwargs):
        checks.append(("localize called", held()))
        result = localize(*args, **kwargs)
        checks.append(("localize returned", held()))
        return result

    def checked_current(self):
        checks.append(("current read", held()))
        return current(self)

    monkeypatch.setattr(twin, "localize", checked_localize)
    monkeypatch.setattr(DigitalTwin, "current", property(checked_current))
    assert not held()  # the probe sees a free lock as free
    # Per action, the checks that must come in this order (localize reads `current` too, in between).
    for name, action, order in (
            ("collimation", lambda: twin.collimation("liver"), ("localize returned", "current read")),
            ("collimation_box", lambda: twin.collimation_box("liver"), ("localize returned",)),
            ("viewfinder", lambda: twin.viewfinder("liver"), ("current read", "localize called"))):
        checks.clear()
        action()
        remaining = iter(what for what, _ in checks)
        assert all(what in remaining for what in order), (name, checks)
        assert all(is_held for _, is_held in checks), (name, checks)


def test_a_view_without_a_timestamp_cannot_join_a_timed_history(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom))
    for i, view in enumerate(views[:2]):
        twin.add(_with_image(view, 1.0, timestamp=float(i), view_id=f"t{i}"))
    with pytest.raises(ValueError, match="view: timestamp: the history's views have timestamps and this one "
                                         "has none"):
        twin.add(views[2])
    assert twin.localize("liver").mode == "3d"  # the history is unharmed
    untimed = DigitalTwin(OracleSegmenter(phantom))
    untimed.add(views[0])
    with pytest.raises(ValueError, match=r"have no timestamps and this one has 5\.0"):
        untimed.add(_with_image(views[1], 1.0, timestamp=5.0))


def test_parallel_views_without_poses_answer_in_2d(phantom):
    """min_separation = 0 lets two pose-less views 0.5° apart through: they fix no depth (and no grid)."""
    import dataclasses

    pose = make_views(1, 64)[0].pose
    cams = [pose.replace(alpha=a).camera() for a in (0.0, 0.5)]
    twin = DigitalTwin(OracleSegmenter(phantom), min_separation=0.0, dedupe=0.0)
    for i, cam in enumerate(cams):
        twin.add(dataclasses.replace(make_views(1, 64)[0], camera=cam, pose=None, view_id=f"p{i}"))
    loc = twin.localize("liver")
    assert loc.mode == "2d" and loc.centroid is None and "parallel" in loc.reason
    with pytest.raises(EmptyReconstructionError, match="found in the current image, but its depth is "
                                                       "unknown"):
        twin.viewfinder("liver")
    with pytest.raises(TypeError, match="prompt: expected a str, got int"):
        twin.viewfinder(123)


def test_no_prompts(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom))
    twin.add(views[0])
    assert twin.localize_many([]) == []
    with pytest.raises(ValueError, match="prompts: expected at least one prompt"):
        twin.segment(views[0], [])


@pytest.mark.parametrize(("field", "value"), [("window_mm", math.inf), ("current_weight", math.inf),
                                              ("current_weight", True), ("quorum", True),
                                              ("gamma", math.nan)])
def test_fusion_config_refuses_infinite_and_boolean_numbers(field, value):
    with pytest.raises(ValueError, match=f"{field}: expected"):
        FusionConfig("x", rule="mean", centroid="pairwise", box="window", **{field: value})


@pytest.mark.parametrize("view_id", [[1, 2], 2.5, ("a", 1), np.int64(3), True])
def test_view_ids_are_str_or_int(views, view_id):
    """A list breaks the twin's cache keys, a float or a tuple the saved session's schema."""
    with pytest.raises(TypeError, match="view_id: expected a str, an int or None"):
        View(None, views[0].camera, view_id=view_id)


def test_suggest_view_limits_default_what_they_leave_out(phantom, views):
    twin = DigitalTwin(OracleSegmenter(phantom))
    for view in views[:2]:
        twin.add(view)
    partial = twin.suggest_view("L4", limits={"primary": (-40, 40)}, step_deg=20)
    full = twin.suggest_view("L4", limits={"primary": (-40, 40), "secondary": (-30, 30)}, step_deg=20)
    assert (partial.pose.alpha, partial.pose.beta) == (full.pose.alpha, full.pose.beta)
    with pytest.raises(ValueError, match="limits: expected the keys 'primary' and 'secondary', got"):
        twin.suggest_view("L4", limits={"primary": (-40, 40), "tilt": (0, 0)})


def test_collimation_refuses_a_batched_camera(phantom, views):
    from fluorotwin.geometry.camera import Camera

    twin = DigitalTwin(OracleSegmenter(phantom))
    twin.add(views[0])  # 2D mode
    cam = views[0].camera
    batched = Camera(cam.intrinsic.expand(2, 3, 3), cam.camera_from_world.expand(2, 4, 4), cam.image_size)
    with pytest.raises(ValueError, match="camera: expected an unbatched Camera, got batch shape"):
        twin.collimation("liver", batched)


@pytest.mark.parametrize("spacing", [2.0, 1.0, 0.5])
def test_window_box_covers_the_positive_pixels_on_any_grid(phantom, spacing):
    """The window box holds the current view's positive pixels' areas (collimation must not cut into the
    structure), also on grids finer than the pixels' footprint, where half a voxel around the pixel
    centres' points would not reach the pixels' edges."""
    from fluorotwin.boxes import Rect

    views = make_views(3, 64)[::2]  # alpha -60 and +60
    oracle = OracleSegmenter(phantom)
    logits = [oracle(v, ["L4"])[0] for v in views]
    cams = [v.camera for v in views]
    pixels = Rect.from_mask(logits[0] > 0)
    grid = VoxelGrid.around(tuple(L4.tolist()), 60.0, spacing)
    rec = backproject(logits, cams, grid, rule="mean")
    est = postprocess(rec, BEST, logits, cams, torch.tensor(views[0].pose.isocenter, dtype=torch.float64))
    shown = est.bbox.project(cams[0])
    assert shown.u0 <= pixels.u0 and shown.v0 <= pixels.v0
    assert shown.u1 >= pixels.u1 and shown.v1 >= pixels.v1


def test_post_processing_reads_float32_cameras_as_fusion_does():
    """Fusion forms P in the camera's own dtype: `postprocess` samples the cameras as given, so every kept
    voxel is read as seen by the views that kept it (float64-converted cameras misread a few).

    Two float32 views of an isocentre a metre or two from the world origin (patient frames often are:
    float32 rounding grows with the coordinates), all-positive logits, the paper's rule: every kept voxel
    is positive in both views, so the pairwise centroid (no prior) is, by hand, the least-squares point of
    the current view's ray through its 2D centroid (the image centre: every pixel weighs the same),
    weighted `current_weight`, and the ray from the other source through the mean of all kept voxels.
    Post-processing that re-read float64-converted cameras would drop the voxels they misread from that
    mean and move the centroid by about 1e-5 mm, far above the float64 rounding of the reference."""
    from fluorotwin.estimators import view_statistics
    from fluorotwin.geometry.carm import MOBILE_CARM

    iso = (800.0, -1500.0, 1200.0)
    pose = MOBILE_CARM.replace(pixels=(64, 64), isocenter=iso)
    cams32 = [pose.replace(alpha=a, beta=b).camera(dtype=torch.float32) for a, b in ((-60.0, -15.0),
                                                                                      (60.0, 15.0))]
    cams64 = [c.to(dtype=torch.float64) for c in cams32]
    logits = [torch.ones(64, 64) for _ in cams32]
    rec = backproject(logits, cams32, VoxelGrid.around(iso, 240.0, 1.0), rule="paper", min_views=2)
    assert rec.count > 10**6 and bool(view_statistics(rec, logits, cams32)[1].all())
    # The case tells the readings apart: float64-converted cameras do miss some of the kept voxels.
    assert not bool(view_statistics(rec, logits, cams64)[1].all())

    config = FusionConfig("pairwise, no prior", rule="paper", centroid="pairwise", prior_weight=0.0)
    origin, direction = cams64[0].rays(torch.tensor([[32.0, 32.0]], dtype=torch.float64))
    mean = rec.points.to(torch.float64).mean(0).numpy()
    source = cams64[1].center.numpy()
    a, b = np.zeros((3, 3)), np.zeros(3)
    for weight, o, d in ((config.current_weight, origin[0].numpy(), direction[0].numpy()),
                         (1.0, source, (mean - source) / np.linalg.norm(mean - source))):
        across = weight * (np.eye(3) - np.outer(d, d))  # the squared distance to the ray, weighted
        a, b = a + across, b + across @ o
    expected = np.linalg.solve(a, b)
    estimate = postprocess(rec, config, logits, cams32)
    assert np.abs(estimate.centroid.numpy() - expected).max() < 1e-9


def test_uncertainty_regions_of_an_unknown_depth_and_bad_levels():
    from fluorotwin.uncertainty import Uncertainty

    unc = Uncertainty(torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                      torch.tensor([2.0, 2.0, math.inf], dtype=torch.float64))
    radius = float(unc.radii(0.9)[0])
    assert radius == pytest.approx(2.0 * math.sqrt(-2 * math.log(0.1)))  # chi-square, 2 dof
    assert unc.contains(torch.tensor([0.999 * radius, 0.0, 1e6])) and not unc.contains(
        torch.tensor([1.001 * radius, 0.0, 0.0]))
    for level in (0.0, 1.0, 1.5, True):
        with pytest.raises(ValueError, match="level: expected a probability in"):
            unc.contains(torch.zeros(3), level)


def test_postprocess_refuses_confidences_that_are_not_probabilities(phantom):
    views = make_views(3, 64)[::2]
    oracle = OracleSegmenter(phantom)
    logits = [oracle(v, ["L4"])[0] for v in views]
    cams = [v.camera for v in views]
    rec = backproject(logits, cams, VoxelGrid.around(tuple(L4.tolist()), 60.0, 4.0), rule="mean")
    for confidences in ((40.0, 0.5), (0.5,), (0.5, 0.5, 0.5), (math.nan, 0.5)):
        with pytest.raises(ValueError, match="confidences: expected"):
            postprocess(rec, BEST, logits, cams, confidences=confidences)
    assert postprocess(rec, BEST, logits, cams, confidences=(None, 0.7)).centroid is not None


def test_the_2d_fallback_keeps_its_own_isocenter():
    cam = make_views(1, 64)[0].camera
    iso = torch.zeros(3, dtype=torch.float64)
    logits = torch.full((64, 64), -5.0)
    logits[20:40, 25:35] = 5.0
    fb = localize_2d(logits, cam, iso)
    iso += 1000.0
    assert float(fb.isocenter.abs().max()) == 0.0

"""DigitalTwin on a sphere phantom with an exact oracle: geometry checked against the known spheres."""

import numpy as np
import pytest
import torch

from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import EmptyReconstructionError, Reconstruction, localize_2d
from fluorotwin.segment import CallableSegmenter, OracleSegmenter
from fluorotwin.twin import (
    BEST,
    PAPER,
    DigitalTwin,
    FusionConfig,
    config_from,
    postprocess,
    triangulate,
    weighted_box,
)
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
    assert len(twin._cache) == 10 and ("v4", "lower lumbar vertebrae") in twin._cache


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


def test_triangulate_exact_and_with_an_outlier():
    x = np.array([10.0, -20.0, 30.0])
    origins = np.array([[0.0, -500.0, 0.0], [500.0, 0.0, 0.0], [0.0, 0.0, 600.0], [-400.0, -300.0, 0.0]])
    dirs = x - origins
    assert np.allclose(triangulate(origins, dirs), x)
    bad = dirs.copy()
    bad[3] = (x + np.array([0.0, 0.0, 80.0])) - origins[3]
    assert np.allclose(triangulate(origins, bad, reject_mm=5.0), x, atol=1e-6)
    assert not np.allclose(triangulate(origins, bad, reject_mm=1e6), x, atol=1.0)
    assert triangulate(origins[:2], np.stack([dirs[0], dirs[0]])) is None


def test_weighted_box_trims_quantiles():
    points = torch.tensor([[float(i), 0.0, 0.0] for i in range(100)], dtype=torch.float64)
    half = torch.zeros(3, dtype=torch.float64)
    full = weighted_box(points, torch.ones(100, dtype=torch.float64), None, half)
    assert full.lo[0] == 0 and full.hi[0] == 99
    trimmed = weighted_box(points, torch.ones(100, dtype=torch.float64), 0.05, half)
    # Cumulative weight reaches 5% at the 5th point (x = 4) and 95% at the 95th (x = 94).
    assert trimmed.lo[0] == 4 and trimmed.hi[0] == 94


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
    assert config_from("mean") is BEST and config_from("vote").rule == "vote"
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

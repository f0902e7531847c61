"""Tests of the acquisition-sequence generator."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fluorotwin.geometry.camera import angle_between
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.phantom.sessions import random_views, render_views
from fluorotwin.views import View

GRID = VoxelGrid.around((10.0, -20.0, 100.0), (360.0, 260.0, 700.0), 5.0)


def signature(views):
    return [(v.pose.alpha, v.pose.beta, v.pose.isocenter, v.timestamp) for v in views]


def test_deterministic_for_a_seed():
    a = random_views(GRID, 30, seed=7)
    b = random_views(GRID, 30, seed=7)
    c = random_views(GRID, 30, seed=8)
    assert signature(a) == signature(b)
    assert signature(a) != signature(c)
    assert all(torch.equal(x.camera.camera_from_world, y.camera.camera_from_world) for x, y in zip(a, b))


def test_angle_ranges_kinds_and_times():
    views = random_views(GRID, 400, seed=1)
    alpha = np.array([v.pose.alpha for v in views])
    beta = np.array([v.pose.beta for v in views])
    assert np.all(np.abs(alpha) <= 95 + 2) and np.all(np.abs(beta) <= 30 + 2)  # + repeat jitter
    kinds = {v.metadata["kind"] for v in views}
    assert kinds == {"ap", "lateral", "oblique", "tilt"}
    firsts = [v for v in views if v.metadata["repeat_of"] is None]
    for v in firsts:
        a, b = abs(v.pose.alpha), abs(v.pose.beta)
        ok = {"ap": a <= 5 and b <= 5, "lateral": 85 <= a <= 95 and b <= 5,
              "oblique": 15 <= a <= 60 and b <= 10, "tilt": a <= 5 and 10 <= b <= 30}
        assert ok[v.metadata["kind"]]
    # Both sides and both tilts occur.
    assert alpha.min() < -80 and alpha.max() > 80 and beta.min() < -20 and beta.max() > 20
    times = np.array([v.timestamp for v in views])
    assert times[0] == 0.0 and np.all(np.diff(times) >= 10.0) and np.all(np.diff(times) <= 90.0)
    assert [v.view_id for v in views] == list(range(400))


def test_isocentres_inside_bounds_and_near_targets():
    targets = np.array([[0.0, -10.0, 50.0], [40.0, 0.0, 250.0]])
    views = random_views(GRID, 200, seed=3, targets=targets, jitter_mm=10.0)
    lo, hi = (b.numpy() for b in GRID.bounds())
    iso = np.array([v.pose.isocenter for v in views])
    assert np.all(iso >= lo) and np.all(iso <= hi)
    # Each isocentre is within a few jitters (+ repeat jitter) of its target, one of the given points.
    target = np.array([v.metadata["target"] for v in views])
    assert all(any(np.allclose(t, p) for p in targets) for t in target)
    assert np.all(np.abs(iso - target) <= 5 * 10.0 + 3.0)
    # Both regions of interest get visited; the session dwells a few viewpoints on each.
    assert {tuple(t) for t in target} == {tuple(p) for p in targets}
    # Without targets the isocentres stay in the central half of the bounds (+ jitter).
    middle = np.array([v.pose.isocenter for v in random_views(GRID, 100, seed=4, jitter_mm=0.0)])
    assert np.all(middle >= lo + 0.25 * (hi - lo) - 3.0) and np.all(middle <= hi - 0.25 * (hi - lo) + 3.0)


def test_near_duplicates_match_the_paper_proportion():
    views = random_views(GRID, 80, seed=0)
    unique = {v.metadata["viewpoint"] for v in views}
    assert len(unique) == 46  # the paper: 80 images, 46 unique viewpoints
    repeats = [v for v in views if v.metadata["repeat_of"] is not None]
    assert len(repeats) == 34
    for v in repeats:
        original = views[v.metadata["repeat_of"]]
        assert original.metadata["repeat_of"] is None and original.view_id < v.view_id
        assert float(angle_between(v.camera, original.camera)) < 10.0
        assert np.all(np.abs(np.subtract(v.pose.isocenter, original.pose.isocenter)) <= 3.0 + 1e-9)
    assert views[0].metadata["repeat_of"] is None
    assert all(v.metadata["repeat_of"] is None for v in random_views(GRID, 20, repeat_fraction=0.0))


def test_phantom_duck_typing_labels_and_prompts():
    labels = torch.zeros(GRID.shape, dtype=torch.int32)
    labels[30:40, 20:30, 60:80] = 3  # two labelled boxes: targets are their centroids
    labels[5:8, 10:11, 2:4] = 7
    centroids = {"liver": torch.tensor([20.0, -10.0, 150.0])}
    phantom = SimpleNamespace(grid=GRID, labels=labels, centroid=lambda prompt: centroids[prompt])
    expected = GRID.index_to_world(torch.tensor([[34.5, 24.5, 69.5], [6.0, 10.0, 2.5]], dtype=torch.float64))
    targets = {tuple(v.metadata["target"]) for v in random_views(phantom, 40, seed=2)}
    assert len(targets) == 2
    assert all(any(np.allclose(t, e, atol=1e-9) for e in expected.numpy()) for t in targets)
    views = random_views(phantom, 10, seed=2, targets=["liver"])
    assert all(v.metadata["target"] == [20.0, -10.0, 150.0] for v in views)
    with pytest.raises(TypeError, match="targets: prompts need a phantom"):
        random_views(GRID, 5, targets=["liver"])


def test_targets_of_huge_label_ids_cost_memory_of_the_volume_not_of_the_ids():
    # Ids far beyond any allocatable bincount (2^45 bins of 8 bytes = 256 TiB): the centroids must come
    # from the distinct ids present, as for small ids.
    small = torch.zeros(GRID.shape, dtype=torch.int64)
    small[30:40, 20:30, 60:80] = 3
    small[5:8, 10:11, 2:4] = 7
    huge = torch.where(small == 7, torch.tensor(2**45), small)
    expected = GRID.index_to_world(torch.tensor([[34.5, 24.5, 69.5], [6.0, 10.0, 2.5]], dtype=torch.float64))
    views = random_views(SimpleNamespace(grid=GRID, labels=huge), 40, seed=2)
    targets = {tuple(v.metadata["target"]) for v in views}
    assert len(targets) == 2
    assert all(any(np.allclose(t, e, atol=1e-9) for e in expected.numpy()) for t in targets)
    assert signature(views) == signature(random_views(SimpleNamespace(grid=GRID, labels=small), 40, seed=2))


def test_preset_and_downsample():
    views = random_views(GRID, 3, preset=LOOP_X, downsample=4)
    assert views[0].camera.image_size == (720, 720)
    assert views[0].pose.sdd == LOOP_X.sdd
    assert random_views(GRID, 2)[0].camera.image_size == (192, 192)
    bounds_views = random_views(([-100, -100, -100], [100, 100, 100]), 5, seed=1)
    assert len(bounds_views) == 5 and all(isinstance(v, View) and v.image is None for v in bounds_views)


def test_render_views_fills_images_and_keeps_the_rest():
    views = random_views(GRID, 4, seed=5, downsample=48)
    rendered = render_views(views, lambda camera: torch.full(camera.image_size, float(camera.height)))
    assert all(r.image is not None and r.image.shape == (32, 32) for r in rendered)
    assert all(v.image is None for v in views)
    assert [r.timestamp for r in rendered] == [v.timestamp for v in views]
    assert [r.metadata for r in rendered] == [v.metadata for v in views]


def test_bad_input():
    with pytest.raises(ValueError, match="n: expected a positive"):
        random_views(GRID, 0)
    with pytest.raises(TypeError, match="preset: expected a CArmPose"):
        random_views(GRID, 3, preset="cios")
    with pytest.raises(ValueError, match="repeat_fraction"):
        random_views(GRID, 3, repeat_fraction=1.0)
    with pytest.raises(ValueError, match="phantom: expected hi > lo"):
        random_views(([0, 0, 0], [1, 1, -1]), 3)
    with pytest.raises(TypeError, match=r"phantom: expected a phantom with \.grid"):
        random_views(42, 3)
    with pytest.raises(ValueError, match=r"targets: expected \(N, 3\)"):
        random_views(GRID, 3, targets=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="factor"):
        random_views(GRID, 3, preset=MOBILE_CARM, downsample=7)
    with pytest.raises(TypeError, match="render: expected a callable"):
        render_views([], None)

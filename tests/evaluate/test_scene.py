"""`draw_subsets` (images with common structures) and `SceneSegmenter`."""

import numpy as np
import pytest
import torch

from fluorotwin.evaluate import draw_subsets


def test_draw_subsets_counts_uniqueness_and_determinism():
    subsets = draw_subsets(12, total=200, n_range=(2, 5), seed=3)
    flat = [s for per in subsets for s in per]
    assert len(flat) == 200
    assert all(s[0] == i for i, per in enumerate(subsets) for s in per)
    assert all(len(set(s)) == len(s) for s in flat)
    for per in subsets:
        assert len({frozenset(s) for s in per}) == len(per)
    sizes = np.bincount([len(s) for s in flat])
    assert sizes[2:6].min() >= 48 and sizes[2:6].max() <= 52
    assert draw_subsets(12, total=200, seed=3) == subsets
    with pytest.raises(ValueError, match="n_range"):
        draw_subsets(3, n_range=(2, 5))


def test_draw_subsets_of_images_with_a_common_structure():
    rng = np.random.default_rng(0)
    shows = rng.random((12, 4)) < 0.35
    shows[:, 0] = False
    subsets = draw_subsets(12, total=120, n_range=(2, 4), seed=1, shows=shows)
    flat = [s for per in subsets for s in per]
    assert 60 <= len(flat) <= 120
    for s in flat:
        assert shows[list(s)].all(0).any()  # some prompt shown by every image of the subset
        assert len(set(s)) == len(s) and list(s[1:]) == sorted(s[1:])
    assert draw_subsets(12, total=120, n_range=(2, 4), seed=1, shows=shows) == subsets
    # Without `shows` the draws ignore visibility: some subsets share no structure.
    free = [s for per in draw_subsets(12, total=120, n_range=(2, 4), seed=1) for s in per]
    assert not all(shows[list(s)].all(0).any() for s in free)
    with pytest.raises(ValueError, match=r"shows: expected a \(12, P\) bool array"):
        draw_subsets(12, total=10, shows=shows[:5])


def test_scene_segmenter_returns_the_segmenters_own_answer_and_refuses_strangers(setup):
    from fluorotwin.evaluate import SceneSegmenter
    from fluorotwin.views import View

    _, views, oracle, scene = setup
    lookup = SceneSegmenter(scene)
    for view in (views[0], scene.views[5]):
        logits, confidence = lookup.segment_with_confidence(view, ["L4", "liver"])
        expected, expected_confidence = oracle.segment_with_confidence(view, ["L4", "liver"])
        assert logits.dtype == torch.float32 and torch.equal(logits, expected)
        assert torch.equal(confidence, expected_confidence)
        assert torch.equal(lookup(view, ["liver"]), expected[1:])
    moved = View(None, views[1].camera, view_id=views[0].view_id)
    with pytest.raises(ValueError, match="expected a view of scene"):
        lookup(moved, ["liver"])
    with pytest.raises(ValueError, match="unknown"):
        lookup(views[0], ["heart"])
    with pytest.raises(TypeError, match="prompts"):
        lookup(views[0], "liver")


def test_ground_truth_voxels_are_the_masks_true_voxels(setup):
    scene = setup[-1]
    for p in range(len(scene.prompts)):
        mask = scene.gt_mask(p)
        voxels = scene.gt_voxels(p)
        assert voxels.dtype == torch.int64 and mask.any()
        assert torch.equal(voxels, torch.nonzero(mask.reshape(-1)).flatten())
        assert scene.gt_voxels(p) is voxels  # found once

"""`evaluate_primary` against `DigitalTwin.localize`, plain references and `fluorotwin.metrics`; the
single-image scores."""

import numpy as np
import pytest
import torch

from fluorotwin import metrics
from fluorotwin.boxes import Box3D
from fluorotwin.estimators import PAPER, Estimate, FusionConfig
from fluorotwin.evaluate import MODES, draw_subsets, evaluate_primary, single_image_stats
from fluorotwin.evaluate.scoring import _scores, _truth
from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import Reconstruction
from fluorotwin.twin import DigitalTwin
from fluorotwin.views import select_views
from tests.evaluate.conftest import CONFIGS, PROMPTS

ALL_CONFIGS = (*CONFIGS, FusionConfig("largest", component="largest", weight="score"),
               FusionConfig("consistent", rule="vote", quorum=0.6, component="consistent", trim=0.05),
               FusionConfig("pairwise", rule="mean", centroid="pairwise", box="window"))



def bilinear_border(image, u, v):
    """Plain bilinear sampling at continuous pixel (u, v), pixel centres at +0.5, edges replicated."""
    h, w = image.shape
    x = np.clip(u - 0.5, 0, w - 1)
    y = np.clip(v - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1])
            + fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def reference_mask(scene, subset, p, rule, quorum=0.5):
    """The fusion rules written out voxel by voxel with projection matrices (no Camera.project)."""
    grid = scene.grid
    x = grid.centers(dtype=torch.float64).reshape(-1, 3).numpy()
    xh = np.concatenate([x, np.ones((len(x), 1))], 1)
    k = np.zeros(len(x))
    m = np.zeros(len(x))
    prob_sum = np.zeros(len(x))
    for n, j in enumerate(subset):
        cam = scene.cameras[j]
        q = xh @ cam.projection_matrix.numpy().T
        h, w = cam.image_size
        with np.errstate(invalid="ignore", divide="ignore"):
            u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        seen = (q[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if n == 0:
            candidate = seen
        val = bilinear_border(scene.logits[j, p].astype(np.float64), np.nan_to_num(u), np.nan_to_num(v))
        k += seen & (val > 0)
        m += seen
        prob_sum += np.where(seen, 1 / (1 + np.exp(-val)), 0.0)
    keep = candidate & (k >= 2)
    if rule == "mean":
        keep &= prob_sum / np.maximum(m, 1) >= 0.5
    elif rule == "vote":
        keep &= k >= quorum * m
    return torch.from_numpy(keep.reshape(grid.shape))


REFERENCE_SUBSETS = [(1, 4, 6), (1, 0, 2, 5, 7)]


def twin_for(segmenter, scene, subset, config):
    """A twin given a subset's views as the protocol gives them: the others in reverse, the primary last."""
    twin = DigitalTwin(segmenter, grid=scene.grid, rule=config)
    for j in (*subset[:0:-1], subset[0]):
        twin.add(scene.views[j])
    return twin


@pytest.fixture(scope="module")
def primary1(setup):
    return evaluate_primary(setup[3], 1, REFERENCE_SUBSETS, CONFIGS, min_gt_voxels=1, min_pixels=1)


@pytest.mark.parametrize(("c", "rule", "quorum"), [(0, "paper", 0.5), (1, "mean", 0.5), (2, "vote", 1.0)])
def test_metrics_equal_those_of_a_plain_reference_fusion(setup, truths, primary1, c, rule, quorum):
    # The plain rules' reconstructions of the views the twin selects (`select_views`, written out here:
    # the paper's 30° rule), voxel by voxel, scored by `fluorotwin.metrics`.
    _, _, _, scene = setup
    out = primary1
    cam0 = scene.cameras[1]
    checked = 0
    for s, subset in enumerate(REFERENCE_SUBSETS):
        history = [scene.views[j] for j in (*subset[:0:-1], subset[0])]
        chosen = select_views(history, scene.views[subset[0]])
        selected = tuple(scene.view_ids.index(v.view_id) for v in chosen)
        assert out["views_used"][s, out["mode"][s, :, c] == 0, c].tolist() == [len(selected)] * int(
            (out["mode"][s, :, c] == 0).sum())
        for p, gt in enumerate(truths):
            got = out["metrics"][s, p, c]
            assert out["mode"][s, p, c] >= 0  # every prompt shows in every view here
            mask = reference_mask(scene, selected, p, rule, quorum)
            if not mask.any():
                assert MODES[out["mode"][s, p, c]] == "2d" and np.isnan(got[1:5]).all()
                continue
            assert MODES[out["mode"][s, p, c]] == "3d"
            rec = Reconstruction.from_mask(scene.grid, mask)
            error = metrics.mask_centroid_error(mask, gt, scene.grid, camera=cam0)
            box = metrics.bbox_precision_recall(rec.bbox, gt, scene.grid, definition="box", camera=cam0)
            vox = metrics.bbox_precision_recall(rec.bbox, gt, scene.grid, definition="voxel", camera=cam0)
            seen = metrics.restrict_to_view(gt, scene.grid, cam0)
            offset = metrics.mask_centroid(mask, scene.grid) - metrics.mask_centroid(seen, scene.grid)
            depth = abs(float(offset @ cam0.principal_axis))
            np.testing.assert_allclose(got, [error, *box, *vox, depth], rtol=1e-9, atol=1e-9)
            checked += 1
    # The twin dropped views < 30° from the ones it kept in the second subset (it fuses 3 of 5).
    assert out["views_used"][1, 0, c] == 3
    assert checked >= 4


def test_answers_are_the_twins_own_bit_for_bit_and_scored_as_metrics_does(setup, truths):
    # Every config (component selection, consensus weights with a trimmed box, the pairwise centroid with
    # its window box) on subsets drawn as the protocol draws them. `evaluate_primary` must record exactly
    # what `DigitalTwin.localize` returns for one prompt with the scene's own segmenter (the oracle, not
    # the stored logits) on the scene's grid (one prompt per subset and config, in turn), and score every
    # answer as the independent `fluorotwin.metrics` does.
    _, _, oracle, scene = setup
    primary = 2
    drawn = draw_subsets(len(scene.views), 40, (2, 5), seed=11, shows=scene.shows(1))[primary][:2]
    subsets = [(2, 0, 5, 7), *drawn]
    out = evaluate_primary(scene, primary, subsets, ALL_CONFIGS, min_gt_voxels=1, min_pixels=1)
    assert out["evaluated"].all() and (out["mode"] >= 0).all()
    np.testing.assert_array_equal(out["n_views"], [len(s) for s in subsets])
    modes = set()
    for s, subset in enumerate(subsets):
        for c, cfg in enumerate(ALL_CONFIGS):
            p = (s + c) % len(PROMPTS)
            loc = twin_for(oracle, scene, subset, cfg).localize(PROMPTS[p])
            modes.add(loc.mode)
            assert MODES[out["mode"][s, p, c]] == (loc.mode if loc.found else "empty")
            assert out["views_used"][s, p, c] == len(loc.views)
            if loc.mode != "3d":
                assert out["reasons"][out["reason"][s, p, c]] == loc.reason
            if loc.found:
                assert np.array_equal(out["centroid"][s, p, c], loc.centroid.numpy())
            if loc.bbox is not None:
                lo_hi = np.stack([loc.bbox.lo.numpy(), loc.bbox.hi.numpy()])
                assert np.array_equal(out["box"][s, p, c], lo_hi)
    assert "3d" in modes
    cam0 = scene.cameras[primary]
    checked = 0
    for s, p, c in zip(*np.nonzero(out["mode"] >= 0)):
        got = out["metrics"][s, p, c]
        if not np.isfinite(out["centroid"][s, p, c]).all():
            assert out["empty"][s, p, c] and np.isnan(got).all()
            continue
        centroid = torch.from_numpy(out["centroid"][s, p, c])
        seen = metrics.restrict_to_view(truths[p], scene.grid, cam0)
        truth = metrics.mask_centroid(seen, scene.grid)
        error = metrics.centroid_error(centroid, truth)
        depth = abs(float((centroid - truth) @ cam0.principal_axis))
        if np.isnan(out["box"][s, p, c]).all():
            assert MODES[out["mode"][s, p, c]] == "2d" and np.isnan(got[1:5]).all()
            np.testing.assert_allclose(got[[0, 5]], [error, depth], rtol=1e-9)
            continue
        box = Box3D(*torch.from_numpy(out["box"][s, p, c]))
        pr_box = metrics.bbox_precision_recall(box, truths[p], scene.grid, definition="box", camera=cam0)
        pr_vox = metrics.bbox_precision_recall(box, truths[p], scene.grid, definition="voxel", camera=cam0)
        np.testing.assert_allclose(got, [error, *pr_box, *pr_vox, depth], rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked >= 30
    # The configs must differ somewhere, or the comparison above could not tell them apart.
    finite = np.isfinite(out["metrics"][..., 0])
    assert len({out["metrics"][..., c, :][finite[..., c]].tobytes() for c in range(len(ALL_CONFIGS))}) > 3


def test_without_a_second_view_30_degrees_away_the_twin_answers_in_2d(setup):
    # Views 1 and 0 are 22° apart: the twin keeps the current view alone and answers from its image (a
    # centroid at the isocentre's depth, no box), saying why. Views 1 and 3 (37°) are fused.
    _, _, _, scene = setup
    out = evaluate_primary(scene, 1, [(1, 0), (1, 3)], (PAPER,), min_gt_voxels=1, min_pixels=1)
    assert (out["mode"][0, :, 0] == MODES.index("2d")).all()
    reasons = {out["reasons"][k] for k in out["reason"][0, :, 0]}
    assert reasons == {"no second view >= 30° from the current one"}
    assert np.isfinite(out["metrics"][0, :, 0, [0, 5]]).all() and np.isnan(out["metrics"][0, :, 0, 1:5]).all()
    assert np.isnan(out["box"][0, :, 0]).all() and (out["views_used"][0, :, 0] == 1).all()
    assert (out["mode"][1, :, 0] == MODES.index("3d")).all() and (out["views_used"][1, :, 0] == 2).all()
    assert (out["reason"][1] == -1).all() and np.isfinite(out["metrics"][1, :, 0]).all()
    with pytest.raises(ValueError, match="starting with primary = 1"):
        evaluate_primary(scene, 1, [(2, 1)], (PAPER,))
    with pytest.raises(ValueError, match="twin_options: 'rule' is set by the protocol"):
        evaluate_primary(scene, 1, [(1, 3)], (PAPER,), twin_options={"rule": "mean"})


def test_evaluated_prompts_are_those_with_enough_truth_in_the_primary_view(setup, truths):
    _, _, _, scene = setup
    cam = scene.cameras[1]
    counts = np.array([int(metrics.restrict_to_view(t, scene.grid, cam).sum()) for t in truths])
    threshold = int(np.sort(counts)[1])
    out = evaluate_primary(scene, 1, [(1, 4)], CONFIGS, min_gt_voxels=threshold, min_pixels=1)
    np.testing.assert_array_equal(out["evaluated"], counts >= threshold)
    assert not out["evaluated"].all()
    skipped = ~out["evaluated"]
    assert np.isnan(out["metrics"][:, skipped]).all() and not out["empty"][:, skipped].any()
    assert (out["mode"][:, skipped] == -1).all() and (out["mode"][:, ~skipped] >= 0).all()


def test_a_prompt_is_evaluated_on_a_subset_only_where_every_view_shows_it(setup):
    # "Images with common structures": the projected ground truth, counted here from the oracle's own
    # masks, must have >= min_pixels pixels in every view of the subset.
    _, views, oracle, scene = setup
    counts = np.array([[int(oracle.ground_truth(v, p, (32, 32)).sum()) for p in PROMPTS] for v in views])
    np.testing.assert_array_equal(scene.truth_pixels, counts)
    min_pixels = int(np.median(counts[counts > 0]))
    subsets = [(1, 0, 3), (1, 4, 6), (1, 2, 5, 7), (1, 6)]
    out = evaluate_primary(scene, 1, subsets, (PAPER,), min_gt_voxels=1, min_pixels=min_pixels)
    expected = np.stack([(counts[list(s)] >= min_pixels).all(0) for s in subsets]) & out["evaluated"]
    assert expected.any() and not expected.all()
    np.testing.assert_array_equal(out["mode"][..., 0] >= 0, expected)


def test_no_positive_voxel_gives_empty_results_for_every_config(setup):
    from dataclasses import replace

    _, _, _, scene = setup
    negative = replace(scene, logits=np.full_like(scene.logits, -5.0))
    out = evaluate_primary(negative, 1, [(1, 3), (1, 2, 4)], CONFIGS, min_gt_voxels=1, min_pixels=1)
    tried = out["mode"] >= 0
    assert tried.sum() >= 6 and out["empty"][tried].all()
    assert np.isnan(out["metrics"]).all() and np.isnan(out["centroid"]).all()


def test_a_box_without_voxel_centres_has_no_voxel_precision():
    # A 1 mm-thick box lying between voxel centres (3 mm grid, centres at 0, 3, 6, ...): the box-to-box
    # numbers are defined, the voxel-wise precision 0/0 is NaN (as metrics.bbox_precision_recall says).
    grid = VoxelGrid((4, 4, 4), torch.diag(torch.tensor([3.0, 3.0, 3.0, 1.0], dtype=torch.float64)))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[1:3, 1, 1] = True  # voxel faces: [1.5, 7.5] x [1.5, 4.5] x [1.5, 4.5]
    truth = _truth(torch.nonzero(mask.reshape(-1)).flatten(), grid)
    thin = Box3D(torch.tensor([4.0, 1.5, 1.5], dtype=torch.float64),
                 torch.tensor([5.0, 4.5, 4.5], dtype=torch.float64))
    est = Estimate(None, torch.tensor([4.5, 3.0, 3.0], dtype=torch.float64), thin)
    got = _scores(est.centroid, est.bbox, truth, np.zeros(3), np.full(3, 3.0), grid.shape,
                  torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    np.testing.assert_allclose(got[[0, 1, 2, 4, 5]], [0.0, 1.0, 1.0 / 6.0, 0.0, 0.0])
    assert np.isnan(got[3])


def _random_blob(rng, shape):
    """A random bool volume: a random sub-box, each voxel in it kept with probability 0.4."""
    lo = rng.integers(0, np.array(shape) // 2)
    hi = lo + rng.integers(1, np.array(shape) - lo + 1)
    mask = np.zeros(shape, dtype=bool)
    inner = tuple(slice(a, b) for a, b in zip(lo, hi))
    mask[inner] = rng.random(hi - lo) < 0.4
    mask[tuple(lo)] = True  # never empty
    return torch.from_numpy(mask)


def test_the_fast_scores_equal_fluorotwin_metrics_bit_for_bit():
    # The evaluation's one re-implementation (the voxel-wise box count by summed-volume table) and the
    # rest of `_scores` against `fluorotwin.metrics` on random anisotropic grids, masks and boxes: boxes
    # of whole voxels (faces on half-voxels), arbitrary boxes reaching past the grid, boxes outside it and
    # an empty (flat) box. Every other grid has index axes against their world axes (negative spacing,
    # e.g. a RAS-ordered NIfTI). Equality is exact (NaN where metrics gives NaN).
    rng = np.random.default_rng(7)
    checked = 0
    for trial in range(16):
        shape = tuple(int(n) for n in rng.integers(3, 14, 3))
        spacing = rng.uniform(0.5, 4.0, 3) * (rng.choice([-1.0, 1.0], 3) if trial % 2 else 1.0)
        origin = rng.uniform(-50.0, 50.0, 3)
        world_from_index = torch.eye(4, dtype=torch.float64)
        world_from_index[:3, :3] = torch.diag(torch.from_numpy(spacing))
        world_from_index[:3, 3] = torch.from_numpy(origin)
        grid = VoxelGrid(shape, world_from_index)
        mask = _random_blob(rng, shape)
        truth = _truth(torch.nonzero(mask.reshape(-1)).flatten(), grid)
        axis = torch.from_numpy(rng.normal(size=3))
        axis = axis / torch.linalg.norm(axis)
        extent = np.array(shape) * spacing
        boxes = []
        for _ in range(10):
            a, b = np.sort(rng.integers(-1, np.array(shape) + 1, (2, 3)), 0)
            boxes.append((origin + (a - 0.5) * spacing, origin + (b + 0.5) * spacing))  # whole voxels
            lo = origin + rng.uniform(-0.3, 1.0, 3) * extent
            boxes.append((lo, lo + rng.uniform(0.0, 0.8, 3) * extent))  # anywhere, any size
        boxes.append((origin - 10 * extent, origin - 9 * extent))  # outside the grid
        half_side = np.array([1.0, 0.0, 1.0])
        boxes.append((origin + extent / 2 - half_side, origin + extent / 2 + half_side))  # a zero side
        for p, q in boxes:
            # Corners ordered per axis (a negative spacing swaps them); a zero side stays flat.
            lo, hi = np.minimum(p, q), np.maximum(p, q)
            box = Box3D(torch.from_numpy(lo), torch.from_numpy(hi))
            centroid = torch.from_numpy(origin + rng.uniform(0, 1, 3) * extent)
            got = _scores(centroid, box, truth, origin, spacing, shape, axis)
            target = metrics.mask_centroid(mask, grid)
            expected = [metrics.centroid_error(centroid, target),
                        *metrics.bbox_precision_recall(box, mask, grid, definition="box"),
                        *metrics.bbox_precision_recall(box, mask, grid, definition="voxel"),
                        abs(float((centroid - target) @ axis))]
            np.testing.assert_array_equal(got, expected)
            checked += np.isfinite(got).all()
    assert checked > 130  # most boxes give six defined numbers, so the comparison is not of NaNs


def test_single_image_scores_are_dice_and_weighted_centroid_distances(setup):
    # DICE and the 2D centroid error written out in numpy: the logits' centroid weighted by the sigmoid
    # of the positive logits, the ground truth's the plain mean of its pixel centres (weights 1).
    _, views, oracle, scene = setup
    pixel_mm = [0.5 + 0.1 * v for v in range(len(views))]
    got = single_image_stats(scene, pixel_mm)
    assert list(got) == PROMPTS
    size = tuple(scene.logits.shape[-2:])
    for p, prompt in enumerate(PROMPTS):
        dice, err = [], []
        for v, view in enumerate(views):
            truth = oracle.ground_truth(view, prompt, size)
            if not truth.any():
                continue
            logits = scene.logits[v, p].astype(np.float64)
            positive = logits > 0
            dice.append(2 * (positive & truth).sum() / (positive.sum() + truth.sum()))
            rows, cols = np.nonzero(truth)
            c_true = np.array([cols.mean(), rows.mean()]) + 0.5
            weight = np.where(positive, 1 / (1 + np.exp(-logits)), 0.0)
            if weight.sum() == 0:
                err.append(np.nan)
                continue
            r, c = np.indices(weight.shape) + 0.5
            c_pred = np.array([(weight * c).sum(), (weight * r).sum()]) / weight.sum()
            err.append(np.linalg.norm(c_pred - c_true) * pixel_mm[v])
        assert len(dice) >= 3
        np.testing.assert_allclose(got[prompt]["dice"], dice, rtol=1e-12)
        np.testing.assert_allclose(got[prompt]["centroid_error_2d"], err, rtol=1e-9, atol=1e-9)

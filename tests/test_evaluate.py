"""The evaluation's scores against plain references and `fluorotwin.metrics`; determinism and executors."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fluorotwin import metrics
from fluorotwin.backproject import backproject
from fluorotwin.estimators import PAPER, FusionConfig, postprocess
from fluorotwin.evaluate import build_scene, draw_subsets, evaluate_primary, paper_protocol
from fluorotwin.reconstruction import Reconstruction
from fluorotwin.segment import OracleSegmenter
from tests.segment.spheres import GridSpheres, make_views

PROMPTS = ["liver", "lower lumbar vertebrae", "L4"]
CONFIGS = (PAPER, FusionConfig("mean", rule="mean"), FusionConfig("vote1", rule="vote", quorum=1.0),
           FusionConfig("cons", weight="consensus", gamma=2.0, trim=0.1))
ALL_CONFIGS = (*CONFIGS, FusionConfig("largest", component="largest", weight="score"),
               FusionConfig("consistent", rule="vote", quorum=0.6, component="consistent", trim=0.05),
               FusionConfig("pairwise", rule="mean", centroid="pairwise", box="window"))


@pytest.fixture(scope="module")
def setup():
    phantom = GridSpheres(spacing=6.0, extent=240.0)
    views = make_views(8, 48)
    oracle = OracleSegmenter(phantom, severity=0.8, seed=2, output_size=(32, 32))
    scene = build_scene(phantom, views, PROMPTS, oracle)
    return phantom, views, oracle, scene


@pytest.fixture(scope="module")
def truths(setup):
    return [setup[0].mask(p) for p in PROMPTS]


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


REFERENCE_SUBSETS = [(1, 4, 6), (1, 0, 2, 5, 7)]


@pytest.fixture(scope="module")
def primary1(setup):
    return evaluate_primary(setup[3], 1, REFERENCE_SUBSETS, CONFIGS, min_gt_voxels=1)


@pytest.mark.parametrize(("c", "rule", "quorum"), [(0, "paper", 0.5), (1, "mean", 0.5), (2, "vote", 1.0)])
def test_metrics_equal_those_of_a_plain_reference_fusion(setup, truths, primary1, c, rule, quorum):
    # The plain rules' reconstructions, written out voxel by voxel, scored by `fluorotwin.metrics`.
    _, _, _, scene = setup
    subsets = REFERENCE_SUBSETS
    out = primary1
    cam0 = scene.cameras[1]
    checked = 0
    for s, subset in enumerate(subsets):
        for p, gt in enumerate(truths):
            mask = reference_mask(scene, subset, p, rule, quorum)
            got = out["metrics"][s, p, c]
            if not mask.any():
                assert out["empty"][s, p, c]
                continue
            rec = Reconstruction.from_mask(scene.grid, mask)
            error = metrics.mask_centroid_error(mask, gt, scene.grid, camera=cam0)
            box = metrics.bbox_precision_recall(rec.bbox, gt, scene.grid, definition="box", camera=cam0)
            vox = metrics.bbox_precision_recall(rec.bbox, gt, scene.grid, definition="voxel", camera=cam0)
            seen = metrics.restrict_to_view(gt, scene.grid, cam0)
            offset = metrics.mask_centroid(mask, scene.grid) - metrics.mask_centroid(seen, scene.grid)
            depth = abs(float(offset @ cam0.principal_axis))
            np.testing.assert_allclose(got, [error, *box, *vox, depth], rtol=1e-9, atol=1e-9)
            checked += 1
    assert checked >= 4


def test_metrics_equal_fluorotwin_metrics_of_the_twins_estimates(setup, truths):
    # Every config, including component selection, consensus weights with a trimmed box and the pairwise
    # centroid with its window box, through `backproject` + `postprocess`, scored by the independent
    # implementations of `metrics`.
    _, _, _, scene = setup
    primary = 2
    subsets = [(2, 0, 5, 7), (2, 6)]
    out = evaluate_primary(scene, primary, subsets, ALL_CONFIGS, min_gt_voxels=1)
    assert out["evaluated"].all()
    np.testing.assert_array_equal(out["n_views"], [4, 2])
    cam0 = scene.cameras[primary]
    checked = 0
    for s, subset in enumerate(subsets):
        logits = [torch.from_numpy(scene.logits[j].astype(np.float32)) for j in subset]
        cameras = [scene.cameras[j] for j in subset]
        for c, cfg in enumerate(ALL_CONFIGS):
            recs = backproject(logits, cameras, scene.grid, rule=cfg.rule, quorum=cfg.quorum,
                               min_views=cfg.min_views)
            for p, rec in enumerate(recs):
                est = postprocess(rec, cfg, [lg[p] for lg in logits], cameras, scene.isocenter(primary))
                if est.centroid is None:
                    assert out["empty"][s, p, c] and np.isnan(out["metrics"][s, p, c]).all()
                    continue
                seen = metrics.restrict_to_view(truths[p], scene.grid, cam0)
                truth = metrics.mask_centroid(seen, scene.grid)
                error = metrics.centroid_error(est.centroid, truth)
                box = metrics.bbox_precision_recall(est.bbox, truths[p], scene.grid, definition="box",
                                                    camera=cam0)
                vox = metrics.bbox_precision_recall(est.bbox, truths[p], scene.grid, definition="voxel",
                                                    camera=cam0)
                assert not out["empty"][s, p, c]
                depth = abs(float((est.centroid - truth) @ cam0.principal_axis))
                np.testing.assert_allclose(out["metrics"][s, p, c], [error, *box, *vox, depth], rtol=1e-9,
                                           atol=1e-9)
                checked += 1
    assert checked >= 20
    # The configs must differ somewhere, or the comparison above could not tell them apart.
    finite = np.isfinite(out["metrics"][..., 0])
    assert len({out["metrics"][..., c, :][finite[..., c]].tobytes() for c in range(len(ALL_CONFIGS))}) > 3


def test_fewer_views_than_min_views_is_empty_and_subsets_start_with_the_primary(setup):
    _, _, _, scene = setup
    three = FusionConfig("three", min_views=3)
    out = evaluate_primary(scene, 1, [(1, 3), (1, 0, 2, 5, 7)], (PAPER, three), min_gt_voxels=1)
    assert out["empty"][0, :, 1].all() and np.isnan(out["metrics"][0, :, 1]).all()
    assert np.isfinite(out["metrics"][0, :, 0, 0]).any()
    assert np.isfinite(out["metrics"][1, :, 1, 0]).any()
    with pytest.raises(ValueError, match="starting with primary = 1"):
        evaluate_primary(scene, 1, [(2, 1)], (PAPER,))


def test_evaluated_prompts_are_those_with_enough_truth_in_the_primary_view(setup, truths):
    _, _, _, scene = setup
    cam = scene.cameras[1]
    counts = np.array([int(metrics.restrict_to_view(t, scene.grid, cam).sum()) for t in truths])
    threshold = int(np.sort(counts)[1])
    out = evaluate_primary(scene, 1, [(1, 4)], CONFIGS, min_gt_voxels=threshold)
    np.testing.assert_array_equal(out["evaluated"], counts >= threshold)
    assert not out["evaluated"].all()
    skipped = ~out["evaluated"]
    assert np.isnan(out["metrics"][:, skipped]).all() and not out["empty"][:, skipped].any()


def test_protocol_deterministic_whatever_the_executor(setup):
    phantom, views, _, _ = setup
    kwargs = dict(views=[views], total_subsets=40, configs=CONFIGS, severity=0.8, logits_size=32, seed=5,
                  progress=False, min_dice=0.0)
    progress = []
    with ThreadPoolExecutor(1) as pool:
        one = paper_protocol([phantom], PROMPTS, executor=pool,
                             **{**kwargs, "progress": lambda d, t: progress.append((d, t))})
    two = paper_protocol([phantom], PROMPTS, max_workers=2, **kwargs)
    assert one.n_subsets == two.n_subsets == 40
    np.testing.assert_array_equal(one.metrics, two.metrics)
    table = two.table("paper")
    assert set(table) <= set(PROMPTS) and table
    row = table["liver"]
    c = 0
    vals = two.metrics[:, 0, c, 0]
    assert row["centroid_error"][0] == pytest.approx(np.nanmean(vals))
    assert row["n"] == int(np.isfinite(vals).sum())
    summary = two.summary("cons", common=["paper", "cons"])
    assert summary["prompts"] == len(table)
    single = two.single_image()
    assert 0 < single["liver"][0] < 1
    tasks = progress[-1][1]
    assert progress == [(d, tasks) for d in range(1, tasks + 1)] and tasks == len(views)


def test_protocol_on_a_local_dask_cluster(setup):
    distributed = pytest.importorskip("dask.distributed")
    phantom, views, _, _ = setup
    kwargs = dict(views=[views], total_subsets=16, configs=CONFIGS[:2], severity=0.8, logits_size=32, seed=1,
                  progress=False, min_dice=0.0)
    reference = paper_protocol([phantom], PROMPTS, executor=ThreadPoolExecutor(1), **kwargs)
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
    with cluster, distributed.Client(cluster) as client:
        result = paper_protocol([phantom], PROMPTS, executor=client.get_executor(), **kwargs)
    np.testing.assert_array_equal(reference.metrics, result.metrics)


def test_protocol_errors(setup):
    phantom, views, _, _ = setup
    with pytest.raises(ValueError, match="phantoms"):
        paper_protocol([], PROMPTS)
    with pytest.raises(ValueError, match="unique names"):
        paper_protocol([phantom], PROMPTS, views=[views], configs=(PAPER, PAPER))
    with pytest.raises(ValueError, match="one sequence of views per phantom"):
        paper_protocol([phantom], PROMPTS, views=[views, views])


def test_no_positive_voxel_gives_empty_results_for_every_config(setup):
    from dataclasses import replace

    _, _, _, scene = setup
    negative = replace(scene, logits=np.full_like(scene.logits, -5.0))
    out = evaluate_primary(negative, 1, [(1, 3), (1, 2, 4)], CONFIGS, min_gt_voxels=1)
    assert out["empty"][:, out["evaluated"]].all()
    assert np.isnan(out["metrics"]).all()


def test_own_process_pool_after_numba_ran_its_openmp_threads_here(setup):
    # GNU OpenMP aborts a worker forked from a process that has used it; the protocol's own pool must then
    # start its workers clean. Last in the file: from here on this process has OpenMP threads.
    numba = pytest.importorskip("numba")
    from fluorotwin import evaluate
    from fluorotwin.grid import VoxelGrid

    phantom, views, _, _ = setup
    grid = VoxelGrid.covering([-120.0] * 3, [120.0] * 3, 3.0)  # enough voxels for the parallel kernel
    backproject([torch.full((2, 48, 48), 5.0)] * 2, [v.camera for v in views[:2]], grid)
    assert evaluate._numba_threads_started()
    if numba.threading_layer() != "omp":
        pytest.skip(f"numba's threading layer here is {numba.threading_layer()!r}, not GNU OpenMP")
    kwargs = dict(views=[views], total_subsets=8, configs=CONFIGS[:2], severity=0.8, logits_size=32, seed=4,
                  progress=False, min_dice=0.0)
    reference = paper_protocol([phantom], PROMPTS, executor=ThreadPoolExecutor(1), **kwargs)
    result = paper_protocol([phantom], PROMPTS, max_workers=2, **kwargs)
    np.testing.assert_array_equal(reference.metrics, result.metrics)


def test_a_box_without_voxel_centres_has_no_voxel_precision():
    # A 1 mm-thick box lying between voxel centres (3 mm grid, centres at 0, 3, 6, ...): the box-to-box
    # numbers are defined, the voxel-wise precision 0/0 is NaN (as metrics.bbox_precision_recall says).
    from fluorotwin.estimators import Estimate
    from fluorotwin.evaluate import _scores, _summed_volume, _Truth
    from fluorotwin.reconstruction import Box3D

    ijk = np.array([[1, 1, 1], [2, 1, 1]])
    origin, spacing, shape = np.zeros(3), np.full(3, 3.0), (4, 4, 4)
    truth = _Truth(np.array([4.5, 3.0, 3.0]), np.array([1.5, 1.5, 1.5]), np.array([7.5, 4.5, 4.5]), 2,
                   *_summed_volume(ijk))
    thin = Box3D(torch.tensor([4.0, 1.5, 1.5], dtype=torch.float64),
                 torch.tensor([5.0, 4.5, 4.5], dtype=torch.float64))
    est = Estimate(None, torch.tensor([4.5, 3.0, 3.0], dtype=torch.float64), thin)
    got = _scores(est, truth, origin, spacing, shape, np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(got[[0, 1, 2, 4, 5]], [0.0, 1.0, 1.0 / 6.0, 0.0, 0.0])
    assert np.isnan(got[3])

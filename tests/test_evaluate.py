"""The evaluation's fast fusion against a plain reference, and the protocol's determinism and executors."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fluorotwin import metrics
from fluorotwin.backproject import backproject
from fluorotwin.evaluate import build_scene, draw_subsets, evaluate_primary, paper_protocol
from fluorotwin.reconstruction import Reconstruction
from fluorotwin.segment import OracleSegmenter
from fluorotwin.twin import PAPER, FusionConfig, postprocess
from tests.segment.spheres import GridSpheres, make_views

PROMPTS = ["liver", "lower lumbar vertebrae", "L4"]
CONFIGS = (PAPER, FusionConfig("mean", rule="mean"), FusionConfig("vote1", rule="vote", quorum=1.0),
           FusionConfig("cons", weight="consensus", gamma=2.0, trim=0.1))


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


@pytest.mark.parametrize(("c", "rule", "quorum"), [(0, "paper", 0.5), (1, "mean", 0.5), (2, "vote", 1.0)])
def test_fast_fusion_matches_a_plain_reference(setup, truths, c, rule, quorum):
    _, _, _, scene = setup
    subsets = [(1, 4, 6), (1, 0, 2, 5, 7)]
    out = evaluate_primary(scene, 1, subsets, CONFIGS, min_gt_voxels=1)
    cam0 = scene.cameras[1]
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
            np.testing.assert_allclose(got, [error, *box, *vox], rtol=1e-9, atol=1e-9)


def test_fast_fusion_matches_backproject_and_twin_postprocess(setup, truths):
    _, _, _, scene = setup
    subset = (2, 0, 5, 7)
    out = evaluate_primary(scene, 2, [subset], CONFIGS, min_gt_voxels=1)
    logits = [torch.from_numpy(scene.logits[j].astype(np.float32)) for j in subset]
    cameras = [scene.cameras[j] for j in subset]
    for c in (0, 3):
        cfg = CONFIGS[c]
        recs = backproject(logits, cameras, scene.grid, rule=cfg.rule, quorum=cfg.quorum)
        for p, rec in enumerate(recs):
            est = postprocess(rec, cfg, [lg[p] for lg in logits], cameras)
            gt_mask = truths[p]
            restricted = metrics.restrict_to_view(gt_mask, scene.grid, cameras[0])
            truth = metrics.mask_centroid(restricted, scene.grid)
            error = float(torch.linalg.norm(est.centroid - truth))
            box = metrics.bbox_precision_recall(est.bbox, gt_mask, scene.grid, definition="box",
                                                camera=cameras[0])
            np.testing.assert_allclose(out["metrics"][0, p, c, :3], [error, *box], rtol=1e-6, atol=1e-6)


def test_protocol_deterministic_whatever_the_executor(setup):
    phantom, views, _, _ = setup
    kwargs = dict(views=[views], total_subsets=40, configs=CONFIGS, severity=0.8, logits_size=32, seed=5,
                  progress=False, min_dice=0.0)
    with ThreadPoolExecutor(1) as pool:
        one = paper_protocol([phantom], PROMPTS, executor=pool, **kwargs)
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
    progress = []
    paper_protocol([phantom], PROMPTS, executor=ThreadPoolExecutor(2), **{**kwargs, "progress": None} |
                   {"progress": lambda d, t: progress.append((d, t))})
    assert progress[-1][0] == progress[-1][1]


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

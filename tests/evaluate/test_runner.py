"""`paper_protocol`: determinism whatever the executor, its own process pool, and its argument errors."""

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fluorotwin.backproject import backproject
from fluorotwin.estimators import PAPER
from fluorotwin.evaluate import MODES, paper_protocol
from fluorotwin.segment import OracleSegmenter
from fluorotwin.twin import DigitalTwin
from tests.evaluate.conftest import CONFIGS, PROMPTS

ARRAYS = ("metrics", "empty", "mode", "reason", "centroids", "boxes", "views_used", "n_views", "phantom")


def assert_same_results(a, b):
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.reasons == b.reasons and a.subsets == b.subsets


@pytest.mark.slow  # process pools start workers that import torch
def test_protocol_deterministic_whatever_the_executor(setup):
    # In this process, one worker process and two: the same answers, bit for bit.
    phantom, views, _, _ = setup
    kwargs = dict(views=[views], total_subsets=16, configs=CONFIGS, severity=0.8, logits_size=32, seed=5,
                  progress=False, min_dice=0.0, min_pixels=1)
    progress = []
    with ThreadPoolExecutor(1) as pool:
        here = paper_protocol([phantom], PROMPTS, executor=pool,
                              **{**kwargs, "progress": lambda d, t: progress.append((d, t))})
    one = paper_protocol([phantom], PROMPTS, max_workers=1, **kwargs)
    two = paper_protocol([phantom], PROMPTS, max_workers=2, **kwargs)
    assert here.n_subsets == one.n_subsets == two.n_subsets == 16
    assert_same_results(here, one)
    assert_same_results(one, two)
    assert (two.mode == MODES.index("3d")).any()
    table = two.table("paper")
    assert set(table) <= set(PROMPTS) and table
    row = table["liver"]
    c = 0
    vals = two.metrics[:, 0, c, 0]
    assert row["centroid_error"][0] == pytest.approx(np.nanmean(vals))
    assert row["n"] == int(np.isfinite(vals).sum())
    assert sum(row["modes"].values()) == int((two.mode[:, 0, c] >= 0).sum())
    summary = two.summary("cons", common=["paper", "cons"])
    assert summary["prompts"] == len(table)
    single = two.single_image()
    assert 0 < single["liver"][0] < 1
    tasks = progress[-1][1]
    # One task per run of consecutive primary views, 4 per worker (here max_workers = the CPU count).
    assert progress == [(d, tasks) for d in range(1, tasks + 1)]
    assert tasks == min(len(views), 4 * (os.cpu_count() or 1))


@pytest.fixture(scope="module")
def small(setup):
    """A small protocol run in this process; prompts count as shown from 40 pixels (of 32²) on."""
    phantom, views, _, _ = setup
    return paper_protocol([phantom], PROMPTS, views=[views], total_subsets=10, configs=CONFIGS[:2],
                          severity=0.8, logits_size=32, seed=3, progress=False, min_dice=0.0, min_pixels=40,
                          executor=ThreadPoolExecutor(1))


def test_protocol_answers_are_those_of_localize_on_sampled_subsets(setup, small):
    # The protocol's recorded centroids and boxes are what `DigitalTwin.localize` returns, bit for bit,
    # for a user's twin with the same oracle, the subset's views and the phantom's grid.
    phantom, views, _, _ = setup
    result = small
    oracle = OracleSegmenter(phantom, 0.0, 3, output_size=(32, 32)).with_severity(0.8)
    evaluated = np.argwhere(result.mode >= 0)
    picked = evaluated[np.random.default_rng(0).choice(len(evaluated), 6, replace=False)]
    modes = set()
    for s, p, c in picked:
        subset = result.subsets[s]
        assert result.phantom[s] == 0 and result.n_views[s] == len(subset)
        twin = DigitalTwin(oracle, grid=phantom.grid, rule=result.configs[c])
        for j in (*subset[:0:-1], subset[0]):
            twin.add(views[j])
        loc = twin.localize(result.prompts[p])
        modes.add(loc.mode)
        assert MODES[result.mode[s, p, c]] == (loc.mode if loc.found else "empty")
        assert np.array_equal(result.centroids[s, p, c], loc.centroid.numpy())
        if loc.bbox is not None:
            assert np.array_equal(result.boxes[s, p, c], np.stack([loc.bbox.lo.numpy(), loc.bbox.hi.numpy()]))
        else:
            assert result.reasons[result.reason[s, p, c]] == loc.reason
    assert "3d" in modes


def test_subsets_are_images_with_a_common_structure(setup, small):
    _, views, oracle, _ = setup
    result = small
    shows = np.array([[int(oracle.ground_truth(v, p, (32, 32)).sum()) >= 40 for p in PROMPTS] for v in views])
    assert len(result.subsets) == result.n_subsets > 0
    for s, subset in enumerate(result.subsets):
        common = shows[list(subset)].all(0)
        assert common.any()
        # Evaluated exactly where every image shows the prompt (and the primary sees its voxels).
        assert not (result.mode[s, :, 0] >= 0)[~common].any()
    assert (~shows).any()  # the rule excluded some (view, prompt) pairs
    assert result.timings["scenes_cpu"] > 0 and result.timings["evaluation_cpu"] > 0


@pytest.mark.slow  # process pools start workers that import torch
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


@pytest.mark.slow  # process pools start workers that import torch
def test_own_process_pool_after_numba_ran_its_openmp_threads_here(setup):
    # GNU OpenMP aborts a worker forked from a process that has used it; the protocol's own pool must then
    # start its workers clean. Last in the file: from here on this process has OpenMP threads.
    numba = pytest.importorskip("numba")
    from fluorotwin.evaluate import runner
    from fluorotwin.grid import VoxelGrid

    phantom, views, _, _ = setup
    grid = VoxelGrid.covering([-120.0] * 3, [120.0] * 3, 3.0)  # enough voxels for the parallel kernel
    backproject([torch.full((2, 48, 48), 5.0)] * 2, [v.camera for v in views[:2]], grid)
    assert runner._numba_threads_started()
    if numba.threading_layer() != "omp":
        pytest.skip(f"numba's threading layer here is {numba.threading_layer()!r}, not GNU OpenMP")
    kwargs = dict(views=[views], total_subsets=8, configs=CONFIGS[:2], severity=0.8, logits_size=32, seed=4,
                  progress=False, min_dice=0.0)
    reference = paper_protocol([phantom], PROMPTS, executor=ThreadPoolExecutor(1), **kwargs)
    result = paper_protocol([phantom], PROMPTS, max_workers=2, **kwargs)
    assert_same_results(reference, result)


def test_result_tables_average_the_finite_scores_and_select_keeps_subsets():
    from fluorotwin.estimators import FusionConfig
    from fluorotwin.evaluate import METRIC_NAMES, ProtocolResult

    other = FusionConfig("other", rule="mean")
    metrics = np.full((4, 2, 2, len(METRIC_NAMES)), np.nan)
    metrics[:, 0, 0, 0] = [10.0, 20.0, np.nan, 40.0]  # prompt "a", config paper: one empty subset
    metrics[:, 0, 1, 0] = [12.0, np.nan, np.nan, 44.0]
    metrics[:, 1, 0, 0] = [5.0, np.nan, np.nan, np.nan]  # prompt "b": evaluated once
    empty = np.zeros((4, 2, 2), dtype=bool)
    empty[2, 0, 0] = True
    result = ProtocolResult(("a", "b"), (PAPER, other), metrics, empty, np.array([2, 3, 2, 3]),
                            np.array([0, 0, 1, 1]), {})
    table = result.table("paper")
    assert table["a"]["centroid_error"] == (pytest.approx(70 / 3), pytest.approx(np.std([10, 20, 40])))
    assert table["a"]["n"] == 3 and table["a"]["empty"] == pytest.approx(1 / 4)
    assert result.table("paper", common=["paper", "other"])["a"]["centroid_error"][0] == 25.0  # 10, 40
    assert result.summary("paper")["centroid_error"] == (pytest.approx((70 / 3 + 5) / 2),
                                                        pytest.approx(abs(70 / 3 - 5) / 2))
    part = result.select(result.phantom == 1)
    assert part.n_subsets == 2 and part.table("paper")["a"]["centroid_error"][0] == 40.0
    np.testing.assert_array_equal(part.n_views, [2, 3])
    with pytest.raises(ValueError, match=r"keep: expected a \(4,\) bool array"):
        result.select(np.array([0, 1]))
    with pytest.raises(KeyError, match="'best' was not evaluated"):
        result.table("best")


def test_mode_counts_say_how_often_each_mode_occurs_and_why():
    from fluorotwin.evaluate import METRIC_NAMES, ProtocolResult

    metrics = np.full((4, 1, 1, len(METRIC_NAMES)), np.nan)
    metrics[:3, 0, 0, 0] = [10.0, 30.0, 50.0]
    mode = np.array([0, 1, 1, 2], dtype=np.int8).reshape(4, 1, 1)  # 3d, 2d, 2d, empty
    reason = np.array([-1, 1, 0, 0], dtype=np.int16).reshape(4, 1, 1)
    reasons = ("the 3D reconstruction is empty", "no second view >= 30° from the current one")
    result = ProtocolResult(("a",), (PAPER,), metrics, mode == 2, np.full(4, 2), np.zeros(4, int), {},
                            mode=mode, reason=reason, reasons=reasons)
    assert result.mode_counts("paper") == [("3d", "", 1), ("2d", reasons[0], 1), ("2d", reasons[1], 1),
                                           ("empty", reasons[0], 1)]
    row = result.table("paper")["a"]
    assert row["modes"] == {"3d": 1, "2d": 2, "empty": 1} and row["n"] == 3
    assert row["2d"] == 0.5 and row["empty"] == 0.25 and row["centroid_error"][0] == 30.0
    assert result.summary("paper")["modes"] == {"3d": 1, "2d": 2, "empty": 1}
    kept = result.select(np.array([True, False, True, True]))
    assert kept.mode_counts("paper") == [("3d", "", 1), ("2d", reasons[0], 1), ("empty", reasons[0], 1)]
    assert result.to_dict()["mode_counts"]["paper"][0] == {"mode": "3d", "reason": "", "evaluations": 1}

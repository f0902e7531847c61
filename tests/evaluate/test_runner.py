"""`paper_protocol`: determinism whatever the executor, its own process pool, and its argument errors."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fluorotwin.backproject import backproject
from fluorotwin.estimators import PAPER
from fluorotwin.evaluate import paper_protocol
from tests.evaluate.conftest import CONFIGS, PROMPTS


@pytest.mark.slow  # process pools start workers that import torch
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
    np.testing.assert_array_equal(reference.metrics, result.metrics)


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

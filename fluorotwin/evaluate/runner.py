"""Running the paper's protocol: calibration, scene building, executors, progress, and the result tables.

`paper_protocol(phantoms, prompts)` reproduces the digital-twin experiment of Killeen et al. on phantoms:
per phantom, a session of unique views (46 in the paper); each view in turn is the primary ("current")
view, with randomly drawn additional views for n = 2..5 views in all (1990 subsets in the paper); the
oracle segmenter, calibrated to the paper's per-prompt FluoroSAM DICE (Table 1), segments every view;
prompts whose oracle DICE exceeds 0.3 are evaluated wherever the current image shows them. Per prompt and
fusion configuration it reports the 3D centroid error and the 3D box precision and recall (Table 2), both
box-to-box and voxel-wise, with the ground truth restricted to the voxels the current image sees; and the
single-image DICE and 2D centroid error (Table 1). The scores are `fluorotwin.evaluate.scoring`'s.

Speed
-----
Every (view, prompt) is segmented once at a reduced resolution (`logits_size`, 128² by default), and the
evaluation measures the twin itself: per subset, one `backproject` call per distinct voxel rule (rule,
quorum, min_views) among the configs fuses all the prompts evaluated on that primary view (the compiled
numba backend when installed settles whole cells of the grid at once and defers the voxel values until a
config reads them), and `estimators.postprocess` (run by `DigitalTwin` too) makes each config's centroid and
box. Per primary view, the ground truth is restricted to the primary view once per prompt, voxel-wise box
counts read a summed-volume table of those voxels (8 look-ups per box), and each view's float16 logits
become float32 tensors once. Workers run torch and numba single-threaded, one process per core. On the
2-core development machine the full protocol for a 3 mm torso phantom (46 views, 2000 subsets, 31 prompts,
`PAPER` and `BEST`, 2 workers) takes 7.9 min, calibration included (`benchmarks/bench_eval.py --configs
paper+best`; docs/evaluation.md).

Parallelism and determinism
---------------------------
One task per (phantom, primary view) runs on any `concurrent.futures.Executor` (a process pool by
default; `dask.distributed.Client(...).get_executor()`; Ray's executor). Subsets are drawn in the caller
from `seed`, tasks are pure functions of their inputs and results are gathered by task index, so the
result is the same for a seed whatever the executor or the number of workers.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..backproject import numba_available
from ..estimators import PAPER, FusionConfig
from ..views import View
from .scene import build_scene, draw_subsets
from .scoring import METRIC_NAMES, evaluate_primary, single_image_stats
from .tables import PAPER_TABLE1

if TYPE_CHECKING:
    from ..segment.oracle import Calibration, OracleSegmenter


@dataclass
class ProtocolResult:
    """Per-subset results of `paper_protocol`.

    Attributes
    ----------
    prompts : tuple of str
    configs : tuple of FusionConfig
    metrics : (S, P, C, 6) float64 — see `evaluate_primary`; S = all subsets of all phantoms.
    empty : (S, P, C) bool
    n_views : (S,) int
    phantom : (S,) int — index of the phantom of each subset.
    single : dict prompt -> dict with "dice" and "centroid_error_2d" arrays (per view, all phantoms).
    calibration : list of Calibration (per phantom) or empty.
    wall_time_s : float
    workers : int
    """

    prompts: tuple[str, ...]
    configs: tuple[FusionConfig, ...]
    metrics: np.ndarray
    empty: np.ndarray
    n_views: np.ndarray
    phantom: np.ndarray
    single: dict[str, dict[str, np.ndarray]]
    calibration: list[Calibration] = field(default_factory=list)
    wall_time_s: float = 0.0
    workers: int = 1

    def _index(self, config: str | FusionConfig) -> int:
        name = config.name if isinstance(config, FusionConfig) else config
        for c, cfg in enumerate(self.configs):
            if cfg.name == name:
                return c
        raise KeyError(f"config: {name!r} was not evaluated; have {[c.name for c in self.configs]}")

    @property
    def n_subsets(self) -> int:
        return int(self.metrics.shape[0])

    def select(self, keep: np.ndarray) -> ProtocolResult:
        """The results of the subsets where `keep` ((S,) bool) is True, e.g. one phantom's or one size's.

        `single` (per view, not per subset) and `calibration` are kept whole.
        """
        keep = np.asarray(keep)
        if keep.dtype != bool or keep.shape != (self.n_subsets,):
            raise ValueError(f"keep: expected a ({self.n_subsets},) bool array, got {keep.dtype} "
                             f"{keep.shape}")
        return ProtocolResult(self.prompts, self.configs, self.metrics[keep], self.empty[keep],
                              self.n_views[keep], self.phantom[keep], self.single, self.calibration,
                              self.wall_time_s, self.workers)

    def table(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Per prompt: {metric: (mean, std), "n": evaluations, "empty": fraction} for one config.

        `common`: names of configs whose reconstructions must all be non-empty for a subset to count
        (compare methods on the same subsets); default: the config alone.
        """
        c = self._index(config)
        out = {}
        for p, prompt in enumerate(self.prompts):
            m = self.metrics[:, p, c]
            ok = np.isfinite(m[:, 0])
            if common:
                for other in common:
                    ok &= np.isfinite(self.metrics[:, p, self._index(other), 0])
            tried = np.isfinite(m[:, 0]) | self.empty[:, p, c]
            if not tried.any():
                continue
            row = {name: _finite_stats(m[ok, i]) for i, name in enumerate(METRIC_NAMES)}
            row["n"] = int(ok.sum())
            row["empty"] = float(self.empty[tried, p, c].mean())
            out[prompt] = row
        return out

    def summary(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Average over prompts of the per-prompt means (as the paper's "Avg." row), and their std.

        "empty" is likewise the mean over prompts of each prompt's empty fraction, not the fraction pooled
        over evaluations: a prompt evaluated a dozen times weighs as much as one evaluated hundreds of times.
        """
        rows = self.table(config, common=common)
        out = {}
        for name in METRIC_NAMES:
            means = np.array([r[name][0] for r in rows.values() if np.isfinite(r[name][0])])
            out[name] = (float(means.mean()), float(means.std())) if means.size else (np.nan, np.nan)
        out["empty"] = float(np.mean([r["empty"] for r in rows.values()])) if rows else np.nan
        out["prompts"] = len(rows)
        return out

    def single_image(self) -> dict[str, tuple[float, float, float, float]]:
        """Per prompt: (DICE mean, std, 2D centroid error mean, std in detector mm), like Table 1."""
        out = {}
        for prompt, d in self.single.items():
            out[prompt] = (*_finite_stats(d["dice"]), *_finite_stats(d["centroid_error_2d"]))
        return out

    def to_dict(self) -> dict:
        """JSON-ready summary: per config the per-prompt table and the average row, and Table 1."""
        names = [c.name for c in self.configs]
        return {
            "prompts": list(self.prompts),
            "configs": {c.name: {k: v for k, v in c.__dict__.items()} for c in self.configs},
            "subsets": self.n_subsets,
            "wall_time_s": self.wall_time_s,
            "workers": self.workers,
            "tables": {n: self.table(n) for n in names},
            "summary": {n: self.summary(n) for n in names},
            "summary_common": {n: self.summary(n, common=names) for n in names},
            "single_image": self.single_image(),
            "calibration": [{"severity": c.severity, "target": c.target, "achieved": c.achieved}
                            for c in self.calibration],
        }

    def save_json(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=1, default=float)


def _single_threaded_worker() -> None:
    # One process per core: torch's and numba's thread pools would oversubscribe the cores (with numba's
    # two threads in each of two workers on two cores, a primary view took 5x longer). numba's default
    # OpenMP layer is avoided: starting it resets OpenMP's thread count behind torch's back (torch would run
    # two threads), and OpenMP teams deadlock in a worker forked from a process whose OpenMP threads ran
    # (torch's, e.g. during calibration). numba's own thread pool ("workqueue") touches no OpenMP state.
    if numba_available():
        import numba

        numba.config.THREADING_LAYER = "workqueue"  # read when numba starts its threads
        numba.set_num_threads(1)
    torch.set_num_threads(1)


def _numba_threads_started() -> bool:
    """True when this process has started numba's thread pool (run a parallel numba kernel)."""
    numba = sys.modules.get("numba")
    if numba is None:
        return False
    try:
        numba.threading_layer()
    except ValueError:  # no parallel numba code has run in this process yet
        return False
    return True


def _process_pool(workers: int) -> ProcessPoolExecutor:
    # numba's thread pools are not fork-safe: with its GNU OpenMP layer a worker forked from a process that
    # has run numba's parallel kernels (e.g. a `backproject` before the protocol) aborts at once. Such a
    # caller gets workers from a fork server, started clean (it imports the caller's main module, so
    # scripts need the __main__ guard).
    # The kernels are compiled (or loaded from numba's disk cache) here first: a worker forked while the
    # parent compiles in the background would inherit numba's compiler lock held, and every worker would
    # otherwise compile the same kernels again.
    from ..backproject import compile_numba

    compile_numba(wait=True)
    context = multiprocessing.get_context("forkserver") if _numba_threads_started() else None
    return ProcessPoolExecutor(max_workers=workers, initializer=_single_threaded_worker, mp_context=context)


def _progress(progress: bool | Callable[[int, int], None], total: int):
    if callable(progress):
        return progress
    if not progress:
        return lambda done, total: None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        state = {"last": -1}

        def report(done: int, total: int) -> None:
            step = int(10 * done / total)
            if step != state["last"]:
                state["last"] = step
                print(f"paper_protocol: {done}/{total} tasks", file=sys.stderr, flush=True)

        return report
    bar = tqdm(total=total, desc="paper_protocol", unit="view")

    def update(done: int, total: int) -> None:
        bar.update(done - bar.n)
        if done == total:
            bar.close()

    return update


def paper_protocol(
    phantoms: Sequence[Any],
    prompts: Sequence[str] | None = None,
    *,
    views: Sequence[Sequence[View]] | None = None,
    n_views: int = 46,
    total_subsets: int = 2000,
    n_range: tuple[int, int] = (2, 5),
    configs: Sequence[FusionConfig] = (PAPER,),
    severity: str | float | Mapping[str, float] | Sequence[Calibration] = "paper",
    logits_size: int = 128,
    min_dice: float = 0.3,
    min_gt_voxels: int = 10,
    calibration_views: int = 12,
    seed: int = 0,
    executor: Executor | None = None,
    max_workers: int | None = None,
    progress: bool | Callable[[int, int], None] = True,
) -> ProtocolResult:
    """The paper's digital-twin evaluation on phantoms, for one or several fusion configurations.

    Parameters
    ----------
    phantoms : sequence of Phantom
        Each with `.grid` (axis-aligned), `.mask(prompt)` and `.project_mask(prompt, camera)`.
    prompts : sequence of str, optional
        Candidates (default: the prompts of the paper's Table 1 the phantom knows).
    views : per phantom a sequence of View, optional
        The session; default `n_views` realistic poses from `fluorotwin.phantom.random_views`.
    n_views : int
        Views per phantom when `views` is None (46 in the paper).
    total_subsets : int
        Subsets per phantom (about 2000; the paper had 1990).
    n_range : (lo, hi)
        Views per subset, current one included (2..5 in the paper).
    configs : sequence of FusionConfig
        Evaluated on the same subsets.
    severity : "paper" | float | mapping | sequence of Calibration
        The oracle's error: "paper" calibrates per phantom to Table 1's DICE (the prompts' targets,
        0.5 for prompts not in it); a number or mapping is used as is; Calibrations (one per phantom)
        are reused.
    logits_size : int
        Resolution (square) of the oracle's logits.
    min_dice : float
        Prompts whose mean oracle DICE on a phantom is at most this are skipped there (0.3 in the paper).
    min_gt_voxels : int
        A prompt is evaluated on a primary view when that many ground-truth voxels are in its view.
    calibration_views : int
        With severity "paper": per prompt, the first this many views of each session that show it
        calibrate the oracle.
    seed : int
        Subsets, views and the oracle's draws.
    executor : Executor, optional
        Default: a process pool of `max_workers` (default `os.cpu_count()`) single-threaded workers.
    progress : bool or callable (done, total)
        tqdm when installed (the `progress` extra), else lines on stderr; a callable gets the counts.

    Returns
    -------
    ProtocolResult
    """
    from ..segment.protocol import check_prompts

    t_start = time.perf_counter()
    phantoms = list(phantoms)
    if not phantoms:
        raise ValueError("phantoms: expected at least one phantom, got none")
    configs = tuple(configs)
    if not configs or not all(isinstance(c, FusionConfig) for c in configs):
        raise TypeError(f"configs: expected a non-empty sequence of FusionConfig, got {configs!r}")
    if len({c.name for c in configs}) != len(configs):
        raise ValueError(f"configs: expected unique names, got {[c.name for c in configs]}")
    if views is not None and len(views) != len(phantoms):
        raise ValueError(f"views: expected one sequence of views per phantom ({len(phantoms)}), "
                         f"got {len(views)}")
    candidates = check_prompts(prompts) if prompts is not None else tuple(PAPER_TABLE1)

    scenes, sessions, calibrations, singles = [], [], [], []
    for index, phantom in enumerate(phantoms):
        session = list(views[index]) if views is not None else _default_views(phantom, n_views, seed + index)
        known = tuple(p for p in candidates if _knows(phantom, p))
        oracle, cal = _oracle_for(phantom, known, session, severity, index, seed, logits_size,
                                  calibration_views)
        if cal is not None:
            calibrations.append(cal)
            kept = tuple(p for p in known if np.isfinite(cal.achieved[p]) and cal.achieved[p] > min_dice)
        else:
            kept = tuple(p for p in known if _oracle_dice(oracle, session, p) > min_dice)
        scene = build_scene(phantom, session, kept, oracle, name=f"phantom{index}")
        scenes.append(scene)
        sessions.append(session)
        pixel_mm = [_pixel_mm(v, logits_size) for v in session]
        singles.append(single_image_stats(scene, oracle, session, pixel_mm))

    all_prompts = tuple(dict.fromkeys(p for s in scenes for p in s.prompts))
    jobs = []
    for index, session in enumerate(sessions):
        for primary, subs in enumerate(draw_subsets(len(session), total_subsets, n_range, seed + index)):
            if subs:
                jobs.append((index, primary, subs))

    own = executor is None
    workers = max_workers or os.cpu_count() or 1
    pool = _process_pool(workers) if own else executor
    report = _progress(progress, len(jobs))
    results: list[dict | None] = [None] * len(jobs)
    try:
        futures = {pool.submit(evaluate_primary, scenes[i], primary, subs, configs,
                               min_gt_voxels=min_gt_voxels): n for n, (i, primary, subs) in enumerate(jobs)}
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            report(done, len(jobs))
    finally:
        if own:
            pool.shutdown()

    blocks_m, blocks_e, blocks_n, blocks_ph = [], [], [], []
    for (index, _, _), res in zip(jobs, results):
        cols = [all_prompts.index(p) for p in scenes[index].prompts]
        s = res["metrics"].shape[0]
        m = np.full((s, len(all_prompts), len(configs), len(METRIC_NAMES)), np.nan)
        e = np.zeros((s, len(all_prompts), len(configs)), dtype=bool)
        m[:, cols] = res["metrics"]
        e[:, cols] = res["empty"]
        blocks_m.append(m)
        blocks_e.append(e)
        blocks_n.append(res["n_views"])
        blocks_ph.append(np.full(s, index))
    single = {}
    for p in all_prompts:
        parts = [s[p] for s in singles if p in s]
        single[p] = {k: np.concatenate([d[k] for d in parts]) for k in ("dice", "centroid_error_2d")}
    return ProtocolResult(all_prompts, configs, np.concatenate(blocks_m), np.concatenate(blocks_e),
                          np.concatenate(blocks_n), np.concatenate(blocks_ph), single, calibrations,
                          time.perf_counter() - t_start, workers if own else -1)


def _finite_stats(x: np.ndarray) -> tuple[float, float]:
    """(mean, std) of the finite values of x (NaN, NaN when none): a box without voxel centres has no
    voxel-wise precision, a mask without a positive pixel no 2D centroid error."""
    x = x[np.isfinite(x)]
    return (float(x.mean()), float(x.std())) if x.size else (np.nan, np.nan)


def _knows(phantom: Any, prompt: str) -> bool:
    try:
        return bool(np.asarray(phantom.mask(prompt)).any())
    except (KeyError, ValueError):
        return False


def _oracle_dice(oracle: OracleSegmenter, views: Sequence[View], prompt: str) -> float:
    from ..segment.oracle import mean_dice

    return mean_dice(oracle, views, prompt, oracle.severity_of(prompt))


def _oracle_for(phantom, prompts, views, severity, index, seed, logits_size, calibration_views):
    from ..segment.oracle import Calibration, OracleSegmenter, calibrate

    size = (logits_size, logits_size)
    # Ray-sampled ground truth (one ray pass per view for every prompt) when the phantom has labels:
    # the exact per-prompt projection costs about 50x more (oracle.ray_label_bits).
    mode = "sampled" if all(hasattr(phantom, a) for a in ("labels", "grid", "label_ids")) else "exact"
    base = OracleSegmenter(phantom, 0.0, seed + index, output_size=size, ground_truth=mode)
    if isinstance(severity, str):
        if severity != "paper":
            raise ValueError(f"severity: expected 'paper', a number, a mapping or Calibrations, "
                             f"got {severity!r}")
        targets = {p: PAPER_TABLE1.get(p, (0.5,))[0] for p in prompts}
        cal = calibrate(phantom, prompts, views, targets, seed=seed + index, output_size=size, iterations=8,
                        oracle=base, max_views=calibration_views)
        return base.with_severity(cal.severity), cal
    if isinstance(severity, Sequence) and severity and isinstance(severity[0], Calibration):
        cal = severity[index]
        return base.with_severity(cal.severity), cal
    return base.with_severity(severity), None


def _pixel_mm(view: View, logits_size: int) -> float:
    """Detector mm per logits pixel (from the pose; else from the focal length, assuming SDD 1020 mm)."""
    if view.pose is not None:
        return view.pose.detector_size[1] / logits_size
    fx = float(view.camera.intrinsic[0, 0])
    return 1020.0 / fx * view.camera.image_size[1] / logits_size


def _default_views(phantom: Any, n: int, seed: int) -> list[View]:
    """`n` unique viewpoints of a Loop-X session (the paper's device), detector read out at 288²."""
    from ..geometry.carm import LOOP_X
    from ..phantom import random_views

    return list(random_views(phantom, n, preset=LOOP_X, seed=seed, downsample=10, repeat_fraction=0.0))

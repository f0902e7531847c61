"""Running the paper's protocol: calibration, scene building, executors, progress, and the result tables.

`paper_protocol(phantoms, prompts)` reproduces the digital-twin experiment of Killeen et al. on phantoms:
per phantom, a session of unique views (46 in the paper); each view in turn is the primary ("current")
view, with randomly drawn additional views for n = 2..5 views in all (1990 subsets in the paper), drawn
among "images with common structures": some prompt is shown by every image of a subset. The oracle
segmenter, calibrated to the paper's per-prompt FluoroSAM DICE (Table 1), segments every view; prompts
whose oracle DICE exceeds 0.3 are evaluated on a subset when every image of it shows them. Each
evaluation is what the twin users call answers: per subset and fusion configuration, a
`DigitalTwin(grid=the phantom's grid, rule=config)` is given the subset's views and asked
`localize_many` (its own view selection, >= 30° apart, and its 2D fallback). Per prompt and
configuration the result reports the 3D centroid error and the 3D box precision and recall (Table 2),
both box-to-box and voxel-wise, with the ground truth restricted to the voxels the current image sees;
how often each mode (3D, 2D fallback, nothing found) occurs and why; and the single-image DICE and 2D
centroid error (Table 1). The scores are `fluorotwin.evaluate.scoring`'s.

Speed
-----
Every (view, prompt) is segmented once at a reduced resolution (`logits_size`, 128² by default) and
stored with the segmenter's confidence; the twins read them back through `SceneSegmenter` (a
`ConfidentSegmenter` that returns the stored float32 logits: the twin computes bit for bit what it
computes with the oracle itself, `tests/evaluate/test_runner.py`). Per primary view, the ground truth is
restricted to the primary view once per prompt and voxel-wise box counts read a summed-volume table of
those voxels (8 look-ups per box). Workers run torch and numba single-threaded, one process per core; a
task evaluates a run of consecutive primary views, so that a scene travels to a worker a few times, not
once per view. Where the time goes (docs/evaluation.md, "Timing"): the twin's post-processing of the
default configuration, then its fusion; scene building (the oracle's calibration and ground truth) runs
in the calling process.

Parallelism and determinism
---------------------------
Tasks (a phantom and a run of its primary views) run on any `concurrent.futures.Executor` (a process pool
by default; `dask.distributed.Client(...).get_executor()`; Ray's executor). Subsets are drawn in the
caller from `seed`, tasks are pure functions of their inputs and results are gathered by task index, so
the result is the same for a seed whatever the executor or the number of workers (pinned bit for bit for
1 and 2 worker processes and an in-process executor).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .._checks import clip_text
from ..backproject import numba_available
from ..estimators import PAPER, FusionConfig
from ..views import View
from .scene import Scene, build_scene, draw_subsets
from .scoring import METRIC_NAMES, MODES, evaluate_primary, single_image_stats
from .tables import PAPER_TABLE1

if TYPE_CHECKING:
    from ..segment.oracle import Calibration, OracleSegmenter


@dataclass
class ProtocolResult:
    """Per-subset results of `paper_protocol`: what the twin answered, how, and its scores.

    Attributes
    ----------
    prompts : tuple of str
    configs : tuple of FusionConfig
    metrics : (S, P, C, 6) float64 — see `evaluate_primary`; S = all subsets of all phantoms.
    empty : (S, P, C) bool — evaluated, and the twin found nothing (mode "empty").
    n_views : (S,) int — views in each subset.
    phantom : (S,) int — index of the phantom of each subset.
    single : dict prompt -> dict with "dice" and "centroid_error_2d" arrays (per view, all phantoms).
    calibration : list of Calibration (per phantom) or empty.
    wall_time_s : float
    workers : int
    mode : (S, P, C) int8, optional
        Index in `MODES` ("3d", "2d", "empty") of each answer, -1 where not evaluated. Default: derived
        from `metrics` and `empty` (a finite centroid error is "3d").
    reason : (S, P, C) int16, optional
        Index in `reasons` of the twin's reason outside 3D mode, -1 otherwise (default all -1).
    reasons : tuple of str
    centroids : (S, P, C, 3) float64 mm, world, optional — the twin's centroids (NaN where none).
    boxes : (S, P, C, 2, 3) float64 mm, world, optional — its boxes' lo and hi (NaN outside 3D mode).
    views_used : (S, P, C) int8, optional — views each answer used (1 in 2D mode).
    subsets : list of S tuples of view indices, optional — each subset, its primary view first.
    timings : dict str -> float, seconds
        Wall time of "scenes" (calibration, segmentation and ground truth of every view, in the calling
        process) and "evaluation" (the tasks); CPU time of the same, "scenes_cpu" (the calling process)
        and "evaluation_cpu" (summed over the tasks, wherever they ran).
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
    mode: np.ndarray | None = None
    reason: np.ndarray | None = None
    reasons: tuple[str, ...] = ()
    centroids: np.ndarray | None = None
    boxes: np.ndarray | None = None
    views_used: np.ndarray | None = None
    subsets: list[tuple[int, ...]] | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode is None:
            mode = np.full(self.empty.shape, -1, dtype=np.int8)
            mode[np.isfinite(self.metrics[..., 0])] = MODES.index("3d")
            mode[self.empty] = MODES.index("empty")
            self.mode = mode
        if self.reason is None:
            self.reason = np.full(self.empty.shape, -1, dtype=np.int16)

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

        `single` (per view, not per subset), `calibration` and `timings` (of the whole run) are kept whole.
        """
        keep = np.asarray(keep)
        if keep.dtype != bool or keep.shape != (self.n_subsets,):
            raise ValueError(f"keep: expected a ({self.n_subsets},) bool array, got {keep.dtype} "
                             f"{keep.shape}")

        def part(a):
            return None if a is None else a[keep]

        subsets = None if self.subsets is None else [s for s, k in zip(self.subsets, keep) if k]
        return ProtocolResult(self.prompts, self.configs, self.metrics[keep], self.empty[keep],
                              self.n_views[keep], self.phantom[keep], self.single, self.calibration,
                              self.wall_time_s, self.workers, part(self.mode), part(self.reason),
                              self.reasons, part(self.centroids), part(self.boxes), part(self.views_used),
                              subsets, self.timings)

    def table(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Per prompt: {metric: (mean, std), "n": answers scored, "empty": fraction, "2d": fraction,
        "modes": {mode: count}} for one config.

        The centroid and depth errors average every answer with a centroid (3D, and the 2D fallback's
        point at the isocentre's depth); the box metrics the 3D answers (a 2D answer has no 3D box).
        "empty" and "2d" are fractions of the evaluations (nothing found; answered in 2D mode).
        `common`: names of configs whose answers must all have a centroid for a subset to count (compare
        methods on the same subsets); default: the config alone.
        """
        c = self._index(config)
        out = {}
        for p, prompt in enumerate(self.prompts):
            m = self.metrics[:, p, c]
            ok = np.isfinite(m[:, 0])
            if common:
                for other in common:
                    ok &= np.isfinite(self.metrics[:, p, self._index(other), 0])
            mode = self.mode[:, p, c]
            tried = mode >= 0
            if not tried.any():
                continue
            row = {name: _finite_stats(m[ok, i]) for i, name in enumerate(METRIC_NAMES)}
            row["n"] = int(ok.sum())
            row["empty"] = float((mode[tried] == MODES.index("empty")).mean())
            row["2d"] = float((mode[tried] == MODES.index("2d")).mean())
            row["modes"] = {name: int((mode == k).sum()) for k, name in enumerate(MODES)}
            out[prompt] = row
        return out

    def summary(self, config: str | FusionConfig = "paper", *, common: Sequence[str] | None = None) -> dict:
        """Average over prompts of the per-prompt means (as the paper's "Avg." row), and their std.

        "empty" and "2d" are likewise means over prompts of each prompt's fraction, not fractions pooled
        over evaluations: a prompt evaluated a dozen times weighs as much as one evaluated hundreds of
        times. "modes" are the counts pooled over every evaluation (`mode_counts` splits them by reason).
        """
        rows = self.table(config, common=common)
        out = {}
        for name in METRIC_NAMES:
            means = np.array([r[name][0] for r in rows.values() if np.isfinite(r[name][0])])
            out[name] = (float(means.mean()), float(means.std())) if means.size else (np.nan, np.nan)
        for key in ("empty", "2d"):
            out[key] = float(np.mean([r[key] for r in rows.values()])) if rows else np.nan
        out["modes"] = {name: sum(r["modes"][name] for r in rows.values()) for name in MODES}
        out["prompts"] = len(rows)
        return out

    def mode_counts(self, config: str | FusionConfig = "paper") -> list[tuple[str, str, int]]:
        """How often each mode occurs for one config, and why: (mode, reason, evaluations), most frequent
        first within each mode ("3d" has the reason "")."""
        c = self._index(config)
        mode, reason = self.mode[..., c].ravel(), self.reason[..., c].ravel()
        out = []
        for k, name in enumerate(MODES):
            here = reason[mode == k]
            if name == "3d":
                if here.size:
                    out.append((name, "", int(here.size)))
                continue
            codes, counts = np.unique(here, return_counts=True)
            for code, count in sorted(zip(codes, counts), key=lambda t: (-t[1], t[0])):
                out.append((name, self.reasons[code] if code >= 0 else "", int(count)))
        return out

    def single_image(self) -> dict[str, tuple[float, float, float, float]]:
        """Per prompt: (DICE mean, std, 2D centroid error mean, std in detector mm), like Table 1."""
        out = {}
        for prompt, d in self.single.items():
            out[prompt] = (*_finite_stats(d["dice"]), *_finite_stats(d["centroid_error_2d"]))
        return out

    def to_dict(self) -> dict:
        """JSON-ready summary: per config the per-prompt table, the average row and the mode counts, and
        Table 1."""
        names = [c.name for c in self.configs]
        return {
            "prompts": list(self.prompts),
            "configs": {c.name: {k: v for k, v in c.__dict__.items()} for c in self.configs},
            "subsets": self.n_subsets,
            "wall_time_s": self.wall_time_s,
            "timings_s": self.timings,
            "workers": self.workers,
            "tables": {n: self.table(n) for n in names},
            "summary": {n: self.summary(n) for n in names},
            "summary_common": {n: self.summary(n, common=names) for n in names},
            "mode_counts": {n: [{"mode": m, "reason": r, "evaluations": k} for m, r, k in self.mode_counts(n)]
                            for n in names},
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
    min_pixels: int = 20,
    twin_options: Mapping[str, Any] | None = None,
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
        Each with `.grid`, `.mask(prompt)` and `.project_mask(prompt, camera)`. The grid must be
        axis-aligned: each index axis along a world LPS axis, in either direction (a RAS-ordered NIfTI
        or slices stored head to feet are evaluated as they are, e.g. from `Phantom.from_nifti`); an
        oblique grid must be resampled first.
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
        A prompt is evaluated on a subset when that many of its ground-truth voxels are in the primary
        view...
    min_pixels : int
        ... and every view of the subset shows it: its projected ground truth has that many pixels at the
        logits' resolution (20 of 128² = 0.12% of the image). Only subsets of images with a common
        structure are drawn (`draw_subsets(shows=...)`), as in the paper.
    twin_options : mapping, optional
        More keyword arguments of every `DigitalTwin` (e.g. `min_separation`); default the twin's.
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
        Its `phantom` indices refer to `phantoms`; a skipped phantom has no subsets (its calibration,
        if any, is kept, so that `calibration` can be given back as `severity`).

    Warns
    -----
    UserWarning
        For each phantom skipped because it gives nothing to evaluate: it has none of the prompts, none of
        its prompts has an oracle DICE above `min_dice`, or no subset of `n_range` views has a prompt that
        every view shows with `min_pixels`. A run over many phantoms keeps the others' results.

    Raises
    ------
    ValueError
        When no phantom gives anything to evaluate (naming each phantom's reason), and for invalid
        arguments.
    """
    from ..segment.protocol import check_prompts

    t_start, cpu_start = time.perf_counter(), time.process_time()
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

    # A phantom that gives nothing to evaluate is skipped with a warning naming why, so that one odd case
    # does not cost the scenes already built (each a calibration of minutes) of a run over many
    # phantoms; a run where no phantom gives anything raises, with every phantom's reason.
    scenes: dict[int, Scene] = {}
    calibrations, singles, skipped = [], [], []
    for index, phantom in enumerate(phantoms):
        session = list(views[index]) if views is not None else _default_views(phantom, n_views, seed + index)
        known = tuple(p for p in candidates if _knows(phantom, p))
        oracle, cal = _oracle_for(phantom, known, session, severity, index, seed, logits_size,
                                  calibration_views)
        if cal is not None:
            calibrations.append(cal)
            dice = {p: float(cal.achieved[p]) for p in known}
        else:
            dice = {p: _oracle_dice(oracle, session, p) for p in known}
        kept = tuple(p for p in known if np.isfinite(dice[p]) and dice[p] > min_dice)
        if not kept:
            why = (f"has none of the prompts {clip_text(repr(candidates))}" if not known else
                   f"no prompt has an oracle DICE above min_dice={min_dice}: "
                   f"{clip_text(repr({p: round(d, 3) for p, d in dice.items()}))}")
            skipped.append(_skip(index, why))
            continue
        scene = build_scene(phantom, session, kept, oracle, name=f"phantom{index}")
        scenes[index] = scene
        singles.append(single_image_stats(scene, [_pixel_mm(v, logits_size) for v in session]))

    t_scenes, cpu_scenes = time.perf_counter(), time.process_time() - cpu_start
    own = executor is None
    workers = max_workers or os.cpu_count() or 1
    tasks = []
    for index, scene in scenes.items():
        drawn = draw_subsets(len(scene.views), total_subsets, n_range, seed + index,
                             shows=scene.shows(min_pixels))
        items = [(primary, subs) for primary, subs in enumerate(drawn) if subs]
        if not items:
            skipped.append(_skip(index, f"no subset of n_range={tuple(n_range)} views has a prompt that "
                                        f"every view shows with min_pixels={min_pixels} pixels"))
            continue
        # A task evaluates a run of consecutive primary views: the scene (~100 MB) travels to a worker
        # once per task, not once per view; 4 tasks per worker keep the workers evenly loaded.
        for run in np.array_split(np.arange(len(items)), min(len(items), 4 * workers)):
            tasks.append((index, [items[k] for k in run]))
    if not tasks:
        raise ValueError("phantoms: nothing to evaluate in any phantom; " + "; ".join(skipped))
    all_prompts = tuple(dict.fromkeys(p for scene in scenes.values() for p in scene.prompts))

    pool = _process_pool(workers) if own else executor
    report = _progress(progress, len(tasks))
    results: list[tuple[list[dict], float] | None] = [None] * len(tasks)
    try:
        options = {"min_gt_voxels": min_gt_voxels, "min_pixels": min_pixels, "twin_options": twin_options}
        futures = {pool.submit(_evaluate_primaries, scenes[i], items, configs, options): n
                   for n, (i, items) in enumerate(tasks)}
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            report(done, len(tasks))
    finally:
        if own:
            pool.shutdown()
    jobs = [(index, subs) for index, items in tasks for _, subs in items]
    cpu_evaluation = sum(cpu for _, cpu in results)
    results = [res for task, _ in results for res in task]

    reasons: dict[str, int] = {}
    blocks: dict[str, list[np.ndarray]] = {k: [] for k in ("metrics", "mode", "reason", "centroid", "box",
                                                            "views_used", "n_views", "phantom")}
    subsets: list[tuple[int, ...]] = []
    fill = {"metrics": np.nan, "mode": -1, "reason": -1, "centroid": np.nan, "box": np.nan, "views_used": 0}
    for (index, subs), res in zip(jobs, results):
        cols = [all_prompts.index(p) for p in scenes[index].prompts]
        s = res["metrics"].shape[0]
        # The task's reason codes, renumbered into one list for all tasks (in task order: deterministic).
        codes = np.array([reasons.setdefault(r, len(reasons)) for r in res["reasons"]] + [-1], dtype=np.int16)
        res = {**res, "reason": codes[res["reason"]]}
        for key, value in fill.items():
            part = res[key]
            block = np.full((s, len(all_prompts), *part.shape[2:]), value, dtype=part.dtype)
            block[:, cols] = part
            blocks[key].append(block)
        blocks["n_views"].append(res["n_views"])
        blocks["phantom"].append(np.full(s, index))
        subsets.extend(subs)
    single = {}
    for p in all_prompts:
        parts = [s[p] for s in singles if p in s]
        single[p] = {k: np.concatenate([d[k] for d in parts]) for k in ("dice", "centroid_error_2d")}
    out = {k: np.concatenate(v) for k, v in blocks.items()}
    t_end = time.perf_counter()
    return ProtocolResult(all_prompts, configs, out["metrics"], out["mode"] == MODES.index("empty"),
                          out["n_views"], out["phantom"], single, calibrations, t_end - t_start,
                          workers if own else -1, out["mode"], out["reason"], tuple(reasons), out["centroid"],
                          out["box"], out["views_used"], subsets,
                          {"scenes": t_scenes - t_start, "evaluation": t_end - t_scenes,
                           "scenes_cpu": cpu_scenes, "evaluation_cpu": cpu_evaluation})


def _evaluate_primaries(scene: Scene, items: Sequence[tuple[int, Sequence[tuple[int, ...]]]],
                        configs: Sequence[FusionConfig],
                        options: Mapping[str, Any]) -> tuple[list[dict[str, Any]], float]:
    """One task: `evaluate_primary` on each (primary, subsets) of `items`, in order, and the CPU seconds
    it took in the process that ran it (a worker's children are not the caller's: fork-server workers
    escape `resource.getrusage(RUSAGE_CHILDREN)`)."""
    start = time.process_time()
    out = [evaluate_primary(scene, primary, subs, configs, **options) for primary, subs in items]
    return out, time.process_time() - start


def _skip(index: int, why: str) -> str:
    """Warn that phantoms[index] is skipped, and why; returns the reason for a final error."""
    reason = f"phantoms[{index}]: {why}"
    warnings.warn(f"{reason}; skipped", UserWarning, stacklevel=3)
    return reason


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
    # the exact per-prompt projection costs about 50x more (oracle.ray_label_bits). Its per-pixel bit
    # sets hold label ids 1..127 only; a phantom whose prompts use other ids gets the exact projection.
    mode = "exact"
    if all(hasattr(phantom, a) for a in ("labels", "grid", "label_ids")):
        if all(0 < i < 128 for p in prompts for i in phantom.label_ids(p)):
            mode = "sampled"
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

"""Full paper protocol on torso phantoms: wall time, and every fusion configuration on the same subsets.

Usage::

    # the full protocol for 1 phantom, ~2000 subsets, paper + best (the timing run)
    .venv/bin/python benchmarks/bench_eval.py --configs paper+best
    # every configuration over three phantoms
    .venv/bin/python benchmarks/bench_eval.py --seeds 0 1 2 --subsets 300 \
        --output benchmarks/bench_eval_population.json
    .venv/bin/python benchmarks/bench_eval.py --smoke              # CI: tiny, no assertions on speed

Prints the per-configuration average rows (the paper's "Avg.") on the subsets where every configuration
is non-empty, the single-image table, and writes JSON (commit, machine, torch version, sizes, wall time,
per-prompt tables) for docs/evaluation.md and its figures (benchmarks/plot_eval.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import numpy as np
import torch

from fluorotwin.estimators import BEST, PAPER, FusionConfig
from fluorotwin.evaluate import PAPER_AVERAGE, paper_protocol
from fluorotwin.phantom import torso

#: The configurations compared in docs/evaluation.md.
CONFIGS = (
    PAPER,
    FusionConfig("mean", rule="mean"),
    FusionConfig("vote 0.67", rule="vote", quorum=0.67),
    FusionConfig("largest", component="largest"),
    FusionConfig("trim 0.02", trim=0.02),
    FusionConfig("pairwise centroid", centroid="pairwise"),
    FusionConfig("paper + pairwise + window", centroid="pairwise", box="window"),
    BEST,
)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="torso phantom seeds")
    parser.add_argument("--subsets", type=int, default=2000, help="subsets per phantom")
    parser.add_argument("--views", type=int, default=46, help="unique views per phantom")
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="process-pool workers")
    parser.add_argument("--configs", choices=["all", "paper+best"], default="all")
    parser.add_argument("--smoke", action="store_true", help="tiny run for CI")
    parser.add_argument("--output", default="benchmarks/bench_eval.json")
    args = parser.parse_args()
    if args.smoke:
        args.seeds, args.subsets, args.views = [0], 24, 8
    configs = CONFIGS if args.configs == "all" else (PAPER, BEST)
    torch.manual_seed(0)
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    phantoms = [torso(seed, 3.0) for seed in args.seeds]
    t_phantoms = time.perf_counter() - t0
    result = paper_protocol(phantoms, n_views=args.views, total_subsets=args.subsets, configs=configs,
                            max_workers=args.workers, progress=True)
    wall = time.perf_counter() - t0
    # CPU time of this process and of the tasks, wherever they ran: on a shared machine the wall time
    # depends on the other load, the CPU time much less.
    cpu_main = time.process_time() - cpu0
    cpu_workers = result.timings["evaluation_cpu"]
    names = [c.name for c in configs]
    print(f"\n{len(phantoms)} phantom(s), {result.n_subsets} subsets, {len(result.prompts)} prompts, "
          f"{len(configs)} configs, {args.workers} workers: protocol {result.wall_time_s:.1f} s "
          f"(+ {t_phantoms:.1f} s building phantoms), CPU {cpu_main:.0f} s here + {cpu_workers:.0f} s in "
          f"workers, load average {os.getloadavg()[0]:.1f}")
    columns = ("P box", "R box", "P vox", "R vox", "empty")
    header = f"{'config':40s} {'centroid mm':>12s} " + " ".join(f"{c:>6s}" for c in columns)
    print(header)
    print(f"{'paper (published, real cadaver)':40s} {PAPER_AVERAGE['centroid_error'][0]:12.1f} "
          f"{PAPER_AVERAGE['precision_box'][0]:6.2f} {PAPER_AVERAGE['recall_box'][0]:6.2f}")
    for name in names:
        s = result.summary(name, common=names)
        print(f"{name:40s} {s['centroid_error'][0]:12.1f} {s['precision_box'][0]:6.3f} "
              f"{s['recall_box'][0]:6.3f} {s['precision_voxel'][0]:6.3f} {s['recall_voxel'][0]:6.3f} "
              f"{s['empty']:6.3f}")
    for name in names:
        print(f"modes, {name}: " + "; ".join(f"{m}{' (' + r + ')' if r else ''} {k}"
                                              for m, r, k in result.mode_counts(name)))
    report = {
        "benchmark": "bench_eval",
        "commit": _commit(),
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_end": os.getloadavg(),
        "torch": torch.__version__,
        "dtype": "logits float16 (stored), fusion float32/float64",
        "seeds": args.seeds,
        "views_per_phantom": args.views,
        "subsets_per_phantom": args.subsets,
        "workers": args.workers,
        "wall_time_s": wall,
        "protocol_time_s": result.wall_time_s,
        "phantom_build_s": t_phantoms,
        "cpu_main_s": cpu_main,
        "cpu_workers_s": cpu_workers,
        "per_phantom": {str(seed): _per_phantom(result, i, names) for i, seed in enumerate(args.seeds)},
        **result.to_dict(),
    }
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as f:
        json.dump(report, f, indent=1, default=float)
    print(f"wrote {args.output}")


def _per_phantom(result, index: int, names: list[str]) -> dict:
    """Average rows of one phantom (its subsets only), on the subsets where every config is non-empty."""
    sub = result.select(result.phantom == index)
    by_n = {int(k): {n: sub.select(sub.n_views == k).summary(n, common=names)["centroid_error"][0]
                     for n in names} for k in np.unique(sub.n_views)}
    return {n: sub.summary(n, common=names) for n in names} | {"by_n_views": by_n}


if __name__ == "__main__":
    main()

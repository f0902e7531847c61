"""Time to the first back-projection in a fresh process, with numba's on-disk cache cold and warm.

Each measurement spawns a fresh Python with `NUMBA_CACHE_DIR` pointing at a temporary folder: the
first process finds it empty (every kernel is compiled: "cold"), the next ones find what the first
wrote ("warm"). Each child times `import fluorotwin`, the first `backproject` call (values
materialized) and a second identical call; then how long after the first call the compiled kernels
were ready (compiled, or loaded from the cache, on the background thread the first call starts), and
one call of the compiled backend. "process s" is the whole child, exit included (a process waits for a
compilation under way, so that the cache is written).

Workload: the 3 mm torso grid of `bench_backproject.py` (134 x 100 x 234 voxels), n = 3 views of 256^2
logits, rule "paper" (the twin's default); `--rules` adds the other voxel rules in the same process
(all rules share one compiled specialization).

Usage::

    python benchmarks/bench_first_call.py                 # 3 cold and 3 warm processes
    python benchmarks/bench_first_call.py --smoke         # 1 of each (CI)
    python benchmarks/bench_first_call.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(rules: list[str]) -> dict:
    """Runs in the fresh process: import, first call, second call (seconds)."""
    t0 = time.perf_counter()
    import fluorotwin  # noqa: F401

    t_import = time.perf_counter() - t0
    sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT / "tests")]
    from bench_backproject import workload

    from fluorotwin.backproject import backproject, compile_numba, numba_available

    logits, cameras, grid = workload(3.0, 3, 1, seed=0)
    out = {"import_s": t_import}
    start = time.perf_counter()
    for rule in rules:
        t0 = time.perf_counter()
        rec = backproject(logits, cameras, grid, rule=rule)
        rec.values  # noqa: B018 - materialize the deferred values (their kernel too)
        out[f"first_{rule}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        backproject(logits, cameras, grid, rule=rule).values  # noqa: B018
        out[f"second_{rule}_s"] = time.perf_counter() - t0
    out["kept"] = rec.count
    if numba_available():
        # The "auto" calls above use torch while the compiled kernels load or compile in the background.
        compile_numba(wait=True)
        out["kernels_ready_s"] = time.perf_counter() - start
        t0 = time.perf_counter()
        backproject(logits, cameras, grid, backend="numba").values  # noqa: B018
        out["numba_call_s"] = time.perf_counter() - t0
    return out


def spawn(cache_dir: str, rules: list[str]) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    code = (
        f"import sys, json; sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); import bench_first_call as b; "
        f"print(json.dumps(b.child({rules!r})))"
    )
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["process_s"] = time.perf_counter() - t0
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--smoke", action="store_true", help="one cold and one warm process")
    parser.add_argument("--processes", type=int, default=None, help="processes of each kind (default 3)")
    parser.add_argument("--rules", default="paper", help="comma-separated voxel rules to call in turn")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    rules = args.rules.split(",")
    processes = args.processes or (1 if args.smoke else 3)
    cold, warm = [], []
    for _ in range(processes):
        with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
            cold.append(spawn(cache, rules))
            warm.append(spawn(cache, rules))
    head = "".join(f"{'first ' + r + ' s':>16}{'second s':>10}" for r in rules)
    print(f"{'':<8}{'import s':>10}{head}{'ready s':>10}{'numba s':>10}{'process s':>11}")
    for name, runs in (("cold", cold), ("warm", warm)):
        med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
        print(
            f"{name:<8}{med['import_s']:>10.2f}"
            + "".join(f"{med[f'first_{r}_s']:>16.3f}{med[f'second_{r}_s']:>10.3f}" for r in rules)
            + f"{med.get('kernels_ready_s', math.nan):>10.2f}{med.get('numba_call_s', math.nan):>10.3f}"
            + f"{med['process_s']:>11.2f}"
        )
    if args.json:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from common import metadata

        out = metadata("cpu", rules=rules, workload="3 mm torso grid, n=3, 256^2 logits, 1 prompt")
        out.update(cold=cold, warm=warm)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""Fusion on a GPU (issue 16): throughput and the 1 mm, n = 5 case, ready for a CUDA machine.

The workloads of `bench_backproject.py` (torso grid at 3 mm and 1 mm, n views of 256² logits), dense and
hierarchical, timed with `torch.utils.benchmark.Timer.blocked_autorange` (which synchronizes CUDA).
Targets: >= 2e10 voxel-view updates/s dense-equivalent (I*J*K*n / time) and 1 mm n = 5 < 20 ms. DRRs on
CUDA are `bench_drr.py --device cuda`. `--device cpu` runs this script on CPU (a smoke check).

Run: ``python benchmarks/bench_gpu.py --json gpu.json`` (or `benchmarks/gpu.sh`, which also runs the
`gpu` tests and writes the table into docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.utils.benchmark import Timer

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from bench_backproject import workload  # noqa: E402
from common import metadata  # noqa: E402

from fluorotwin.backproject import backproject  # noqa: E402


def _median_ms(fn, min_run_time: float) -> float:
    return Timer(stmt="fn()", globals={"fn": fn}).blocked_autorange(min_run_time=min_run_time).median * 1e3


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--smoke", action="store_true", help="small sizes (no speed claim)")
    parser.add_argument("--min-run-time", type=float, default=0.5)
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("bench_gpu: no CUDA device is visible to torch (use --device cpu for a smoke run)")
    device = torch.device(args.device)
    scale = 0.25 if args.smoke else 1.0
    rows = []
    for spacing, n in ((3.0, 3), (3.0, 5), (1.0, 5)):
        if args.smoke and spacing == 1.0:
            spacing = 2.0
        logits, cameras, grid = workload(spacing, n, scale=scale)
        logits = [lg.to(device) for lg in logits]
        for method in ("dense", "hierarchical"):
            def call(logits=logits, cameras=cameras, grid=grid, method=method):
                backproject(logits, cameras, grid, method=method, device=device)
            call()
            ms = _median_ms(call, args.min_run_time)
            voxels = grid.shape[0] * grid.shape[1] * grid.shape[2]
            rows.append({"case": f"fusion {spacing:g} mm n={n}", "method": method, "ms": ms,
                         "updates_per_s": voxels * n / (ms * 1e-3)})
    for row in rows:
        rate = f"  {row['updates_per_s']:.2e} updates/s" if "updates_per_s" in row else ""
        print(f"{row['case']:<22} {row['method']:<13} {row['ms']:9.2f} ms{rate}")
    if args.json:
        args.json.write_text(json.dumps({"meta": metadata(device=str(device)), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

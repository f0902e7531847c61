"""DRR and exact mask projection speed: a 512 x 512 x 133 CT (0.7 x 0.7 x 2.5 mm) rendered at 256^2 and up.

Targets (issue 16): a 256^2 DRR of this CT in <= 80 ms on CPU at Joseph's sampler's fidelity, the exact
`project_mask` in <= 60 ms, both also on CUDA through the same API. Each CPU case runs on both backends
in one run: "numba" (the fused kernels, extra ``fast``) and "torch" (the batched ``grid_sample``
implementation, the one before issue 16), so the ratio of the two compares like with like on the same
machine and load. DiffDRR is not installed here, so no ratio against it is measured (the earlier
quoted 2.8 s was never measured in this script).

Usage::

    python benchmarks/bench_drr.py                      # 256^2 and 512^2, CPU (and CUDA when available)
    python benchmarks/bench_drr.py --smoke              # tiny sizes, seconds (CI)
    python benchmarks/bench_drr.py --json out.json --device cpu --threads 2 --sizes 256
    python benchmarks/bench_drr.py --march              # also the 3D ray marcher (slow: ~10 s a call)

Timing: torch.utils.benchmark.Timer.blocked_autorange (warm-up, CUDA synchronization, median and IQR),
then ``--repeats`` single calls, of which the best wall clock and the best CPU time of the process (all
threads) are reported too: on a machine that other processes load, the best of a few calls is the
closest to the quiet figure, and CPU time does not count the waits for a core. The first call of each
numba kernel in the process (compilation, or loading numba's cache) is reported apart.

The CT is seeded smooth random blobs inside an elliptic body, in 1/mm, exactly 0 in the air around it
(about half the volume, which the numba kernels skip); the camera is the Cios-like MOBILE_CARM preset at
AP with its 1536^2 detector read out at the image size; the mask is the CT's "bone" (mu > 0.04 /mm).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.benchmark import Timer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.phantom.render import drr, project_mask


def synthetic_ct(shape: tuple[int, int, int], spacing: tuple[float, float, float], seed: int = 0):
    """Seeded smooth CT-like attenuation (1/mm) on an axis-aligned grid centred on the origin."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand((1, 1, *(max(2, n // 16) for n in shape)), generator=gen)
    blobs = F.interpolate(coarse, size=shape, mode="trilinear", align_corners=False)[0, 0]
    grid = VoxelGrid.around((0.0, 0.0, 0.0), [n * s for n, s in zip(shape, spacing)], spacing)
    i = torch.linspace(-1, 1, shape[0])[:, None, None]
    j = torch.linspace(-1, 1, shape[1])[None, :, None]
    body = (i / 0.9) ** 2 + (j / 0.7) ** 2 <= 1.0
    mu = torch.where(body, 0.018 + 0.03 * (blobs > 0.7) * blobs, torch.zeros(()))
    return mu.float().contiguous(), grid


def machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=False, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "unknown"


def timed(fn, min_run: float, repeats: int, cuda: bool) -> dict:
    timer = Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    m = timer.blocked_autorange(min_run_time=min_run)
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        if cuda:
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {"median_s": m.median, "iqr_s": m.iqr, "runs": len(m.times),
            "best_wall_s": min(walls), "best_cpu_s": min(cpus), "repeats": repeats}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes for CI (no speed claim)")
    parser.add_argument("--device", action="append",
                        help="cpu and/or cuda (default: cpu, and cuda if present)")
    parser.add_argument("--sizes", type=int, nargs="+", help="image sizes (default 256 512)")
    parser.add_argument("--min-run-time", type=float, default=1.0, help="seconds per measurement")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads, also the numba kernels' (default: torch's)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="single calls after the timer, for the best wall clock and CPU time")
    parser.add_argument("--march", action="store_true", help="also time the 3D ray marcher (first size only)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]

    if args.smoke:
        shape, spacing, sizes, min_run = (64, 64, 20), (5.6, 5.6, 16.6), args.sizes or [64], 0.05
    else:
        shape, spacing, sizes, min_run = (512, 512, 133), (0.7, 0.7, 2.5), args.sizes or [256, 512], \
            args.min_run_time
    devices = args.device or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    has_numba = importlib.util.find_spec("numba") is not None
    torch.manual_seed(0)
    mu, grid = synthetic_ct(shape, spacing)
    mask = mu > 0.04
    rows, first_calls = [], {}
    for device in devices:
        vol, vmask = mu.to(device), mask.to(device)
        backends = (["numba"] if has_numba and device == "cpu" else []) + ["torch"]
        for size in sizes:
            camera = MOBILE_CARM.replace(pixels=(size, size)).camera()
            cases = []
            for backend in backends:
                cases.append(("drr", backend, lambda v=vol, c=camera, d=device, b=backend:
                              drr(v, grid, c, device=d, backend=b)))
                cases.append(("project_mask", backend, lambda m=vmask, c=camera, d=device, b=backend:
                              project_mask(m, grid, c, device=d, backend=b)))
            if args.march and size == sizes[0]:
                cases.append(("drr_march", "torch", lambda v=vol, c=camera, d=device:
                              drr(v, grid, c, method="march", device=d)))
            for name, backend, fn in cases:
                start = time.perf_counter()
                fn()  # warm-up (CUDA context, allocator; numba compilation or cache load)
                if backend == "numba" and name not in first_calls:
                    first_calls[name] = time.perf_counter() - start
                row = {"device": device, "case": name, "backend": backend, "image": size,
                       **timed(fn, min_run, 1 if args.smoke else args.repeats, device == "cuda")}
                rows.append(row)
                print(f"{device:5s} {name:13s} {backend:6s} {size:5d}^2  "
                      f"median {row['median_s'] * 1e3:9.1f} ms  IQR {row['iqr_s'] * 1e3:7.1f} ms  "
                      f"best of {row['repeats']}: wall {row['best_wall_s'] * 1e3:7.1f} ms, "
                      f"CPU {row['best_cpu_s'] * 1e3:7.1f} ms")
    for row in rows:
        if row["backend"] == "numba":
            ref = [r for r in rows if r["backend"] == "torch" and r["case"] == row["case"]
                   and r["image"] == row["image"] and r["device"] == row["device"]]
            if ref:
                row["torch_over_numba"] = ref[0]["median_s"] / row["median_s"]
                print(f"{row['case']:13s} {row['image']:5d}^2: numba {row['torch_over_numba']:.1f}x faster "
                      "than torch on CPU")
    for name, seconds in first_calls.items():
        print(f"first numba call of {name} (compile or cache load): {seconds:.2f} s")
    result = {
        "benchmark": "drr",
        "commit": commit(),
        "machine": machine(),
        "threads": torch.get_num_threads(),
        # Other processes on the machine distort CPU timings: the 1-minute load average before and after.
        "load_average": [load_before, os.getloadavg()[0]],
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "numba": importlib.import_module("numba").__version__ if has_numba else None,
        "dtype": "float32",
        "ct_shape": list(shape),
        "ct_spacing_mm": list(spacing),
        "images": sizes,
        "smoke": args.smoke,
        "numba_first_call_s": first_calls,
        "results": rows,
    }
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

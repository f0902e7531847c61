"""DRR speed: a 512 x 512 x 133 CT (0.7 x 0.7 x 2.5 mm) rendered at 256^2, 512^2 and 1024^2.

The target (issue 4): a 256^2 DRR at least twice as fast as DiffDRR's renderer, which takes about 2.8 s
for that CT on the 2-core development machine, i.e. <= 1.4 s, without resampling the volume. DiffDRR is not
a dependency, so its time is the quoted reference, not measured here.

Usage::

    python benchmarks/bench_drr.py                 # full sizes, CPU (and CUDA when available)
    python benchmarks/bench_drr.py --smoke         # tiny sizes, seconds (CI)
    python benchmarks/bench_drr.py --json out.json --device cpu --threads 2

Timing: torch.utils.benchmark.Timer.blocked_autorange (warm-up, CUDA synchronization, median and IQR).
The CT is seeded smooth random blobs inside an elliptic body, in 1/mm; the camera is the Cios-like
MOBILE_CARM preset at AP with its 1536^2 detector read out at the image size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.benchmark import Timer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.phantom.render import drr, project_mask

DIFFDRR_256_S = 2.8  # DiffDRR's renderer, 256^2 of this CT on the development machine (issue 4)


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny sizes for CI (no speed claim)")
    parser.add_argument("--device", action="append",
                        help="cpu and/or cuda (default: cpu, and cuda if present)")
    parser.add_argument("--sizes", type=int, nargs="+", help="image sizes (default 256 512 1024)")
    parser.add_argument("--min-run-time", type=float, default=1.0, help="seconds per measurement")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]

    if args.smoke:
        shape, spacing, sizes, min_run = (64, 64, 20), (5.6, 5.6, 16.6), args.sizes or [64], 0.05
    else:
        shape, spacing, sizes, min_run = (512, 512, 133), (0.7, 0.7, 2.5), args.sizes or [256, 512, 1024], \
            args.min_run_time
    devices = args.device or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    torch.manual_seed(0)
    mu, grid = synthetic_ct(shape, spacing)
    mask = mu > 0.04
    rows = []
    for device in devices:
        vol = mu.to(device)
        vmask = mask.to(device)
        for size in sizes:
            camera = MOBILE_CARM.replace(pixels=(size, size)).camera()
            cases = [("slices", lambda v=vol, c=camera, d=device: drr(v, grid, c, device=d))]
            if size == sizes[0]:
                # The 3D ray marcher at half the smallest voxel, for the ratio (slow: only the first size).
                cases.append(("march",
                              lambda v=vol, c=camera, d=device: drr(v, grid, c, method="march", device=d)))
                cases.append(("project_mask",
                              lambda m=vmask, c=camera, d=device: project_mask(m, grid, c, device=d)))
            for name, fn in cases:
                fn()  # warm-up (CUDA context, allocator)
                timer = Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
                m = timer.blocked_autorange(min_run_time=min_run)
                row = {"device": device, "method": name, "image": size, "median_s": m.median, "iqr_s": m.iqr,
                       "runs": len(m.times)}
                rows.append(row)
                print(f"{device:5s} {name:13s} {size:5d}^2  median {m.median:8.4f} s  IQR {m.iqr:.4f} s")
    result = {
        "benchmark": "drr",
        "commit": commit(),
        "machine": machine(),
        "threads": torch.get_num_threads(),
        # Other processes on the machine distort CPU timings: the 1-minute load average before and after.
        "load_average": [load_before, os.getloadavg()[0]],
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "dtype": "float32",
        "ct_shape": list(shape),
        "ct_spacing_mm": list(spacing),
        "smoke": args.smoke,
        "diffdrr_256_reference_s": DIFFDRR_256_S,
        "results": rows,
    }
    first = [r for r in rows if r["method"] == "slices" and r["image"] == 256 and r["device"] == "cpu"]
    if first and not args.smoke:
        print(f"256^2 on CPU: {DIFFDRR_256_S / first[0]['median_s']:.1f}x faster than DiffDRR's quoted 2.8 s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Back-projection speed and memory: numpy reference vs dense vs hierarchical, numba and pure torch.

Workload (issue 3): a torso grid 134 x 100 x 234 at 3 mm (3.1 M voxels) and the same extent at 1 mm
(85 M voxels); n = 2, 3, 5 views of 256^2 logits from the Cios-like mobile C-arm (MOBILE_CARM, detector
read out at 256^2), isocentre at a random point of the torso, random angles (LAO/RAO within 90 degrees,
cranial/caudal within 25, views at least 30 degrees apart, as view selection keeps them); logits are the
smooth closed-form projections of an ellipsoid union (positive exactly inside its silhouette). One
prompt is a 4-ellipsoid structure near the isocentre (positive in 10-20% of each image); the
35-prompt case adds 34 random structures of 1-3 ellipsoids around it (some out of view). Everything is seeded.

Usage::

    python benchmarks/bench_backproject.py            # full (about 2-3 minutes on 2 cores)
    python benchmarks/bench_backproject.py --smoke    # small grids, one fresh process each (< 20 s)
    python benchmarks/bench_backproject.py --json out.json
    python benchmarks/bench_backproject.py --many-prompts   # 35 prompts / 1 prompt only, best of 7 (~1 min)

Reported: median ms (blocked_autorange), voxel-view updates per second (I*J*K*n / time, the dense-
equivalent rate: the kernels touch only voxels inside view 0's frustum), peak extra memory (the RSS
high-water mark of a fresh process over one call, after a warm-up call), and the target ratios:
reference/hierarchical at 3 mm n=5, time(1 mm)/time(3 mm) at n=5 and time(35 prompts)/time(1 prompt)
at n=3 — each ratio the median over several fresh processes.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from common import metadata, peak_extra_bytes, run_json_subprocess, time_ms  # noqa: E402
from reference_backproject import ellipsoid_logits, random_ellipsoids, reference_fuse, reference_samples  # noqa: E402

from fluorotwin.backproject import backproject, compile_numba, numba_available  # noqa: E402
from fluorotwin.geometry.camera import angle_between  # noqa: E402
from fluorotwin.geometry.carm import MOBILE_CARM  # noqa: E402
from fluorotwin.grid import VoxelGrid  # noqa: E402

EXTENT_MM = (402.0, 300.0, 702.0)  # 134 x 100 x 234 voxels at 3 mm
IMAGE = (256, 256)


def workload(spacing: float, n_views: int, n_prompts: int = 1, seed: int = 0, scale: float = 1.0):
    """(logits list, cameras, grid): `scale` < 1 shrinks the grid extent (smoke runs)."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid.around((0.0, 0.0, 0.0), [e * scale for e in EXTENT_MM], spacing)
    iso = rng.uniform([-40, -30, -150], [40, 30, 150]) * scale
    cameras = []
    while len(cameras) < n_views:
        pose = MOBILE_CARM.replace(
            alpha=float(rng.uniform(-90, 90)),
            beta=float(rng.uniform(-25, 25)),
            isocenter=tuple(iso + rng.uniform(-15, 15, size=3)),
        )
        cam = pose.camera().resized(IMAGE)
        if all(float(angle_between(cam, c)) >= 30 for c in cameras):
            cameras.append(cam)
    structures = [random_ellipsoids(rng, iso, 25 * scale, (10 * scale, 28 * scale), 4)]
    half = np.array([90, 60, 120]) * scale
    for _ in range(n_prompts - 1):
        centre = iso + rng.uniform(-half, half)
        structures.append(
            random_ellipsoids(rng, centre, 20 * scale, (8 * scale, 40 * scale), int(rng.integers(1, 4)))
        )
    logits = []
    for cam in cameras:
        maps = [ellipsoid_logits(cam, s) for s in structures]
        logits.append(maps[0] if n_prompts == 1 else torch.stack(maps))
    return logits, cameras, grid


def reference_call(logits, cameras, grid):
    return reference_fuse(reference_samples(logits, cameras, grid), rule="paper")


def variants(include_reference: bool) -> dict:
    out = {}
    if include_reference:
        out["numpy reference"] = lambda lg, cams, g: reference_call(lg, cams, g)
    for backend in (["numba"] if numba_available() else []) + ["torch"]:
        for method in ("dense", "hierarchical"):
            out[f"{method} ({backend})"] = lambda lg, cams, g, b=backend, m=method: backproject(
                lg, cams, g, method=m, backend=b
            )
    return out


# -------------------------------------------------------------------------------- fresh-process children
def child_ratio(args) -> dict:
    """Hierarchical (auto backend) times for the three ratio targets, in this one process."""
    # The "auto" backend is torch while the compiled kernels are not ready: have them ready first.
    compile_numba(wait=True)
    scale = args.scale
    out = {}
    lg35, cams3, g3 = workload(3.0, 3, 35, seed=args.seed, scale=scale)
    cases = {
        "3mm_n5": workload(3.0, 5, 1, seed=args.seed, scale=scale),
        "1mm_n5": workload(1.0, 5, 1, seed=args.seed, scale=scale),
        # the single-prompt baseline is the first prompt of the 35-prompt scene
        "3mm_n3_1p": ([t[0] for t in lg35], cams3, g3),
        "3mm_n3_35p": (lg35, cams3, g3),
    }
    for name, (lg, cams, g) in cases.items():
        out[name] = time_ms(
            lambda lg=lg, cams=cams, g=g: backproject(lg, cams, g, method="hierarchical"),
            min_run_time=args.min_run_time,
        )["median_ms"]
        # The compiled backend computes values on first use: the same call with every value materialized.
        out[f"{name}_values"] = time_ms(
            lambda lg=lg, cams=cams, g=g: [r.values for r in _as_list(backproject(lg, cams, g))],
            min_run_time=args.min_run_time,
        )["median_ms"]
    if args.with_reference:
        lg, cams, g = cases["3mm_n5"]
        out["reference_3mm_n5"] = time_ms(lambda: reference_call(lg, cams, g), min_run_time=0.1)["median_ms"]
    return out


def many_prompts(repeats: int) -> dict:
    """Best-of-`repeats` ms of one `backproject` call (auto backend) with 1 and with 35 prompts at 3 mm
    n = 3, without and with every value materialized, the four cases interleaved in each repeat (so a
    load change on a shared machine hits them alike); the single prompt is the 35-prompt scene's first."""
    compile_numba(wait=True)
    lg35, cams, g = workload(3.0, 3, 35)
    cases = {"1p": [t[0] for t in lg35], "35p": lg35}
    best: dict[str, float] = {}
    for _ in range(repeats):
        for name, lg in cases.items():
            for values in (False, True):
                key = f"{name}_values" if values else name

                def call(lg=lg, values=values):
                    recs = _as_list(backproject(lg, cams, g))
                    if values:
                        for r in recs:
                            r.values  # noqa: B018 - materializes the deferred values
                call()
                start = time.perf_counter()
                call()
                best[key] = min(best.get(key, math.inf), (time.perf_counter() - start) * 1e3)
    best["ratio"] = best["35p"] / best["1p"]
    best["ratio_values"] = best["35p_values"] / best["1p_values"]
    return best


def _as_list(result) -> list:
    return result if isinstance(result, list) else [result]


def child_memory(args) -> dict:
    lg, cams, g = workload(args.spacing, args.views, 1, seed=args.seed, scale=args.scale)
    if args.variant == "numpy reference":
        fn = lambda: reference_call(lg, cams, g)  # noqa: E731
    else:
        method, backend = args.variant.split(" (")
        fn = lambda: backproject(lg, cams, g, method=method, backend=backend.rstrip(")"))  # noqa: E731
        fn()  # warm-up: compilation, lazy imports
    extra = peak_extra_bytes(fn)
    result = fn()
    n_kept = int(result[0][0].sum()) if isinstance(result, list) else result.count
    return {"extra_bytes": extra, "mask_bytes": g.num_voxels, "kept": int(n_kept)}


# ----------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--smoke", action="store_true", help="small grids, few processes (CI)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--processes", type=int, default=None, help="fresh processes per ratio (default 5)")
    parser.add_argument(
        "--many-prompts", action="store_true", help="only 35 prompts / 1 prompt (best of --repeats)"
    )
    parser.add_argument("--repeats", type=int, default=7, help="repeats of --many-prompts (default 7)")
    parser.add_argument("--child", choices=["ratio", "memory"], help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--scale", type=float, default=1.0, help=argparse.SUPPRESS)
    parser.add_argument("--spacing", type=float, default=1.0, help=argparse.SUPPRESS)
    parser.add_argument("--views", type=int, default=5, help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="hierarchical (numba)", help=argparse.SUPPRESS)
    parser.add_argument("--min-run-time", type=float, default=0.3, help=argparse.SUPPRESS)
    parser.add_argument("--with-reference", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "ratio":
        print(json.dumps(child_ratio(args)))
        return
    if args.child == "memory":
        print(json.dumps(child_memory(args)))
        return
    if args.many_prompts:
        best = many_prompts(args.repeats)
        print(
            f"3 mm n=3, best of {args.repeats}: 1 prompt {best['1p']:.2f} ms call, "
            f"{best['1p_values']:.2f} ms with values; 35 prompts {best['35p']:.2f} ms call, "
            f"{best['35p_values']:.2f} ms with values; "
            f"35 / 1: {best['ratio']:.1f}x call, {best['ratio_values']:.1f}x with values (target <= 8x)"
        )
        return

    torch.manual_seed(0)
    scale = 0.25 if args.smoke else 1.0
    processes = args.processes or (1 if args.smoke else 5)
    min_run = 0.01 if args.smoke else 0.3
    rows = []
    print(f"{'case':<18}{'variant':<24}{'ms':>10}{'IQR ms':>9}{'voxel-view/s':>14}{'vs ref':>8}{'kept':>10}")
    for spacing, views_list in (
        (3.0, (2, 3, 5) if not args.smoke else (5,)),
        (1.0, (2, 3, 5) if not args.smoke else (5,)),
    ):
        for n in views_list:
            lg, cams, g = workload(spacing, n, 1, scale=scale)
            ref_ms = None
            for name, fn in variants(include_reference=spacing == 3.0).items():
                if name == "dense (torch)" and (spacing == 1.0 or args.smoke):
                    continue  # ~seconds per call at 1 mm; the numba dense row gives the dense baseline
                t = time_ms(
                    lambda fn=fn, lg=lg, cams=cams, g=g: fn(lg, cams, g),
                    min_run_time=0.05 if name == "numpy reference" else min_run,
                )
                result = fn(lg, cams, g)
                kept = int(result[0][0].sum()) if name == "numpy reference" else result.count
                if name == "numpy reference":
                    ref_ms = t["median_ms"]
                rate = g.num_voxels * n / (t["median_ms"] * 1e-3)
                speedup = ref_ms / t["median_ms"] if ref_ms else None
                rows.append(
                    {
                        "case": f"{spacing:g} mm n={n}",
                        "spacing_mm": spacing,
                        "views": n,
                        "prompts": 1,
                        "grid": list(g.shape),
                        "variant": name,
                        **t,
                        "voxel_view_per_s": rate,
                        "speedup_vs_reference": speedup,
                        "kept": kept,
                    }
                )
                print(
                    f"{rows[-1]['case']:<18}{name:<24}{t['median_ms']:>10.2f}{t['iqr_ms']:>9.2f}{rate:>14.3g}"
                    f"{(f'{speedup:.1f}x' if speedup else '-'):>8}{kept:>10}"
                )
    lg, cams, g = workload(3.0, 3, 35, scale=scale)
    for name, fn in variants(include_reference=False).items():
        if name == "dense (torch)" or (args.smoke and name != "hierarchical (numba)"):
            continue
        t = time_ms(lambda fn=fn: fn(lg, cams, g), min_run_time=min_run)
        rate = g.num_voxels * 3 * 35 / (t["median_ms"] * 1e-3)
        rows.append(
            {
                "case": "3 mm n=3, 35 prompts",
                "spacing_mm": 3.0,
                "views": 3,
                "prompts": 35,
                "grid": list(g.shape),
                "variant": name,
                **t,
                "voxel_view_per_s": rate,
            }
        )
        print(f"{'3 mm n=3 35p':<18}{name:<24}{t['median_ms']:>10.2f}{t['iqr_ms']:>9.2f}{rate:>14.3g}")

    # Ratios, each from fresh processes (median over processes).
    base = [
        "benchmarks/bench_backproject.py",
        "--child",
        "ratio",
        "--scale",
        str(scale),
        "--min-run-time",
        str(min_run),
    ]
    per_process = [
        run_json_subprocess([*base, "--seed", "0", *(["--with-reference"] if i == 0 else [])])
        for i in range(processes)
    ]
    ratio_1mm = statistics.median(p["1mm_n5"] / p["3mm_n5"] for p in per_process)
    ratio_35 = statistics.median(p["3mm_n3_35p"] / p["3mm_n3_1p"] for p in per_process)
    speedup_ref = per_process[0]["reference_3mm_n5"] / per_process[0]["3mm_n5"]
    memory = {}
    mem_variants = ["hierarchical (numba)", "dense (numba)"] if numba_available() else []
    for variant in [*mem_variants, "hierarchical (torch)"][: 1 if args.smoke else None]:
        memory[variant] = run_json_subprocess(
            [
                "benchmarks/bench_backproject.py",
                "--child",
                "memory",
                "--variant",
                variant,
                "--spacing",
                "1",
                "--views",
                "5",
                "--scale",
                str(scale),
            ]
        )
    if not args.smoke:
        memory["numpy reference (3 mm)"] = run_json_subprocess(
            [
                "benchmarks/bench_backproject.py",
                "--child",
                "memory",
                "--variant",
                "numpy reference",
                "--spacing",
                "3",
                "--views",
                "5",
                "--scale",
                str(scale),
            ]
        )
    print()
    print(f"reference / hierarchical, 3 mm n=5: {speedup_ref:.1f}x   (target >= 50x; process 0)")
    print(
        f"1 mm / 3 mm hierarchical, n=5: {ratio_1mm:.2f}x   (target <= 10x; median of {processes} processes: "
        + ", ".join(f"{p['1mm_n5'] / p['3mm_n5']:.2f}" for p in per_process)
        + ")"
    )
    print(
        f"35 prompts / 1 prompt, 3 mm n=3: {ratio_35:.2f}x   (target <= 10x; "
        + ", ".join(f"{p['3mm_n3_35p'] / p['3mm_n3_1p']:.2f}" for p in per_process)
        + ")"
    )
    for case in ("3mm_n5", "1mm_n5", "3mm_n3_1p", "3mm_n3_35p"):
        calls = [p[case] for p in per_process]
        with_values = [p[f"{case}_values"] for p in per_process]
        print(
            f"{case}: call {statistics.median(calls):.2f} ms, with values materialized "
            f"{statistics.median(with_values):.2f} ms (medians over processes)"
        )
    ratio_1mm_values = statistics.median(p["1mm_n5_values"] / p["3mm_n5_values"] for p in per_process)
    ratio_35_values = statistics.median(p["3mm_n3_35p_values"] / p["3mm_n3_1p_values"] for p in per_process)
    print(f"with values: 1 mm / 3 mm {ratio_1mm_values:.2f}x, 35 prompts / 1 prompt {ratio_35_values:.2f}x")
    for variant, mem in memory.items():
        extra = mem["extra_bytes"]
        text = "n/a" if extra is None else f"{extra / 2**20:.1f} MiB"
        print(
            f"peak extra memory, {variant}, 1 mm n=5: {text}   (mask {mem['mask_bytes'] / 2**20:.1f} MiB; "
            f"target <= mask + 64 MiB; kept {mem['kept']})"
            if "3 mm" not in variant
            else f"peak extra memory, {variant}, n=5: {text}"
        )
    if args.json:
        out = metadata(
            "cpu",
            dtype="float32",
            image=list(IMAGE),
            extent_mm=list(EXTENT_MM),
            scale=scale,
            numba=numba_available(),
        )
        out.update(
            rows=rows,
            ratio_processes=per_process,
            ratio_1mm_over_3mm=ratio_1mm,
            ratio_35_over_1_prompt=ratio_35,
            ratio_1mm_over_3mm_with_values=ratio_1mm_values,
            ratio_35_over_1_prompt_with_values=ratio_35_values,
            speedup_reference_3mm_n5=speedup_ref,
            memory=memory,
            voxels=math.prod(workload(3.0, 2, 1, scale=scale)[2].shape),
        )
        args.json.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

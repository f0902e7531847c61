"""Interactive latency of `DigitalTwin.localize` (issue 14): one prompt and eight, warm, per configuration.

The torso phantom (3 mm), three Loop-X views of 128² (AP, oblique, lateral) around the lumbar spine, the
oracle at Table 1 severity 1.0; segmentations are cached by the twin after the first call, so the times
are fusion + post-processing (+ the uncertainty), what a user waits for on each question.
Targets on a quiet 2-core machine: <= 40 ms for one prompt, <= 100 ms for eight (medians; the fastest
block is printed too).

Run: ``.venv/bin/python benchmarks/bench_latency.py [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torch.utils.benchmark import Timer

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import metadata

import fluorotwin as ft
from fluorotwin.backproject import compile_numba
from fluorotwin.estimators import CONFIGS

PROMPTS = ["lumbar vertebrae", "sacrum", "liver", "right kidney", "left kidney", "spleen", "L3", "aorta"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--spacing", type=float, default=3.0)
    parser.add_argument("--min-run-time", type=float, default=1.0)
    args = parser.parse_args(argv)
    compile_numba(wait=True)
    phantom = ft.phantom.torso(seed=0, spacing_mm=args.spacing)
    oracle = ft.segment.OracleSegmenter(phantom, 1.0, seed=0, output_size=(128, 128))
    target = tuple(phantom.centroid("lumbar vertebrae").tolist())
    preset = ft.carm.LOOP_X.replace(pixels=(128, 128))
    views = [ft.View(None, p.camera(), timestamp=float(i), view_id=f"v{i}", pose=p)
             for i, p in enumerate(preset.replace(alpha=a, isocenter=target) for a in (0.0, 40.0, 90.0))]
    rows = []
    for name, config in CONFIGS.items():
        twin = ft.DigitalTwin(oracle, rule=config)
        for v in views:
            twin.add(v)
        twin.localize_many(PROMPTS)  # segment once (cached), compile/load kernels
        for label, call in (("1 prompt", lambda t=twin: t.localize(PROMPTS[0])),
                            ("8 prompts", lambda t=twin: t.localize_many(PROMPTS))):
            ms = Timer("call()", globals={"call": call}).blocked_autorange(min_run_time=args.min_run_time)
            # The fastest block too: on a shared or virtual machine whose speed drifts, the median moves
            # with the other load while the fastest block stays near the quiet machine's time.
            best = min(ms.times)
            rows.append({"config": name, "case": label, "median_ms": ms.median * 1e3, "iqr_ms": ms.iqr * 1e3,
                         "best_ms": best * 1e3})
            print(f"{name:>9} {label:>9}: {ms.median * 1e3:7.1f} ms (IQR {ms.iqr * 1e3:.1f}, "
                  f"fastest block {best * 1e3:.1f})")
    if args.json:
        args.json.write_text(json.dumps({"meta": metadata(device="cpu"), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

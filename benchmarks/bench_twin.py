"""The twin users call, measured: `DigitalTwin.localize_many` on phantom sessions with a calibrated oracle.

For each phantom seed: a Loop-X session of `--views` realistic poses (`fluorotwin.phantom.random_views`),
the oracle calibrated per prompt to the paper's Table 1 DICE, and `--subsets` subsets of 2..5 views
pairwise >= 30° apart (so that the twin's own view selection fuses all of them, as in the paper's
"images with common structures"); the prompts of a subset are those the oracle's ground truth shows in
every one of its images. Each subset is given to a fresh `DigitalTwin` (history: the other views, then
the current one) for every configuration, and scored against the structure voxels the current view sees:

* centroid error (mm), box precision and recall (box-to-box, `fluorotwin.metrics.bbox_precision_recall`),
  how often each mode occurs and why;
* the uncertainty's calibration: how often the true centroid lies in the nominal 50/80/90/95% regions,
  per number of views;
* next-view advice (`--advice`): on 2-view subsets, the suggested third view (`DigitalTwin.suggest_view`)
  against a random reachable third view at least 30° from both, centroid error after each.

Run: ``.venv/bin/python benchmarks/bench_twin.py --seeds 0 3 4 --subsets 120 --advice 40`` (JSON with
every record in --output). ``--smoke`` runs one tiny seed.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

import fluorotwin as ft
from fluorotwin.estimators import BEST, CONFIGS, config_from
from fluorotwin.evaluate.tables import PAPER_TABLE1
from fluorotwin.geometry.carm import LOOP_X, MOBILE_CARM
from fluorotwin.metrics import bbox_precision_recall, mask_centroid, restrict_to_view
from fluorotwin.segment.oracle import OracleSegmenter, calibrate

LEVELS = (0.5, 0.8, 0.9, 0.95)


def _session(seed, n_views, spacing, logits, preset="loopx", exact=False, strip_poses=False):
    phantom = ft.phantom.torso(seed=seed, spacing_mm=spacing)
    device = LOOP_X if preset == "loopx" else MOBILE_CARM
    views = ft.phantom.random_views(phantom, n_views, preset=device, seed=seed,
                                    downsample=10 if preset == "loopx" else 8, repeat_fraction=0.0)
    if strip_poses:  # cameras only, as from DICOM, DeepDRR, DiffDRR or OpenCV
        views = [ft.View(v.image, v.camera, v.timestamp, v.view_id) for v in views]
    size = (logits, logits)
    prompts = [p for p in PAPER_TABLE1 if bool(phantom.mask(p).any())]
    base = OracleSegmenter(phantom, 0.0, seed, output_size=size, ground_truth="sampled")
    if exact:
        return phantom, views, base, prompts
    targets = {p: PAPER_TABLE1[p][0] for p in prompts}
    cal = calibrate(
        phantom, prompts, views, targets, seed=seed, output_size=size, iterations=8, oracle=base, max_views=12
    )
    oracle = base.with_severity(cal.severity)
    # The paper skips prompts whose mean DICE is at most 0.3.
    prompts = [p for p in prompts if cal.achieved.get(p, 0.0) > 0.3]
    return phantom, views, oracle, prompts


def _draw_subsets(views, visible, rng, count, min_sep=30.0):
    """Subsets (current first) of 2..5 views pairwise >= min_sep apart, with >= 1 prompt in all of them."""
    cams = [v.camera.to(dtype=torch.float64) for v in views]
    out, tries = [], 0
    while len(out) < count and tries < count * 50:
        tries += 1
        n = int(rng.integers(2, 6))
        order = rng.permutation(len(views))
        chosen = [int(order[0])]
        for j in order[1:]:
            if len(chosen) == n:
                break
            if all(float(ft.angle_between(cams[j], cams[k])) >= min_sep for k in chosen):
                chosen.append(int(j))
        if len(chosen) < 2:
            continue
        common = np.all(visible[chosen], axis=0)
        if common.any():
            out.append((tuple(chosen), np.flatnonzero(common)))
    return out


class _Truth:
    def __init__(self, phantom, views, prompts):
        self.phantom, self.views, self.prompts = phantom, views, prompts
        self._cache = {}

    def __call__(self, v: int, p: int):
        key = (v, p)
        if key not in self._cache:
            mask = restrict_to_view(
                self.phantom.mask(self.prompts[p]), self.phantom.grid, self.views[v].camera
            )
            centre = mask_centroid(mask, self.phantom.grid) if int(mask.sum()) >= 10 else None
            self._cache[key] = (mask, centre)
        return self._cache[key]


def _localize(oracle, views, subset, prompts, config):
    twin = ft.DigitalTwin(oracle, rule=config)
    for v in (*subset[1:][::-1], subset[0]):
        twin.add(views[v])
    t0 = time.perf_counter()
    out = twin.localize_many(prompts)
    return twin, out, time.perf_counter() - t0


def _score(loc, truth_mask, truth_centre, grid):
    rec = {"mode": loc.mode, "reason": loc.reason, "n": len(loc.views)}
    if loc.centroid is None:
        rec.update(error=math.nan, precision=math.nan, recall=0.0, coverage=[False] * len(LEVELS))
        return rec
    offset = loc.centroid.to(torch.float64) - truth_centre.to(torch.float64)
    rec["error"] = float(torch.linalg.norm(offset))
    # Split along the current view's principal axis (depth) and across it (what its own image fixes).
    axis = loc.current.camera.to(dtype=torch.float64, device="cpu").principal_axis
    depth = float(offset @ axis)
    rec["depth_error"] = abs(depth)
    rec["lateral_error"] = float(torch.linalg.norm(offset - depth * axis))
    pr = bbox_precision_recall(loc.bbox, truth_mask, grid) if loc.bbox is not None else None
    rec["precision"] = math.nan if pr is None else float(pr.precision)
    rec["recall"] = 0.0 if pr is None else float(pr.recall)
    unc = loc.uncertainty
    rec["coverage"] = [bool(unc is not None and unc.contains(truth_centre, q)) for q in LEVELS]
    rec["mahalanobis"] = math.nan if unc is None else unc.mahalanobis(truth_centre)
    rec["box_confidence"] = loc.box_confidence
    return rec


def run_seed(seed, args, configs):
    t0 = time.perf_counter()
    phantom, views, oracle, prompts = _session(seed, args.views, args.spacing, args.logits, args.preset,
                                               args.exact, args.strip_poses)
    visible = np.array([[bool(oracle.ground_truth(v, p).sum() >= 20) for p in prompts] for v in views])
    rng = np.random.default_rng(1000 + seed)
    subsets = _draw_subsets(views, visible, rng, args.subsets)
    truth = _Truth(phantom, views, prompts)
    records = []
    latency = defaultdict(list)
    for subset, common in subsets:
        keep = [p for p in common if truth(subset[0], p)[1] is not None]
        if not keep:
            continue
        names = [prompts[p] for p in keep]
        for config in configs:
            _, locs, seconds = _localize(oracle, views, subset, names, config)
            latency[config.name].append((len(names), seconds))
            for p, loc in zip(keep, locs):
                mask, centre = truth(subset[0], p)
                records.append(
                    {
                        "seed": seed,
                        "config": config.name,
                        "prompt": prompts[p],
                        "subset": subset,
                        **_score(loc, mask, centre, phantom.grid),
                    }
                )
    advice = _advice(seed, phantom, views, oracle, prompts, visible, truth, rng, args.advice,
                     args.advice_pool)
    print(
        f"seed {seed}: {len(subsets)} subsets, {len(prompts)} prompts, {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    return records, advice, {k: v for k, v in latency.items()}


def _advice(seed, phantom, views, oracle, prompts, visible, truth, rng, count, pool=0):
    """Suggested vs random reachable third view after two views, on the twin's default.

    With `pool` > 0, also `pool` more reachable third views per question, drawn without replacement from
    a generator of their own (so the questions and the single random draw stay those of `pool` 0): the
    mean error over the random draw and them estimates a random choice's expected error, and their
    minimum what the best of them in hindsight would give (a bound no advice from the same pool beats).
    """
    out = []
    pairs = [s for s in _draw_subsets(views, visible, rng, count * 3) if len(s[0]) == 2][:count]
    for subset, common in pairs:
        p = int(rng.choice(common))
        _, centre = truth(subset[0], p)
        if centre is None:
            continue
        twin, (loc,), _ = _localize(oracle, views, subset, [prompts[p]], BEST)
        if loc.mode != "3d":
            continue
        try:
            suggestion = twin.suggest_view(
                prompts[p], limits={"primary": (-90, 90), "secondary": (-30, 30)}, step_deg=10
            )
        except (ValueError, ft.EmptyReconstructionError):
            continue
        base = twin.current.pose
        candidates = []
        for alpha in range(-90, 91, 10):
            for beta in range(-30, 31, 10):
                pose = base.replace(alpha=float(alpha), beta=float(beta), isocenter=suggestion.pose.isocenter)
                cam = pose.camera(dtype=torch.float64)
                if all(
                    float(ft.angle_between(cam, v.camera.to(dtype=torch.float64))) >= 30 for v in twin.history
                ):
                    candidates.append(pose)
        pick = int(rng.integers(len(candidates)))
        random_pose = candidates[pick]
        others = [c for i, c in enumerate(candidates) if i != pick]
        extra = np.random.default_rng([seed, len(out), 17]).permutation(len(others))[:pool]
        trials = [("suggested", suggestion.pose), ("random", random_pose)]
        trials += [(f"pool{i}", others[int(j)]) for i, j in enumerate(extra)]
        errors, geometry = {}, []
        for name, pose in trials:
            trial = ft.DigitalTwin(oracle, rule=BEST)
            for v in twin.history:
                trial.add(v)
            trial.add(
                ft.View(
                    None,
                    pose.camera(),
                    view_id=f"{name}",
                    pose=pose,
                    timestamp=(twin.current.timestamp or 0.0) + 1.0,
                )
            )
            # The current view stays the one the question was asked in.
            (after,) = trial.localize_many([prompts[p]], current=twin.current)
            errors[name] = float(torch.linalg.norm(after.centroid - centre)) if after.found else math.nan
            if not pool:
                continue
            cam = pose.camera(dtype=torch.float64)
            geometry.append({
                "view": name, "alpha": pose.alpha, "beta": pose.beta, "error": errors[name],
                # angles (degrees) to the current view and to the other view of the pair
                "to_current": float(ft.angle_between(cam, twin.current.camera.to(dtype=torch.float64))),
                "to_other": float(min(ft.angle_between(cam, v.camera.to(dtype=torch.float64))
                                      for v in twin.history if v is not twin.current)),
                # the two-view box's image in this view, as a fraction of the image
                "box_fraction": math.nan if loc.bbox is None else float(
                    loc.bbox.project(cam).clip(cam.image_size).area / (cam.image_size[0] * cam.image_size[1])
                ),
            })
        pooled = [errors.pop(f"pool{i}") for i in range(len(extra))]
        out.append(
            {
                "seed": seed,
                "prompt": prompts[p],
                "before": float(torch.linalg.norm(loc.centroid - centre)),
                **errors,
                **({"pool": [errors["random"], *pooled], "trials": geometry} if pool else {}),
                "predicted_improvement": suggestion.improvement,
            }
        )
    return out


def summarize(records, configs):
    rows = {}
    for config in configs:
        rs = [r for r in records if r["config"] == config.name]
        by_prompt = defaultdict(list)
        for r in rs:
            by_prompt[r["prompt"]].append(r)
        per_prompt = {
            k: (
                np.nanmean([r["error"] for r in v]),
                np.nanmean([r["precision"] for r in v]),
                np.mean([r["recall"] for r in v]),
            )
            for k, v in by_prompt.items()
        }
        arr = np.array(list(per_prompt.values()))
        modes = defaultdict(int)
        for r in rs:
            modes[r["mode"] if r["mode"] == "3d" else f"2d: {r['reason'].split(';')[0]}"] += 1
        coverage = {}
        for n in (2, 3, 4, 5, "all"):
            sel = [r for r in rs if r["mode"] == "3d" and (n == "all" or r["n"] == n)]
            if sel:
                coverage[str(n)] = [
                    float(np.mean([r["coverage"][i] for r in sel])) for i in range(len(LEVELS))
                ]
        rows[config.name] = {
            "evaluations": len(rs),
            "median_error": float(np.nanmedian([r["error"] for r in rs])),
            "pooled_recall": float(np.mean([r["recall"] for r in rs])),
            "prompts": len(per_prompt),
            "centroid_error": float(np.nanmean(arr[:, 0])),
            "precision": float(np.nanmean(arr[:, 1])),
            "recall": float(np.nanmean(arr[:, 2])),
            "pooled_error": float(np.nanmean([r["error"] for r in rs])),
            # Pooled over 3D answers, per number of fused views: |depth| and across-ray error (mm).
            "error_parts": {
                str(n): [float(np.mean([r[k] for r in sel])) for k in ("depth_error", "lateral_error")]
                for n in (2, 3, 4, 5, "all")
                if (sel := [r for r in rs if "depth_error" in r and (n == "all" or r["n"] == n)])
            },
            "modes": dict(modes),
            "coverage": coverage,
        }
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 3, 4])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--subsets", type=int, default=120)
    parser.add_argument("--advice", type=int, default=40)
    parser.add_argument("--advice-pool", type=int, default=0,
                        help="more random reachable third views per advice question (mean and best of them)")
    parser.add_argument("--spacing", type=float, default=4.0)
    parser.add_argument("--logits", type=int, default=128)
    parser.add_argument("--configs", nargs="+", default=["paper", "best"])
    parser.add_argument("--output", default="benchmarks/bench_twin.json")
    parser.add_argument("--preset", choices=("loopx", "mobile"), default="loopx",
                        help="device of the session: Loop-X (SID 747 mm) or a mobile C-arm (SID 530 mm)")
    parser.add_argument("--exact", action="store_true", help="exact masks (oracle severity 0)")
    parser.add_argument("--strip-poses", action="store_true", help="give the twin cameras only, no poses")
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args(argv)
    if args.smoke:
        args.seeds, args.views, args.subsets, args.advice, args.spacing, args.logits = [0], 8, 4, 1, 8.0, 48
    torch.set_num_threads(max(1, torch.get_num_threads()))
    configs = [config_from(c) if c != "best" else BEST for c in args.configs]
    records, advice, latency = [], [], {}
    for seed in args.seeds:
        r, a, lat = run_seed(seed, args, configs)
        records += r
        advice += a
        latency[seed] = lat
    summary = {
        "per_seed": {s: summarize([r for r in records if r["seed"] == s], configs) for s in args.seeds},
        "pooled": summarize(records, configs),
    }
    if advice:
        sug = np.array([a["suggested"] for a in advice])
        rnd = np.array([a["random"] for a in advice])
        summary["advice"] = {
            "pairs": len(advice),
            "suggested_mean": float(np.nanmean(sug)),
            "random_mean": float(np.nanmean(rnd)),
            "suggested_median": float(np.nanmedian(sug)),
            "random_median": float(np.nanmedian(rnd)),
            "before_mean": float(np.nanmean([a["before"] for a in advice])),
        }
        if args.advice_pool:
            pools = [np.array(a["pool"]) for a in advice]
            summary["advice"].update(
                pool_size=max(len(x) for x in pools),  # fewer where a question has fewer reachable views
                pool_mean=float(np.nanmean([np.nanmean(x) for x in pools])),
                pool_best_mean=float(np.nanmean([np.nanmin(x) for x in pools])),
                pool_best_median=float(np.nanmedian([np.nanmin(x) for x in pools])),
                # How often the suggestion beats each drawn view, over every (question, view) pair.
                suggested_beats=float(np.mean(np.concatenate(
                    [a["suggested"] < x for a, x in zip(advice, pools)]))),
            )
    for scope, rows in [
        ("pooled", summary["pooled"]),
        *[(f"seed {s}", v) for s, v in summary["per_seed"].items()],
    ]:
        print(f"== {scope}")
        for name, row in rows.items():
            print(
                f"{name:>10}: centroid {row['centroid_error']:6.1f} mm  precision {row['precision']:.3f}  "
                f"recall {row['recall']:.3f}  (pooled {row['pooled_error']:.1f} mm, "
                f"{row['evaluations']} evals; median {row['median_error']:.1f} mm, pooled recall "
                f"{row['pooled_recall']:.2f})"
                f"  modes {row['modes']}"
            )
            for n, cov in row["coverage"].items():
                print(
                    f"{'':>12}coverage n={n}: " + "  ".join(f"{q:.0%}->{c:.2f}" for q, c in zip(LEVELS, cov))
                )
            for n, (depth, lateral) in row["error_parts"].items():
                print(f"{'':>12}n={n}: |depth| {depth:.1f} mm, across the current view {lateral:.1f} mm")
    if "advice" in summary:
        print("advice:", json.dumps(summary["advice"]))
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    meta = {
        "commit": commit,
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "args": vars(args),
        "configs": [c.name for c in configs],
        "all_configs": sorted(CONFIGS),
    }
    Path(args.output).write_text(
        json.dumps(
            {
                "meta": meta,
                "summary": summary,
                "records": records,
                "advice": advice,
                "latency": {str(k): v for k, v in latency.items()},
            },
            indent=1,
            default=str,
        )
    )


if __name__ == "__main__":
    main()

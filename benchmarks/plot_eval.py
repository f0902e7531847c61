"""Figures of docs/evaluation.md from the JSON written by benchmarks/bench_eval.py.

Usage::

    .venv/bin/python benchmarks/plot_eval.py docs/data/evaluation.json --best "<config name>"

Writes docs/figures/evaluation_per_prompt.png (per prompt, like the paper's figure: 3D centroid error
and box precision / recall, published vs our simulation under the paper's rule vs the best configuration)
and docs/figures/evaluation_configs.png (every configuration's average row).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from fluorotwin.evaluate import PAPER_AVERAGE, PAPER_TABLE1, PAPER_TABLE2


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("json")
    parser.add_argument("--best", required=True, help="name of the best configuration")
    parser.add_argument("--outdir", default="docs/figures")
    parser.add_argument("--markdown", action="store_true", help="print the tables of docs/evaluation.md")
    args = parser.parse_args()
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise ImportError("plot_eval needs matplotlib: pip install fluorotwin[viz]") from error
    with open(args.json) as f:
        data = json.load(f)
    if args.markdown:
        print(markdown(data, args.best))
    os.makedirs(args.outdir, exist_ok=True)
    paper_rows = data["tables"]["paper"]
    best_rows = data["tables"][args.best]
    prompts = [p for p in PAPER_TABLE2
               if p in paper_rows and paper_rows[p]["n"] > 0 and best_rows[p]["n"] > 0]
    prompts.sort(key=lambda p: PAPER_TABLE2[p][0])

    fig, axes = plt.subplots(1, 3, figsize=(15, 0.32 * len(prompts) + 1.8), sharey=True)
    y = np.arange(len(prompts))
    series = [("published (cadaver, FluoroSAM)", None, "#777777"),
              ("ours, paper rule", paper_rows, "#d62728"),
              (f"ours, {args.best}", best_rows, "#1f77b4")]
    metrics = [("centroid_error", 0, "3D centroid error (mm)"), ("precision_box", 2, "box precision"),
               ("recall_box", 4, "box recall")]
    for ax, (key, col, title) in zip(axes, metrics):
        for k, (label, rows, color) in enumerate(series):
            offset = (k - 1) * 0.27
            if rows is None:
                mean = np.array([PAPER_TABLE2[p][col] for p in prompts])
                std = np.array([PAPER_TABLE2[p][col + 1] for p in prompts])
            else:
                mean = np.array([rows[p][key][0] for p in prompts])
                std = np.array([rows[p][key][1] for p in prompts])
            ax.barh(y + offset, mean, height=0.26, xerr=std, color=color, label=label,
                    error_kw={"elinewidth": 0.6, "capsize": 1.5, "ecolor": "#333333"})
        ax.set_title(title)
        ax.grid(axis="x", alpha=0.3)
        if key != "centroid_error":
            ax.set_xlim(0, 1.05)
        else:
            ax.set_xlim(left=0)
    axes[0].set_yticks(y, prompts)
    axes[0].invert_yaxis()
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=3, fontsize=9, bbox_to_anchor=(0.5, 0.975))
    n = data.get("subsets", "?")
    title = (f"Digital-twin localization per prompt (mean ± std). Ours: simulated, {n} subsets of 2-5 views "
             "on a torso phantom, oracle calibrated to FluoroSAM's DICE")
    fig.suptitle(title, fontsize=10, y=0.998)
    fig.tight_layout(rect=(0, 0, 1, 0.955))
    path = os.path.join(args.outdir, "evaluation_per_prompt.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}", file=sys.stderr)

    summary = data["summary_common"]
    names = list(summary)
    fig, axes = plt.subplots(1, 3, figsize=(15, 0.36 * len(names) + 1.6), sharey=True)
    y = np.arange(len(names))
    for ax, (key, title) in zip(axes, [("centroid_error", "mean 3D centroid error (mm)"),
                                       ("precision_box", "box precision (box-to-box)"),
                                       ("recall_box", "box recall (box-to-box)")]):
        values = [summary[n][key][0] for n in names]
        colors = ["#d62728" if n == "paper" else "#1f77b4" if n == args.best else "#aaaaaa" for n in names]
        ax.barh(y, values, color=colors)
        ax.axvline(PAPER_AVERAGE[key][0], color="#333333", ls="--", lw=1,
                   label="published (paper)" + (" = target floor" if key == "recall_box" else ""))
        ax.set_xlim(0, 1.18 * max(max(values), PAPER_AVERAGE[key][0]))
        for yy, v in zip(y, values):
            ax.text(v, yy, f" {v:.1f}" if key == "centroid_error" else f" {v:.2f}", va="center", fontsize=7)
        ax.set_title(title)
        ax.grid(axis="x", alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    axes[0].set_yticks(y, names)
    axes[0].invert_yaxis()
    fig.suptitle("Fusion configurations on the same subsets (averages over prompts; red = paper rule, blue = "
                 "default); simulated segmentations", fontsize=10)
    fig.tight_layout()
    path = os.path.join(args.outdir, "evaluation_configs.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}", file=sys.stderr)


def markdown(data: dict, best: str) -> str:
    """The tables of docs/evaluation.md, from bench_eval's JSON (so that no number is copied by hand)."""
    out = []
    summary = data["summary_common"]
    base = summary["paper"]
    # Runs before the depth error was recorded have no such column.
    has_depth = "depth_error" in base
    depth_head = " depth error (mm) |" if has_depth else ""
    out.append(f"| configuration | 3D centroid error (mm) | vs paper rule |{depth_head} box precision | "
               "vs paper rule | box recall | voxel precision | voxel recall | empty |")
    out.append("|---" * (10 if has_depth else 9) + "|")
    pa = PAPER_AVERAGE
    err, prec, rec = pa["centroid_error"], pa["precision_box"], pa["recall_box"]
    dash = " – |" if has_depth else ""
    out.append(f"| **published** (paper, cadaver + FluoroSAM) | {err[0]:.2f} ± {err[1]:.2f} | – |{dash} "
               f"{prec[0]:.2f} ± {prec[1]:.2f} | – | {rec[0]:.2f} ± {rec[1]:.2f} | – | – | – |")
    for name, s in summary.items():
        label = f"**{name}**" if name in ("paper", best) else name
        depth = f" {s['depth_error'][0]:.1f} |" if has_depth else ""
        d_err = 100 * (s["centroid_error"][0] / base["centroid_error"][0] - 1)
        d_prec = 100 * (s["precision_box"][0] / base["precision_box"][0] - 1)
        out.append(f"| {label} | {s['centroid_error'][0]:.1f} ± {s['centroid_error'][1]:.1f} | "
                   f"{d_err:+.1f}% |{depth} "
                   f"{s['precision_box'][0]:.3f} ± {s['precision_box'][1]:.2f} | {d_prec:+.1f}% | "
                   f"{s['recall_box'][0]:.3f} ± {s['recall_box'][1]:.2f} | {s['precision_voxel'][0]:.3f} | "
                   f"{s['recall_voxel'][0]:.3f} | {s['empty']:.3f} |")
    out.append("")
    if len(data.get("per_phantom", {})) > 1:
        out.append("| phantom seed | centroid paper (mm) | centroid best (mm) | change | precision paper | "
                   "precision best | change | recall paper | recall best |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        for seed, rows in data["per_phantom"].items():
            a, b = rows["paper"], rows[best]
            out.append(f"| {seed} | {a['centroid_error'][0]:.1f} | {b['centroid_error'][0]:.1f} | "
                       f"{100 * (b['centroid_error'][0] / a['centroid_error'][0] - 1):+.1f}% | "
                       f"{a['precision_box'][0]:.3f} | {b['precision_box'][0]:.3f} | "
                       f"{100 * (b['precision_box'][0] / a['precision_box'][0] - 1):+.1f}% | "
                       f"{a['recall_box'][0]:.3f} | {b['recall_box'][0]:.3f} |")
        out.append("")
    if "mode_counts" in data:  # runs before the twin-based runner have none
        out.append(mode_table(data))
        out.append("")
    out.append("| prompt | err published | err paper rule | err best | P published | P paper | P best | "
               "R published | R paper | R best | n |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|")
    paper_rows, best_rows = data["tables"]["paper"], data["tables"][best]
    for prompt, ref in PAPER_TABLE2.items():
        if prompt not in paper_rows or paper_rows[prompt]["n"] == 0:
            out.append(f"| {prompt} | {ref[0]:.1f} | – | – | {ref[2]:.2f} | – | – | {ref[4]:.2f} | – | – "
                       "| 0 |")
            continue
        a, b = paper_rows[prompt], best_rows[prompt]
        ea, eb = a["centroid_error"][0], b["centroid_error"][0]
        pa_, pb = a["precision_box"][0], b["precision_box"][0]
        ra, rb = a["recall_box"][0], b["recall_box"][0]
        out.append(f"| {prompt} | {ref[0]:.1f} | {ea:.1f} | {eb:.1f} | {ref[2]:.2f} | {pa_:.2f} | {pb:.2f} | "
                   f"{ref[4]:.2f} | {ra:.2f} | {rb:.2f} | {a['n']} |")
    out.append("")
    out.append("| prompt | DICE published | DICE oracle (calibrated) | 2D centroid err published (mm) | "
               "2D centroid err oracle (mm) |")
    out.append("|---|---|---|---|---|")
    for prompt, (dice, _, err, _) in PAPER_TABLE1.items():
        ours = data["single_image"].get(prompt)
        if ours is None:
            out.append(f"| {prompt} | {dice:.2f} | (not evaluated: oracle DICE ≤ 0.3) | {err:.1f} | – |")
        else:
            d_mean, d_std, e_mean = ours[0], ours[1], ours[2]
            out.append(f"| {prompt} | {dice:.2f} | {d_mean:.2f} ± {d_std:.2f} | {err:.1f} | {e_mean:.1f} |")
    return "\n".join(out)


def mode_table(data: dict) -> str:
    """Markdown: per configuration, how often each mode occurred and why (bench_eval's "mode_counts")."""
    out = ["| configuration | mode | reason | evaluations | share |", "|---|---|---|---|---|"]
    for name, rows in data["mode_counts"].items():
        total = sum(r["evaluations"] for r in rows)
        for r in rows:
            reason = r["reason"] or "–"
            out.append(f"| {name} | {r['mode']} | {reason} | {r['evaluations']} | "
                       f"{100 * r['evaluations'] / total:.1f}% |")
    return "\n".join(out)


if __name__ == "__main__":
    main()

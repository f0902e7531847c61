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

import numpy as np

from fluorotwin.evaluate import PAPER_AVERAGE, PAPER_TABLE2


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("json")
    parser.add_argument("--best", required=True, help="name of the best configuration")
    parser.add_argument("--outdir", default="docs/figures")
    args = parser.parse_args()
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise ImportError("plot_eval needs matplotlib: pip install fluorotwin[viz]") from error
    with open(args.json) as f:
        data = json.load(f)
    os.makedirs(args.outdir, exist_ok=True)
    paper_rows = data["tables"]["paper"]
    best_rows = data["tables"][args.best]
    prompts = [p for p in PAPER_TABLE2 if p in paper_rows]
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
    axes[0].legend(loc="lower right", fontsize=8)
    n = data.get("subsets", "?")
    title = (f"Digital-twin localization per prompt (mean ± std). Ours: simulated, {n} subsets of 2-5 views "
             "on a torso phantom, oracle calibrated to FluoroSAM's DICE")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = os.path.join(args.outdir, "evaluation_per_prompt.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")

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
        ax.axvline(PAPER_AVERAGE[key][0], color="#333333", ls="--", lw=1, label="published (paper)")
        if key == "recall_box":
            ax.axvline(0.7, color="#2ca02c", ls=":", lw=1.2, label="target recall 0.7")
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
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""The uncertainty's calibration plot of docs/evaluation.md, from a `bench_twin.py` JSON.

For each number of views n (and all together): the fraction of evaluations whose true centroid lies in
the nominal q region of `Localization.uncertainty`, against q. Calibrated means on the diagonal.

Run: ``.venv/bin/python benchmarks/plot_uncertainty.py benchmarks/bench_twin.json --config pairwise
--output docs/figures/uncertainty_calibration.png``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy.stats import chi2


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("json", type=Path)
    parser.add_argument("--config", default="pairwise")
    parser.add_argument("--output", type=Path, default=Path("docs/figures/uncertainty_calibration.png"))
    args = parser.parse_args(argv)
    data = json.loads(args.json.read_text())
    records = [r for r in data["records"] if r["config"] == args.config and r["mode"] == "3d"
               and r.get("mahalanobis") is not None and np.isfinite(r["mahalanobis"])]
    levels = np.linspace(0.05, 0.99, 40)
    fig, ax = plt.subplots(figsize=(5.2, 5.0))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    seeds = sorted({r["seed"] for r in records})
    for n in (2, 3, 4, 5, "all"):
        sel = np.array([r["mahalanobis"] for r in records if n == "all" or r["n"] == n])
        if sel.size < 10:
            continue
        observed = [(sel**2 <= chi2.ppf(q, 3)).mean() for q in levels]
        ax.plot(levels, observed, lw=2.5 if n == "all" else 1.3, color="k" if n == "all" else None,
                label=f"n = {n} ({sel.size})" if n != "all" else f"all ({sel.size})")
    ax.axvline(0.9, color="0.8", lw=0.8)
    ax.axhspan(0.85, 0.95, xmin=0.0, xmax=1.0, color="tab:green", alpha=0.08, label="target at 90%: 85–95%")
    ax.set_xlabel("nominal probability of the region")
    ax.set_ylabel("fraction of true centroids inside")
    ax.set_title(f"Centroid uncertainty, config '{args.config}', seeds {', '.join(map(str, seeds))}")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

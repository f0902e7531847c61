"""Figure: AP and lateral DRRs of the parametric torso with projected ground-truth masks.

Run from the repository root: ``python docs/figures/phantom.py`` (writes docs/figures/phantom_drr.png).

Geometry: the Loop-X source-isocentre and source-detector distances (`fluorotwin.geometry.carm.LOOP_X`)
with a virtual 1400 x 700 mm detector at 384 x 192 pixels, so that the whole torso (about 840 mm from
mid-femur to C7) fits in one view; the isocentre sits on the spine at T12/L1. Images are as seen from
the source (docs/conventions.md): in the AP view the source is posterior, so the patient's right is on
the image's right; in the lateral view (LAO 90: source on the patient's right, detector on the left)
anterior is on the image's right.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from fluorotwin.geometry.carm import LOOP_X
from fluorotwin.phantom import torso

OUT = Path(__file__).with_name("phantom_drr.png")
PROMPTS = {
    "lower lumbar vertebrae": (0.95, 0.35, 0.15),
    "right lung": (0.2, 0.55, 1.0),
    "liver": (0.85, 0.2, 0.65),
    "left femur": (0.2, 0.85, 0.3),
    "heart": (1.0, 0.85, 0.1),
}


def main() -> None:
    phantom = torso(seed=0, spacing_mm=2.0)
    iso = phantom.centroid("T12").tolist()
    iso = (0.0, iso[1], iso[2] - 60.0)
    scout = LOOP_X.replace(detector_size=(1400.0, 700.0), pixels=(384, 192), isocenter=iso)
    views = {
        "AP (source posterior)\npatient's right on image right": scout.replace(alpha=0.0),
        "Lateral (LAO 90, source on patient's right)\nanterior on image right": scout.replace(alpha=90.0),
    }
    fig, axes = plt.subplots(1, 2, figsize=(9, 9.6))
    for ax, (title, pose) in zip(axes, views.items()):
        camera = pose.camera()
        # Window the log-converted radiograph on the body (air excluded), as a viewing station would.
        line = phantom.drr(camera, output="line_integral").numpy()
        lo, hi = np.percentile(line[line > 0.3], [1.0, 99.7])
        image = np.clip((line - lo) / (hi - lo), 0.0, 1.0)
        rgb = np.repeat(image[..., None], 3, axis=-1)
        masks = {prompt: phantom.project_mask(prompt, camera).numpy() for prompt in PROMPTS}
        for prompt, mask in masks.items():
            rgb[mask] = 0.75 * rgb[mask] + 0.25 * np.asarray(PROMPTS[prompt])
        ax.imshow(rgb, interpolation="bilinear")
        for prompt, mask in masks.items():
            ax.contour(mask.astype(float), levels=[0.5], colors=[PROMPTS[prompt]], linewidths=1.2)
        ax.set_title(title, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Patch(color=c, label=p) for p, c in PROMPTS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=9, frameon=False)
    fig.suptitle("fluorotwin parametric torso (seed 0, 2 mm): DRRs with projected masks", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

"""Localize a prompt in 3D from two views of the synthetic torso phantom.

An AP and a lateral shot of the phantom are taken with a Loop-X-like C-arm, segmented by the phantom's
oracle (exact projected masks), and fused by the digital twin. The script prints the 3D centroid and box
next to the ground truth and, with --output, draws both views and the 3D result.

    python examples/localize_two_views.py --prompt "lumbar vertebrae" --output out/
    python examples/localize_two_views.py --small          # seconds (what CI runs)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fluorotwin import metrics
from fluorotwin.geometry.carm import LOOP_X
from fluorotwin.phantom import torso
from fluorotwin.reconstruction import Reconstruction
from fluorotwin.segment import OracleSegmenter
from fluorotwin.twin import DigitalTwin
from fluorotwin.views import View


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompt", default="lumbar vertebrae")
    parser.add_argument("--small", action="store_true", help="coarse phantom and small images (CI)")
    parser.add_argument("--output", type=Path, help="folder for the figure (needs matplotlib)")
    args = parser.parse_args(argv)
    spacing, pixels = (6.0, 96) if args.small else (3.0, 288)

    phantom = torso(seed=0, spacing_mm=spacing)
    isocenter = tuple(phantom.centroid(args.prompt).tolist())  # world LPS, mm
    twin = DigitalTwin(OracleSegmenter(phantom))
    for name, alpha in (("AP", 0.0), ("lateral", 90.0)):  # DICOM primary angle, LAO positive
        pose = LOOP_X.replace(pixels=(pixels, pixels), alpha=alpha, isocenter=isocenter)
        camera = pose.camera()
        twin.add(View(phantom.drr(camera), camera, view_id=name, pose=pose))

    found = twin.localize(args.prompt)
    truth = phantom.mask(args.prompt)
    error = metrics.centroid_error(found.centroid, metrics.mask_centroid(truth, phantom.grid))
    precision, recall = metrics.bbox_precision_recall(found.bbox, truth, phantom.grid)
    print(f"{args.prompt!r}: mode {found.mode}, views {found.views}")
    print(f"  centroid {[round(x, 1) for x in found.centroid.tolist()]} mm (LPS), error {error:.1f} mm")
    print(f"  box precision {precision:.2f}, recall {recall:.2f}")

    if args.output is not None:
        from matplotlib.figure import Figure

        from fluorotwin import viz

        args.output.mkdir(parents=True, exist_ok=True)
        fig = Figure(figsize=(15, 5), layout="constrained")
        for i, view in enumerate(twin.history):
            logits = twin.segment(view, [args.prompt])[0]
            rect = twin.collimation(args.prompt, view.camera)
            viz.overlay(view, {args.prompt: logits}, rect={args.prompt: rect}, box={args.prompt: found.bbox},
                        ax=fig.add_subplot(1, 3, i + 1),
                        title=f"{view.view_id}, as seen from the source")
        true_set = Reconstruction.from_mask(phantom.grid, truth)
        viz.plot_scene(None, points=found.reconstruction.points, truth=true_set.points, box=found.bbox,
                       truth_box=true_set.bbox, ax=fig.add_subplot(1, 3, 3, projection="3d"),
                       title="reconstruction vs ground truth\n(whole structure; world LPS, mm)")
        # "tight" keeps the 3D axis labels, which constrained layout does not measure, inside the picture.
        fig.savefig(args.output / "localize_two_views.png", dpi=100, bbox_inches="tight")
        print(f"wrote {args.output / 'localize_two_views.png'}")
    return error


if __name__ == "__main__":
    main()

"""Plug in your own segmenter: a function or a class that maps (view, prompts) to logits.

fluorotwin's `Segmenter` protocol is one call, `segmenter(view, prompts) -> (len(prompts), h, w)` logits
(probability = sigmoid; positive = logit > 0), at the image's resolution or a lower one over the same
detector area. Real models read `view.image`. This example writes a tiny image-based "model" (bone is
bright in a DRR: in each row, the brightest pixels near the image's vertical midline are "vertebrae"),
validates it with `check_segmenter`, and lets the digital twin fuse it over three views.

    python examples/custom_segmenter.py
    python examples/custom_segmenter.py --small   # seconds (what CI runs)
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import torch

from fluorotwin import metrics
from fluorotwin.geometry.carm import LOOP_X
from fluorotwin.phantom import torso
from fluorotwin.segment import CallableSegmenter, Segmenter, check_segmenter
from fluorotwin.twin import DigitalTwin
from fluorotwin.views import View


class BrightSpine:
    """A class-style segmenter: knows one prompt, "vertebrae", and reads the image's pixels.

    In each image row, the pixels of a central band brighter than that row's `quantile` of the band are
    called spine: in an AP-ish view of the lumbar spine the vertebrae are the brightest part of each row.
    """

    def __init__(self, quantile: float = 0.5, band: float = 0.12) -> None:
        self.quantile = quantile
        self.band = band  # half-width of the central band, as a fraction of the image width

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        image = view.image if view.image.ndim == 2 else view.image.mean(0)
        w = image.shape[-1]
        columns = (torch.arange(w) + 0.5) / w
        central = (columns - 0.5).abs() < self.band
        threshold = torch.quantile(image[:, central], self.quantile, dim=1, keepdim=True)  # per row
        scale = 20.0 / (image.max() - image.min()).clamp_min(1e-6)  # about ±10 logits over the image
        logits = torch.where(central, (image - threshold) * scale, torch.full_like(image, -10.0))
        out = [logits if p == "vertebrae" else torch.full_like(image, -10.0) for p in prompts]
        return torch.stack(out).float()


def threshold_function(view: View, prompt: str) -> torch.Tensor:
    """A function-style segmenter, one prompt at a time (wrapped by CallableSegmenter(per_prompt=True))."""
    return BrightSpine()(view, [prompt])[0]


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="coarse phantom and small images (CI)")
    args = parser.parse_args(argv)
    spacing, pixels = (6.0, 96) if args.small else (3.0, 288)

    model = BrightSpine()
    print("satisfies the Segmenter protocol:", isinstance(model, Segmenter))  # it only sees __call__ ...
    check_segmenter(model)  # ... check_segmenter runs it on a tiny view and validates the logits
    check_segmenter(CallableSegmenter(threshold_function, per_prompt=True))

    phantom = torso(seed=0, spacing_mm=spacing)
    isocenter = tuple(phantom.centroid("lumbar vertebrae").tolist())
    twin = DigitalTwin(model)
    for i, (alpha, beta) in enumerate(((0.0, 0.0), (35.0, 0.0), (-35.0, 0.0))):  # the spine stays central
        pose = LOOP_X.replace(pixels=(pixels, pixels), alpha=alpha, beta=beta, isocenter=isocenter)
        camera = pose.camera()
        twin.add(View(phantom.drr(camera), camera, view_id=f"view {i}", pose=pose))

    found = twin.localize("vertebrae")
    truth = metrics.restrict_to_view(phantom.mask("vertebrae"), phantom.grid, twin.current.camera)
    error = metrics.centroid_error(found.centroid, metrics.mask_centroid(truth, phantom.grid))
    print(f"vertebrae by a threshold 'model': mode {found.mode}, {found.reconstruction.count} voxels, "
          f"centroid error {error:.1f} mm against the vertebrae the current view shows")
    return error


if __name__ == "__main__":
    main()

"""The segmenter plug-in protocol and its run-time checker.

A segmenter turns one view and a list of text prompts into per-prompt **logits**: `[len(prompts), h, w]`
float, probability = sigmoid(logit), "positive" = logit > 0. The logits cover the whole detector area of
the view: `(h, w)` is the image's `(H, W)` or a lower resolution over the same area, whose camera is
`view.camera.resized((h, w))` (see `logits_camera`). A model encodes the image once per call, so callers
pass every prompt they need for a view in one call.

`typing.runtime_checkable` only sees that `__call__` exists; `check_segmenter` runs the plug-in on a tiny
input and validates what it returns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch

from ..geometry.camera import Camera
from ..geometry.carm import CArmPose
from ..views import View

#: Prompts `check_segmenter` uses when none are given: one plain organ and one group, both in every
#: vocabulary the library ships (`fluorotwin.anatomy`).
DEFAULT_CHECK_PROMPTS = ("vertebrae", "liver")


@runtime_checkable
class Segmenter(Protocol):
    """Anything that maps (view, prompts) to logits.

    Methods
    -------
    __call__(view, prompts) -> (len(prompts), h, w) float tensor
        `view` : View (real models read `view.image`; the phantom oracle reads `view.camera`);
        `prompts` : sequence of str. Returns finite logits covering the view's detector area, at the
        image's resolution or a lower one over the same area (`logits_camera` gives its camera).
    """

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor: ...


def check_prompts(prompts: object) -> tuple[str, ...]:
    """Validate a sequence of non-empty prompt strings (a bare string is refused: it is not a list)."""
    if isinstance(prompts, str) or not isinstance(prompts, Sequence):
        raise TypeError(f"prompts: expected a sequence of strings such as ['liver'], got {prompts!r}")
    out = tuple(prompts)
    for i, p in enumerate(out):
        if not isinstance(p, str) or not p.strip():
            raise TypeError(f"prompts[{i}]: expected a non-empty string, got {p!r}")
    return out


def logits_camera(view: View, logits: torch.Tensor) -> Camera:
    """The camera of a logits map `(..., h, w)` of `view`: the view's camera resized to (h, w)."""
    size = tuple(int(s) for s in logits.shape[-2:])
    return view.camera if size == view.camera.image_size else view.camera.resized(size)


def validate_logits(
    logits: object,
    view: View,
    prompts: Sequence[str],
    *,
    name: str = "logits",
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Check a segmenter's output for one view and return it unchanged.

    Parameters
    ----------
    logits : object
        What the segmenter returned; expected a floating tensor `(len(prompts), h, w)`, finite, with
        (h, w) of the view's aspect ratio (within one pixel) and at most its resolution.
    view : View
    prompts : sequence of str
    device : torch device, optional
        When given, the tensor must live there.

    Raises
    ------
    TypeError, ValueError
        Naming `name`, the expectation and what came.
    """
    if not isinstance(logits, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape (len(prompts), H, W), "
                        f"got {type(logits).__name__}")
    if not logits.is_floating_point():
        raise TypeError(f"{name}: expected a floating dtype (logits), got {logits.dtype}")
    if logits.ndim != 3 or logits.shape[0] != len(prompts):
        raise ValueError(f"{name}: expected shape (len(prompts), H, W) = ({len(prompts)}, H, W), "
                         f"got {tuple(logits.shape)}")
    h, w = view.camera.image_size
    lh, lw = int(logits.shape[1]), int(logits.shape[2])
    # A lower resolution must keep the aspect ratio up to the rounding of one pixel.
    if lh > h or lw > w or lh == 0 or lw == 0 or abs(lh / h - lw / w) > 1.0 / min(lh, lw):
        raise ValueError(f"{name}: expected (H, W) = {(h, w)} to match view.camera.image_size, or a lower "
                         f"resolution of the same aspect ratio, got {(lh, lw)}")
    if device is not None and logits.device != torch.device(device):
        raise ValueError(f"{name}: expected a tensor on device {torch.device(device)}, got {logits.device}")
    if not bool(torch.isfinite(logits).all()):
        raise ValueError(f"{name}: expected finite logits, got NaN or inf")
    return logits


def tiny_view(size: int = 32, *, image: bool = True, seed: int = 0) -> View:
    """A small AP mobile-C-arm view of the world origin (for plug-in checks): `size` x `size` pixels.

    The image, when asked for, is seeded noise in [0, 1] so that models that read pixels have input.
    """
    pose = CArmPose(sid=530.0, sdd=1020.0, detector_size=(298.0, 298.0), pixels=(size, size))
    pixels = None
    if image:
        generator = torch.Generator().manual_seed(seed)
        pixels = torch.rand((size, size), generator=generator, dtype=torch.float32)
    return View(pixels, pose.camera(), view_id=f"check-{size}-{seed}", pose=pose)


def check_segmenter(
    segmenter: object,
    view: View | None = None,
    prompts: Sequence[str] = DEFAULT_CHECK_PROMPTS,
    *,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Run a segmenter plug-in once on a tiny input and validate its output.

    Parameters
    ----------
    segmenter : object
        Expected to satisfy `Segmenter` (a callable `(view, prompts) -> logits`).
    view : View, optional
        The input; by default `tiny_view()`: a 32 x 32 AP view of the world origin with a noise image
        (pass a view of your phantom for the oracle, whose structures are elsewhere).
    prompts : sequence of str
        Prompts to ask for (default: "vertebrae", "liver").
    device : torch device, optional
        When given, the logits must come back on it.

    Returns
    -------
    logits : (len(prompts), h, w) float tensor, as the segmenter returned it.

    Raises
    ------
    TypeError
        If `segmenter` is not callable or returns something other than a floating tensor.
    ValueError
        If the shape, resolution, device or finiteness is wrong; the message names what came.
    """
    if not callable(segmenter):
        raise TypeError(f"segmenter: expected a callable (view, prompts) -> logits, "
                        f"got {type(segmenter).__name__}")
    prompts = check_prompts(prompts)
    if view is None:
        view = tiny_view()
    elif not isinstance(view, View):
        raise TypeError(f"view: expected a View or None, got {type(view).__name__}")
    out = segmenter(view, list(prompts))
    label = f"{type(segmenter).__name__}(view, {list(prompts)!r})"
    return validate_logits(out, view, prompts, name=label, device=device)


def is_finite_number(value: object) -> bool:
    """True for a real, finite int or float (bool excluded)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

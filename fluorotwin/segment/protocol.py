"""The segmenter plug-in protocol and its run-time checker.

A segmenter turns one view and a list of text prompts into per-prompt **logits**: `[len(prompts), h, w]`
float, probability = sigmoid(logit), "positive" = logit > 0. The logits cover the whole detector area of
the view: `(h, w)` is the image's `(H, W)` or a lower resolution over the same area, whose camera is
`view.camera.resized((h, w))` (see `logits_camera`). A model encodes the image once per call, so callers
pass every prompt they need for a view in one call.

Confidence (optional)
---------------------
A segmenter that can tell how much to trust each of its answers (FluoroSAM's predicted IoU, the oracle's
imitation of it) also satisfies `ConfidentSegmenter`:

    segment_with_confidence(view, prompts) -> (logits, confidence)

with `logits` exactly what `__call__(view, prompts)` returns and `confidence` a `(len(prompts),)` float32
tensor in [0, 1] (one value per prompt of this view: the predicted IoU of the returned mask with the
truth), or None when the segmenter cannot tell for this call. Consumers (the twin, the evaluation) call
the module-level `segment_with_confidence(segmenter, view, prompts)`, which works for *any* segmenter
(confidence None for those without the method) and validates both outputs. Confidence is returned with
the logits, never kept on the segmenter, so concurrent calls cannot read each other's values.

`typing.runtime_checkable` only sees that the methods exist; `check_segmenter` runs the plug-in on a tiny
input and validates what it returns (both methods, for a `ConfidentSegmenter`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch

from ..geometry.camera import Camera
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


@runtime_checkable
class ConfidentSegmenter(Segmenter, Protocol):
    """A `Segmenter` that also says how much each answer is to be trusted.

    Methods
    -------
    __call__(view, prompts) -> (len(prompts), h, w) float tensor
        As for `Segmenter`.
    segment_with_confidence(view, prompts) -> (logits, confidence)
        `logits` as `__call__` returns them; `confidence` a `(len(prompts),)` float tensor in [0, 1] (the
        predicted IoU of each prompt's mask with the truth in this view), or None when the segmenter
        cannot tell for this call.
    """

    def segment_with_confidence(
        self, view: View, prompts: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor | None]: ...


def check_view_and_prompts(view: object, prompts: object) -> tuple[str, ...]:
    """Validate the arguments of a segmenter call; returns the prompts as a tuple."""
    if not isinstance(view, View):
        raise TypeError(f"view: expected a View, got {type(view).__name__}")
    return check_prompts(prompts)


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


def validate_confidence(
    confidence: object, prompts: Sequence[str], *, name: str = "confidence"
) -> torch.Tensor | None:
    """Check a segmenter's confidence for one view; returns it as float32 (None passes through).

    Parameters
    ----------
    confidence : object
        Expected None or a floating tensor `(len(prompts),)`, every value finite and in [0, 1].
    prompts : sequence of str

    Raises
    ------
    TypeError, ValueError
        Naming `name`, the expectation and what came.
    """
    if confidence is None:
        return None
    if not isinstance(confidence, torch.Tensor) or not confidence.is_floating_point():
        kind = confidence.dtype if isinstance(confidence, torch.Tensor) else type(confidence).__name__
        raise TypeError(f"{name}: expected None or a floating torch.Tensor of shape (len(prompts),), "
                        f"got {kind}")
    if tuple(confidence.shape) != (len(prompts),):
        raise ValueError(f"{name}: expected shape (len(prompts),) = ({len(prompts)},), "
                         f"got {tuple(confidence.shape)}")
    if not bool(((confidence >= 0) & (confidence <= 1)).all()):
        raise ValueError(f"{name}: expected values in [0, 1], got {confidence.tolist()[:8]}")
    return confidence.to(torch.float32)


def segment_with_confidence(
    segmenter: object, view: View, prompts: Sequence[str]
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Logits and per-prompt confidence of one view from any segmenter.

    Parameters
    ----------
    segmenter : Segmenter
        A `ConfidentSegmenter` is asked through `segment_with_confidence`; any other segmenter is called
        and its confidence is None.
    view : View
    prompts : sequence of str

    Returns
    -------
    logits : (len(prompts), h, w) float tensor, validated as by `check_segmenter`.
    confidence : (len(prompts),) float32 tensor in [0, 1] on the logits' device, or None
        The segmenter's trust in each prompt's answer (e.g. FluoroSAM's predicted IoU); None when the
        segmenter gives none.
    """
    prompts = check_view_and_prompts(view, prompts)
    label = type(segmenter).__name__
    if isinstance(segmenter, ConfidentSegmenter):
        returned = segmenter.segment_with_confidence(view, list(prompts))
        if not isinstance(returned, tuple) or len(returned) != 2:
            raise TypeError(f"{label}.segment_with_confidence: expected a pair (logits, confidence), "
                            f"got {type(returned).__name__}")
        logits, confidence = returned
        name = f"{label}.segment_with_confidence"
    elif callable(segmenter):
        logits, confidence, name = segmenter(view, list(prompts)), None, label
    else:
        raise TypeError(f"segmenter: expected a callable (view, prompts) -> logits, got {label}")
    logits = validate_logits(logits, view, prompts, name=f"{name} logits")
    confidence = validate_confidence(confidence, prompts, name=f"{name} confidence")
    return logits, None if confidence is None else confidence.to(logits.device)


def tiny_view(size: int = 32, *, image: bool = True, seed: int = 0) -> View:
    """A small AP mobile-C-arm view of the world origin (for plug-in checks): `size` x `size` pixels.

    The image, when asked for, is seeded noise in [0, 1] so that models that read pixels have input.
    """
    from ..geometry.carm import CArmPose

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
        If the shape, resolution, device or finiteness is wrong; the message names what came. A
        `ConfidentSegmenter` must also give, through `segment_with_confidence`, logits of the same shape
        and a valid confidence (see `validate_confidence`).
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
    out = validate_logits(out, view, prompts, name=label, device=device)
    if isinstance(segmenter, ConfidentSegmenter):
        logits, _ = segment_with_confidence(segmenter, view, prompts)
        if logits.shape != out.shape:
            raise ValueError(f"{type(segmenter).__name__}.segment_with_confidence: expected logits of the "
                             f"shape __call__ returns, {tuple(out.shape)}, got {tuple(logits.shape)}")
    return out


def is_finite_number(value: object) -> bool:
    """True for a real, finite int or float (bool excluded)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

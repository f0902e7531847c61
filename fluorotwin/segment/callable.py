"""Wrap a plain function as a `Segmenter`."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from ..views import View
from .protocol import check_view_and_prompts, validate_logits

#: How a refused mask can be turned into logits: +-10 (sigmoid(10) = 1 - 4.5e-5), the range of the
#: library's own "nothing found" (`fluorotwin.segment.fluorosam.NO_MASK_LOGIT` = -10).
_MASK_TO_LOGITS = "(mask.float() * 2 - 1) * 10"


class CallableSegmenter:
    """A segmenter from a function.

    Parameters
    ----------
    fn : callable
        With `per_prompt=False` (default): `fn(view, prompts) -> (len(prompts), h, w)` logits;
        with `per_prompt=True`: `fn(view, prompt) -> (h, w)` logits, called once per prompt.
        Floating tensors or numpy arrays (float16, bfloat16, float32, float64) are accepted; (h, w) is
        the view's resolution or a lower one over the same detector area.
    per_prompt : bool
        How `fn` is called (see above).
    device : torch device, optional
        Where the returned logits are put (default: where `fn` put them; numpy goes to the CPU).

    Returns of `__call__` are float32 tensors `(len(prompts), h, w)`, validated (shape, finiteness), and
    always a copy: a function that reuses one output buffer, or a caller that edits the result in place,
    cannot change an answer already given (the twin caches them).

    Raises
    ------
    TypeError
        When `fn` returns anything but a real floating array: bool and integer masks are refused, since
        a 0/1 mask read as logits gives p = 0.5 over the whole background. Convert explicitly, e.g.
        `(mask.float() * 2 - 1) * 10` (logits +-10).
    ValueError
        When every value `fn` returned for a call lies in [0, 1]: probabilities (or a 0/1 mask as
        floats) rather than logits. Read as logits they put p >= 0.5 on every pixel, the whole image
        "positive", so the wrapper refuses rather than warns (a warning is easily lost in a batch run and
        the result would still be wrong). Convert with `torch.logit(p, eps=1e-6)`. True logits never lie
        in [0, 1] everywhere in practice: that would be p in [0.5, 0.73] on every pixel, no background.
        An all-zero output (p = 0.5 everywhere, "no idea" rather than "nothing there") is refused for the
        same reason: return a negative logit such as -10 where the structure is absent. The test is made
        on the whole output of a call (probabilities stay in [0, 1] for every prompt).
    """

    def __init__(
        self,
        fn: Callable[..., object],
        *,
        per_prompt: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        if not callable(fn):
            raise TypeError(f"fn: expected a callable, got {type(fn).__name__}")
        self.fn = fn
        self.per_prompt = bool(per_prompt)
        self.device = None if device is None else torch.device(device)

    def __repr__(self) -> str:
        name = getattr(self.fn, "__name__", type(self.fn).__name__)
        return f"CallableSegmenter({name}, per_prompt={self.per_prompt})"

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        prompts = check_view_and_prompts(view, prompts)
        if self.per_prompt:
            maps = []
            for i, prompt in enumerate(prompts):
                out = _as_float_tensor(self.fn(view, prompt), f"fn(view, prompts[{i}])")
                if out.ndim != 2:
                    raise ValueError(f"fn(view, prompts[{i}]): expected logits of shape (H, W), "
                                     f"got {tuple(out.shape)}")
                maps.append(out)
            shapes = {tuple(m.shape) for m in maps}
            if len(shapes) > 1:
                raise ValueError(f"fn: expected one (H, W) for every prompt of a view, got {sorted(shapes)}")
            logits = torch.stack(maps) if maps else torch.zeros((0, *view.camera.image_size))
            name = "fn(view, prompt) for every prompt"
        else:
            logits = _as_float_tensor(self.fn(view, list(prompts)), "fn(view, prompts)")
            name = "fn(view, prompts)"
        if self.device is not None:
            logits = logits.to(self.device)
        logits = validate_logits(logits, view, prompts, name=f"{self!r} output")
        _refuse_probabilities(logits, name)
        return logits


def _as_float_tensor(value: object, name: str) -> torch.Tensor:
    """A float32 tensor holding its own copy of `value` (never the caller's memory)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "f":
            raise TypeError(_dtype_message(name, value.dtype))
        # torch.tensor copies; from_numpy would share the caller's buffer.
        return torch.tensor(value, dtype=torch.float32)
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array of logits, "
                        f"got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(_dtype_message(name, value.dtype))
    # `.to(float32)` alone returns the tensor itself when it is float32 already.
    return value.to(torch.float32, copy=True)


def _dtype_message(name: str, dtype: object) -> str:
    return (f"{name}: expected real logits (a floating dtype), got dtype {dtype}: bool and integer masks are "
            f"refused, since a 0/1 mask read as logits gives p = 0.5 on the background; convert "
            f"explicitly, e.g. {_MASK_TO_LOGITS} (logits +-10)")


def _refuse_probabilities(logits: torch.Tensor, name: str) -> None:
    """Raise when every value of a non-empty output lies in [0, 1] (see `CallableSegmenter`)."""
    if logits.numel() == 0:
        return
    lo, hi = (float(v) for v in torch.aminmax(logits.detach()))
    if lo < 0.0 or hi > 1.0:
        return
    if bool(((logits == 0) | (logits == 1)).all()):
        what, fix = "a 0/1 mask", f"convert it to logits, e.g. {_MASK_TO_LOGITS}"
        if hi == 0.0:
            what, fix = "all zeros (p = 0.5 everywhere)", "return a negative logit, e.g. -10, where absent"
    else:
        what, fix = "probabilities", "convert them with torch.logit(p, eps=1e-6)"
    raise ValueError(f"{name}: expected logits (p = sigmoid(logit), positive where logit > 0), got values "
                     f"all in [0, 1] (min {lo:.4g}, max {hi:.4g}): {what}, which would make every pixel "
                     f"p >= 0.5; {fix}")

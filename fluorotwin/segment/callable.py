"""Wrap a plain function as a `Segmenter`."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from ..views import View
from .protocol import check_view_and_prompts, validate_logits


class CallableSegmenter:
    """A segmenter from a function.

    Parameters
    ----------
    fn : callable
        With `per_prompt=False` (default): `fn(view, prompts) -> (len(prompts), h, w)` logits;
        with `per_prompt=True`: `fn(view, prompt) -> (h, w)` logits, called once per prompt.
        Tensors or numpy arrays (any real dtype) are accepted; (h, w) is the view's resolution or a lower
        one over the same detector area.
    per_prompt : bool
        How `fn` is called (see above).
    device : torch device, optional
        Where the returned logits are put (default: where `fn` put them; numpy goes to the CPU).

    Returns of `__call__` are float32 tensors `(len(prompts), h, w)`, validated (shape, finiteness).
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
        else:
            logits = _as_float_tensor(self.fn(view, list(prompts)), "fn(view, prompts)")
        if self.device is not None:
            logits = logits.to(self.device)
        return validate_logits(logits, view, prompts, name=f"{self!r} output")


def _as_float_tensor(value: object, name: str) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array of logits, "
                        f"got {type(value).__name__}")
    if value.dtype == torch.bool or value.is_complex():
        raise TypeError(f"{name}: expected real logits, got dtype {value.dtype}")
    return value.to(torch.float32)

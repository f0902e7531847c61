"""Adapter for FluoroSAM-like text-prompted X-ray segmentation models.

Written against FluoroSAM's published interface (Killeen et al. 2024; code CC BY-NC-SA 4.0, weights about
2.5 GB; neither is shipped nor downloaded here):

* `model.encode_image(image)`: `image` (H, W) float in [0, 1] -> an opaque embedding;
* `model.predict_mask(embedding, text_prompt, **kwargs)` -> a logits heatmap at the model's input size,
  returned in one of three shapes depending on the options and the outcome:
  `(mask, multimask)` normally, `(mask, iou, multimask)` with `return_iou=True`, or a bare array of zeros
  when the predicted IoU is below the model's threshold (no mask).

The adapter normalizes the image to [0, 1], resizes it to the model's input size, encodes it once per view
(bounded cache keyed on `view.view_id`), decodes every prompt from that embedding, and returns logits at
the view's resolution (or `output_size`). A bare zero array means "nothing found" and becomes a uniform
`no_mask_logit` (default -10, p ≈ 4.5e-5): zero logits would otherwise read as p = 0.5 everywhere.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from .._checks import check_image_size
from ..views import View
from .protocol import check_prompts, is_finite_number, validate_logits

Normalization = Literal["minmax", "percentile", "none"]


class FluoroSAMSegmenter:
    """A `Segmenter` around a FluoroSAM-like model.

    Parameters
    ----------
    model : object
        Has `encode_image(image)` and `predict_mask(embedding, text_prompt, **kwargs)` as described in
        the module docstring. Images are passed as float32 numpy arrays unless `tensor_input=True`.
    input_size : (H, W) int or int, optional
        The model's input resolution (e.g. 1024); the image is resized to it (bilinear, antialiased)
        before encoding. None passes the image at its own size.
    output_size : (h, w) int, optional
        Resolution of the returned logits (over the whole detector area); default the view's (H, W).
        A lower one keeps fusion cheap; its camera is `view.camera.resized(output_size)`.
    normalize : "minmax" | "percentile" | "none"
        How the image is brought to [0, 1]: min-max over the image, the 0.5th-99.5th percentiles (robust
        to collimator edges and metal), or none (the image must already lie in [0, 1]).
    invert : bool
        Map intensity x to 1 - x after normalization (for displays where bone is dark).
    predict_kwargs : mapping, optional
        Extra keyword arguments for every `predict_mask` call (e.g. `{"return_iou": True}`).
    no_mask_logit : float
        Logit used everywhere when the model returns a bare array of zeros (no mask above its IoU
        threshold).
    cache_size : int
        How many image embeddings are kept (least recently used first out); 0 disables the cache.
    tensor_input : bool
        Pass the image to `encode_image` as a torch tensor on `device` instead of a numpy array.
    device : torch device, optional
        Where the logits are returned (default CPU).

    Notes
    -----
    The heatmap a model returns may be of any size: it is taken to cover the model's input image, which
    covers the whole detector, and is resized bilinearly (align_corners=False) to `output_size`.
    """

    def __init__(
        self,
        model: Any,
        *,
        input_size: int | Sequence[int] | None = None,
        output_size: Sequence[int] | None = None,
        normalize: Normalization = "minmax",
        invert: bool = False,
        predict_kwargs: Mapping[str, Any] | None = None,
        no_mask_logit: float = -10.0,
        cache_size: int = 8,
        tensor_input: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        for method in ("encode_image", "predict_mask"):
            if not callable(getattr(model, method, None)):
                raise TypeError(f"model: expected an object with a callable `{method}`, "
                                f"got {type(model).__name__}")
        if normalize not in ("minmax", "percentile", "none"):
            raise ValueError(f"normalize: expected 'minmax', 'percentile' or 'none', got {normalize!r}")
        if not is_finite_number(no_mask_logit):
            raise ValueError(f"no_mask_logit: expected a finite number, got {no_mask_logit!r}")
        if not isinstance(cache_size, int) or isinstance(cache_size, bool) or cache_size < 0:
            raise ValueError(f"cache_size: expected a non-negative int, got {cache_size!r}")
        if isinstance(input_size, int) and not isinstance(input_size, bool):
            input_size = (input_size, input_size)
        self.model = model
        self.input_size = None if input_size is None else check_image_size(input_size, "input_size")
        self.output_size = None if output_size is None else check_image_size(output_size, "output_size")
        self.normalize = normalize
        self.invert = bool(invert)
        self.predict_kwargs = dict(predict_kwargs or {})
        self.no_mask_logit = float(no_mask_logit)
        self.cache_size = cache_size
        self.tensor_input = bool(tensor_input)
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self._embeddings: OrderedDict[object, Any] = OrderedDict()

    def __repr__(self) -> str:
        return (f"FluoroSAMSegmenter({type(self.model).__name__}, input_size={self.input_size}, "
                f"normalize={self.normalize!r})")

    # ------------------------------------------------------------------ image side
    def preprocess(self, image: torch.Tensor) -> torch.Tensor:
        """(H, W) or (1, H, W) image -> (H', W') float32 in [0, 1] at the model's input size."""
        if not isinstance(image, torch.Tensor):
            raise TypeError(f"image: expected a torch.Tensor, got {type(image).__name__}")
        x = image.detach().to(device="cpu", dtype=torch.float32)
        if x.ndim == 3 and x.shape[0] == 1:
            x = x[0]
        if x.ndim != 2:
            raise ValueError(f"image: expected a single-channel image (H, W) or (1, H, W), "
                             f"got {tuple(image.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("image: expected finite intensities, got NaN or inf")
        if self.normalize == "none":
            if float(x.min()) < 0 or float(x.max()) > 1:
                raise ValueError(f"image: normalize='none' expects intensities in [0, 1], got "
                                 f"[{float(x.min()):.4g}, {float(x.max()):.4g}]")
        else:
            if self.normalize == "minmax":
                lo, hi = x.min(), x.max()
            else:
                q = torch.quantile(x.reshape(-1)[:: max(1, x.numel() // 1_000_000)],
                                   torch.tensor([0.005, 0.995]))
                lo, hi = q[0], q[1]
            span = float(hi - lo)
            # A constant image carries no contrast: send mid-grey rather than divide by zero.
            x = torch.full_like(x, 0.5) if span <= 0 else ((x - lo) / span).clamp(0.0, 1.0)
        if self.invert:
            x = 1.0 - x
        if self.input_size is not None and tuple(x.shape) != self.input_size:
            x = F.interpolate(x[None, None], size=self.input_size, mode="bilinear", align_corners=False,
                              antialias=True)[0, 0].clamp(0.0, 1.0)
        return x

    def embed(self, view: View) -> Any:
        """The model's embedding of `view.image` (cached per `view.view_id` when it is set)."""
        if view.image is None:
            raise ValueError("view.image: FluoroSAMSegmenter reads pixels, got a view without an image")
        key = view.view_id
        if key is not None and key in self._embeddings:
            self._embeddings.move_to_end(key)
            return self._embeddings[key]
        x = self.preprocess(view.image)
        embedding = self.model.encode_image(x.to(self.device) if self.tensor_input else x.numpy())
        if key is not None and self.cache_size > 0:
            self._embeddings[key] = embedding
            while len(self._embeddings) > self.cache_size:
                self._embeddings.popitem(last=False)
        return embedding

    def clear_cache(self) -> None:
        """Forget every cached embedding."""
        self._embeddings.clear()

    # ------------------------------------------------------------------ decoder side
    def _heatmap(self, returned: object, prompt: str) -> torch.Tensor | None:
        """The (h, w) logits in whatever `predict_mask` returned; None for the bare zero array."""
        if isinstance(returned, tuple | list):
            if len(returned) not in (2, 3):
                raise ValueError(f"model.predict_mask(..., {prompt!r}): expected (mask, multimask) or "
                                 f"(mask, iou, multimask), got a {type(returned).__name__} "
                                 f"of {len(returned)}")
            mask, bare = returned[0], False
        else:
            mask, bare = returned, True
        if isinstance(mask, np.ndarray):
            mask = torch.from_numpy(np.ascontiguousarray(mask))
        if not isinstance(mask, torch.Tensor):
            raise TypeError(f"model.predict_mask(..., {prompt!r}): expected an array mask, "
                            f"got {type(mask).__name__}")
        mask = mask.detach().to(device="cpu", dtype=torch.float32)
        while mask.ndim > 2 and mask.shape[0] == 1:
            mask = mask[0]
        if mask.ndim != 2:
            raise ValueError(f"model.predict_mask(..., {prompt!r}): expected a mask of shape (h, w), "
                             f"got {tuple(mask.shape)}")
        if bare and not bool(mask.any()):
            return None
        if not bool(torch.isfinite(mask).all()):
            raise ValueError(f"model.predict_mask(..., {prompt!r}): returned NaN or inf logits")
        return mask

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """(len(prompts), h, w) float32 logits on `device`, h, w = `output_size` or the view's size."""
        if not isinstance(view, View):
            raise TypeError(f"view: expected a View, got {type(view).__name__}")
        prompts = check_prompts(prompts)
        size = self.output_size or view.camera.image_size
        embedding = self.embed(view) if prompts else None
        maps = []
        for prompt in prompts:
            heat = self._heatmap(self.model.predict_mask(embedding, prompt, **self.predict_kwargs), prompt)
            if heat is None:
                maps.append(torch.full(size, self.no_mask_logit, dtype=torch.float32))
            elif tuple(heat.shape) != size:
                shrink = heat.shape[0] > size[0] or heat.shape[1] > size[1]
                maps.append(F.interpolate(heat[None, None], size=size, mode="bilinear", align_corners=False,
                                          antialias=shrink)[0, 0])
            else:
                maps.append(heat)
        logits = torch.stack(maps) if maps else torch.zeros((0, *size), dtype=torch.float32)
        return validate_logits(logits.to(self.device), view, prompts, name=f"{self!r} output")

"""Adapter for FluoroSAM, the text-prompted segment-anything model for X-ray (Killeen et al. 2024).

Written against the released code (github.com/arcadelab/fluorosam, package `fluorosam`; code and weights
CC BY-NC-SA 4.0, weights about 2.5 GB; neither is shipped nor downloaded here):

* `model.encode_image(image)`: `image` a numpy (H, W) float32 in [0, 1]; the model remembers (H, W) as
  the original size, resizes the longest side to its square input size S (1024; albumentations
  `LongestMaxSize`), normalizes, pads bottom/right to S x S (`Sam.preprocess`) and returns an embedding.
* `model.predict_mask(embedding, text_prompt, original_size=None, iou_threshold=0, return_iou=False)`
  decodes three candidates, keeps the one of highest predicted IoU and returns its logits at
  `original_size`, in one of four forms:

  ==========================  ===================  ======================================
  outcome                     return_iou=False     return_iou=True
  ==========================  ===================  ======================================
  a mask                      (mask, multimask)    (mask, iou, multimask)
  best IoU < iou_threshold    np.zeros((H, W))     (np.zeros((H, W)), iou)
  ==========================  ===================  ======================================

  mask (H, W), multimask (3, H, W), iou a float; (H, W) = `original_size`.

Geometry: `predict_mask` upsamples the decoder's output to S x S and hands `postprocess_masks` the whole
square as the input size, so nothing of the bottom/right padding is cropped: the padded square is
stretched onto `original_size`. Only a square image comes back registered: for H < W, row r of the image
comes back at about r H / W (a 48 x 64 image's centre row 23.5 at 17.5), and likewise for the columns
when W < H. The adapter therefore pads as FluoroSAM's CLI does (for PNG/JPEG input): the image goes
centred in an L x L square, L = max(H, W), filled with the image's mean value (the odd pixel of an odd
difference below or right); it encodes that square, decodes at `original_size` = (L, L), and crops the
view's (H, W) window back out of the returned logits. Pixel (i, j) of the view is pixel (i + top, j + left)
of the square, top = (L - H) // 2, left = (L - W) // 2.

The adapter brings the image to [0, 1] (`normalize`), pads it as above and encodes it once (embeddings
cached under the exact content of the encoded square, so views that share a `view_id` but not their pixels
never share an embedding), decodes every prompt with `original_size` = (L, L) of that image (the model's
remembered size belongs to whichever image it encoded last), and returns logits at the view's resolution,
or `output_size`. Both "nothing found" forms become a uniform `NO_MASK_LOGIT` (zero logits would read as
p = 0.5 everywhere). It asks for the predicted IoU (`return_iou=True`) unless told otherwise and returns
it, per prompt, as the confidence of `segment_with_confidence` (`fluorotwin.segment.protocol`). Model
calls are serialized by a lock (the model keeps per-image state), so one adapter may serve several
threads.

Note: the released `encode_image` writes a debug picture to `debug/sam/model_input.png` under the
working directory on every call.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from .._checks import check_image_size, clip_text
from ..views import View
from ._cache import LRUCache, array_key
from .protocol import check_view_and_prompts, is_finite_number, validate_logits

Normalization = Literal["minmax", "percentile", "uint16", "none"]
_NORMALIZATIONS = ("minmax", "percentile", "uint16", "none")

#: Logit returned everywhere for "nothing found" (sigmoid(-10) ≈ 4.5e-5): far below any decision
#: threshold, yet finite, so a probability-averaging fusion rule is not dominated by one view.
NO_MASK_LOGIT = -10.0

#: The full scale of 16-bit raw detector values: FluoroSAM's own CLI reads DICOM pixels as `pixels / 65535`.
UINT16_MAX = 65535.0


class FluoroSAMSegmenter:
    """A `ConfidentSegmenter` around FluoroSAM (or a model with its `encode_image` / `predict_mask`).

    Parameters
    ----------
    model : object
        Has `encode_image(image)` and `predict_mask(embedding, text_prompt, **kwargs)` as described in
        the module docstring, e.g. `SALitModule` (see `from_checkpoint`).
    output_size : (h, w) int, optional
        Resolution of the returned logits (over the whole detector area); default the view's (H, W).
        A lower one keeps fusion cheap; its camera is `view.camera.resized(output_size)`.
    normalize : "minmax" | "percentile" | "uint16" | "none"
        How the image is brought to [0, 1]: min-max over the image; the 0.5th-99.5th percentiles (robust
        to collimator edges and metal); "uint16", `pixels / 65535` as FluoroSAM's CLI reads DICOM (raw
        16-bit values, no windowing; values outside [0, 65535] are refused); or none (the image must
        already lie in [0, 1]).
    invert : bool
        Map intensity x to 1 - x after normalization (for displays where bone is dark).
    predict_kwargs : mapping, optional
        Extra keyword arguments for every `predict_mask` call, e.g. `{"iou_threshold": 0.2}` (the value
        of FluoroSAM's CLI). `return_iou` defaults to True; `original_size` is set by the adapter.
    no_mask_logit : float
        Logit used everywhere when the model found nothing (default `NO_MASK_LOGIT`).
    cache_size : int
        How many image embeddings are kept (least recently used first out); 0 disables the cache.
    device : torch device, optional
        Where the logits and confidences are returned (default CPU).

    Notes
    -----
    The image goes to `encode_image` padded to a centred square with its mean value (`model_input`), and
    the view's (H, W) window is cropped out of the logits (see the module docstring: the released
    `predict_mask` stretches the model's padded square onto `original_size`, so an unpadded non-square
    image would come back misregistered). The crop is resized bilinearly (align_corners=False,
    antialiased when shrinking) to `output_size` when one is set. Only single-channel images, (H, W) or
    (1, H, W), are accepted.
    """

    def __init__(
        self,
        model: Any,
        *,
        output_size: Sequence[int] | None = None,
        normalize: Normalization = "minmax",
        invert: bool = False,
        predict_kwargs: Mapping[str, Any] | None = None,
        no_mask_logit: float = NO_MASK_LOGIT,
        cache_size: int = 8,
        device: torch.device | str | None = None,
    ) -> None:
        for method in ("encode_image", "predict_mask"):
            if not callable(getattr(model, method, None)):
                raise TypeError(f"model: expected an object with a callable `{method}`, "
                                f"got {type(model).__name__}")
        if normalize not in _NORMALIZATIONS:
            raise ValueError(f"normalize: expected one of {_NORMALIZATIONS}, got {normalize!r}")
        if not is_finite_number(no_mask_logit):
            raise ValueError(f"no_mask_logit: expected a finite number, got {no_mask_logit!r}")
        if not isinstance(cache_size, int) or isinstance(cache_size, bool) or cache_size < 0:
            raise ValueError(f"cache_size: expected a non-negative int, got {cache_size!r}")
        kwargs = {"return_iou": True, **dict(predict_kwargs or {})}
        if "original_size" in kwargs:
            raise ValueError("predict_kwargs: expected no 'original_size' (the adapter passes the size of "
                             f"each padded image), got {sorted(kwargs)}")
        self.model = model
        self.output_size = None if output_size is None else check_image_size(output_size, "output_size")
        self.normalize = normalize
        self.invert = bool(invert)
        self.predict_kwargs = kwargs
        self.no_mask_logit = float(no_mask_logit)
        self.cache_size = cache_size
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self._embeddings: LRUCache[Any] = LRUCache(cache_size)
        self._model_lock = threading.Lock()

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: torch.device | str | None = None, **kwargs: Any
    ) -> FluoroSAMSegmenter:
        """Build the released FluoroSAM model from its checkpoint file, as its CLI does, and wrap it.

        Parameters
        ----------
        path : path-like
            The downloaded weights file (about 2.5 GB; nothing is downloaded here).
        device : torch device, optional
            Where the model runs and the logits are returned; default CUDA when available, else CPU.
        **kwargs
            Passed to the constructor (`output_size`, `normalize`, `predict_kwargs`, ...).

        Raises
        ------
        TypeError
            When `path` is not a str or path-like.
        FileNotFoundError
            When `path` is not a file.
        ImportError
            When the `fluorosam` package is not installed (it is not a fluorotwin extra).
        """
        if not isinstance(path, str | os.PathLike):
            raise TypeError(f"path: expected a str or path-like checkpoint file, got {type(path).__name__}")
        path = os.fsdecode(path)
        if not os.path.isfile(path):
            shown = path if len(path) <= 200 else f"{path[:200]}... ({len(path)} characters)"
            raise FileNotFoundError(f"path: expected a FluoroSAM checkpoint file, got {shown!r}: "
                                    "no such file")
        try:
            from fluorosam.build_model import create_sam_model
            from fluorosam.model_wrapper import SALitModule
        except ImportError as error:
            raise ImportError(
                "FluoroSAMSegmenter.from_checkpoint needs the `fluorosam` package (CC BY-NC-SA 4.0, not a "
                "fluorotwin extra): pip install git+https://github.com/arcadelab/fluorosam (it brings CLIP, "
                "mmcv/mmdet, lightning and timm)"
            ) from error
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        device = torch.device(device)
        network = create_sam_model(backbone="swin-l", pretrained=True, weight_path=path)
        # SALitModule moves the network to `device` and sends its inputs there (its `device` attribute);
        # a plain `.to(device)` would leave the inputs on the CPU.
        module = SALitModule(network, device=str(device)).eval()
        return cls(module, device=device, **kwargs)

    def __repr__(self) -> str:
        return f"FluoroSAMSegmenter({type(self.model).__name__}, normalize={self.normalize!r})"

    # ------------------------------------------------------------------ image side
    def preprocess(self, image: torch.Tensor) -> torch.Tensor:
        """(H, W) or (1, H, W) image -> (H, W) float32 CPU tensor in [0, 1] (`normalize`, `invert`)."""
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
        lo, hi = float(x.min()), float(x.max())
        if self.normalize in ("none", "uint16"):
            top = 1.0 if self.normalize == "none" else UINT16_MAX
            if lo < 0 or hi > top:
                raise ValueError(f"image: normalize={self.normalize!r} expects intensities in [0, {top:g}], "
                                 f"got [{lo:.6g}, {hi:.6g}]")
            x = x / top
        else:
            if self.normalize == "percentile":
                q = torch.quantile(x.reshape(-1)[:: max(1, x.numel() // 1_000_000)],
                                   torch.tensor([0.005, 0.995]))
                lo, hi = float(q[0]), float(q[1])
            # A constant image carries no contrast: send mid-grey rather than divide by zero.
            x = torch.full_like(x, 0.5) if hi <= lo else ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
        return 1.0 - x if self.invert else x

    def model_input(self, image: torch.Tensor) -> np.ndarray:
        """(H, W) or (1, H, W) image -> (L, L) float32 numpy in [0, 1], L = max(H, W), for `encode_image`.

        The preprocessed image (`preprocess`) centred in a square filled with its mean value, as
        FluoroSAM's CLI pads non-square images; the view's pixel (i, j) is the square's
        (i + (L - H) // 2, j + (L - W) // 2).
        """
        x = self.preprocess(image).numpy()
        if x.shape[0] == x.shape[1]:
            return x
        (top, left), side = _square_offsets(x.shape)
        square = np.full((side, side), x.mean(dtype=np.float64), dtype=np.float32)
        square[top:top + x.shape[0], left:left + x.shape[1]] = x
        return square

    def embed(self, view: View) -> Any:
        """The model's embedding of `model_input(view.image)` (cached under the content of that square)."""
        if view.image is None:
            raise ValueError("view.image: FluoroSAMSegmenter reads pixels, got a view without an image")
        x = self.model_input(view.image)

        def encode() -> Any:
            with self._model_lock, torch.no_grad():
                return self.model.encode_image(x)

        return self._embeddings.get_or_compute(array_key(x), encode)

    def clear_cache(self) -> None:
        """Forget every cached embedding."""
        self._embeddings.clear()

    # ------------------------------------------------------------------ decoder side
    def segment_with_confidence(
        self, view: View, prompts: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Logits and FluoroSAM's predicted IoU per prompt.

        Returns
        -------
        logits : (len(prompts), h, w) float32 on `device`; h, w = `output_size` or the view's (H, W)
        confidence : (len(prompts),) float32 in [0, 1] on `device`, or None
            The predicted IoU of each prompt's best candidate, clipped to [0, 1] (an IoU head may
            overshoot slightly); for "nothing found" it is the IoU of the candidate rejected below
            `iou_threshold`. None when the model gave no IoU (`predict_kwargs={"return_iou": False}`).
        """
        prompts = check_view_and_prompts(view, prompts)
        size = self.output_size or view.camera.image_size
        h, w = view.camera.image_size
        (top, left), side = _square_offsets((h, w))
        embedding = self.embed(view) if prompts else None
        maps, ious = [], []
        for i, prompt in enumerate(prompts):
            with self._model_lock, torch.no_grad():
                try:
                    returned = self.model.predict_mask(embedding, prompt, original_size=(side, side),
                                                       **self.predict_kwargs)
                except RuntimeError as error:
                    # FluoroSAM tokenizes each prompt with CLIP (`clip.tokenize`, without truncation),
                    # which raises this for more than 77 tokens.
                    if "too long for context length" not in str(error):
                        raise
                    raise ValueError(f"prompts[{i}]: expected a prompt FluoroSAM's text encoder can read "
                                     f"(CLIP, 77 tokens at most), got {clip_text(prompt)!r} (shorten it, "
                                     "e.g. to the structure's name)") from error
            mask, iou = _read_prediction(returned, prompt, (side, side), (h, w))
            ious.append(iou)
            if mask is None:
                maps.append(torch.full(size, self.no_mask_logit, dtype=torch.float32))
                continue
            mask = mask[top:top + h, left:left + w]
            if tuple(mask.shape) != size:
                shrink = mask.shape[0] > size[0] or mask.shape[1] > size[1]
                maps.append(F.interpolate(mask[None, None], size=size, mode="bilinear", align_corners=False,
                                          antialias=shrink)[0, 0])
            else:
                maps.append(mask)
        logits = torch.stack(maps) if maps else torch.zeros((0, *size), dtype=torch.float32)
        logits = validate_logits(logits.to(self.device), view, prompts, name=f"{self!r} output")
        if any(iou is None for iou in ious):
            return logits, None
        return logits, torch.tensor(ious, dtype=torch.float32, device=self.device)

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """(len(prompts), h, w) float32 logits on `device`, h, w = `output_size` or the view's (H, W)."""
        return self.segment_with_confidence(view, prompts)[0]


def _is_scalar(value: object) -> bool:
    """True for a number or a one-element array: the `iou` of FluoroSAM's returns (a multimask is 3-D)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, int | float | np.number):
        return True
    if isinstance(value, torch.Tensor):
        return value.ndim <= 1 and value.numel() == 1
    return isinstance(value, np.ndarray) and value.ndim <= 1 and value.size == 1


def _square_offsets(shape: tuple[int, ...]) -> tuple[tuple[int, int], int]:
    """((top, left), L) of an (H, W) image centred in its L x L square, L = max(H, W)."""
    h, w = int(shape[0]), int(shape[1])
    side = max(h, w)
    return ((side - h) // 2, (side - w) // 2), side


def _read_prediction(
    returned: object, prompt: str, size: tuple[int, int], view_size: tuple[int, int]
) -> tuple[torch.Tensor | None, float | None]:
    """(mask or None for "nothing found", predicted IoU or None) from one `predict_mask` return.

    `size` is the `original_size` the model was given (the padded square), `view_size` the view's (H, W).
    """
    call = f"model.predict_mask(..., {prompt!r})"
    if isinstance(returned, tuple | list):
        if len(returned) == 3:
            mask, iou, found = returned[0], returned[1], True
        elif len(returned) == 2 and _is_scalar(returned[1]):
            mask, iou, found = returned[0], returned[1], False
        elif len(returned) == 2:
            mask, iou, found = returned[0], None, True
        else:
            raise ValueError(f"{call}: expected (mask, multimask), (mask, iou, multimask), (zeros, iou) or "
                             f"bare zeros, got a {type(returned).__name__} of {len(returned)}")
    else:
        mask, iou, found = returned, None, False
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(np.ascontiguousarray(mask))
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{call}: expected an array mask, got {type(mask).__name__}")
    mask = mask.detach().to(device="cpu", dtype=torch.float32)
    while mask.ndim > 2 and mask.shape[0] == 1:
        mask = mask[0]
    if tuple(mask.shape) != size:
        raise ValueError(f"{call}: expected a mask at the original_size it was given, {size} (the view's "
                         f"(H, W) = {view_size} padded to a square), got {tuple(mask.shape)}")
    if iou is not None:
        iou = float(iou.reshape(()) if isinstance(iou, np.ndarray | torch.Tensor) else iou)
        if not np.isfinite(iou):
            raise ValueError(f"{call}: expected a finite predicted IoU, got {iou}")
        iou = min(1.0, max(0.0, iou))
    if not found:
        # The two below-threshold forms carry zeros by contract; anything else is a misread form.
        if bool(mask.any()):
            raise ValueError(f"{call}: a bare array or an (array, iou) pair is FluoroSAM's 'nothing found' "
                             f"and must be zeros, got values in [{float(mask.min()):.4g}, "
                             f"{float(mask.max()):.4g}] (wrap other models with CallableSegmenter)")
        return None, iou
    if not bool(torch.isfinite(mask).all()):
        raise ValueError(f"{call}: returned NaN or inf logits")
    return mask, iou

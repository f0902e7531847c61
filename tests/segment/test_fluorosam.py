"""FluoroSAMSegmenter against a stand-in that reproduces the released FluoroSAM's calling conventions.

`StandIn` mirrors `fluorosam.model_wrapper.SALitModule` (and `mobilesamv2/modeling/sam.py`):
`encode_image` remembers the image's size, resizes its longest side to the square input size S
(albumentations `LongestMaxSize`), normalizes to [-1, 1] and pads bottom/right with zeros to S x S
(`Sam.preprocess`); `predict_mask` decodes at S / `downsample` and runs `postprocess_masks` with the whole
S x S square as input size (as `SALitModule` passes `self._image_size`): upsample to S x S, crop nothing,
resize to `original_size` (or the remembered size). It keeps the candidate of highest predicted IoU and
returns one of its four forms depending on `return_iou` and `iou_threshold`. Its "encoder" is the identity
and its "decoder" thresholds intensity (bright for "liver", dark for "heart"), so what it finds is where the
image shows it, and any misregistration comes from the geometry alone.
"""

import re
import sys
import threading
import time
import types

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.segment import (
    ConfidentSegmenter,
    FluoroSAMSegmenter,
    check_segmenter,
    segment_with_confidence,
)
from fluorotwin.segment.fluorosam import NO_MASK_LOGIT
from fluorotwin.views import View

#: prompt -> (rows, cols of the block that `make_view` paints, as fractions of (H, W), predicted IoU of the
#: best candidate)
ANSWERS = {"liver": ((0.375, 0.625), (0.25, 0.375), 0.9), "heart": ((0.375, 0.625), (0.625, 0.75), 0.1)}
#: prompt -> +1 when the structure is bright (the maximum of the image), -1 when dark (the minimum)
POLARITY = {"liver": 1.0, "heart": -1.0}


class StandIn:
    """The released geometry around an identity encoder and a thresholding decoder; records its inputs.

    The decoder's logits are 20 (p v - level) at its low resolution, v the normalized intensity in [-1, 1]
    and p the prompt's polarity; the default level 0.9 keeps `make_view`'s blocks (v = +-1) and not its
    ramp (|v| <= 0.8) nor the mean padding.
    """

    def __init__(self, pause: float = 0.0, input_size: int = 128, downsample: int = 1, level: float = 0.9):
        self.encoded: list[np.ndarray] = []
        self.sizes: list[tuple[int, int]] = []
        self.forms: list[str] = []
        self.pause = pause
        self.input_size = input_size
        self.downsample = downsample
        self.level = level  # the decoder's threshold on the normalized [-1, 1] intensity
        self.inside = 0
        self.overlapped = False

    def _enter(self):
        self.inside += 1
        self.overlapped |= self.inside > 1
        time.sleep(self.pause)  # widens the window in which an unserialized second thread would enter

    def encode_image(self, image, mixture=True):
        self._enter()
        self.encoded.append(np.array(image, copy=True))
        self._original_size = image.shape[:2]
        s = self.input_size
        h, w = image.shape[:2]
        scale = s / max(h, w)  # LongestMaxSize(max_size=S): the longest side becomes S
        x = torch.from_numpy(np.array(image, dtype=np.float32))[None, None]
        x = F.interpolate(x, size=(round(h * scale), round(w * scale)), mode="bilinear", align_corners=False)
        x = (x - 0.5) / 0.5  # Sam.preprocess: pixel_mean = pixel_std = 0.5 ...
        x = F.pad(x, (0, s - x.shape[-1], 0, s - x.shape[-2]))  # ... then zeros bottom/right to S x S
        self.inside -= 1
        return x.numpy()

    def predict_mask(self, image_embedding, text_prompt, points=None, original_size=None, pad=None,
                     iou_threshold=0, return_iou=False):
        self._enter()
        if original_size is None:
            original_size = self._original_size
        self.sizes.append(tuple(original_size))
        iou = ANSWERS[text_prompt][2]
        s = self.input_size
        square = torch.from_numpy(image_embedding)
        low = F.interpolate(square, size=(s // self.downsample,) * 2, mode="bilinear", align_corners=False)
        low_res = 20.0 * (POLARITY[text_prompt] * low - self.level)
        low_res = torch.cat([low_res, low_res - 1, low_res - 2], dim=1)  # three candidates, the first best
        # Sam.postprocess_masks(low_res, input_size=(S, S), original_size):
        masks = F.interpolate(low_res, (s, s), mode="bilinear", align_corners=False)
        masks = masks[..., :s, :s]
        masks = F.interpolate(masks, tuple(original_size), mode="bilinear", align_corners=False)
        multimask = masks[0].numpy()
        mask = multimask[0]
        self.inside -= 1
        if iou < iou_threshold:
            self.forms.append("(zeros, iou)" if return_iou else "zeros")
            zeros = np.zeros(original_size, dtype=np.float32)
            return (zeros, iou) if return_iou else zeros
        self.forms.append("(mask, iou, multimask)" if return_iou else "(mask, multimask)")
        return (mask, iou, multimask) if return_iou else (mask, multimask)


def make_view(size=(128, 96), low=100.0, high=4000.0, view_id="a"):
    """A ramp over the middle 80 % of [low, high], with the liver block at `high` and the heart's at `low`."""
    pose = MOBILE_CARM.replace(pixels=size, detector_size=(size[0] * 0.3, size[1] * 0.3))
    h, w = size
    span = high - low
    image = torch.linspace(low + 0.1 * span, high - 0.1 * span, h * w, dtype=torch.float64).reshape(h, w)
    image[block("liver", size)] = high
    image[block("heart", size)] = low
    return View(image.float(), pose.camera(), view_id=view_id, pose=pose)


def block(prompt, size):
    (r0, r1), (c0, c1), _ = ANSWERS[prompt]
    h, w = size
    out = torch.zeros(size, dtype=torch.bool)
    out[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)] = True
    return out


def test_image_goes_as_a_mean_padded_centred_square_once_for_many_prompts_and_logits_come_back_at_it():
    model = StandIn()
    view = make_view()
    out = FluoroSAMSegmenter(model)(view, ["liver", "heart"])
    assert len(model.encoded) == 1
    sent = model.encoded[0]
    assert sent.dtype == np.float32 and sent.shape == (128, 128)
    image = view.image.double().numpy()
    normalized = (image - image.min()) / (image.max() - image.min())
    np.testing.assert_allclose(sent[:, 16:112], normalized, atol=1e-6)
    # FluoroSAM's CLI pads with the mean value, on both sides.
    np.testing.assert_allclose(sent[:, :16], normalized.mean(), atol=1e-6)
    np.testing.assert_allclose(sent[:, 112:], normalized.mean(), atol=1e-6)
    assert model.sizes == [(128, 128), (128, 128)]
    assert out.shape == (2, 128, 96) and out.dtype == torch.float32
    for i, prompt in enumerate(["liver", "heart"]):
        assert torch.equal(out[i] > 0, block(prompt, (128, 96)))


@pytest.mark.parametrize("size", [(48, 64), (64, 48), (45, 64), (64, 61), (64, 64), (40, 20)])
def test_a_blob_comes_back_where_it_is_in_a_non_square_image(size):
    # The released predict_mask stretches the model's bottom/right-padded square onto original_size; with
    # the real model's proportions (S = 1024 decoded at 256, here 64 at 16) an unpadded 48 x 64 image's
    # blob came back 6 rows up with IoU 0.06.
    h, w = size
    pose = MOBILE_CARM.replace(pixels=size, detector_size=(h * 0.3, w * 0.3))
    image = torch.zeros(size)
    rows, cols = slice(h // 4, h // 4 + 10), slice(w // 2, w // 2 + 10)  # off-centre: a shift shows too
    image[rows, cols] = 1.0
    # The decoder's level halfway between the blob (+1) and the background (-1).
    seg = FluoroSAMSegmenter(StandIn(input_size=64, downsample=4, level=0.0), normalize="none")
    positive = seg(View(image, pose.camera(), view_id="blob", pose=pose), ["liver"])[0] > 0
    truth = image > 0.5
    iou = float((positive & truth).sum() / (positive | truth).sum())
    assert iou > 0.65  # the 4x coarser decoder rounds a 10-pixel blob
    found, true = positive.nonzero().double().mean(0), truth.nonzero().double().mean(0)
    assert torch.allclose(found, true, atol=0.5), (found, true)


@pytest.mark.parametrize(
    ("return_iou", "threshold", "forms"),
    [
        (False, 0.0, ["(mask, multimask)", "(mask, multimask)"]),
        (True, 0.0, ["(mask, iou, multimask)", "(mask, iou, multimask)"]),
        (False, 0.5, ["(mask, multimask)", "zeros"]),
        (True, 0.5, ["(mask, iou, multimask)", "(zeros, iou)"]),
    ],
)
def test_every_return_form(return_iou, threshold, forms):
    model = StandIn()
    seg = FluoroSAMSegmenter(model, predict_kwargs={"return_iou": return_iou, "iou_threshold": threshold})
    logits, confidence = seg.segment_with_confidence(make_view(), ["liver", "heart"])
    assert model.forms == forms
    assert torch.equal(logits[0] > 0, block("liver", (128, 96)))
    if threshold > 0:
        # Both below-threshold forms are "nothing found", never zero logits (p = 0.5 everywhere).
        assert torch.all(logits[1] == NO_MASK_LOGIT)
    else:
        assert torch.equal(logits[1] > 0, block("heart", (128, 96)))
    if return_iou:
        assert torch.allclose(confidence, torch.tensor([0.9, 0.1]))
    else:
        assert confidence is None


def test_the_adapter_asks_for_the_iou_by_default_and_is_a_confident_segmenter():
    seg = FluoroSAMSegmenter(StandIn(), predict_kwargs={"iou_threshold": 0.5})
    assert isinstance(seg, ConfidentSegmenter)
    view = make_view()
    logits, confidence = segment_with_confidence(seg, view, ["heart", "liver"])
    assert torch.all(logits[0] == NO_MASK_LOGIT)
    assert torch.allclose(confidence, torch.tensor([0.1, 0.9]))
    assert torch.equal(seg(view, ["heart", "liver"]), logits)
    assert check_segmenter(seg, view=view, prompts=["liver"]).shape == (1, 128, 96)


def test_uint16_normalization_is_the_cli_division():
    model = StandIn()
    raw = torch.tensor([[0.0, 1000.0, 65535.0], [300.0, 40000.0, 7.0]])
    pose = MOBILE_CARM.replace(pixels=(2, 3), detector_size=(0.6, 0.9))
    FluoroSAMSegmenter(model, normalize="uint16")(View(raw, pose.camera(), view_id="u"), ["liver"])
    x = raw.numpy() / np.float32(65535)
    # 2 x 3 -> 3 x 3: the one row of padding goes below ((L - H) // 2 = 0 rows above), at the mean.
    np.testing.assert_array_equal(model.encoded[0][:2], x)
    np.testing.assert_allclose(model.encoded[0][2], np.full(3, x.mean()), rtol=1e-6)
    with pytest.raises(ValueError, match=r"'uint16' expects intensities in \[0, 65535\]"):
        FluoroSAMSegmenter(StandIn(), normalize="uint16").preprocess(torch.tensor([[-1.0, 3.0]]))


def test_embeddings_are_cached_by_content_not_view_id():
    model = StandIn()
    seg = FluoroSAMSegmenter(model, cache_size=2)
    seg(make_view(view_id="a"), ["liver"])
    seg(make_view(view_id="b"), ["heart"])  # same pixels under another id: the same embedding
    assert len(model.encoded) == 1
    # The same id with other pixels (one changed; an affine change of the whole image would normalize
    # back to the same input): a new embedding.
    view = make_view(view_id="a")
    image = view.image.clone()
    image[0, 0] += 1000.0
    seg(View(image, view.camera, view_id="a", pose=view.pose), ["liver"])
    assert len(model.encoded) == 2 and not np.array_equal(model.encoded[0], model.encoded[1])
    seg.clear_cache()
    seg(make_view(view_id="a"), ["liver"])
    assert len(model.encoded) == 3


def test_original_size_is_passed_for_each_cached_image():
    # The model remembers the size of the image it encoded last; a cached embedding of another image must
    # be decoded at its own size.
    model = StandIn()
    seg = FluoroSAMSegmenter(model)
    big, small = make_view((128, 96), view_id="big"), make_view((64, 48), view_id="small")
    seg(big, ["liver"])
    seg(small, ["liver"])
    out = seg(big, ["liver"])
    assert len(model.encoded) == 2 and model.sizes == [(128, 128), (64, 64), (128, 128)]
    assert out.shape == (1, 128, 96)


def test_output_size_resamples_the_mask():
    seg = FluoroSAMSegmenter(StandIn(), output_size=(32, 24))
    out = check_segmenter(seg, view=make_view(), prompts=["liver"])
    assert out.shape == (1, 32, 24)
    # Block rows 48:80, cols 24:36 of 128 x 96 -> rows 12:20, cols 6:9 of 32 x 24 (4x, align_corners=False).
    positive = (out[0] > 0).nonzero()
    assert positive[:, 0].min() >= 11 and positive[:, 0].max() <= 20
    assert positive[:, 1].min() >= 5 and positive[:, 1].max() <= 9
    assert bool(out[0, 16, 7] > 0) and bool(out[0, 16, 16] < 0)


def test_percentile_normalization_ignores_outliers_and_none_checks_range():
    image = torch.rand(64, 64, generator=torch.Generator().manual_seed(0))
    image[0, 0] = 1e6
    x = FluoroSAMSegmenter(StandIn(), normalize="percentile").preprocess(image)
    assert float(x.median()) > 0.3  # min-max would squash everything to ~0
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        FluoroSAMSegmenter(StandIn(), normalize="none").preprocess(image)
    assert torch.equal(FluoroSAMSegmenter(StandIn(), normalize="minmax", invert=True).preprocess(
        torch.tensor([[0.0, 2.0]])), torch.tensor([[1.0, 0.0]]))


def test_concurrent_calls_are_serialized_and_agree_with_serial_ones():
    model = StandIn(pause=0.002)
    seg = FluoroSAMSegmenter(model)
    views = [make_view(view_id=i, high=4000.0 + i) for i in range(4)]
    results = {}

    def run(view):
        results[view.view_id] = seg(view, ["liver", "heart"])

    threads = [threading.Thread(target=run, args=(v,)) for v in views]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not model.overlapped
    serial = FluoroSAMSegmenter(StandIn())
    for view in views:
        assert torch.equal(results[view.view_id], serial(view, ["liver", "heart"]))


def fake_fluorosam(monkeypatch):
    """Install a stand-in `fluorosam` package (build_model, model_wrapper) into sys.modules."""
    calls = {}

    def create_sam_model(**kwargs):
        calls["create_sam_model"] = kwargs
        return "network"

    class SALitModule(StandIn):
        def __init__(self, model, device="cpu"):
            super().__init__()
            calls["wrapped"], calls["device"] = model, device
            self.training = True

        def eval(self):
            self.training = False
            return self

    package = types.ModuleType("fluorosam")
    build_model = types.ModuleType("fluorosam.build_model")
    build_model.create_sam_model = create_sam_model
    model_wrapper = types.ModuleType("fluorosam.model_wrapper")
    model_wrapper.SALitModule = SALitModule
    package.build_model, package.model_wrapper = build_model, model_wrapper
    for name, module in [("fluorosam", package), ("fluorosam.build_model", build_model),
                         ("fluorosam.model_wrapper", model_wrapper)]:
        monkeypatch.setitem(sys.modules, name, module)
    return calls


def test_from_checkpoint_builds_the_released_model_as_its_cli(monkeypatch, tmp_path):
    calls = fake_fluorosam(monkeypatch)
    ckpt = tmp_path / "model_weights.pth"
    ckpt.write_bytes(b"weights")
    seg = FluoroSAMSegmenter.from_checkpoint(ckpt, device="cpu", output_size=(32, 24))
    assert calls["create_sam_model"] == {"backbone": "swin-l", "pretrained": True, "weight_path": str(ckpt)}
    assert calls["wrapped"] == "network" and calls["device"] == "cpu"
    assert seg.model.training is False and seg.output_size == (32, 24)
    assert seg(make_view(), ["liver"]).shape == (1, 32, 24)


def test_from_checkpoint_errors(monkeypatch, tmp_path):
    fake_fluorosam(monkeypatch)
    missing = tmp_path / "nowhere.pth"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        FluoroSAMSegmenter.from_checkpoint(missing)
    with pytest.raises(TypeError, match="path"):
        FluoroSAMSegmenter.from_checkpoint(42)
    ckpt = tmp_path / "w.pth"
    ckpt.write_bytes(b"weights")
    monkeypatch.setitem(sys.modules, "fluorosam.build_model", None)  # an import of it raises ImportError
    with pytest.raises(ImportError, match="arcadelab/fluorosam"):
        FluoroSAMSegmenter.from_checkpoint(ckpt)


class Returns(StandIn):
    def __init__(self, returned):
        super().__init__()
        self.returned = returned

    def predict_mask(self, image_embedding, text_prompt, **kwargs):
        return self.returned


@pytest.mark.parametrize(
    ("returned", "error", "match"),
    [
        ((np.zeros((128, 128)),), ValueError, r"\(mask, multimask\)"),
        (np.ones((128, 128)), ValueError, "must be zeros"),
        ((np.ones((128, 128)), 0.1), ValueError, "must be zeros"),
        ((np.zeros((128, 96)), np.zeros((3, 128, 96))), ValueError,
         r"original_size it was given, \(128, 128\) \(the view's \(H, W\) = \(128, 96\) padded"),
        ((np.zeros((128, 128)), float("nan"), np.zeros((3, 128, 128))), ValueError, "finite predicted IoU"),
        (("mask", np.zeros((3, 128, 128))), TypeError, "array mask"),
    ],
)
def test_misread_returns_are_refused(returned, error, match):
    with pytest.raises(error, match=match):
        FluoroSAMSegmenter(Returns(returned))(make_view(), ["liver"])


def test_errors():
    with pytest.raises(TypeError, match="encode_image"):
        FluoroSAMSegmenter(object())
    with pytest.raises(ValueError, match="normalize"):
        FluoroSAMSegmenter(StandIn(), normalize="zscore")
    with pytest.raises(ValueError, match="original_size"):
        FluoroSAMSegmenter(StandIn(), predict_kwargs={"original_size": (1, 1)})
    view = make_view()
    with pytest.raises(ValueError, match="without an image"):
        FluoroSAMSegmenter(StandIn())(View(None, view.camera, view_id="x"), ["liver"])


def test_an_overshooting_iou_is_clipped_to_one():
    mask = np.full((128, 128), -1.0, dtype=np.float32)
    seg = FluoroSAMSegmenter(Returns((mask, 1.03, np.stack([mask] * 3))))
    _, confidence = seg.segment_with_confidence(make_view(), ["liver"])
    assert confidence.tolist() == [1.0]


class Tokenizes(StandIn):
    """The released `predict_mask` tokenizes with `clip.tokenize([text_prompt])`, which raises for more
    than CLIP's 77 tokens (its own message); a word a token here, as a stand-in for the BPE count."""

    def predict_mask(self, image_embedding, text_prompt, **kwargs):
        if len(text_prompt.split()) + 2 > 77:  # start and end tokens
            raise RuntimeError(f"Input {text_prompt} is too long for context length 77")
        return super().predict_mask(image_embedding, text_prompt, **kwargs)


def test_a_prompt_longer_than_clips_context_is_refused_by_name():
    long = "the " * 80 + "liver"
    with pytest.raises(ValueError, match=r"prompts\[1\]: expected a prompt FluoroSAM's text encoder can "
                                         r"read \(CLIP, 77 tokens at most\), got 'the the"):
        FluoroSAMSegmenter(Tokenizes())(make_view(), ["liver", long])
    assert FluoroSAMSegmenter(Tokenizes())(make_view(), ["liver"]).shape[0] == 1

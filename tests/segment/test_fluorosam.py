"""FluoroSAMSegmenter against a stand-in that reproduces the released FluoroSAM's calling conventions.

`StandIn` mirrors `fluorosam.model_wrapper.SALitModule`: `encode_image` remembers the image's size,
`predict_mask` decodes at `original_size` (or that remembered size), keeps the candidate of highest
predicted IoU and returns one of its four forms depending on `return_iou` and `iou_threshold`.
"""

import re
import sys
import threading
import time
import types

import numpy as np
import pytest
import torch

from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.segment import (
    ConfidentSegmenter,
    FluoroSAMSegmenter,
    check_segmenter,
    segment_with_confidence,
)
from fluorotwin.segment.fluorosam import NO_MASK_LOGIT
from fluorotwin.views import View

#: prompt -> (rows, cols of the positive block as fractions of (H, W), predicted IoU of the best candidate)
ANSWERS = {"liver": ((0.375, 0.625), (0.25, 0.375), 0.9), "heart": ((0.375, 0.625), (0.625, 0.75), 0.1)}


class StandIn:
    """+5 logits on the prompt's block at the original size, -5 elsewhere; records what it was given."""

    def __init__(self, pause: float = 0.0):
        self.encoded: list[np.ndarray] = []
        self.sizes: list[tuple[int, int]] = []
        self.forms: list[str] = []
        self.pause = pause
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
        self.inside -= 1
        return {"id": len(self.encoded), "shape": image.shape[:2]}

    def predict_mask(self, image_embedding, text_prompt, points=None, original_size=None, pad=None,
                     iou_threshold=0, return_iou=False):
        self._enter()
        if original_size is None:
            original_size = self._original_size
        self.sizes.append(tuple(original_size))
        (r0, r1), (c0, c1), iou = ANSWERS[text_prompt]
        h, w = original_size
        mask = np.full((h, w), -5.0, dtype=np.float32)
        mask[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)] = 5.0
        multimask = np.stack([mask, mask - 1, mask - 2])
        self.inside -= 1
        if iou < iou_threshold:
            self.forms.append("(zeros, iou)" if return_iou else "zeros")
            zeros = np.zeros(original_size, dtype=np.float32)
            return (zeros, iou) if return_iou else zeros
        self.forms.append("(mask, iou, multimask)" if return_iou else "(mask, multimask)")
        return (mask, iou, multimask) if return_iou else (mask, multimask)


def make_view(size=(128, 96), low=100.0, high=4000.0, view_id="a"):
    pose = MOBILE_CARM.replace(pixels=size, detector_size=(size[0] * 0.3, size[1] * 0.3))
    h, w = size
    image = torch.linspace(low, high, h * w, dtype=torch.float64).reshape(h, w).float()
    return View(image, pose.camera(), view_id=view_id, pose=pose)


def block(prompt, size):
    (r0, r1), (c0, c1), _ = ANSWERS[prompt]
    h, w = size
    out = torch.zeros(size, dtype=torch.bool)
    out[int(r0 * h):int(r1 * h), int(c0 * w):int(c1 * w)] = True
    return out


def test_image_goes_at_its_own_size_once_for_many_prompts_and_logits_come_back_at_it():
    model = StandIn()
    view = make_view()
    out = FluoroSAMSegmenter(model)(view, ["liver", "heart"])
    assert len(model.encoded) == 1
    sent = model.encoded[0]
    assert sent.dtype == np.float32 and sent.shape == (128, 96)
    ramp = view.image.double().numpy()
    np.testing.assert_allclose(sent, (ramp - ramp.min()) / (ramp.max() - ramp.min()), atol=1e-6)
    assert model.sizes == [(128, 96), (128, 96)]
    assert out.shape == (2, 128, 96) and out.dtype == torch.float32
    for i, prompt in enumerate(["liver", "heart"]):
        assert torch.equal(out[i] > 0, block(prompt, (128, 96)))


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
    np.testing.assert_array_equal(model.encoded[0], raw.numpy() / np.float32(65535))
    with pytest.raises(ValueError, match=r"'uint16' expects intensities in \[0, 65535\]"):
        FluoroSAMSegmenter(StandIn(), normalize="uint16").preprocess(torch.tensor([[-1.0, 3.0]]))


def test_embeddings_are_cached_by_content_not_view_id():
    model = StandIn()
    seg = FluoroSAMSegmenter(model, cache_size=2)
    seg(make_view(view_id="a"), ["liver"])
    seg(make_view(view_id="b"), ["heart"])  # same pixels under another id: the same embedding
    assert len(model.encoded) == 1
    seg(make_view(view_id="a", high=5000.0), ["liver"])  # the same id with other pixels: a new one
    assert len(model.encoded) == 2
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
    assert len(model.encoded) == 2 and model.sizes[-1] == (128, 96)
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
        ((np.zeros((128, 96)),), ValueError, r"\(mask, multimask\)"),
        (np.ones((128, 96)), ValueError, "must be zeros"),
        ((np.ones((128, 96)), 0.1), ValueError, "must be zeros"),
        ((np.zeros((64, 48)), np.zeros((3, 64, 48))), ValueError, r"original size \(H, W\) = \(128, 96\)"),
        ((np.zeros((128, 96)), float("nan"), np.zeros((3, 128, 96))), ValueError, "finite predicted IoU"),
        (("mask", np.zeros((3, 128, 96))), TypeError, "array mask"),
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
    mask = np.full((128, 96), -1.0, dtype=np.float32)
    seg = FluoroSAMSegmenter(Returns((mask, 1.03, np.stack([mask] * 3))))
    _, confidence = seg.segment_with_confidence(make_view(), ["liver"])
    assert confidence.tolist() == [1.0]

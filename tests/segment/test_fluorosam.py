"""FluoroSAMSegmenter against a stand-in model that reproduces FluoroSAM's calling conventions."""

import numpy as np
import pytest
import torch

from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.segment import FluoroSAMSegmenter, check_segmenter
from fluorotwin.views import View


class StandIn:
    """Input 64 x 64 in [0, 1]; heatmap 16 x 16: +5 logits on one pixel block, -5 elsewhere.

    The block's column depends on the prompt; "nothing" triggers the bare zero array; `return_iou`
    adds the IoU to the tuple as FluoroSAM does.
    """

    size = 64

    def __init__(self):
        self.encoded = []

    def encode_image(self, image):
        assert isinstance(image, np.ndarray) and image.shape == (self.size, self.size)
        self.encoded.append((float(image.min()), float(image.max())))
        return {"id": len(self.encoded)}

    def predict_mask(self, embedding, text_prompt, return_iou=False):
        assert "id" in embedding
        if text_prompt == "nothing":
            return np.zeros((16, 16), dtype=np.float32)
        heat = np.full((1, 16, 16), -5.0, dtype=np.float32)
        col = 4 if text_prompt == "liver" else 10
        heat[0, 6:10, col:col + 2] = 5.0
        multimask = np.repeat(heat, 3, axis=0)
        return (heat, np.float32(0.9), multimask) if return_iou else (heat, multimask)


def make_view(size=128, low=100.0, high=4000.0, view_id="a"):
    pose = MOBILE_CARM.replace(pixels=(size, size))
    image = torch.linspace(low, high, size * size, dtype=torch.float64).reshape(size, size).float()
    return View(image, pose.camera(), view_id=view_id, pose=pose)


@pytest.mark.parametrize("return_iou", [False, True])
def test_one_encoding_for_many_prompts_and_resized_output(return_iou):
    model = StandIn()
    seg = FluoroSAMSegmenter(model, input_size=64, predict_kwargs={"return_iou": return_iou})
    view = make_view()
    out = seg(view, ["liver", "heart", "nothing"])
    assert len(model.encoded) == 1
    assert out.shape == (3, 128, 128) and out.dtype == torch.float32
    # Heatmap block rows 6:10, cols 4:6 of 16 -> rows 48:80, cols 32:48 of 128 (8x, align_corners=False).
    positive = (out[0] > 0).nonzero()
    assert positive[:, 0].min() >= 46 and positive[:, 0].max() <= 81
    assert positive[:, 1].min() >= 30 and positive[:, 1].max() <= 49
    assert bool(out[0, 64, 40] > 0) and bool(out[0, 64, 88] < 0) and bool(out[1, 64, 88] > 0)
    # Bare zeros (below the IoU threshold) are "no mask", not p = 0.5.
    assert torch.all(out[2] == -10.0)


def test_normalization_and_embedding_cache():
    model = StandIn()
    seg = FluoroSAMSegmenter(model, input_size=(64, 64), cache_size=1)
    seg(make_view(view_id="a"), ["liver"])
    lo, hi = model.encoded[0]
    # Antialiased 2x downsampling of the ramp averages the extreme pixels with their neighbours.
    assert lo == pytest.approx(0.0, abs=0.01) and hi == pytest.approx(1.0, abs=0.01)
    seg(make_view(view_id="a"), ["heart"])
    assert len(model.encoded) == 1
    seg(make_view(view_id="b"), ["heart"])
    seg(make_view(view_id="a"), ["heart"])  # evicted by "b" (cache_size=1)
    assert len(model.encoded) == 3


def test_percentile_normalization_ignores_outliers_and_none_checks_range():
    image = torch.rand(64, 64, generator=torch.Generator().manual_seed(0))
    image[0, 0] = 1e6
    x = FluoroSAMSegmenter(StandIn(), normalize="percentile").preprocess(image)
    assert float(x.median()) > 0.3  # min-max would squash everything to ~0
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        FluoroSAMSegmenter(StandIn(), normalize="none").preprocess(image)
    assert torch.equal(FluoroSAMSegmenter(StandIn(), normalize="minmax", invert=True).preprocess(
        torch.tensor([[0.0, 2.0]])), torch.tensor([[1.0, 0.0]]))


def test_output_size_and_check_segmenter():
    seg = FluoroSAMSegmenter(StandIn(), input_size=64, output_size=(32, 32))
    out = check_segmenter(seg, view=make_view(), prompts=["liver"])
    assert out.shape == (1, 32, 32)


def test_errors():
    with pytest.raises(TypeError, match="encode_image"):
        FluoroSAMSegmenter(object())
    with pytest.raises(ValueError, match="normalize"):
        FluoroSAMSegmenter(StandIn(), normalize="zscore")
    seg = FluoroSAMSegmenter(StandIn(), input_size=64)
    view = make_view()
    with pytest.raises(ValueError, match="without an image"):
        seg(View(None, view.camera, view_id="x"), ["liver"])

    class Weird(StandIn):
        def predict_mask(self, embedding, text_prompt, **kw):
            return (np.zeros((16, 16)),)

    with pytest.raises(ValueError, match=r"\(mask, multimask\)"):
        FluoroSAMSegmenter(Weird(), input_size=64)(view, ["liver"])

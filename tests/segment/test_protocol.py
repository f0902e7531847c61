import numpy as np
import pytest
import torch

from fluorotwin import segment


def zeros(view, prompts):
    return torch.zeros((len(prompts), *view.camera.image_size))


def test_check_segmenter_accepts_a_valid_plugin_and_returns_its_output():
    out = segment.check_segmenter(zeros, prompts=["liver", "heart", "ribs"])
    assert out.shape == (3, 32, 32)
    assert isinstance(segment.CallableSegmenter(zeros), segment.Segmenter)


def test_check_segmenter_accepts_lower_resolution_of_same_aspect():
    out = segment.check_segmenter(lambda v, p: torch.zeros((len(p), 16, 16)))
    assert out.shape[1:] == (16, 16)
    cam = segment.logits_camera(segment.tiny_view(), out)
    assert cam.image_size == (16, 16)
    # The resized camera maps the image centre to the same ray.
    full = segment.tiny_view().camera
    assert torch.allclose(cam.rays(cam.image_center)[1], full.rays(full.image_center)[1])


@pytest.mark.parametrize(
    ("fn", "error", "match"),
    [
        (lambda v, p: np.zeros((len(p), 32, 32)), TypeError, "torch.Tensor"),
        (lambda v, p: torch.zeros((len(p), 32, 32), dtype=torch.int64), TypeError, "floating"),
        (lambda v, p: torch.zeros((32, 32)), ValueError, r"\(2, H, W\)"),
        (lambda v, p: torch.zeros((len(p) + 1, 32, 32)), ValueError, r"got \(3, 32, 32\)"),
        (lambda v, p: torch.zeros((len(p), 64, 64)), ValueError, "lower"),
        (lambda v, p: torch.zeros((len(p), 32, 8)), ValueError, "aspect"),
        (lambda v, p: torch.full((len(p), 32, 32), float("nan")), ValueError, "finite"),
    ],
)
def test_check_segmenter_rejects_bad_output(fn, error, match):
    with pytest.raises(error, match=match):
        segment.check_segmenter(fn)


def test_check_segmenter_rejects_non_callables_and_bad_prompts():
    with pytest.raises(TypeError, match="callable"):
        segment.check_segmenter(42)
    with pytest.raises(TypeError, match="sequence of strings"):
        segment.check_segmenter(zeros, prompts="liver")
    with pytest.raises(TypeError, match=r"prompts\[1\]"):
        segment.check_segmenter(zeros, prompts=["liver", ""])


def test_check_segmenter_device_check():
    with pytest.raises(ValueError, match="device meta"):
        segment.check_segmenter(zeros, device="meta")


def test_callable_per_prompt_and_numpy():
    calls = []

    def one(view, prompt):
        calls.append(prompt)
        return np.full(view.camera.image_size, float(len(prompt)))

    seg = segment.CallableSegmenter(one, per_prompt=True)
    out = seg(segment.tiny_view(), ["ab", "abcd"])
    assert calls == ["ab", "abcd"]
    assert out.dtype == torch.float32
    assert out[0].unique().tolist() == [2.0] and out[1].unique().tolist() == [4.0]


def test_callable_errors_name_the_call():
    with pytest.raises(ValueError, match=r"fn\(view, prompts\[0\]\)"):
        wrong_count = segment.CallableSegmenter(lambda v, p: np.zeros((2, 32, 32)), per_prompt=True)
        wrong_count(segment.tiny_view(), ["x"])
    with pytest.raises(TypeError, match="fn: expected a callable"):
        segment.CallableSegmenter("nope")
    with pytest.raises(TypeError, match="real logits"):
        boolean = segment.CallableSegmenter(lambda v, p: torch.zeros((1, 32, 32), dtype=torch.bool))
        boolean(segment.tiny_view(), ["x"])


class Rated:
    """A confident segmenter whose confidence is whatever it is given."""

    def __init__(self, confidence):
        self.confidence = confidence

    def __call__(self, view, prompts):
        return zeros(view, prompts)

    def segment_with_confidence(self, view, prompts):
        return zeros(view, prompts), self.confidence


def test_segment_with_confidence_for_any_segmenter():
    logits, confidence = segment.segment_with_confidence(zeros, segment.tiny_view(), ["liver", "heart"])
    assert logits.shape == (2, 32, 32) and confidence is None
    assert not isinstance(segment.CallableSegmenter(zeros), segment.ConfidentSegmenter)
    rated = Rated(torch.tensor([0.25, 1.0], dtype=torch.float64))
    assert isinstance(rated, segment.ConfidentSegmenter)
    logits, confidence = segment.segment_with_confidence(rated, segment.tiny_view(), ["liver", "heart"])
    assert confidence.dtype == torch.float32 and confidence.tolist() == [0.25, 1.0]
    assert segment.segment_with_confidence(Rated(None), segment.tiny_view(), ["liver"])[1] is None
    assert segment.check_segmenter(rated, prompts=["liver", "heart"]).shape == (2, 32, 32)


@pytest.mark.parametrize(
    ("confidence", "error", "match"),
    [
        ([0.5, 0.5], TypeError, "floating torch.Tensor"),
        (torch.tensor([1, 0]), TypeError, "torch.int64"),
        (torch.tensor([0.5]), ValueError, r"\(len\(prompts\),\) = \(2,\), got \(1,\)"),
        (torch.tensor([0.5, 1.5]), ValueError, r"in \[0, 1\]"),
        (torch.tensor([0.5, float("nan")]), ValueError, r"in \[0, 1\]"),
    ],
)
def test_bad_confidence_is_refused_by_the_helper_and_the_checker(confidence, error, match):
    with pytest.raises(error, match=match):
        segment.segment_with_confidence(Rated(confidence), segment.tiny_view(), ["liver", "heart"])
    with pytest.raises(error, match=match):
        segment.check_segmenter(Rated(confidence), prompts=["liver", "heart"])


def test_segment_with_confidence_checks_its_arguments_and_the_pair():
    class NotAPair(Rated):
        def segment_with_confidence(self, view, prompts):
            return zeros(view, prompts)

    with pytest.raises(TypeError, match=r"a pair \(logits, confidence\)"):
        segment.segment_with_confidence(NotAPair(None), segment.tiny_view(), ["liver"])
    with pytest.raises(TypeError, match="view: expected a View"):
        segment.segment_with_confidence(zeros, "view", ["liver"])
    with pytest.raises(TypeError, match="segmenter: expected a callable"):
        segment.segment_with_confidence(42, segment.tiny_view(), ["liver"])

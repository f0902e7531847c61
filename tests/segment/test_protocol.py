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


def _buffered():
    """A function that writes every answer into one preallocated buffer (a common numpy pattern)."""
    buffer = np.empty((1, 32, 32), np.float32)

    def fn(view, prompts):
        buffer[...] = -5.0
        buffer[0, :, :8] = 5.0 if view.view_id.endswith("-1") else -5.0  # view 1: the structure at left
        buffer[0, :, -8:] = 5.0 if view.view_id.endswith("-2") else -5.0  # view 2: at right
        return buffer

    return fn, buffer


def test_callable_returns_its_own_memory_whatever_fn_reuses():
    fn, buffer = _buffered()
    seg = segment.CallableSegmenter(fn)
    first = seg(segment.tiny_view(seed=1), ["liver"])
    kept = first.clone()
    seg(segment.tiny_view(seed=2), ["liver"])  # fn overwrites its buffer
    assert torch.equal(first, kept) and bool((first[0, :, :8] > 0).all())
    first.add_(100.0)  # a consumer's in-place edit does not reach the user's buffer
    assert float(buffer.max()) == 5.0
    out = torch.full((1, 32, 32), -3.0)
    tensor_seg = segment.CallableSegmenter(lambda v, p: out)
    tensor_seg(segment.tiny_view(), ["liver"]).mul_(0.0)
    assert float(out.max()) == -3.0
    # Per prompt: each map is the function's buffer too.
    one, _ = _buffered()
    per_prompt = segment.CallableSegmenter(lambda v, p: one(v, [p])[0], per_prompt=True)
    a = per_prompt(segment.tiny_view(seed=1), ["liver"])
    per_prompt(segment.tiny_view(seed=2), ["liver"])
    assert bool((a[0, :, :8] > 0).all()) and bool((a[0, :, -8:] < 0).all())


def test_the_twin_cache_keeps_each_views_answer_from_a_buffer_reusing_function():
    from fluorotwin.twin import DigitalTwin

    fn, _ = _buffered()
    twin = DigitalTwin(segment.CallableSegmenter(fn))
    v1, v2 = segment.tiny_view(seed=1), segment.tiny_view(seed=2)
    first = twin.segment(v1, ["liver"]).clone()
    twin.segment(v2, ["liver"])
    assert torch.equal(twin.segment(v1, ["liver"]), first)


@pytest.mark.parametrize("dtype", [np.uint8, np.int32, np.int64, bool])
@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_callable_refuses_integer_and_bool_masks_saying_how_to_convert(dtype, kind):
    mask = np.zeros((1, 32, 32), dtype)
    mask[0, 10:20, 10:20] = 1
    value = mask if kind == "numpy" else torch.from_numpy(mask)
    seg = segment.CallableSegmenter(lambda v, p: value)
    with pytest.raises(TypeError, match=r"fn\(view, prompts\): expected real logits .*got dtype .*"
                                        r"\(mask\.float\(\) \* 2 - 1\) \* 10"):
        seg(segment.tiny_view(), ["liver"])
    per_prompt = segment.CallableSegmenter(lambda v, p: value[0], per_prompt=True)
    with pytest.raises(TypeError, match=r"fn\(view, prompts\[0\]\): expected real logits"):
        per_prompt(segment.tiny_view(), ["liver"])


def _probabilities():
    truth = np.zeros((32, 32), bool)
    truth[10:20, 10:20] = True
    return truth, np.where(truth, 0.95, 0.02).astype(np.float32)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: _probabilities()[1],
         r"all in \[0, 1\] \(min 0\.02, max 0\.95\): probabilities.*torch\.logit"),
        (lambda: _probabilities()[0].astype(np.float64), r"a 0/1 mask.*\(mask\.float\(\) \* 2 - 1\) \* 10"),
        (lambda: np.zeros((32, 32), np.float32), r"all zeros \(p = 0\.5 everywhere\).*-10"),
        (lambda: torch.sigmoid(torch.randn(32, 32, dtype=torch.float16)), "probabilities"),
    ],
)
def test_callable_refuses_probabilities_and_float_masks(make, match):
    value = make()
    seg = segment.CallableSegmenter(lambda v, p: value[None])
    with pytest.raises(ValueError, match=r"fn\(view, prompts\): expected logits .*" + match):
        seg(segment.tiny_view(), ["liver"])
    with pytest.raises(ValueError, match=match):
        segment.check_segmenter(segment.CallableSegmenter(lambda v, p: value, per_prompt=True),
                                prompts=["liver", "heart"])


def test_callable_accepts_logits_and_the_suggested_conversions():
    truth, probabilities = _probabilities()
    logits = torch.logit(torch.from_numpy(probabilities), eps=1e-6)
    converted = segment.CallableSegmenter(lambda v, p: logits[None])
    assert torch.equal(converted(segment.tiny_view(), ["liver"])[0] > 0, torch.from_numpy(truth))
    mask = torch.from_numpy(truth)
    from_mask = segment.CallableSegmenter(lambda v, p: ((mask.float() * 2 - 1) * 10)[None])
    assert from_mask(segment.tiny_view(), ["liver"]).unique().tolist() == [-10.0, 10.0]
    # Logits within [0, 1] on one map pass when another map of the call is negative somewhere.
    mixed = segment.CallableSegmenter(lambda v, p: np.stack([probabilities, probabilities - 0.5]))
    assert mixed(segment.tiny_view(), ["liver", "heart"]).shape == (2, 32, 32)
    assert segment.CallableSegmenter(lambda v, p: np.zeros((0, 32, 32), np.float32))(
        segment.tiny_view(), []).shape == (0, 32, 32)

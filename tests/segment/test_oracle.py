import threading

import numpy as np
import pytest
import torch
from scipy import ndimage

from fluorotwin.segment import (
    ConfidentSegmenter,
    OracleSegmenter,
    calibrate,
    check_segmenter,
    segment_with_confidence,
)
from fluorotwin.segment.oracle import _smooth_field, dice_2d, mean_dice, neighbour_names, signed_distance
from fluorotwin.views import View

from .spheres import SpherePhantom, make_views


def test_signed_distance_sign_is_the_mask_and_matches_edt():
    mask = np.zeros((20, 30), dtype=bool)
    mask[5:15, 8:20] = True
    d = signed_distance(mask)
    assert np.array_equal(d > 0, mask)
    # Centre pixel (10, 14): 5 pixels to the nearest outside pixel centre (row 4 or 15 ... col 7), minus 1/2.
    assert d[10, 14] == pytest.approx(ndimage.distance_transform_edt(mask)[10, 14] - 0.5)
    assert d[0, 0] < -5
    assert np.all(signed_distance(np.zeros((4, 4), bool)) < 0)


@pytest.mark.parametrize(("nodes", "shape"), [(5, (128, 128)), (12, (96, 130)), (2, (7, 3))])
def test_smooth_field_is_the_two_dimensional_cubic_interpolation(nodes, shape):
    # The error model's smooth fields are computed separably: the same numbers as scipy's 2D cubic
    # spline of the same normal draws on the pixel grid.
    field = _smooth_field(np.random.default_rng(7), nodes, shape)
    coarse = np.random.default_rng(7).standard_normal((nodes, nodes))
    rows, cols = (np.linspace(0, nodes - 1, n) for n in shape)
    grid = np.meshgrid(rows, cols, indexing="ij")
    expected = ndimage.map_coordinates(coarse, grid, order=3, mode="nearest")
    assert field.shape == shape
    np.testing.assert_allclose(field, expected, rtol=0, atol=1e-12)


def test_neighbour_names():
    assert neighbour_names({"vertebrae_L5"}, 1) == {"vertebrae_S1"}
    assert neighbour_names({"vertebrae_L3", "vertebrae_L4"}, -1) == {"vertebrae_L2", "vertebrae_L3"}
    assert neighbour_names({"vertebrae_T12"}, 1) == {"vertebrae_L1"}
    assert neighbour_names({"rib_left_12"}, 1) == frozenset()
    assert neighbour_names({"rib_right_3"}, -2) == {"rib_right_1"}
    assert neighbour_names({"liver"}, 1) == frozenset()


def test_severity_zero_is_the_exact_projected_mask(phantom, views):
    oracle = OracleSegmenter(phantom)
    logits = check_segmenter(oracle, view=views[0], prompts=["lower lumbar vertebrae", "liver"])
    for i, prompt in enumerate(["lower lumbar vertebrae", "liver"]):
        truth = phantom.project_mask(prompt, views[0].camera).numpy()
        assert truth.any()
        assert np.array_equal(logits[i].numpy() > 0, truth)
    assert float(logits.abs().max()) <= 12.0


def test_output_size_renders_the_truth_at_that_size(phantom, views):
    oracle = OracleSegmenter(phantom, output_size=(32, 32))
    out = oracle(views[1], ["liver"])
    assert out.shape == (1, 32, 32)
    truth = phantom.project_mask("liver", views[1].camera.resized((32, 32))).numpy()
    assert np.array_equal(out[0].numpy() > 0, truth)


def test_deterministic_per_seed_view_prompt_whatever_the_order(phantom, views):
    a = OracleSegmenter(phantom, severity=1.0, seed=3)
    b = OracleSegmenter(phantom, severity=1.0, seed=3)
    first = a(views[2], ["liver", "vertebrae_L4"])
    b(views[0], ["liver"])
    second = b(views[2], ["vertebrae_L4", "liver"])
    assert torch.equal(first[0], second[1]) and torch.equal(first[1], second[0])
    other_seed = OracleSegmenter(phantom, severity=1.0, seed=4)(views[2], ["liver"])
    assert not torch.equal(first[0], other_seed[0])


def test_error_grows_with_severity(phantom):
    views = make_views(12)
    oracle = OracleSegmenter(phantom, seed=1)
    dice = [mean_dice(oracle, views, "liver", s) for s in (0.0, 0.5, 1.5, 4.0)]
    assert dice[0] == pytest.approx(1.0)
    assert dice[0] > dice[1] > dice[2] > dice[3]
    assert dice[3] < 0.6


def test_confusion_with_neighbouring_levels(phantom):
    views = make_views(12)
    oracle = OracleSegmenter(phantom, severity=3.0, seed=0)
    hits = 0
    for view in views:
        pred = oracle(view, ["L4"])[0].numpy() > 0
        truth = oracle.ground_truth(view, "L4")
        others = oracle.ground_truth(view, "vertebrae_L3") | oracle.ground_truth(view, "vertebrae_L5")
        if dice_2d(pred, others & ~truth) > dice_2d(pred, truth):
            hits += 1
    # p(confuse) = min(1, 0.3 s) = 0.9, half the offsets are +-1 (the others fall off the phantom's L3..L5).
    assert 2 <= hits <= 12


def test_per_prompt_severity_mapping(phantom, views):
    oracle = OracleSegmenter(phantom, severity={"liver": 2.0}, default_severity=0.0)
    out = oracle(views[0], ["liver", "vertebrae_L4"])
    assert np.array_equal(out[1].numpy() > 0, oracle.ground_truth(views[0], "vertebrae_L4"))
    assert not np.array_equal(out[0].numpy() > 0, oracle.ground_truth(views[0], "liver"))
    with pytest.raises(ValueError, match=r"severity\['liver'\]"):
        OracleSegmenter(phantom, severity={"liver": -1.0})
    with pytest.raises(TypeError, match="project_mask"):
        OracleSegmenter(object())


def test_ground_truth_is_cached(phantom, views):
    oracle = OracleSegmenter(phantom, severity=1.0)
    oracle(views[0], ["liver"])
    calls = phantom.calls
    oracle.with_severity(2.0)(views[0], ["liver"])
    assert phantom.calls == calls


@pytest.mark.parametrize("mode", ["exact", "sampled"])
def test_editing_a_returned_ground_truth_changes_no_later_answer(views, mode):
    from fluorotwin.phantom import Phantom

    labels = np.zeros((40, 40, 40), dtype=np.int16)
    labels[10:20, 12:30, 15:25] = 5
    affine = np.diag([4.0, 4.0, 4.0, 1.0])
    affine[:3, 3] = -78.0
    phantom = Phantom.from_volumes(np.zeros(labels.shape, np.float32), labels, affine, {5: "liver"})
    oracle = OracleSegmenter(phantom, output_size=(32, 32), ground_truth=mode)
    before_logits = oracle(views[0], ["liver"])
    truth = oracle.ground_truth(views[0], "liver")
    before = truth.copy()
    assert before.any() and truth.flags.writeable  # the caller's own array, to edit as it likes
    truth[:] = False
    assert np.array_equal(oracle.ground_truth(views[0], "liver"), before)
    assert torch.equal(oracle(views[0], ["liver"]), before_logits)
    assert torch.equal(OracleSegmenter(phantom, severity=1.0, output_size=(32, 32), ground_truth=mode)(
        views[0], ["liver"]), oracle.with_severity(1.0)(views[0], ["liver"]))


def test_calibrate_reaches_the_target(phantom):
    views = make_views(10)
    cal = calibrate(phantom, ["liver", "lower lumbar vertebrae"], views,
                    {"liver": 0.6, "lower lumbar vertebrae": 0.45}, output_size=(48, 48), iterations=10)
    assert cal.achieved["liver"] == pytest.approx(0.6, abs=0.04)
    assert cal.achieved["lower lumbar vertebrae"] == pytest.approx(0.45, abs=0.04)
    # The achieved value is what an oracle with those severities really gives.
    oracle = OracleSegmenter(phantom, cal.severity, output_size=(48, 48))
    assert mean_dice(oracle, views, "liver", cal.severity["liver"]) == pytest.approx(cal.achieved["liver"])
    assert "liver" in cal.table()
    with pytest.raises(ValueError, match="target_dice"):
        calibrate(phantom, ["liver"], views, 1.5)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_ray_label_bits_are_the_labels_each_rays_samples_meet(views, backend):
    # Written out ray by ray: the samples every half voxel (nearest voxel) inside the grid, and the bit of
    # every label id in 1..127 among them; 0, negative and larger values set no bit.
    from fluorotwin.grid import VoxelGrid
    from fluorotwin.segment.oracle import ray_label_bits

    rng = np.random.default_rng(2)
    labels = np.zeros((18, 15, 21), dtype=np.int16)
    for value in (3, 63, 64, 100, 127, 130, -4):
        lo = rng.integers(0, 10, 3)
        labels[lo[0] : lo[0] + 6, lo[1] : lo[1] + 5, lo[2] : lo[2] + 7] = value
    affine = np.diag([6.0, 7.0, 5.0, 1.0])
    affine[:3, 3] = [-51.0, -49.0, -50.0]
    grid = VoxelGrid(labels.shape, torch.tensor(affine))
    camera = views[0].camera.resized((12, 10))
    if backend == "numba":
        pytest.importorskip("numba")
    got = ray_label_bits(labels, grid, camera, backend=backend)
    origins, dirs = camera.to(dtype=torch.float64).rays(
        torch.tensor([[c + 0.5, r + 0.5] for r in range(12) for c in range(10)], dtype=torch.float64))
    inv = np.linalg.inv(affine)
    shape = np.array(labels.shape)
    for ray, (origin, direction) in enumerate(zip(origins.numpy(), dirs.numpy())):
        o, d = inv[:3, :3] @ origin + inv[:3, 3], inv[:3, :3] @ direction
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-0.5 - o) / d, (shape - 0.5 - o) / d
        near, far = max(np.nanmax(np.minimum(t0, t1)), 0.0), np.nanmin(np.maximum(t0, t1))
        step = 0.5 / np.abs(d).max()
        seen = set()
        t = near
        while far > near and t <= far:
            seen.add(int(labels[tuple(np.clip(np.rint(o + t * d).astype(int), 0, shape - 1))]))
            t = near + step * (round((t - near) / step) + 1)
        expected = np.zeros(2, dtype=np.uint64)
        for value in seen:
            if 0 < value < 128:
                expected[value >> 6] |= np.uint64(1) << np.uint64(value & 63)
        assert np.array_equal(got.reshape(-1, 2)[ray], expected), ray
    assert got.any() and (got[..., 1] != 0).any()


def test_ray_label_bits_backends_agree_bit_for_bit(views):
    # Many rays through a larger, finely labelled volume (every id of both words, and out-of-range
    # values), from every test view: the compiled walk and the chunked arrays set the same bits.
    pytest.importorskip("numba")
    from fluorotwin.grid import VoxelGrid
    from fluorotwin.segment.oracle import ray_label_bits

    labels = np.random.default_rng(5).integers(-3, 140, (40, 36, 44)).astype(np.int16)
    labels[labels % 5 == 0] = 0
    affine = np.diag([2.5, 2.0, 3.0, 1.0])
    affine[:3, 3] = [-50.0, -36.0, -66.0]
    grid = VoxelGrid(labels.shape, torch.tensor(affine))
    for view in views:
        camera = view.camera.resized((33, 29))
        compiled = ray_label_bits(labels, grid, camera, backend="numba")
        arrays = ray_label_bits(labels, grid, camera, backend="numpy", chunk=100)
        assert compiled.any()
        np.testing.assert_array_equal(compiled, arrays)
    with pytest.raises(ValueError, match="backend"):
        ray_label_bits(labels, grid, camera, backend="cuda")


def test_sampled_ground_truth_agrees_with_the_exact_projection(views):
    from fluorotwin.phantom import Phantom

    labels = np.zeros((40, 40, 40), dtype=np.int16)
    labels[10:20, 12:30, 15:25] = 5  # liver
    labels[24:30, 5:15, 8:36] = 29  # vertebrae_L3
    affine = np.diag([4.0, 4.0, 4.0, 1.0])
    affine[:3, 3] = -78.0
    phantom = Phantom.from_volumes(np.zeros(labels.shape, np.float32), labels, affine,
                                   {5: "liver", 29: "vertebrae_L3"})
    exact = OracleSegmenter(phantom, output_size=(48, 48))
    sampled = OracleSegmenter(phantom, output_size=(48, 48), ground_truth="sampled")
    for view in views[:3]:
        for prompt in ("liver", "L3", "liver and L3"):
            a, b = exact.ground_truth(view, prompt), sampled.ground_truth(view, prompt)
            assert a.any() and dice_2d(a, b) > 0.95
    with pytest.raises(TypeError, match="sampled"):
        OracleSegmenter(SpherePhantom(), ground_truth="sampled")


def test_one_view_id_with_two_cameras_is_two_views(phantom, views):
    # The same id on another camera (e.g. a re-used counter) must not be served the first camera's masks.
    oracle = OracleSegmenter(phantom, output_size=(32, 32))
    first = View(None, views[0].camera, view_id="same")
    second = View(None, views[3].camera, view_id="same")
    a, b = oracle(first, ["liver"]), oracle(second, ["liver"])
    assert not torch.equal(a, b)
    truth = phantom.project_mask("liver", views[3].camera.resized((32, 32))).numpy()
    assert np.array_equal(b[0].numpy() > 0, truth)
    noisy = OracleSegmenter(phantom, severity=1.0, output_size=(32, 32))
    noisy(first, ["liver"])
    fresh = OracleSegmenter(phantom, severity=1.0, output_size=(32, 32))
    assert torch.equal(noisy(second, ["liver"]), fresh(second, ["liver"]))


def test_concurrent_calls_agree_with_serial_ones(phantom, views):
    prompts = ["liver", "vertebrae_L4"]
    shared = OracleSegmenter(phantom, severity=1.5, seed=2, output_size=(32, 32))
    results = {}

    def run(i):
        results[i] = shared.segment_with_confidence(views[i % len(views)], prompts)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2 * len(views))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    serial = OracleSegmenter(phantom, severity=1.5, seed=2, output_size=(32, 32))
    for i, (logits, confidence) in results.items():
        expected = serial.segment_with_confidence(views[i % len(views)], prompts)
        assert torch.equal(logits, expected[0]) and torch.equal(confidence, expected[1])


def test_confidence_is_one_for_exact_masks_and_deterministic(phantom, views):
    exact = OracleSegmenter(phantom)
    assert isinstance(exact, ConfidentSegmenter)
    logits, confidence = segment_with_confidence(exact, views[0], ["liver", "vertebrae_L4", "L1"])
    assert confidence.tolist() == [1.0, 1.0, 1.0]
    assert torch.equal(logits, exact(views[0], ["liver", "vertebrae_L4", "L1"]))
    a = OracleSegmenter(phantom, severity=2.0, seed=5, output_size=(32, 32))
    b = OracleSegmenter(phantom, severity=2.0, seed=5, output_size=(32, 32))
    c = OracleSegmenter(phantom, severity=2.0, seed=6, output_size=(32, 32))
    first = a.segment_with_confidence(views[1], ["liver", "vertebrae_L4"])[1]
    b(views[2], ["liver"])
    assert torch.equal(first, b.segment_with_confidence(views[1], ["vertebrae_L4", "liver"])[1].flip(0))
    assert not torch.equal(first, c.segment_with_confidence(views[1], ["liver", "vertebrae_L4"])[1])
    assert bool(((first >= 0) & (first <= 1)).all())


def test_confidence_tracks_the_true_dice(phantom):
    # Pooled over views and prompts of several severities (DICE std about 0.3 here), the predicted IoU
    # correlates with the true DICE as a SAM-family IoU head does (Pearson 0.5-0.7); 0.62 for this seed.
    severity = {"liver": 0.6, "vertebrae_L3": 1.0, "vertebrae_L4": 2.0, "vertebrae_L5": 3.0,
                "lower lumbar vertebrae": 1.5}
    oracle = OracleSegmenter(phantom, severity, seed=0, output_size=(32, 32))
    predicted, true = [], []
    for view in make_views(10, 32):
        logits, confidence = oracle.segment_with_confidence(view, list(severity))
        for i, prompt in enumerate(severity):
            truth = oracle.ground_truth(view, prompt)
            if truth.any():
                true.append(dice_2d(logits[i].numpy() > 0, truth))
                predicted.append(float(confidence[i]))
    assert len(true) >= 40
    assert 0.5 <= np.corrcoef(predicted, true)[0, 1] <= 0.75
    # Noise, not a copy: the predicted IoU is not the DICE itself.
    assert np.abs(np.subtract(predicted, true)).mean() > 0.1


@pytest.mark.slow
def test_confidence_correlation_on_the_torso_with_table1_severities():
    from fluorotwin.evaluate import PAPER_TABLE1
    from fluorotwin.geometry.carm import LOOP_X
    from fluorotwin.phantom import torso
    from fluorotwin.phantom.sessions import random_views

    phantom = torso(seed=0, spacing_mm=8.0)
    views = list(random_views(phantom, 24, preset=LOOP_X, seed=0, downsample=10, repeat_fraction=0.0))
    prompts = [p for p in PAPER_TABLE1 if bool(np.asarray(phantom.mask(p)).any())]
    base = OracleSegmenter(phantom, 0.0, 0, output_size=(64, 64), ground_truth="sampled")
    cal = calibrate(phantom, prompts, views, {p: PAPER_TABLE1[p][0] for p in prompts}, output_size=(64, 64),
                    iterations=8, oracle=base, max_views=8)
    oracle = base.with_severity(cal.severity)
    predicted, true = [], []
    for view in views:
        logits, confidence = oracle.segment_with_confidence(view, prompts)
        for i, prompt in enumerate(prompts):
            truth = oracle.ground_truth(view, prompt)
            if truth.any():
                true.append(dice_2d(logits[i].numpy() > 0, truth))
                predicted.append(float(confidence[i]))
    # 0.63 over 532 (view, prompt) pairs when IOU_NOISE_SD = 0.4 was chosen.
    assert len(true) > 300
    assert 0.55 <= np.corrcoef(predicted, true)[0, 1] <= 0.7


def test_a_severity_applies_to_its_prompt_however_it_is_written():
    """A per-prompt severity keyed "Pelvis" holds for "pelvis", "the pelvis " too (the keys' canonical
    phrases); an exact key still wins, and unknown prompts get the default."""
    from tests.segment.spheres import GridSpheres

    oracle = OracleSegmenter(GridSpheres(), severity={"Liver": 2.0, "the liver": 3.0, "blob": 1.0},
                             default_severity=0.5)
    assert oracle.severity_of("Liver") == 2.0 and oracle.severity_of("the liver") == 3.0
    assert oracle.severity_of("liver") == 2.0 and oracle.severity_of("  LIVER ") == 2.0
    assert oracle.severity_of("blob") == 1.0 and oracle.severity_of("spleen") == 0.5
    assert oracle.severity_of("no such organ") == 0.5

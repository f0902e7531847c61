"""`paper_protocol` on awkward but valid inputs: large label ids, phantoms that give nothing to evaluate."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from fluorotwin.evaluate import paper_protocol
from fluorotwin.geometry.carm import LOOP_X
from fluorotwin.phantom import Phantom, random_views
from fluorotwin.segment.oracle import Calibration
from tests.evaluate.conftest import PROMPTS
from tests.evaluate.test_runner import assert_same_results
from tests.segment.spheres import GridSpheres

SMALL = {"total_subsets": 8, "logits_size": 32, "seed": 3, "progress": False, "min_dice": 0.0}


def two_organs(liver_id: int, spleen_id: int) -> Phantom:
    """A 30³ phantom at 8 mm with a liver and a spleen block of the given label ids."""
    n = 30
    labels = np.zeros((n, n, n), np.int32)
    labels[6:15, 8:19, 9:21] = liver_id
    labels[17:24, 8:15, 8:22] = spleen_id
    ct = np.where(labels > 0, 60.0, 0.0).astype(np.float32)
    affine = np.diag([8.0, 8.0, 8.0, 1.0])
    affine[:3, 3] = -8.0 * (n - 1) / 2
    return Phantom.from_volumes(ct, labels, affine, {liver_id: "liver", spleen_id: "spleen"})


def test_label_ids_beyond_the_sampled_ground_truth_use_the_exact_one():
    # Ray-sampled ground truth holds ids 1..127; with an id of 200 the protocol must fall back to the exact
    # projection, which does not depend on the ids: same results as with other ids outside 1..127.
    a, b = two_organs(200, 5), two_organs(1000, 300)
    views = random_views(a, 4, preset=LOOP_X, seed=0, downsample=48, repeat_fraction=0.0)
    run = {**SMALL, "views": [views], "severity": 0.5, "min_pixels": 1, "logits_size": 24, "total_subsets": 4,
           "n_range": (2, 3)}
    with ThreadPoolExecutor(1) as pool:
        first = paper_protocol([a], ["liver", "spleen"], executor=pool, **run)
        second = paper_protocol([b], ["liver", "spleen"], executor=pool, **run)
    assert first.prompts == ("liver", "spleen") and first.n_subsets > 0
    assert np.isfinite(first.metrics[..., 0]).any()
    assert_same_results(first, second)


class NoPrompt(GridSpheres):
    """A phantom that shows none of the prompts."""

    def mask(self, prompt: str) -> torch.Tensor:
        return torch.zeros(self.grid.shape, dtype=torch.bool)


def calibration(dice: float) -> Calibration:
    """A calibration at the tests' severity 0.8 whose recorded DICE decides which prompts are kept."""
    return Calibration({p: 0.8 for p in PROMPTS}, {p: 0.5 for p in PROMPTS}, {p: dice for p in PROMPTS}, 8)


def test_phantoms_without_anything_to_evaluate_are_skipped_with_a_warning(setup):
    phantom, views, _, _ = setup
    # Views whose isocentre lies 2 m from the phantom: no prompt is shown, so no subset can be drawn.
    away = [v.__class__(None, v.pose.replace(isocenter=(0.0, 0.0, 2000.0)).camera(), view_id=v.view_id,
                        pose=v.pose.replace(isocenter=(0.0, 0.0, 2000.0))) for v in views]
    good, poor = calibration(0.9), calibration(0.1)
    with ThreadPoolExecutor(1) as pool:
        reference = paper_protocol([phantom], PROMPTS, views=[views], severity=[good], executor=pool,
                                   min_pixels=40, **SMALL)
        # Phantom index 1 is the one evaluated: its subsets are drawn from seed + 1 (hence seed 2 here).
        with pytest.warns(UserWarning) as caught:
            result = paper_protocol([NoPrompt(), phantom, phantom, phantom], PROMPTS,
                                    views=[views, views, views, away], severity=[good, good, poor, good],
                                    executor=pool, min_pixels=40, **{**SMALL, "seed": 2, "min_dice": 0.3})
    messages = [str(w.message) for w in caught]
    assert any(m.startswith("phantoms[0]: has none of the prompts") for m in messages)
    assert any(m.startswith("phantoms[2]: no prompt has an oracle DICE above min_dice=0.3") for m in messages)
    assert any(m.startswith("phantoms[3]: no subset of n_range=(2, 5)") and "min_pixels=40" in m
               for m in messages)
    assert (result.phantom == 1).all() and result.n_subsets == reference.n_subsets
    for name in ("metrics", "empty", "mode", "centroids", "boxes", "views_used", "n_views"):
        np.testing.assert_array_equal(getattr(result, name), getattr(reference, name), err_msg=name)
    assert result.subsets == reference.subsets
    assert len(result.calibration) == 4  # one per phantom, so that it can be given back as `severity`


def test_nothing_to_evaluate_in_any_phantom_raises_naming_why(setup):
    phantom, views, _, _ = setup
    run = {**SMALL, "views": [views], "severity": [calibration(0.9)], "executor": ThreadPoolExecutor(1)}
    cases = [([NoPrompt()], {}, r"phantoms\[0\]: has none of the prompts"),
             ([phantom], {"min_dice": 0.95}, r"phantoms\[0\]: no prompt .* min_dice=0.95"),
             ([phantom], {"min_pixels": 10**6},
              r"phantoms\[0\]: no subset of n_range=\(2, 5\).*min_pixels=1000000")]
    for phantoms, extra, message in cases:
        with pytest.warns(UserWarning), pytest.raises(ValueError, match="nothing to evaluate in any phantom; "
                                                                        + message):
            paper_protocol(phantoms, PROMPTS, **{**run, **extra})


class FlippedSpheres(GridSpheres):
    """`GridSpheres` on the same voxel centres, its index axes j and k running against the world's (as a
    RAS-ordered NIfTI's i and j do)."""

    def __init__(self) -> None:
        super().__init__(spacing=6.0, extent=240.0)
        affine = self.grid.world_from_index.clone()
        n = torch.tensor(self.grid.shape, dtype=torch.float64)
        for axis in (1, 2):
            affine[:3, 3] += affine[:3, axis] * (n[axis] - 1)
            affine[:3, axis] = -affine[:3, axis]
        self.grid = type(self.grid)(self.grid.shape, affine)


def test_grids_with_flipped_axes_are_evaluated_as_the_same_world(setup):
    phantom, views, _, _ = setup
    flipped = FlippedSpheres()
    assert torch.allclose(torch.sort(flipped.grid.centers().reshape(-1, 3), 0).values,
                          torch.sort(phantom.grid.centers().reshape(-1, 3), 0).values)
    run = {**SMALL, "views": [views], "severity": 0.8, "min_pixels": 40, "executor": ThreadPoolExecutor(1)}
    first = paper_protocol([phantom], PROMPTS, **run)
    second = paper_protocol([flipped], PROMPTS, **run)
    assert np.isfinite(first.metrics[..., 3]).sum() > 10  # voxel-wise precision, the counts' metric
    np.testing.assert_array_equal(first.mode, second.mode)
    # The twin sums the same voxels in another order: equal to float64 rounding of its float32 logits.
    np.testing.assert_allclose(second.metrics, first.metrics, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(second.boxes, first.boxes, atol=1e-6)

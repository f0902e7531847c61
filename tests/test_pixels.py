"""The package's one 2D centroid and one bilinear sampler (fluorotwin.pixels)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from fluorotwin.backproject import backproject
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.pixels import bilinear_sample, pixel_centroid, pixel_moments, sample_voxels


def test_pixel_centroid_of_a_mask_is_the_mean_pixel_centre_and_of_logits_the_weighted_one():
    mask = torch.zeros(2, 8, 10, dtype=torch.bool)
    mask[0, 2:4, 5] = True  # rows 2-3, column 5: centres (5.5, 2.5) and (5.5, 3.5)
    assert pixel_centroid(mask)[0].tolist() == [5.5, 3.0]
    assert all(math.isnan(x) for x in pixel_centroid(mask)[1].tolist())  # an empty map
    logits = torch.full((8, 10), -4.0)
    logits[1, 1], logits[6, 8] = 3.0, 1.0
    a, b = 1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(-1.0))
    expected = [(a * 1.5 + b * 8.5) / (a + b), (a * 1.5 + b * 6.5) / (a + b)]
    assert pixel_centroid(logits).tolist() == pytest.approx(expected, abs=1e-12)
    with pytest.raises(ValueError, match=r"scores: expected shape \(\.\.\., H, W\)"):
        pixel_centroid(torch.zeros(5))


def test_pixel_moments_spread_is_the_weighted_rms_distance_of_the_positive_pixel_centres():
    mask = torch.zeros(2, 8, 10, dtype=torch.bool)
    mask[0, 2:4, 5] = True
    mask[0, 6, 1] = True
    uv, spread = pixel_moments(mask)
    centres = torch.tensor([[5.5, 2.5], [5.5, 3.5], [1.5, 6.5]], dtype=torch.float64)
    assert torch.allclose(uv[0], centres.mean(0), atol=1e-12)
    rms = math.sqrt(float(((centres - centres.mean(0)) ** 2).sum(-1).mean()))
    assert float(spread[0]) == pytest.approx(rms, rel=1e-12)
    assert math.isnan(float(spread[1])) and torch.equal(uv[0], pixel_centroid(mask)[0])
    logits = torch.full((8, 10), -4.0)
    logits[1, 1], logits[6, 8] = 3.0, 1.0
    a, b = 1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(-1.0))
    # Two points: each lies its partner's weight share of the distance d from the weighted centroid.
    d = math.hypot(7.0, 5.0)
    assert float(pixel_moments(logits)[1]) == pytest.approx(d * math.sqrt(a * b) / (a + b), rel=1e-12)


def test_bilinear_sample_is_grid_sample_with_border_padding():
    generator = torch.Generator().manual_seed(0)
    maps = torch.randn(3, 7, 9, generator=generator)
    u = torch.rand(200, generator=generator) * 9
    v = torch.rand(200, generator=generator) * 7
    seen = torch.ones(200, dtype=torch.bool)
    grid = torch.stack([2 * u / 9 - 1, 2 * v / 7 - 1], -1)[None, None]
    reference = F.grid_sample(maps[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    assert torch.allclose(bilinear_sample(maps, u, v, seen), reference[0, :, 0], atol=1e-5)
    assert not bilinear_sample(maps, u, v, torch.zeros(200, dtype=torch.bool)).any()


def test_post_processing_reads_every_kept_voxel_as_fusion_did():
    # Kept by the paper rule means positive in >= 2 views; the post-processing sampler must agree on
    # every kept voxel, marginal ones included (a grid_sample re-sampling disagreed on some).
    generator = torch.Generator().manual_seed(1)
    cameras = [MOBILE_CARM.replace(pixels=(48, 48), alpha=a, beta=b).camera() for a, b in ((0, 0), (50, 10),
                                                                                          (-70, -5))]
    logits = [torch.randn(48, 48, generator=generator) * 3 + 1 for _ in cameras]
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 160.0, 4.0)
    rec = backproject(logits, cameras, grid, rule="paper", min_views=2)
    assert rec.count > 100
    positive = torch.zeros(rec.count, dtype=torch.int64)
    for lg, cam in zip(logits, cameras):
        values, seen = sample_voxels(lg, cam, grid, rec.indices)
        positive += (seen & (values > 0)).to(torch.int64)
    assert bool((positive >= 2).all())


def test_sample_voxels_refuses_logits_at_another_size_and_batched_cameras():
    """Projected against the logits' own shape, half-size logits would silently read other pixels."""
    from fluorotwin.geometry.camera import Camera

    cam = MOBILE_CARM.replace(pixels=(32, 32)).camera()
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 60.0, 6.0)
    ijk = torch.tensor([[5, 5, 5], [2, 7, 4]])
    full = torch.arange(32 * 32, dtype=torch.float32).reshape(32, 32)
    values, seen = sample_voxels(full, cam, grid, ijk)
    assert bool(seen.all()) and bool((values > 0).all())
    with pytest.raises(ValueError, match=r"logits: expected \(H, W\) = \(32, 32\) \(camera.image_size\)"):
        sample_voxels(full[::2, ::2], cam, grid, ijk)
    half, _ = sample_voxels(full[::2, ::2].contiguous(), cam.resized((16, 16)), grid, ijk)
    assert half.shape == values.shape
    batched = Camera(cam.intrinsic.expand(2, 3, 3), cam.camera_from_world.expand(2, 4, 4), cam.image_size)
    with pytest.raises(ValueError, match="camera: expected an unbatched Camera"):
        sample_voxels(full, batched, grid, ijk)

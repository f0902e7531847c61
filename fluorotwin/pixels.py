"""Pixel-space operations shared by fusion, post-processing, fallbacks and metrics, written once.

* `pixel_centroid`: the library's one 2D centroid. Positive pixels (logit > 0, or True in a mask) weighted
  by their probability (sigmoid of the logit; 1 for a mask), averaged at their centres (c + 1/2, r + 1/2).
  A binary mask is a map of probabilities 0 and 1, so ground truth and predictions use one definition.
* `pixel_from_index` / `project_index` / `bilinear_sample`: the float32 arithmetic of the fusion kernels
  (`fluorotwin/_kernels/problem.py`, "Exactness contract"), so that post-processing reads exactly the
  logit the kernel read for a voxel, and the evaluation measures what the library returns.

Convention (docs/conventions.md): pixel (row r, column c) covers [c, c+1) x [r, r+1); u = column, v = row;
bilinear taps are pixel centres, edge pixels are replicated within the half-pixel border
(`grid_sample(align_corners=False, padding_mode="border")`).
"""

from __future__ import annotations

import torch

from .geometry.camera import Camera
from .grid import VoxelGrid

F32 = torch.float32


def pixel_centroid(scores: torch.Tensor) -> torch.Tensor:
    """Probability-weighted mean pixel centre of the positive pixels.

    Parameters
    ----------
    scores : (..., H, W) bool mask or float logits
        A mask counts its True pixels with weight 1; logits count pixels with logit > 0 with weight
        sigmoid(logit).

    Returns
    -------
    (..., 2) float64 tensor, pixels (u, v) = (column, row), on `scores`' device; NaN where a map has no
    positive pixel.
    """
    return pixel_moments(scores)[0]


def pixel_moments(scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`pixel_centroid` and the positive pixels' spread around it, from the maps' row and column sums.

    Parameters
    ----------
    scores : (..., H, W) bool mask or float logits, weighted as in `pixel_centroid`.

    Returns
    -------
    uv : (..., 2) float64, pixels, the centroid; spread : (...) float64, pixels, the weighted RMS
    distance of the pixel centres from it. Both NaN where a map has no positive pixel.
    """
    if scores.ndim < 2:
        raise ValueError(f"scores: expected shape (..., H, W), got {tuple(scores.shape)}")
    if scores.dtype == torch.bool:
        weight = scores.to(torch.float64)
    else:
        lg = scores.detach().to(torch.float64)
        weight = torch.where(lg > 0, torch.sigmoid(lg), torch.zeros_like(lg))
    h, w = scores.shape[-2:]
    cols = torch.arange(w, dtype=torch.float64, device=weight.device) + 0.5
    rows = torch.arange(h, dtype=torch.float64, device=weight.device) + 0.5
    # Every moment is separable: a map's column and row sums carry all of them.
    per_col, per_row = weight.sum(-2), weight.sum(-1)
    total = per_col.sum(-1)
    u = (per_col * cols).sum(-1) / total
    v = (per_row * rows).sum(-1) / total
    second = ((per_col * cols**2).sum(-1) + (per_row * rows**2).sum(-1)) / total
    spread = torch.sqrt(torch.clamp(second - u**2 - v**2, min=0.0))
    # 0 / 0 is already NaN; written out so that a total of exactly 0 never yields inf.
    nan = torch.full_like(total, float("nan"))
    found = total > 0
    uv = torch.stack([torch.where(found, u, nan), torch.where(found, v, nan)], -1)
    return uv, torch.where(found, spread, nan)


def pixel_from_index(camera: Camera, grid: VoxelGrid) -> torch.Tensor:
    """(3, 4) float64 on CPU: voxel index (i, j, k, 1) -> pixel homogeneous, P @ world_from_index
    ((..., 3, 4) for a batched camera).

    Rounded to float32 it is the matrix M of the kernels' exactness contract.
    """
    return camera.projection_matrix.to(device="cpu", dtype=torch.float64) @ grid.world_from_index.to(
        device="cpu", dtype=torch.float64)


def project_index(
    m32: torch.Tensor, ijk: torch.Tensor, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project voxel indices with the kernels' float32 arithmetic.

    Parameters
    ----------
    m32 : (3, 4) float32, `pixel_from_index(...)` rounded.
    ijk : (N, 3) int voxel indices.
    size : (H, W) of the image.

    Returns
    -------
    u, v : (N,) float32 pixels; seen : (N,) bool, depth > 0 and 0 <= u < W, 0 <= v < H.
    """
    m = m32.tolist()
    fi, fj, fk = (ijk[:, d].to(F32) for d in range(3))
    h0, h1, h2 = (((fi * m[r][0] + m[r][3]) + fj * m[r][1]) + fk * m[r][2] for r in range(3))
    u, v = h0 / h2, h1 / h2
    hh, ww = size
    seen = (h2 > 0) & (u >= 0) & (u < ww) & (v >= 0) & (v < hh)
    return u, v, seen


def bilinear_taps(
    u: torch.Tensor, v: torch.Tensor, seen: torch.Tensor, size: tuple[int, int]
) -> tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor, torch.Tensor]:
    """The four taps and weights of bilinear sampling at pixels (u, v), the kernels' float32 arithmetic.

    Parameters
    ----------
    u, v : (N,) float32 pixels; seen : (N,) bool (unseen samples read pixel (0, 0)); size : (H, W).

    Returns
    -------
    taps : four (N,) int64 flat pixel indices r * W + c, in the order (r0, c0), (r0, c1), (r1, c0), (r1, c1);
    wx, wy : (N,) float32 weights. x = min(max(u - 1/2, 0), W - 1), x0 = floor(x), wx = x - x0,
    c0 = x0, c1 = min(c0 + 1, W - 1) (rows alike).
    """
    hh, ww = size
    x = (torch.where(seen, u, 0.0) - 0.5).clamp(0, ww - 1)
    y = (torch.where(seen, v, 0.0) - 0.5).clamp(0, hh - 1)
    x0, y0 = torch.floor(x), torch.floor(y)
    c0, r0 = x0.long(), y0.long()
    c1 = torch.clamp(c0 + 1, max=ww - 1)
    r1 = torch.clamp(r0 + 1, max=hh - 1)
    return (r0 * ww + c0, r0 * ww + c1, r1 * ww + c0, r1 * ww + c1), x - x0, y - y0


def bilinear_mix(t00: torch.Tensor, t01: torch.Tensor, t10: torch.Tensor, t11: torch.Tensor,
                 wx: torch.Tensor, wy: torch.Tensor) -> torch.Tensor:
    """(1 - wy) ((1 - wx) t00 + wx t01) + wy ((1 - wx) t10 + wx t11), in this order of float32 operations."""
    omx, omy = 1.0 - wx, 1.0 - wy
    return omy * (omx * t00 + wx * t01) + wy * (omx * t10 + wx * t11)


def bilinear_sample(maps: torch.Tensor, u: torch.Tensor, v: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of (C, H, W) float32 maps at pixels (u, v) (`bilinear_taps`, `bilinear_mix`).

    Parameters
    ----------
    maps : (C, H, W) float32.
    u, v : (N,) float32 pixels; seen : (N,) bool.

    Returns
    -------
    (C, N) float32, 0 where unseen.
    """
    taps, wx, wy = bilinear_taps(u, v, seen, tuple(maps.shape[-2:]))
    flat = maps.reshape(maps.shape[0], -1)
    s = bilinear_mix(*(flat[:, t] for t in taps), wx, wy)
    return torch.where(seen, s, torch.zeros_like(s))


def sample_voxels(
    logits: torch.Tensor, camera: Camera, grid: VoxelGrid, ijk: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One view's logits at voxel centres, exactly as the fusion kernels read them.

    Parameters
    ----------
    logits : (C, H, W) or (H, W) float, at `camera`'s image size.
    camera : Camera, unbatched.
    grid : VoxelGrid of the voxels.
    ijk : (N, 3) int voxel indices.

    Returns
    -------
    values : (C, N) float32 (or (N,) for 2D logits), 0 where unseen; seen : (N,) bool.
    """
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got {camera!r:.200}")
    if not isinstance(logits, torch.Tensor) or logits.ndim not in (2, 3):
        raise ValueError(f"logits: expected a (C, H, W) or (H, W) tensor, got "
                         f"{tuple(getattr(logits, 'shape', ()))}")
    if tuple(logits.shape[-2:]) != camera.image_size:
        # Projected against the wrong size, every sample would silently read another pixel.
        raise ValueError(f"logits: expected (H, W) = {camera.image_size} (camera.image_size), got "
                         f"{tuple(logits.shape[-2:])}; for logits at another resolution pass "
                         "camera.resized((H, W))")
    squeeze = logits.ndim == 2
    maps = (logits[None] if squeeze else logits).detach().to(device="cpu", dtype=F32)
    m32 = pixel_from_index(camera, grid).to(F32)
    u, v, seen = project_index(m32, ijk.cpu(), tuple(maps.shape[-2:]))
    values = bilinear_sample(maps, u, v, seen)
    return (values[0] if squeeze else values), seen


__all__ = [
    "bilinear_mix",
    "bilinear_sample",
    "bilinear_taps",
    "pixel_centroid",
    "pixel_from_index",
    "pixel_moments",
    "project_index",
    "sample_voxels",
]

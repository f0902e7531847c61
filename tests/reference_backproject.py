"""Plain float64 numpy reference of `fluorotwin.backproject`, written for clarity, and random test scenes.

The reference follows the documented semantics literally and independently of the kernels: voxel
centres from `VoxelGrid.centers`, projection with the camera's 3x4 matrix, sampling written after
`grid_sample(align_corners=False, padding_mode="border")` (normalize, unnormalize, clip, four weighted
taps), the rules as DESIGN.md states them (the paper's mean over the positive views included), all in
float64 on whole arrays. It is slow and memory-hungry by design (it materializes every centre); use it
on small grids, or the 3 mm torso grid in benchmarks.

Scenes: unions of random ellipsoids, seen by random cameras; `ellipsoid_logits` renders smooth logits
(positive exactly inside an ellipsoid's silhouette) in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fluorotwin.geometry.camera import Camera
from fluorotwin.grid import VoxelGrid


@dataclass
class ReferenceSamples:
    """Per view (n) and prompt (C), over the grid (I, J, K), float64."""

    seen: np.ndarray  # (n, I, J, K) bool
    logit: np.ndarray  # (n, C, I, J, K) sampled logits (0 where not seen)
    u: np.ndarray  # (n, I, J, K) pixels (column); NaN behind the source
    v: np.ndarray  # (n, I, J, K) pixels (row)
    depth: np.ndarray  # (n, I, J, K) mm
    sizes: list  # (H, W) per view


def sample_border(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` (C, H, W) at pixel coordinates (u, v), grid_sample-style.

    Follows torch's `grid_sample(align_corners=False, padding_mode="border")` step by step: normalize
    u_norm = 2u/W - 1, unnormalize ix = ((u_norm + 1) W - 1) / 2, clip to [0, W - 1], weight the four
    neighbours by the opposite areas. Returns (C, *u.shape).
    """
    _, h, w = image.shape
    x_norm = 2.0 * u / w - 1.0
    y_norm = 2.0 * v / h - 1.0
    ix = np.clip(((x_norm + 1.0) * w - 1.0) / 2.0, 0.0, w - 1.0)
    iy = np.clip(((y_norm + 1.0) * h - 1.0) / 2.0, 0.0, h - 1.0)
    ix_nw, iy_nw = np.floor(ix), np.floor(iy)
    ix_se, iy_se = ix_nw + 1.0, iy_nw + 1.0
    nw = (ix_se - ix) * (iy_se - iy)
    ne = (ix - ix_nw) * (iy_se - iy)
    sw = (ix_se - ix) * (iy - iy_nw)
    se = (ix - ix_nw) * (iy - iy_nw)

    def tap(col: np.ndarray, row: np.ndarray) -> np.ndarray:
        # A tap one past the border has weight 0 (ix = W - 1 exactly), so clamping its index is harmless.
        return image[:, np.clip(row, 0, h - 1).astype(np.int64), np.clip(col, 0, w - 1).astype(np.int64)]

    return nw * tap(ix_nw, iy_nw) + ne * tap(ix_se, iy_nw) + sw * tap(ix_nw, iy_se) + se * tap(ix_se, iy_se)


def reference_samples(logits: list[torch.Tensor], cameras: list[Camera], grid: VoxelGrid) -> ReferenceSamples:
    """Project every voxel centre into every view and sample the logits there (float64)."""
    centres = grid.centers(dtype=torch.float64).numpy()
    seen, logit, us, vs, depths, sizes = [], [], [], [], [], []
    for image, camera in zip(logits, cameras):
        img = image.detach().cpu().numpy().astype(np.float64)
        img = img[None] if img.ndim == 2 else img
        h, w = camera.image_size
        p = camera.projection_matrix.detach().cpu().numpy().astype(np.float64)
        hom = centres @ p[:, :3].T + p[:, 3]
        depth = hom[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(depth > 0, hom[..., 0] / depth, np.nan)
            v = np.where(depth > 0, hom[..., 1] / depth, np.nan)
            inside = (depth > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        s = sample_border(img, np.where(inside, u, 0.0), np.where(inside, v, 0.0))
        seen.append(inside)
        logit.append(np.where(inside, s, 0.0))
        us.append(u)
        vs.append(v)
        depths.append(depth)
        sizes.append((h, w))
    return ReferenceSamples(
        np.stack(seen), np.stack(logit), np.stack(us), np.stack(vs), np.stack(depths), sizes
    )


def reference_fuse(
    samples: ReferenceSamples, *, min_views: int = 2, rule: str = "paper", quorum: float = 0.5
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per prompt: (kept (I, J, K) bool, value (I, J, K) float64: mean positive probability or NaN)."""
    out = []
    candidate = samples.seen[0]
    n_seen = samples.seen.sum(0)
    for c in range(samples.logit.shape[1]):
        s = samples.logit[:, c]
        prob = 1.0 / (1.0 + np.exp(-s))
        positive = samples.seen & (s > 0)
        n_pos = positive.sum(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_positive = np.where(positive, prob, 0.0).sum(0) / n_pos
            mean_seen = np.where(samples.seen, prob, 0.0).sum(0) / n_seen
        if rule == "paper":
            kept = (n_pos >= min_views) & (mean_positive >= 0.5)
        elif rule == "mean":
            kept = (n_pos >= min_views) & (mean_seen >= 0.5)
        elif rule == "vote":
            kept = (n_pos >= min_views) & (n_pos >= quorum * n_seen)
        else:
            raise ValueError(f"rule: unknown {rule!r}")
        kept &= candidate
        out.append((kept, np.where(kept, mean_positive, np.nan)))
    return out


def ambiguous_voxels(
    samples: ReferenceSamples, rule: str, *, tol_px: float = 1e-3, tol_rel: float = 1e-4
) -> np.ndarray:
    """(C, I, J, K) bool: voxels whose decision float32 rounding may legitimately flip.

    A voxel is ambiguous when, in some view, its projection lies within `tol_px` pixels of the image
    edge or its depth within rounding of 0, or (where seen) its sampled logit lies within
    `tol_rel * max|logit|` of 0; under "mean", also when its mean probability is within that of 1/2.
    float32 projection errors on the test grids are ~1e-5 px and sample errors ~1e-6 max|logit|, far
    inside these bands.
    """
    c_count = samples.logit.shape[1]
    edge = np.zeros(samples.seen.shape[1:], dtype=bool)
    for i, (h, w) in enumerate(samples.sizes):
        u, v, d = samples.u[i], samples.v[i], samples.depth[i]
        near = np.abs(d) < 1e-6 * (1 + np.abs(d).max())
        with np.errstate(invalid="ignore"):
            near |= (
                (np.abs(u) < tol_px)
                | (np.abs(u - w) < tol_px)
                | (np.abs(v) < tol_px)
                | (np.abs(v - h) < tol_px)
            )
        edge |= near
    out = np.zeros((c_count, *edge.shape), dtype=bool)
    for c in range(c_count):
        s = samples.logit[:, c]
        scale = max(1e-30, float(np.abs(s).max()))
        amb = edge | (samples.seen & (np.abs(s) < tol_rel * scale)).any(0)
        if rule == "mean":
            prob = 1.0 / (1.0 + np.exp(-s))
            n_seen = np.maximum(samples.seen.sum(0), 1)
            mean_seen = np.where(samples.seen, prob, 0.0).sum(0) / n_seen
            amb |= np.abs(mean_seen - 0.5) < tol_rel * scale
        out[c] = amb
    return out


# ------------------------------------------------------------------------------------------------ scenes
@dataclass
class Ellipsoid:
    """{x : (x - centre)^T A (x - centre) <= 1}, world mm."""

    centre: np.ndarray  # (3,)
    a: np.ndarray  # (3, 3) symmetric positive definite

    def contains(self, points: np.ndarray) -> np.ndarray:
        d = points - self.centre
        return np.einsum("...i,ij,...j->...", d, self.a, d) <= 1.0


def random_ellipsoids(
    rng: np.random.Generator, centre: np.ndarray, spread: float, radii: tuple[float, float], count: int
) -> list[Ellipsoid]:
    """`count` random ellipsoids, semi-axes in `radii` (mm), centres within `spread` mm of `centre`."""
    out = []
    for _ in range(count):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        semi = rng.uniform(*radii, size=3)
        a = q @ np.diag(1.0 / semi**2) @ q.T
        out.append(Ellipsoid(centre + rng.uniform(-spread, spread, size=3), a))
    return out


def ellipsoid_logits(camera: Camera, ellipsoids: list[Ellipsoid], *, gain: float = 6.0) -> torch.Tensor:
    """(H, W) float32 smooth logits, positive exactly where the pixel centre's ray meets an ellipsoid.

    For one ellipsoid, m^2 = min over the ray of the Mahalanobis distance^2 to its centre; the ray meets
    it iff m^2 <= 1, and the logit is gain * tanh(1 - m^2) (max over the union).
    """
    h, w = camera.image_size
    rows, cols = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pixels = np.stack([cols.ravel(), rows.ravel(), np.ones(h * w)], axis=-1)
    k = camera.intrinsic.detach().cpu().numpy().astype(np.float64)
    rotation = camera.rotation.detach().cpu().numpy().astype(np.float64)
    d = np.linalg.solve(k, pixels.T).T @ rotation  # world directions R^T K^-1 (u, v, 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(camera.center.detach().cpu().numpy().astype(np.float64), d.shape)
    best = np.full(o.shape[0], -np.inf)
    for e in ellipsoids:
        wv = o - e.centre
        dad = np.einsum("ni,ij,nj->n", d, e.a, d)
        daw = np.einsum("ni,ij,nj->n", d, e.a, wv)
        waw = np.einsum("ni,ij,nj->n", wv, e.a, wv)
        m2 = waw - daw**2 / dad
        best = np.maximum(best, gain * np.tanh(1.0 - m2))
    return torch.from_numpy(best.reshape(h, w).astype(np.float32))


def random_camera(
    rng: np.random.Generator,
    target: np.ndarray,
    image_size: tuple[int, int],
    *,
    distance: tuple[float, float] = (250.0, 600.0),
    fov_mm: float = 120.0,
) -> Camera:
    """A camera at a random direction and distance looking near `target`; its image spans ~`fov_mm` there."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    dist = rng.uniform(*distance)
    centre = target + dist * direction
    aim = target + rng.uniform(-10, 10, size=3)
    up = rng.normal(size=3)
    if abs(np.dot(up, direction)) > 0.9 * np.linalg.norm(up):
        up = np.cross(direction, [1.0, 0.0, 0.0]) + np.cross(direction, [0.0, 1.0, 0.0])
    h, w = image_size
    sdd = 1.6 * dist
    spacing = fov_mm * 1.6 / max(h, w) * rng.uniform(0.8, 1.25)
    return Camera.look_at(centre, aim, up, image_size=image_size, sdd=sdd, pixel_spacing=spacing)


def random_grid(
    rng: np.random.Generator, centre: np.ndarray, shape: tuple[int, int, int], spacing: float, oblique: bool
) -> VoxelGrid:
    """A grid of `shape` voxels of ~`spacing` mm around `centre`; rotated and anisotropic when `oblique`."""
    affine = np.eye(4)
    if oblique:
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        affine[:3, :3] = q @ np.diag(spacing * rng.uniform(0.7, 1.3, size=3))
    else:
        affine[:3, :3] = np.diag([spacing] * 3)
    half = affine[:3, :3] @ ((np.array(shape) - 1) / 2.0)
    affine[:3, 3] = centre - half
    return VoxelGrid(shape, torch.from_numpy(affine))

"""How sure a localization is: a Gaussian on the centroid, from the views' geometry and agreement.

Model
-----
Every view that constrains the centroid contributes one ray, and the centroid lies near each ray with an
isotropic error *across* the ray (nothing along it): the current view's ray through its 2D centroid, and
for every other view the ray through the centroid of the voxels it agrees on with the current view.
Ray r has a standard deviation s_r (mm, across the ray) and information J_r = (I - d_r d_r^T) / s_r^2.
Every other view's voxels are cut by the current view's mask, so the k other rays share the current
segmentation's error: their information is averaged, not added, while the spread of their directions
still pins the depth (`fluorotwin.estimators`),

    A = J_0 + (1/k) sum_{r >= 1} J_r  (+ a a^T / s_p^2 for a depth prior along the axis a),

and the centroid's covariance is A^-1. Two rays 20° apart pin the depth to about s / sin 20°, a lateral
view to s: the e / sin(theta) growth of the depth error is in the model, not added to it.

s_r is the segmentation's 2D centroid error carried to the structure's depth: `scale_mm` (a floor for a
point-like structure) plus `extent_fraction` times the structure's spread across the ray (bigger masks
have bigger centroid errors), divided by the segmenter's confidence for that view when it gives one.
Views that disagree widen the region: when the rays' chi-square per degree of freedom (2 per ray, minus
3 for the point) exceeds 1, the covariance is scaled by it. The two constants are calibrated so that
the 90% region holds the true centroid 90% of the time on phantoms (docs/evaluation.md,
"Uncertainty"); nothing is fitted per image.

The 2D fallback has no depth: its `Uncertainty` has an infinite standard deviation along the current
view's ray through the centroid, and `covariance` is None; so has a 3D answer whose views fix no depth
(the paper's rule with fewer than 3 voxels two views agree on).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import check_probability
from .geometry.camera import Camera
from .pixels import pixel_moments

#: Calibrated ray error model (docs/evaluation.md, "Uncertainty"): floor (mm) and fraction of the spread.
SCALE_MM = 1.7
EXTENT_FRACTION = 0.30


@dataclass(frozen=True)
class Uncertainty:
    """A Gaussian on a 3D point, held as its principal axes (infinite sigmas allowed).

    Attributes
    ----------
    mean : (3,) float64 tensor, mm, world (LPS)
    axes : (3, 3) float64 tensor, columns are unit principal directions (world)
    sigmas : (3,) float64 tensor, mm, standard deviation along each axis; `inf` = unknown (2D depth)
    """

    mean: torch.Tensor
    axes: torch.Tensor
    sigmas: torch.Tensor

    def __post_init__(self) -> None:
        # Cheap (3 and 3 x 3 numbers), and what a hand-edited results file is checked by.
        for name, shape in (("mean", (3,)), ("axes", (3, 3)), ("sigmas", (3,))):
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape:
                raise ValueError(f"{name}: expected a {shape} tensor, got {type(value).__name__} "
                                 f"{tuple(getattr(value, 'shape', ()))}")
        if not bool(torch.isfinite(self.mean).all()) or not bool(torch.isfinite(self.axes).all()):
            raise ValueError(f"mean, axes: expected finite values, got {self.mean.tolist()} and "
                             f"{self.axes.tolist()}")
        gram = self.axes.T.to(torch.float64) @ self.axes.to(torch.float64)
        if not bool(torch.allclose(gram, torch.eye(3, dtype=torch.float64), atol=1e-6)):
            raise ValueError(f"axes: expected orthonormal columns, got {self.axes.tolist()}")
        if bool(torch.isnan(self.sigmas).any()) or bool((self.sigmas < 0).any()):
            raise ValueError(f"sigmas: expected standard deviations >= 0 (inf: unknown), got "
                             f"{self.sigmas.tolist()}")

    @classmethod
    def from_information(cls, mean: torch.Tensor, information: np.ndarray) -> Uncertainty:
        """From an information (inverse covariance) matrix (3, 3) mm^-2; a zero eigenvalue is unknown."""
        values, vectors = np.linalg.eigh(0.5 * (information + information.T))
        with np.errstate(divide="ignore"):
            known = values > 1e-12 * max(values.max(), 1e-300)
            sigmas = np.where(known, 1.0 / np.sqrt(np.abs(values)), np.inf)
        order = np.argsort(sigmas)
        return cls(torch.as_tensor(mean, dtype=torch.float64).cpu(),
                   torch.from_numpy(vectors[:, order].copy()), torch.from_numpy(sigmas[order].copy()))

    @property
    def depth_known(self) -> bool:
        """False when some direction is unconstrained (the 2D fallback)."""
        return bool(torch.isfinite(self.sigmas).all())

    @property
    def covariance(self) -> torch.Tensor | None:
        """(3, 3) float64, mm^2, exactly symmetric; None when a direction is unknown."""
        if not self.depth_known:
            return None
        product = self.axes @ torch.diag(self.sigmas**2) @ self.axes.T
        # The product is symmetric only to rounding (2e-15 relative): a consumer's Cholesky or symmetry
        # check (scipy's multivariate_normal, numpy's eigh on the lower half) must see the same matrix.
        return (product + product.T) / 2

    def radii(self, level: float = 0.9) -> torch.Tensor:
        """(3,) mm: semi-axes of the region holding the point with probability `level` (chi-square with
        one degree of freedom per known direction, as `contains`; inf along an unknown one)."""
        level = check_probability(level, "level")
        return self.sigmas * math.sqrt(_chi2_quantile(level, self._known()))

    def _known(self) -> int:
        return max(int(torch.isfinite(self.sigmas).sum()), 1)

    def mahalanobis(self, point: object) -> float:
        """Mahalanobis distance of a world point (3,) mm from the mean (inf-sigma directions ignored)."""
        p = torch.as_tensor(point, dtype=torch.float64).cpu().reshape(3)
        z = self.axes.T @ (p - self.mean)
        finite = torch.isfinite(self.sigmas)
        return float(torch.sqrt(((z[finite] / self.sigmas[finite]) ** 2).sum()))

    def contains(self, point: object, level: float = 0.9) -> bool:
        """True when `point` lies in the `level` region (in the known directions for the 2D fallback)."""
        level = check_probability(level, "level")
        return self.mahalanobis(point) ** 2 <= _chi2_quantile(level, self._known())

    def box_confidence(self, lo: torch.Tensor, hi: torch.Tensor, samples: int = 4096) -> float:
        """Probability that the point lies in the box [lo, hi] (mm, world), by seeded sampling; NaN in 2D."""
        if not self.depth_known:
            return math.nan
        z = _standard_normal(samples) * self.sigmas.numpy()
        x = z @ self.axes.numpy().T + self.mean.numpy()
        inside = np.all((x >= lo.cpu().numpy()) & (x <= hi.cpu().numpy()), axis=1)
        return float(inside.mean())

    def to_dict(self) -> dict:
        """JSON-ready: mean, axes (rows = directions), sigmas (null = unknown)."""
        return {"mean_mm": [float(x) for x in self.mean],
                "axes": [[float(x) for x in self.axes[:, i]] for i in range(3)],
                "sigmas_mm": [float(s) if math.isfinite(s) else None for s in self.sigmas.tolist()]}


@functools.lru_cache(maxsize=4)
def _standard_normal(samples: int) -> np.ndarray:
    # The same seeded draws for every box (what a fresh default_rng(0) gives), drawn once: the draws cost
    # more than the test of the box. Read-only, since every call shares them.
    z = np.random.default_rng(0).standard_normal((samples, 3))
    z.flags.writeable = False
    return z


def _chi2_quantile(level: float, dof: int) -> float:
    # Imported here: scipy.special is not needed by `import fluorotwin` (docs/architecture.md).
    from scipy.special import gammaincinv

    return 2.0 * float(gammaincinv(dof / 2.0, level))


def ray_information(directions: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """(3, 3) information of rays: sum_r (I - d_r d_r^T) / sigma_r^2 (directions need not be unit)."""
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    w = 1.0 / np.asarray(sigmas, dtype=np.float64) ** 2
    return ((np.eye(3)[None] - d[:, :, None] * d[:, None, :]) * w[:, None, None]).sum(0)


def ray_chi2(point: np.ndarray, origins: np.ndarray, directions: np.ndarray, sigmas: np.ndarray) -> float:
    """Sum over rays of (distance of `point` from the ray / sigma)^2; (R, 3) origins and directions, mm."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    rel = np.asarray(point, dtype=np.float64)[None] - origins
    across = rel - (rel * d).sum(1, keepdims=True) * d
    return float(((across**2).sum(1) / np.asarray(sigmas, dtype=np.float64) ** 2).sum())


def image_rays(logits: torch.Tensor, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each map's own ray through its 2D centroid and its pixel spread (`pixels.pixel_moments`), in one pass.

    Parameters
    ----------
    logits : (C, h, w) float, at `camera`'s image size (C maps, e.g. the prompts of one image).
    camera : Camera, unbatched.

    Returns
    -------
    origins, directions : (C, 3) float64 (mm, world; unit directions), NaN for a map without a positive
    pixel; spread_px : (C,) float64, the positive pixels' probability-weighted RMS distance from their
    centroid (pixels), NaN likewise.
    """
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise TypeError(f"camera: expected an unbatched Camera, got {type(camera).__name__}")
    if not isinstance(logits, torch.Tensor) or not logits.is_floating_point() or logits.ndim != 3 \
            or tuple(logits.shape[-2:]) != camera.image_size:
        raise ValueError(f"logits: expected (C, h, w) float maps with (h, w) = camera.image_size "
                         f"{camera.image_size}, got {type(logits).__name__} "
                         f"{tuple(getattr(logits, 'shape', ()))}")
    uv, spread = pixel_moments(logits.detach().cpu())
    found = ~uv.isnan().any(-1)
    origins = torch.full((logits.shape[0], 3), math.nan, dtype=torch.float64)
    directions = origins.clone()
    if bool(found.any()):
        o, d = camera.to(dtype=torch.float64, device="cpu").rays(uv[found])
        origins[found], directions[found] = o, d
    return origins.numpy(), directions.numpy(), spread.numpy()


def image_ray(
    logits: torch.Tensor, camera: Camera, depth_mm: float, confidence: float | None = None
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """A view's own ray: through its 2D centroid (`pixel_centroid`), with its error across it.

    Parameters
    ----------
    logits : (h, w) float, at `camera`'s image size.
    camera : Camera, unbatched.
    depth_mm : float, the structure's camera depth (mm), where the pixel spread is carried to mm.
    confidence : the segmenter's confidence in [0, 1] for this view, or None.

    Returns
    -------
    origin (3,) and unit direction (3,) (mm, world), and sigma (mm, `ray_sigma` of the positive pixels'
    probability-weighted RMS spread at `depth_mm`, `image_rays`); None when no pixel is positive.
    """
    origins, directions, spread = image_rays(logits[None], camera)
    if not math.isfinite(spread[0]):
        return None
    return origins[0], directions[0], ray_sigma(spread_mm(float(spread[0]), camera, depth_mm), confidence)


def spread_mm(spread_px: float, camera: Camera, depth_mm: float) -> float:
    """A spread in pixels carried to mm at camera depth `depth_mm` (the focal length in pixels, geometric
    mean of both axes; a depth under 1 mm counts as 1 mm)."""
    focal = math.sqrt(abs(float(torch.linalg.det(camera.intrinsic[:2, :2].to(torch.float64).cpu()))))
    return spread_px * max(depth_mm, 1.0) / focal


def ray_sigma(spread_mm: float, confidence: float | None = None) -> float:
    """The across-ray error (mm) of a view's ray for a structure of the given spread (RMS, mm)."""
    sigma = SCALE_MM + EXTENT_FRACTION * spread_mm
    if confidence is not None and math.isfinite(confidence):
        sigma /= max(confidence, 0.05)
    return sigma


__all__ = [
    "EXTENT_FRACTION",
    "SCALE_MM",
    "Uncertainty",
    "image_ray",
    "image_rays",
    "ray_chi2",
    "ray_information",
    "ray_sigma",
    "spread_mm",
]

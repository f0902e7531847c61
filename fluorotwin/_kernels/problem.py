"""The kernel-ready form of a back-projection call and the float32 arithmetic all backends share.

Exactness contract
------------------
Every backend (numba on CPU, torch on CPU or CUDA) evaluates a voxel with the *same sequence of
correctly rounded IEEE float32 operations* (+, -, *, /, floor, comparisons, table look-ups), never a
fused multiply-add and never a library transcendental, so that

* the dense and the hierarchical method keep the same voxels (the hierarchical one only skips cells
  that provably cannot pass, or skips views that provably cannot matter, and then evaluates the rest
  with the dense per-voxel code), and
* the backends agree bit for bit with each other.

The per-voxel arithmetic, for view v with M = pixel_from_index32[v] = P_v @ world_from_index rounded to
float32 (3 x 4, voxel index -> homogeneous pixel):

    h_r = ((M[r, 3] + M[r, 0] * i) + M[r, 1] * j) + M[r, 2] * k          r = 0, 1, 2
    seen  = h_2 > 0  and  0 <= u < W  and  0 <= v < H,   u = h_0 / h_2,  v = h_1 / h_2
    x = min(max(u - 0.5, 0), W - 1),  x0 = floor(x),  wx = x - x0,  c0 = x0,  c1 = min(c0 + 1, W - 1)
    (same for rows), then
    s = (1 - wy) * ((1 - wx) * L[r0, c0] + wx * L[r0, c1]) + wy * ((1 - wx) * L[r1, c0] + wx * L[r1, c1])

which is `grid_sample(align_corners=False, padding_mode="border")` at u_norm = 2u/W - 1. The probability
enters through q = sigmoid(s) - 1/2 = sign(s) * (1 - e) / (2 (1 + e)) with e = min(exp(-|s|), 1), and
exp is the Cephes single-precision polynomial evaluated with the operations above; q has the sign of
s exactly (q = 0 only when e rounds to 1), which the hierarchical accept tests rely on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# Codes of the voxel rules (`backproject(rule=...)`, module docstring of `fluorotwin.backproject`) as the
# kernels take them: plain ints, which numba compiles as constants.
RULE_PAPER, RULE_MEAN, RULE_VOTE = 0, 1, 2
RULES = {"paper": RULE_PAPER, "mean": RULE_MEAN, "vote": RULE_VOTE}

# Cell status codes of the hierarchical method (per cell and prompt).
REJECT, BOUNDARY, ACCEPT = 0, 1, 2

# Cephes expf: exp(x) = 2^k * p(r), x = k ln2 + r. LN2_HI has 9 significant bits, so k * LN2_HI is exact
# for |k| <= 126; all constants are exactly representable in float32.
EXP_MIN = -87.0  # exp(-87) = 1.6e-38 is still a normal float32; below it q is 1/2 to the last bit anyway
LOG2E = 1.44269502162933349609375
LN2_HI = 0.693359375
LN2_LO = -2.12194440e-4
EXP_POLY = (
    1.9875691500e-4,
    1.3981999507e-3,
    8.3334519073e-3,
    4.1665795894e-2,
    1.6666665459e-1,
    5.0000001201e-1,
)
POW2_MIN = -126  # table of 2^k, k in [-126, 0]

# A logit counts as "surely positive after interpolation" when it is at least this: every bilinear weight
# is >= 2^-48 in float32, so a convex combination of such logits cannot underflow to 0.
SAFE_POSITIVE = 2.0**-60

# Relative error bound of h_r computed in float32 (M rounded, 3 products, 3 sums: <= 6 * 2^-24),
# with a safety factor of about 10.7 (2^-18): the hierarchical bounds widen every footprint by this much.
H_REL_ERR = 2.0**-18


@dataclass(frozen=True, eq=False)
class FusionProblem:
    """One validated call, ready for a backend.

    Attributes
    ----------
    shape : (I, J, K) grid shape.
    n_views, n_prompts : int
    device : torch.device of the logits and of the results.
    pixel_from_index64 : (n, 3, 4) float64, CPU: P_v @ world_from_index, voxel index (i, j, k, 1) ->
        homogeneous pixel (column, row, 1) * depth; the hierarchical bounds use it.
    pixel_from_index32 : (n, 3, 4) float32, CPU: `pixel_from_index64` rounded, the matrices of the
        per-voxel arithmetic (module docstring).
    logits : list of (H_v * W_v, C) float32 on `device` (one row per pixel, so one bilinear tap reads
        the C prompts together); contiguous (channels last) except on CPU, where they are transposed
        views of `flat_logits`.
    flat_logits : (sum_v C H_v W_v,) float32 numpy array holding the views back to back, each planar
        (C, H_v, W_v) (CPU), or None.
    positive_boxes : (n, C, 4) int64 numpy array, per view and prompt (row lo, row hi, col lo, col hi) of
        the pixels with logit > 0 ((H, -1, W, -1): none), found as the compiled backend copies the
        logits into `flat_logits` (`fusion_numba.ingest`); None for the torch backend.
    tiny : (n,) bool numpy array, a view holds a logit in (0, SAFE_POSITIVE); None with `positive_boxes`.
    sizes : list of (H_v, W_v).
    rule : RULE_PAPER, RULE_MEAN or RULE_VOTE: the voxel rule (not a `FusionConfig`).
    min_views : int.
    need : tuple of n + 1 ints: need[s] = the fewest positive views that satisfy `positive >= quorum * s`
        (evaluated in float64, as the plain reference does).
    err : (n, 3) float64: bound on |h_r(float32) - h_r(exact)| over the grid, for each view and row r.
    max_bytes : int: the most memory the backend may allocate for its bookkeeping and for the result
        (`require_bytes`).
    """

    shape: tuple[int, int, int]
    n_views: int
    n_prompts: int
    device: torch.device
    pixel_from_index64: torch.Tensor
    pixel_from_index32: torch.Tensor
    logits: list[torch.Tensor]
    flat_logits: np.ndarray | None
    positive_boxes: np.ndarray | None
    tiny: np.ndarray | None
    sizes: list[tuple[int, int]]
    rule: int
    min_views: int
    need: tuple[int, ...]
    err: torch.Tensor
    max_bytes: int

    def require_bytes(self, nbytes: int, what: str) -> None:
        """Refuse (ValueError naming `max_bytes`) to allocate `nbytes` for `what` beyond `max_bytes`."""
        if nbytes > self.max_bytes:
            raise ValueError(
                f"max_bytes: {what} would need {nbytes / 2**30:.3g} GiB, above max_bytes = "
                f"{self.max_bytes / 2**30:.3g} GiB (grid {self.shape}, {self.n_prompts} prompt(s), "
                f"{self.n_views} views); pass a larger max_bytes to backproject, or use a smaller or "
                "coarser grid"
            )


def need_table(quorum: float, n_views: int) -> tuple[int, ...]:
    """need[s] = min {k integer >= 0 : k >= quorum * s (float64)} for s = 0..n_views."""
    table = []
    for s in range(n_views + 1):
        threshold = quorum * s
        k = max(0, int(threshold) - 1)
        while k < threshold:
            k += 1
        table.append(k)
    return tuple(table)


def error_bounds(pixel_from_index64: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """(n, 3) bound on the float32 rounding error of h_r over every voxel index of the grid."""
    extent = torch.tensor([s - 1 for s in shape] + [1], dtype=torch.float64)
    return H_REL_ERR * (pixel_from_index64.abs() * extent).sum(-1)


def exp_neg(a: torch.Tensor) -> torch.Tensor:
    """exp(-a) for a >= 0 (float32), by the Cephes polynomial in basic float32 operations (see module doc)."""
    x = torch.clamp(-a, min=EXP_MIN)
    k = torch.floor(x * LOG2E + 0.5)
    r = (x - k * LN2_HI) - k * LN2_LO
    z = r * r
    p0, p1, p2, p3, p4, p5 = EXP_POLY
    y = (((((r * p0 + p1) * r + p2) * r + p3) * r + p4) * r + p5) * z + r + 1.0
    pow2 = torch.tensor([2.0**e for e in range(POW2_MIN, 1)], dtype=torch.float32, device=a.device)
    return y * pow2[(k - POW2_MIN).long()]


def half_tanh(s: torch.Tensor) -> torch.Tensor:
    """q = sigmoid(s) - 1/2 in float32, with the sign of s (exactly; see module doc)."""
    e = torch.clamp(exp_neg(s.abs()), max=1.0)
    q = 0.5 * (1.0 - e) / (1.0 + e)
    return torch.where(s > 0, q, -q)


def summed_area_tables(logits: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Counts of positive pixels over rectangles, for one view.

    Parameters
    ----------
    logits : (H * W, C) float32, channels last.
    size : (H, W).

    Returns
    -------
    strict, safe : (C, H + 1, W + 1) int32 on CPU: summed-area tables of `logit > 0` and of
        `logit >= SAFE_POSITIVE`; the count over rows r0..r1 and columns c0..c1 (inclusive) is
        S[r1 + 1, c1 + 1] - S[r0, c1 + 1] - S[r1 + 1, c0] + S[r0, c0].
    """
    h, w = size
    image = logits.T.reshape(-1, h, w)
    out = []
    for positive in (image > 0, image >= SAFE_POSITIVE):
        table = torch.zeros(image.shape[0], h + 1, w + 1, dtype=torch.int32, device=logits.device)
        table[:, 1:, 1:] = (
            positive.to(torch.int32).cumsum(-1, dtype=torch.int32).cumsum(-2, dtype=torch.int32)
        )
        out.append(table.cpu())
    return out[0], out[1]

"""Pure-torch fusion backend (CPU and CUDA): conservative cell classification, then per-voxel evaluation.

The grid is cut into cubic cells of `CELL` voxels a side. `classify` gives every cell and prompt a status
(REJECT: no voxel can pass; ACCEPT: every voxel passes; BOUNDARY: evaluate each voxel) and, per view, a
flag saying the view cannot change the cell's result (see `problem.py` for the arithmetic both backends
share). The dense method uses only the exact view-0 test at cell level (a cell that view 0 provably
does not see holds no candidate) and evaluates every other voxel.

Memory: cells are processed one slab (one cell layer along i) at a time, in chunks of at most
`CHUNK_ELEMENTS` voxel-prompt pairs, so no temporary scales with the grid.
"""

from __future__ import annotations

import math

import torch

from ..pixels import bilinear_mix, bilinear_taps
from .problem import (
    ACCEPT,
    BOUNDARY,
    REJECT,
    RULE_MEAN,
    RULE_VOTE,
    FusionProblem,
    half_tanh,
    summed_area_tables,
)

CELL = 8
CHUNK_ELEMENTS = 1 << 20
F32 = torch.float32
F64 = torch.float64


def cell_layout(
    shape: tuple[int, int, int], cell: int
) -> tuple[tuple[int, int, int], torch.Tensor, torch.Tensor]:
    """Cell grid shape, and per cell (C order) its first and last voxel index (ncells, 3) int64 (CPU)."""
    counts = tuple(math.ceil(s / cell) for s in shape)
    axes = [torch.arange(c, dtype=torch.int64) for c in counts]
    idx = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    lo = idx * cell
    hi = torch.minimum(lo + cell, torch.tensor(shape)) - 1
    return counts, lo, hi  # type: ignore[return-value]


def classify(
    problem: FusionProblem, lo: torch.Tensor, hi: torch.Tensor, bounds: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """Status (ncells, C) int8 and view-skip flags (ncells, n) bool of every cell (CPU tensors).

    With `bounds=False` (dense) only view 0's exact "sees none" test is used.
    """
    n, c_count = problem.n_views, problem.n_prompts
    centre = (lo + hi).to(F64) / 2
    half = (hi - lo).to(F64) / 2
    centre4 = torch.cat([centre, torch.ones_like(centre[:, :1])], dim=1)
    ncells = lo.shape[0]
    kmin = torch.zeros(ncells, c_count, dtype=torch.int64)
    kmax = torch.zeros_like(kmin)
    smin = torch.zeros(ncells, dtype=torch.int64)
    smax = torch.zeros_like(smin)
    negpossible = torch.zeros(ncells, c_count, dtype=torch.bool)
    none_views, irrelevant = [], []
    all_seen0 = cand = None
    for v in range(n):
        m = problem.pixel_from_index64[v]
        e0, e1, e2 = (float(x) for x in problem.err[v])
        h, w = problem.sizes[v]
        hc = centre4 @ m.T
        rad = half @ m[:, :3].abs().T
        gu, gv = w * m[2] - m[0], h * m[2] - m[1]
        gu_c, gu_r = centre4 @ gu, half @ gu[:3].abs()
        gv_c, gv_r = centre4 @ gv, half @ gv[:3].abs()
        d_lo, d_hi = hc[:, 2] - rad[:, 2], hc[:, 2] + rad[:, 2]
        h0_lo, h0_hi = hc[:, 0] - rad[:, 0], hc[:, 0] + rad[:, 0]
        h1_lo, h1_hi = hc[:, 1] - rad[:, 1], hc[:, 1] + rad[:, 1]
        # u < W in float32 needs W h2 - h0 above the errors of h0 and W h2 and the division's rounding.
        tol_u = e0 + w * e2 + w * d_hi.abs() * 2.0**-21
        tol_v = e1 + h * e2 + h * d_hi.abs() * 2.0**-21
        front = d_lo > e2
        all_seen = front & (h0_lo > e0) & (h1_lo > e1) & (gu_c - gu_r > tol_u) & (gv_c - gv_r > tol_v)
        none = (d_hi < -e2) | (
            front & ((h0_hi < -e0) | (h1_hi < -e1) | (gu_c + gu_r < -tol_u) | (gv_c + gv_r < -tol_v))
        )
        if v == 0:
            cand, all_seen0 = ~none, all_seen
            if not bounds:
                break
        none_views.append(none)
        d1 = torch.where(front, d_lo, torch.ones_like(d_lo))
        d2 = torch.where(front, d_hi, torch.ones_like(d_hi))
        taps = []
        for lo_h, hi_h, size, e_r in ((h0_lo, h0_hi, w, e0), (h1_lo, h1_hi, h, e1)):
            a = torch.where(front, lo_h, torch.zeros_like(lo_h))
            b = torch.where(front, hi_h, torch.zeros_like(hi_h))
            p_lo = torch.minimum(a / d1, a / d2)
            p_hi = torch.maximum(b / d1, b / d2)
            slack = (e_r + (size + 1) * e2) / (d1 - e2).clamp(min=1e-300) + 2.0**-20 * (size + 1) + 1e-6
            x_lo = ((p_lo - slack).clamp(0, size) - 0.5).clamp(0, size - 1)
            x_hi = ((p_hi + slack).clamp(0, size) - 0.5).clamp(0, size - 1)
            first = torch.floor(x_lo).long()
            last = torch.minimum(torch.floor(x_hi).long() + 1, torch.tensor(size - 1))
            taps.append((first, last))
        (c0, c1), (r0, r1) = taps
        strict, safe = summed_area_tables(problem.logits[v], (h, w))
        stride = w + 1
        corners = ((r1 + 1) * stride + c1 + 1, r0 * stride + c1 + 1, (r1 + 1) * stride + c0, r0 * stride + c0)
        area = ((r1 - r0 + 1) * (c1 - c0 + 1)).unsqueeze(1)

        pos_all = front.unsqueeze(1) & (_rect_count(safe, corners) == area)
        pos_none = front.unsqueeze(1) & (_rect_count(strict, corners) == 0)
        seen_some = ~none
        kmin += (all_seen.unsqueeze(1) & pos_all).long()
        kmax += (seen_some.unsqueeze(1) & ~pos_none).long()
        smin += all_seen.long()
        smax += seen_some.long()
        negpossible |= seen_some.unsqueeze(1) & ~pos_all
        irrelevant.append(none.unsqueeze(1) | pos_none)
    assert cand is not None and all_seen0 is not None
    if not bounds:
        status = torch.where(cand, BOUNDARY, REJECT).to(torch.int8).unsqueeze(1).expand(ncells, c_count)
        return status.contiguous(), torch.zeros(ncells, n, dtype=torch.bool)
    need = torch.tensor(problem.need, dtype=torch.int64)
    m_views = problem.min_views
    reject = ~cand.unsqueeze(1) | (kmax < m_views)
    accept = all_seen0.unsqueeze(1) & (kmin >= m_views)
    if problem.rule == RULE_VOTE:
        reject |= kmax < need[smin].unsqueeze(1)
        accept &= kmin >= need[smax].unsqueeze(1)
    elif problem.rule == RULE_MEAN:
        accept &= ~negpossible
    status = torch.full((ncells, c_count), BOUNDARY, dtype=torch.int8)
    status[accept] = ACCEPT
    status[reject] = REJECT
    # A view may be skipped where it sees nothing, or where every prompt is settled and the view is
    # negative (or unseen) for each accepted one: it then adds neither a positive count nor a value.
    skip = torch.stack(
        [
            none_views[v] | ((status == REJECT) | ((status == ACCEPT) & irrelevant[v])).all(1)
            for v in range(n)
        ],
        dim=1,
    )
    return status, skip


def _rect_count(table: torch.Tensor, corners: tuple) -> torch.Tensor:
    """(ncells, C) counts over each cell's pixel rectangle from a (C, H + 1, W + 1) summed-area table."""
    flat = table.reshape(table.shape[0], -1)
    a, b, c, d = (flat[:, i].T.to(torch.int64) for i in corners)
    return a - b - c + d


def evaluate(
    problem: FusionProblem, ijk: torch.Tensor, status: torch.Tensor, skip: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Evaluate voxels exactly.

    Parameters
    ----------
    ijk : (N, 3) int64 voxel indices, on the problem's device.
    status : (N, C) int8, the status of each voxel's cell (REJECT prompts are not kept).
    skip : (N, n) bool, views that cannot change the voxel's result.

    Returns
    -------
    keep : (N, C) bool, and value : (N, C) float32 (mean positive probability; meaningful where kept).
    """
    n = problem.n_views
    fi, fj, fk = (ijk[:, d].to(F32) for d in range(3))
    npts, c_count = status.shape
    device = ijk.device
    kc = torch.zeros(npts, c_count, dtype=torch.int32, device=device)
    qs = torch.zeros(npts, c_count, dtype=F32, device=device)
    ps = torch.zeros(npts, c_count, dtype=F32, device=device)
    seen = torch.zeros(npts, dtype=torch.int64, device=device)
    active = status > REJECT
    m32 = problem.pixel_from_index32.tolist()
    cand = torch.ones(npts, dtype=torch.bool, device=device)
    for v in range(n):
        m = m32[v]
        h0, h1, h2 = (((fi * m[r][0] + m[r][3]) + fj * m[r][1]) + fk * m[r][2] for r in range(3))
        hh, ww = problem.sizes[v]
        u = h0 / h2
        w_ = h1 / h2
        vis = (h2 > 0) & (u >= 0) & (u < ww) & (w_ >= 0) & (w_ < hh) & ~skip[:, v]
        if v == 0:
            # View 0 is skipped only in cells accepted for every active prompt, which it sees entirely.
            cand = vis | skip[:, 0]
        seen += vis
        # The one bilinear sampler of the package (fluorotwin.pixels), on channels-last rows of C prompts.
        taps, wx, wy = bilinear_taps(u, w_, vis, (hh, ww))
        table = problem.logits[v]
        s = bilinear_mix(*(table[t] for t in taps), wx.unsqueeze(1), wy.unsqueeze(1))
        q = half_tanh(s)
        counted = vis.unsqueeze(1) & active
        pos = counted & (s > 0)
        kc += pos.to(torch.int32)
        ps = ps + torch.where(pos, 0.5 + q, 0.0)
        if problem.rule == RULE_MEAN:
            qs = qs + torch.where(counted, q, 0.0)
    m_views = problem.min_views
    passed = kc >= m_views
    if problem.rule == RULE_VOTE:
        need = torch.tensor(problem.need, dtype=torch.int32, device=device)
        passed &= kc >= need[seen].unsqueeze(1)
    elif problem.rule == RULE_MEAN:
        passed &= qs >= 0
    keep = cand.unsqueeze(1) & ((status == ACCEPT) | ((status == BOUNDARY) & passed))
    value = ps / kc.clamp(min=1).to(F32)
    return keep, value


def fuse(
    problem: FusionProblem, hierarchical: bool, cell: int = CELL
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per prompt: (voxels (N,) int64 sorted flat indices, values (N,) float32), on the problem's device."""
    shape = problem.shape
    ncells = math.prod(math.ceil(s / cell) for s in shape)
    n, c_count = problem.n_views, problem.n_prompts
    # Per cell: corners and layout (~100 bytes), the bounds' float64 and int64 temporaries (~100), counts
    # and flags per prompt (~20 C), per view and prompt (2 n (C + 1)).
    problem.require_bytes(
        ncells * (200 + 20 * c_count + 2 * n * (c_count + 1)), "the per-cell bookkeeping"
    )
    counts, lo, hi = cell_layout(shape, cell)
    status, skip = classify(problem, lo, hi, hierarchical)
    nvox = (hi - lo + 1).prod(1)
    total = int(((status > REJECT).sum(1) * nvox).sum())
    problem.require_bytes(12 * total, f"the result (up to {total} voxel-prompt pairs, 12 bytes each)")
    device = problem.device
    active = (status > REJECT).any(1)
    nj, nk = shape[1], shape[2]
    offsets = torch.stack(torch.meshgrid(*[torch.arange(cell)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)
    per_chunk = max(1, CHUNK_ELEMENTS // (cell**3 * max(c_count, problem.n_views)))
    kept: list[list[torch.Tensor]] = [[] for _ in range(c_count)]
    values: list[list[torch.Tensor]] = [[] for _ in range(c_count)]
    slab_of = torch.div(torch.arange(lo.shape[0]), counts[1] * counts[2], rounding_mode="floor")
    for slab in range(counts[0]):
        cells = torch.nonzero(active & (slab_of == slab)).squeeze(1)
        slab_idx: list[list[torch.Tensor]] = [[] for _ in range(c_count)]
        slab_val: list[list[torch.Tensor]] = [[] for _ in range(c_count)]
        for start in range(0, cells.numel(), per_chunk):
            chunk = cells[start : start + per_chunk]
            ijk = (lo[chunk].unsqueeze(1) + offsets).reshape(-1, 3)
            owner = chunk.repeat_interleave(offsets.shape[0])
            inside = (ijk <= hi[owner]).all(1)
            ijk, owner = ijk[inside], owner[inside]
            keep, value = evaluate(problem, ijk.to(device), status[owner].to(device), skip[owner].to(device))
            flat = ((ijk[:, 0] * nj + ijk[:, 1]) * nk + ijk[:, 2]).to(device)
            for c in range(c_count):
                sel = keep[:, c]
                slab_idx[c].append(flat[sel])
                slab_val[c].append(value[sel, c])
        for c in range(c_count):
            if slab_idx[c]:
                idx = torch.cat(slab_idx[c])
                order = torch.argsort(idx)
                kept[c].append(idx[order])
                values[c].append(torch.cat(slab_val[c])[order])
    out = []
    for c in range(c_count):
        if kept[c]:
            out.append((torch.cat(kept[c]), torch.cat(values[c])))
        else:
            out.append(
                (torch.zeros(0, dtype=torch.int64, device=device), torch.zeros(0, dtype=F32, device=device))
            )
    return out

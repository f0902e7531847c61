"""Fused CPU fusion backend compiled with numba (optional extra `fluorotwin[fast]`).

The same two stages as `fusion_torch`, as scalar loops: `_classify` walks the cells once (view 0 first,
so cells outside its frustum cost one test), and `_fuse_voxels` walks the grid in C order, row by row,
visiting only the active cells of each row, so the kept voxels come out sorted and straight into their
output buffers: nothing of grid size is ever allocated. Every float32 operation of the per-voxel test is
the one `problem.py` specifies (numba, like LLVM without fast-math, neither reorders nor fuses them).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import torch

from .problem import (
    ACCEPT,
    BOUNDARY,
    EXP_MIN,
    EXP_POLY,
    LN2_HI,
    LN2_LO,
    LOG2E,
    MEAN,
    PAPER,
    POW2_MIN,
    REJECT,
    VOTE,
    FusionProblem,
    summed_area_tables,
)

CELL = 8

_F = np.float32
_ZERO, _HALF, _ONE = _F(0.0), _F(0.5), _F(1.0)
_EXP_MIN, _LOG2E, _LN2_HI, _LN2_LO = _F(EXP_MIN), _F(LOG2E), _F(LN2_HI), _F(LN2_LO)
_P0, _P1, _P2, _P3, _P4, _P5 = (_F(c) for c in EXP_POLY)
_POW2 = np.array([2.0**e for e in range(POW2_MIN, 1)], dtype=np.float32)
_POW2_MIN = POW2_MIN
_REJECT, _BOUNDARY, _ACCEPT = REJECT, BOUNDARY, ACCEPT
_PAPER, _MEAN, _VOTE = PAPER, MEAN, VOTE


@nb.njit(cache=True, nogil=True)
def _exp_neg(a):  # pragma: no cover - compiled
    x = max(-a, _EXP_MIN)
    k = np.floor(x * _LOG2E + _HALF)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    z = r * r
    y = (((((r * _P0 + _P1) * r + _P2) * r + _P3) * r + _P4) * r + _P5) * z + r + _ONE
    return y * _POW2[int(k) - _POW2_MIN]


@nb.njit(cache=True, nogil=True)
def _half_tanh(s):  # pragma: no cover - compiled
    e = min(_exp_neg(abs(s)), _ONE)
    q = _HALF * (_ONE - e) / (_ONE + e)
    return q if s > _ZERO else -q


@nb.njit(cache=True, nogil=True)
def _half_tanh_array(s):  # pragma: no cover - compiled
    out = np.empty_like(s)
    for i in range(s.shape[0]):
        out[i] = _half_tanh(s[i])
    return out


@nb.njit(cache=True, nogil=True)
def _rect(sat, base, stride, r0, r1, c0, c1):  # pragma: no cover - compiled
    return (np.int64(sat[base + (r1 + 1) * stride + c1 + 1]) - sat[base + r0 * stride + c1 + 1]
            - sat[base + (r1 + 1) * stride + c0] + sat[base + r0 * stride + c0])


@nb.njit(cache=True, nogil=True)
def _taps(lo_h, hi_h, d1, d2, size, e_r, e2):  # pragma: no cover - compiled
    """First and last pixel index any seen voxel of the cell can read along one image axis."""
    p_lo = min(lo_h / d1, lo_h / d2)
    p_hi = max(hi_h / d1, hi_h / d2)
    slack = (e_r + (size + 1) * e2) / (d1 - e2) + 2.0**-20 * (size + 1) + 1e-6
    x_lo = min(max(min(max(p_lo - slack, 0.0), size) - 0.5, 0.0), size - 1.0)
    x_hi = min(max(min(max(p_hi + slack, 0.0), size) - 0.5, 0.0), size - 1.0)
    return int(math.floor(x_lo)), min(int(math.floor(x_hi)) + 1, size - 1)


@nb.njit(cache=True, nogil=True)
def _classify(shape, cell, m, err, hs, ws, sat_strict, sat_safe, sat_off, n_prompts, rule, min_views, need,
              bounds, status, skip, col_ptr, active_ck, cap):  # pragma: no cover - compiled
    ni, nj, nk = shape[0], shape[1], shape[2]
    n = m.shape[0]
    nci, ncj, nck = (ni + cell - 1) // cell, (nj + cell - 1) // cell, (nk + cell - 1) // cell
    kmin = np.zeros(n_prompts, np.int64)
    kmax = np.zeros(n_prompts, np.int64)
    negpossible = np.zeros(n_prompts, np.bool_)
    irrelevant = np.zeros((n, n_prompts), np.bool_)
    none_v = np.zeros(n, np.bool_)
    p = 0
    for ci in range(nci):
        i0 = ci * cell
        i1 = min(i0 + cell, ni) - 1
        for cj in range(ncj):
            j0 = cj * cell
            j1 = min(j0 + cell, nj) - 1
            col = ci * ncj + cj
            col_ptr[col] = p
            for ck in range(nck):
                k0 = ck * cell
                k1 = min(k0 + cell, nk) - 1
                c_id = col * nck + ck
                ic, jc, kc = 0.5 * (i0 + i1), 0.5 * (j0 + j1), 0.5 * (k0 + k1)
                ir, jr, kr = 0.5 * (i1 - i0), 0.5 * (j1 - j0), 0.5 * (k1 - k0)
                nvox = (i1 - i0 + 1) * (j1 - j0 + 1) * (k1 - k0 + 1)
                kmin[:] = 0
                kmax[:] = 0
                negpossible[:] = False
                smin = 0
                smax = 0
                cand = True
                all0 = False
                for v in range(n):
                    h = hs[v]
                    w = ws[v]
                    e0, e1, e2 = err[v, 0], err[v, 1], err[v, 2]
                    hc0 = m[v, 0, 0] * ic + m[v, 0, 1] * jc + m[v, 0, 2] * kc + m[v, 0, 3]
                    hc1 = m[v, 1, 0] * ic + m[v, 1, 1] * jc + m[v, 1, 2] * kc + m[v, 1, 3]
                    hc2 = m[v, 2, 0] * ic + m[v, 2, 1] * jc + m[v, 2, 2] * kc + m[v, 2, 3]
                    r0_ = abs(m[v, 0, 0]) * ir + abs(m[v, 0, 1]) * jr + abs(m[v, 0, 2]) * kr
                    r1_ = abs(m[v, 1, 0]) * ir + abs(m[v, 1, 1]) * jr + abs(m[v, 1, 2]) * kr
                    r2_ = abs(m[v, 2, 0]) * ir + abs(m[v, 2, 1]) * jr + abs(m[v, 2, 2]) * kr
                    gu_c = w * hc2 - hc0
                    gv_c = h * hc2 - hc1
                    gu_r = (abs(w * m[v, 2, 0] - m[v, 0, 0]) * ir + abs(w * m[v, 2, 1] - m[v, 0, 1]) * jr
                            + abs(w * m[v, 2, 2] - m[v, 0, 2]) * kr)
                    gv_r = (abs(h * m[v, 2, 0] - m[v, 1, 0]) * ir + abs(h * m[v, 2, 1] - m[v, 1, 1]) * jr
                            + abs(h * m[v, 2, 2] - m[v, 1, 2]) * kr)
                    d_lo, d_hi = hc2 - r2_, hc2 + r2_
                    tol_u = e0 + w * e2 + w * abs(d_hi) * 2.0**-21
                    tol_v = e1 + h * e2 + h * abs(d_hi) * 2.0**-21
                    front = d_lo > e2
                    all_seen = (front and hc0 - r0_ > e0 and hc1 - r1_ > e1 and gu_c - gu_r > tol_u
                                and gv_c - gv_r > tol_v)
                    none = d_hi < -e2 or (front and (hc0 + r0_ < -e0 or hc1 + r1_ < -e1
                                                      or gu_c + gu_r < -tol_u or gv_c + gv_r < -tol_v))
                    if v == 0:
                        if none:
                            cand = False
                            break
                        all0 = all_seen
                        if not bounds:
                            break
                    none_v[v] = none
                    if none:
                        irrelevant[v, :] = True
                        continue
                    smax += 1
                    if all_seen:
                        smin += 1
                    c0 = c1 = r0 = r1 = 0
                    if front:
                        c0, c1 = _taps(hc0 - r0_, hc0 + r0_, d_lo, d_hi, w, e0, e2)
                        r0, r1 = _taps(hc1 - r1_, hc1 + r1_, d_lo, d_hi, h, e1, e2)
                    area = (r1 - r0 + 1) * (c1 - c0 + 1)
                    stride = w + 1
                    for c in range(n_prompts):
                        pos_all = False
                        pos_none = False
                        if front:
                            base = sat_off[v] + c * (h + 1) * stride
                            pos_all = _rect(sat_safe, base, stride, r0, r1, c0, c1) == area
                            pos_none = _rect(sat_strict, base, stride, r0, r1, c0, c1) == 0
                        if all_seen and pos_all:
                            kmin[c] += 1
                        if not pos_none:
                            kmax[c] += 1
                        if not pos_all:
                            negpossible[c] = True
                        irrelevant[v, c] = pos_none
                if not cand:
                    for c in range(n_prompts):
                        status[c_id * n_prompts + c] = _REJECT
                    continue
                any_active = False
                for c in range(n_prompts):
                    st = _BOUNDARY
                    if bounds:
                        if kmax[c] < min_views or (rule == _VOTE and kmax[c] < need[smin]):
                            st = _REJECT
                        elif all0 and kmin[c] >= min_views and (
                            rule == _PAPER or (rule == _VOTE and kmin[c] >= need[smax])
                            or (rule == _MEAN and not negpossible[c])
                        ):
                            st = _ACCEPT
                    status[c_id * n_prompts + c] = st
                    if st != _REJECT:
                        any_active = True
                        cap[c] += nvox
                for v in range(n):
                    flag = bounds and (v > 0 and none_v[v])
                    if bounds and not flag:
                        flag = True
                        for c in range(n_prompts):
                            st = status[c_id * n_prompts + c]
                            if st == _BOUNDARY or (st == _ACCEPT and not irrelevant[v, c]):
                                flag = False
                                break
                    skip[c_id * n + v] = flag
                if any_active:
                    active_ck[p] = ck
                    p += 1
    col_ptr[nci * ncj] = p


@nb.njit(cache=True, nogil=True)
def _fuse_voxels(shape, cell, m, logits, l_off, hs, ws, n_prompts, rule, min_views, need, status, skip,
                 col_ptr, active_ck, out_idx, out_val, out_off, counts):  # pragma: no cover - compiled
    ni, nj, nk = shape[0], shape[1], shape[2]
    n = m.shape[0]
    ncj, nck = (nj + cell - 1) // cell, (nk + cell - 1) // cell
    nci = (ni + cell - 1) // cell
    a = np.empty((n, 3), np.float32)
    b = np.empty((n, 3), np.float32)
    kc = np.zeros(n_prompts, np.int64)
    qs = np.zeros(n_prompts, np.float32)
    ps = np.zeros(n_prompts, np.float32)
    hf = np.empty(n, np.float32)
    wf = np.empty(n, np.float32)
    for v in range(n):
        hf[v] = _F(hs[v])
        wf[v] = _F(ws[v])
    for ci in range(nci):
        for i in range(ci * cell, min(ci * cell + cell, ni)):
            fi = _F(i)
            for v in range(n):
                for r in range(3):
                    a[v, r] = fi * m[v, r, 0] + m[v, r, 3]
            for cj in range(ncj):
                col = ci * ncj + cj
                p0, p1 = col_ptr[col], col_ptr[col + 1]
                if p0 == p1:
                    continue
                for j in range(cj * cell, min(cj * cell + cell, nj)):
                    fj = _F(j)
                    for v in range(n):
                        for r in range(3):
                            b[v, r] = a[v, r] + fj * m[v, r, 1]
                    for p in range(p0, p1):
                        ck = active_ck[p]
                        c_id = col * nck + ck
                        sbase = c_id * n_prompts
                        vbase = c_id * n
                        for k in range(ck * cell, min(ck * cell + cell, nk)):
                            fk = _F(k)
                            seen = 0
                            cand = True
                            kc[:] = 0
                            qs[:] = _ZERO
                            ps[:] = _ZERO
                            for v in range(n):
                                if skip[vbase + v]:
                                    continue
                                h2 = b[v, 2] + fk * m[v, 2, 2]
                                hh, ww = hf[v], wf[v]
                                if not h2 > _ZERO:
                                    if v == 0:
                                        cand = False
                                        break
                                    continue
                                u = (b[v, 0] + fk * m[v, 0, 2]) / h2
                                y_ = (b[v, 1] + fk * m[v, 1, 2]) / h2
                                if not (u >= _ZERO and u < ww and y_ >= _ZERO and y_ < hh):
                                    if v == 0:
                                        cand = False
                                        break
                                    continue
                                seen += 1
                                x = min(max(u - _HALF, _ZERO), ww - _ONE)
                                y = min(max(y_ - _HALF, _ZERO), hh - _ONE)
                                x0 = np.floor(x)
                                y0 = np.floor(y)
                                wx = x - x0
                                wy = y - y0
                                omx = _ONE - wx
                                omy = _ONE - wy
                                w_int = ws[v]
                                c0 = int(x0)
                                r0 = int(y0)
                                c1 = min(c0 + 1, w_int - 1)
                                r1 = min(r0 + 1, hs[v] - 1)
                                base = l_off[v]
                                t00 = base + (r0 * w_int + c0) * n_prompts
                                t01 = base + (r0 * w_int + c1) * n_prompts
                                t10 = base + (r1 * w_int + c0) * n_prompts
                                t11 = base + (r1 * w_int + c1) * n_prompts
                                for c in range(n_prompts):
                                    if status[sbase + c] == _REJECT:
                                        continue
                                    s = (omy * (omx * logits[t00 + c] + wx * logits[t01 + c])
                                         + wy * (omx * logits[t10 + c] + wx * logits[t11 + c]))
                                    if s > _ZERO:
                                        q = _half_tanh(s)
                                        kc[c] += 1
                                        ps[c] += _HALF + q
                                        qs[c] += q
                                    elif rule == _MEAN:
                                        qs[c] += _half_tanh(s)
                            if not cand:
                                continue
                            flat = (i * nj + j) * nk + k
                            for c in range(n_prompts):
                                st = status[sbase + c]
                                if st == _REJECT:
                                    continue
                                keep = st == _ACCEPT
                                if not keep and kc[c] >= min_views:
                                    if rule == _PAPER:
                                        keep = True
                                    elif rule == _VOTE:
                                        keep = kc[c] >= need[seen]
                                    else:
                                        keep = qs[c] >= _ZERO
                                if keep:
                                    pos = out_off[c] + counts[c]
                                    out_idx[pos] = flat
                                    out_val[pos] = ps[c] / _F(kc[c])
                                    counts[c] += 1


def half_tanh(s: torch.Tensor) -> torch.Tensor:
    """The compiled q(s) on a 1-D float32 CPU tensor (for the bit-parity tests against `problem.half_tanh`)."""
    return torch.from_numpy(_half_tanh_array(s.contiguous().numpy()))


def fuse(problem: FusionProblem, hierarchical: bool, cell: int = CELL) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per prompt: (voxels (N,) int64 sorted flat indices, values (N,) float32), CPU tensors."""
    n, c_count = problem.n_views, problem.n_prompts
    shape = np.array(problem.shape, dtype=np.int64)
    nci, ncj, nck = (math.ceil(s / cell) for s in problem.shape)
    ncells = nci * ncj * nck
    hs = np.array([s[0] for s in problem.sizes], dtype=np.int64)
    ws = np.array([s[1] for s in problem.sizes], dtype=np.int64)
    need = np.array(problem.need, dtype=np.int64)
    m64 = problem.m64.numpy()
    if hierarchical:
        tables = [summed_area_tables(problem.logits[v], problem.sizes[v]) for v in range(n)]
        sat_strict = np.concatenate([t[0].reshape(-1).numpy() for t in tables])
        sat_safe = np.concatenate([t[1].reshape(-1).numpy() for t in tables])
        sizes = [t[0].numel() for t in tables]
    else:
        sat_strict = sat_safe = np.zeros(1, dtype=np.int32)
        sizes = [0] * n
    sat_off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    status = np.empty(ncells * c_count, dtype=np.int8)
    skip = np.zeros(ncells * n, dtype=np.bool_)
    col_ptr = np.zeros(nci * ncj + 1, dtype=np.int64)
    active_ck = np.empty(ncells, dtype=np.int64)
    cap = np.zeros(c_count, dtype=np.int64)
    _classify(shape, cell, m64, problem.err.numpy(), hs, ws, sat_strict, sat_safe, sat_off, c_count,
              problem.rule, problem.min_views, need, hierarchical, status, skip, col_ptr, active_ck, cap)
    flat_logits = [t.reshape(-1).numpy() for t in problem.logits]
    logits = flat_logits[0] if n == 1 else np.concatenate(flat_logits)
    l_off = np.concatenate([[0], np.cumsum([t.size for t in flat_logits])[:-1]]).astype(np.int64)
    out_off = np.concatenate([[0], np.cumsum(cap)[:-1]]).astype(np.int64)
    total = int(cap.sum())
    out_idx = np.empty(total, dtype=np.int64)
    out_val = np.empty(total, dtype=np.float32)
    counts = np.zeros(c_count, dtype=np.int64)
    _fuse_voxels(shape, cell, problem.m32.numpy(), logits, l_off, hs, ws, c_count, problem.rule,
                 problem.min_views, need, status, skip, col_ptr, active_ck, out_idx, out_val, out_off, counts)
    out = []
    for c in range(c_count):
        start, count = int(out_off[c]), int(counts[c])
        if c_count == 1 and count == total:
            out.append((torch.from_numpy(out_idx), torch.from_numpy(out_val)))
        else:
            out.append((torch.from_numpy(out_idx[start:start + count].copy()),
                        torch.from_numpy(out_val[start:start + count].copy())))
    return out

"""Fused CPU fusion backend compiled with numba (optional extra `fluorotwin[fast]`).

The same two stages as `fusion_torch`, as scalar loops. `_classify` bounds blocks of BLOCK^3 cells
first (view 0 first, so a block outside its frustum costs one test), then sub-blocks of 2^3 cells of
the blocks that are not settled for every prompt, then only the cells of unsettled sub-blocks,
re-bounding only their unsettled prompts, with summed-area tables cropped to each prompt's box of
positive pixels; one column of blocks per task. `_fuse_voxels` runs one slab (cell layer along i) per
task: each cell with unsettled prompts is projected once for all its prompts (`_project_cell`), each of
those prompts tested on its voxels (`_test_cell`, which computes every sample's q and value term in
loops without branches), and the kept voxels' values computed there, as are the values of the cell's
accepted prompts (the projections exist); then the slab is walked in C order, row by row,
visiting only its active cells, so the kept voxels come out sorted, straight into the slab's region of
the output buffers: nothing of grid size is ever allocated. Large calls run both stages, and the
per-prompt passes over each view's logits (`ingest`, the tables), on numba's thread pool. Only the
values of cells accepted for every prompt that is not rejected there (no projection was made) are left
to `_values`, called on first use (docs/method.md, "Deferred values"). Every float32 operation of the
per-voxel test is the one `problem.py` specifies (numba, like LLVM without fast-math, neither reorders
nor fuses them). Post-processing (`fluorotwin.estimators`) reads the kept voxels through the same
module: the views' samples at them (`sample_views`), their world points (`voxel_points`) and the
moments of the subsets each pair of views agrees on (`masked_moments`).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import types
from collections.abc import Callable

import numba as nb
import numpy as np
import torch
from numba.extending import intrinsic

from .problem import (
    ACCEPT,
    BOUNDARY,
    EXP_MIN,
    EXP_POLY,
    LN2_HI,
    LN2_LO,
    LOG2E,
    POW2_MIN,
    REJECT,
    RULE_MEAN,
    RULE_PAPER,
    RULE_VOTE,
    SAFE_POSITIVE,
    FusionProblem,
)

CELL = 4  # voxels per cell side (the unit of the per-voxel stage)
BLOCK = 4  # cells per block side (the first, coarse classification)
PARALLEL_MIN_VOXELS = 1 << 18  # voxel-prompt pairs to evaluate before the voxel stage goes parallel
PARALLEL_MIN_CELL_TESTS = 1 << 20  # cell-prompt-view triples before the classification goes parallel
PARALLEL_MIN_PIXELS = 1 << 18  # pixel-prompt pairs of a view before its per-prompt passes go parallel
VALUE_CHUNK = 1 << 13  # kept voxels of one prompt per task of the deferred values

_F = np.float32
_ZERO, _HALF, _ONE = _F(0.0), _F(0.5), _F(1.0)
_EXP_MIN, _LOG2E, _LN2_HI, _LN2_LO = _F(EXP_MIN), _F(LOG2E), _F(LN2_HI), _F(LN2_LO)
_P0, _P1, _P2, _P3, _P4, _P5 = (_F(c) for c in EXP_POLY)
_POW2 = np.array([2.0**e for e in range(POW2_MIN, 1)], dtype=np.float32)
_POW2_MIN = POW2_MIN
_REJECT, _BOUNDARY, _ACCEPT = REJECT, BOUNDARY, ACCEPT
_PAPER, _MEAN, _VOTE = RULE_PAPER, RULE_MEAN, RULE_VOTE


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


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _half_tanh_into(s, nv, exp_scratch, out):  # pragma: no cover - compiled
    """out[t] = _half_tanh(s[t]) for t < nv, bit for bit, in two loops without branches that LLVM
    vectorizes: 2^k is built from its exponent bits (k is in [-126, 0], so 2^k is a normal float32)
    in `bits` (int32) and read through `scale`, its float32 view, instead of gathered from _POW2."""
    poly, bits, scale = exp_scratch
    for t in range(nv):
        x = max(-abs(s[t]), _EXP_MIN)
        k = np.floor(x * _LOG2E + _HALF)
        r = (x - k * _LN2_HI) - k * _LN2_LO
        z = r * r
        poly[t] = (((((r * _P0 + _P1) * r + _P2) * r + _P3) * r + _P4) * r + _P5) * z + r + _ONE
        bits[t] = (np.int32(k) + np.int32(127)) << np.int32(23)
    for t in range(nv):
        e = min(poly[t] * scale[t], _ONE)
        q = _HALF * (_ONE - e) / (_ONE + e)
        out[t] = q if s[t] > _ZERO else -q


@intrinsic
def _claim(typingctx, counter):  # pragma: no cover - compiled
    """The next task number of a pool: atomically counter[0] += 1 (int64 (1,) array), returning the value
    before. numba's prange splits its range into equal contiguous parts, one per thread, under the OpenMP
    and workqueue layers (whatever `parallel_chunksize` says): uneven tasks are instead claimed one at a
    time by a loop over the threads."""
    if not (isinstance(counter, nb.types.Array) and counter.dtype == nb.types.int64):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        one = context.get_constant(nb.types.int64, 1)
        return builder.atomic_rmw("add", array.data, one, "seq_cst")

    return nb.types.int64(counter), codegen


@nb.njit(cache=True, nogil=True)
def _rect(sat, base, stride, r0, r1, c0, c1):  # pragma: no cover - compiled
    return (
        np.int64(sat[base + (r1 + 1) * stride + c1 + 1])
        - sat[base + r0 * stride + c1 + 1]
        - sat[base + (r1 + 1) * stride + c0]
        + sat[base + r0 * stride + c0]
    )


@nb.njit(cache=True, nogil=True)
def _signs(sat_strict, sat_safe, box, off, r0, r1, c0, c1):  # pragma: no cover - compiled
    """(every pixel of rows r0..r1 x columns c0..c1 is >= SAFE_POSITIVE, none is > 0) for one view and
    prompt, from its tables cropped to the bounding box `box` = (row lo, row hi, col lo, col hi) of its
    positive pixels (pixels outside the box are <= 0); `off` = (strict, safe) table offsets."""
    br0, br1, bc0, bc1 = box[0], box[1], box[2], box[3]
    stride = bc1 - bc0 + 2
    rr0, rr1, cc0, cc1 = max(r0, br0), min(r1, br1), max(c0, bc0), min(c1, bc1)
    if rr0 > rr1 or cc0 > cc1:
        return False, True
    none = _rect(sat_strict, off[0], stride, rr0 - br0, rr1 - br0, cc0 - bc0, cc1 - bc0) == 0
    if r0 < br0 or r1 > br1 or c0 < bc0 or c1 > bc1:
        return False, none
    area = (r1 - r0 + 1) * (c1 - c0 + 1)
    return _rect(sat_safe, off[1], stride, r0 - br0, r1 - br0, c0 - bc0, c1 - bc0) == area, none


@nb.njit(cache=True, nogil=True)
def _taps(lo_h, hi_h, d1, d2, size, e_r, e2):  # pragma: no cover - compiled
    """First and last pixel index any seen voxel of the cell can read along one image axis."""
    p_lo = min(lo_h / d1, lo_h / d2)
    p_hi = max(hi_h / d1, hi_h / d2)
    slack = (e_r + (size + 1) * e2) / (d1 - e2) + 2.0**-20 * (size + 1) + 1e-6
    x_lo = min(max(min(max(p_lo - slack, 0.0), size) - 0.5, 0.0), size - 1.0)
    x_hi = min(max(min(max(p_hi + slack, 0.0), size) - 0.5, 0.0), size - 1.0)
    return math.floor(x_lo), min(math.floor(x_hi) + 1, size - 1)


@nb.njit(cache=True, nogil=True)
def _copy(dst, src):  # pragma: no cover - compiled
    """dst[...] = src for C-contiguous arrays of one shape. A loop, because numba's array-to-array slice
    assignment compiles string formatting for its broadcast errors: seconds of compilation each."""
    d = dst.reshape(-1)
    s = src.reshape(-1)
    for t in range(d.shape[0]):
        d[t] = s[t]


@nb.njit(cache=True, nogil=True)
def _settled_alive(st):  # pragma: no cover - compiled
    """(no prompt is BOUNDARY, some prompt is not REJECT) for statuses `st` (C,)."""
    settled = True
    alive = False
    for c in range(st.shape[0]):
        if st[c] == _BOUNDARY:
            settled = False
        if st[c] != _REJECT:
            alive = True
    return settled, alive


@nb.njit(cache=True, nogil=True)
def _box(lo, hi, scene, scratch, prior, prior_irrelevant, st_out, skip_out):  # pragma: no cover - compiled
    """Classify the voxel box [lo, hi] (inclusive (i, j, k) corners): st_out (C,), skip_out (n,).

    `scene` is the tuple `fuse` builds (matrices, error bounds, image sizes, cropped tables, positive
    boxes, rule); `scratch` holds per-call work arrays. Prompts whose `prior` status (that of an enclosing
    box) is settled keep it, with its per-view `prior_irrelevant` flags: bounds that hold on a box hold on
    its sub-boxes. On return scratch[3] (`irrelevant`, (n, C)) holds this box's per-view flags.
    """
    m, err, hs, ws, sat_strict, sat_safe, sat_off, pbox, n_prompts, rule, min_views, need, bounds = scene
    kmin, kmax, negpossible, irrelevant, none_v = scratch
    i0, j0, k0 = lo
    i1, j1, k1 = hi
    n = m.shape[0]
    ic, jc, kc = 0.5 * (i0 + i1), 0.5 * (j0 + j1), 0.5 * (k0 + k1)
    ir, jr, kr = 0.5 * (i1 - i0), 0.5 * (j1 - j0), 0.5 * (k1 - k0)
    kmin[:] = 0
    kmax[:] = 0
    negpossible[:] = False
    smin = 0
    smax = 0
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
        gu_r = (
            abs(w * m[v, 2, 0] - m[v, 0, 0]) * ir
            + abs(w * m[v, 2, 1] - m[v, 0, 1]) * jr
            + abs(w * m[v, 2, 2] - m[v, 0, 2]) * kr
        )
        gv_r = (
            abs(h * m[v, 2, 0] - m[v, 1, 0]) * ir
            + abs(h * m[v, 2, 1] - m[v, 1, 1]) * jr
            + abs(h * m[v, 2, 2] - m[v, 1, 2]) * kr
        )
        d_lo, d_hi = hc2 - r2_, hc2 + r2_
        # u < W in float32 needs W h2 - h0 above the errors of h0 and W h2 and the division's rounding.
        tol_u = e0 + w * e2 + w * abs(d_hi) * 2.0**-21
        tol_v = e1 + h * e2 + h * abs(d_hi) * 2.0**-21
        front = d_lo > e2
        all_seen = front and hc0 - r0_ > e0 and hc1 - r1_ > e1 and gu_c - gu_r > tol_u and gv_c - gv_r > tol_v
        none = d_hi < -e2 or (
            front and (hc0 + r0_ < -e0 or hc1 + r1_ < -e1 or gu_c + gu_r < -tol_u or gv_c + gv_r < -tol_v)
        )
        if v == 0:
            if none:
                st_out[:] = _REJECT
                return
            all0 = all_seen
            if not bounds:
                st_out[:] = _BOUNDARY
                skip_out[:] = False
                return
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
        for c in range(n_prompts):
            if prior[c] != _BOUNDARY:
                irrelevant[v, c] = prior_irrelevant[v, c]
                continue
            pos_all = False
            pos_none = False
            if front:
                pos_all, pos_none = _signs(sat_strict, sat_safe, pbox[v, c], sat_off[v, c], r0, r1, c0, c1)
            if all_seen and pos_all:
                kmin[c] += 1
            if not pos_none:
                kmax[c] += 1
            if not pos_all:
                negpossible[c] = True
            irrelevant[v, c] = pos_none
    for c in range(n_prompts):
        if prior[c] != _BOUNDARY:
            st_out[c] = prior[c]
            continue
        st = _BOUNDARY
        if kmax[c] < min_views or (rule == _VOTE and kmax[c] < need[smin]):
            st = _REJECT
        elif (
            all0
            and kmin[c] >= min_views
            and (
                rule == _PAPER
                or (rule == _VOTE and kmin[c] >= need[smax])
                or (rule == _MEAN and not negpossible[c])
            )
        ):
            st = _ACCEPT
        st_out[c] = st
    # A view may be skipped where it sees nothing, or where every prompt is settled and the view is
    # negative (or unseen) for each accepted one: it then adds neither a positive count nor a value.
    for v in range(n):
        flag = none_v[v]
        if not flag:
            flag = True
            for c in range(n_prompts):
                if st_out[c] == _BOUNDARY or (st_out[c] == _ACCEPT and not irrelevant[v, c]):
                    flag = False
                    break
        skip_out[v] = flag


@nb.njit(cache=True, nogil=True)
def _classify_column(bi, bj, shape, cell, factor, scene, status, skip, active, cap):  # pragma: no cover
    """Statuses of the cells of block column (bi, bj) (voxel corner; every block along k), settled
    first on blocks of `factor`^3 cells.

    A block whose prompts are all settled (rejected or accepted) passes its status and view-skip flags to
    its cells (the bounds of a box hold on its sub-boxes); the cells of unsettled blocks are settled on
    sub-blocks of 2^3 cells, then one by one. `active` flags the cells some prompt does not reject;
    `cap` (ci, cj, prompt) counts the voxels of the cells active for each prompt. A column writes only
    its own cells' entries, so columns may run concurrently.
    """
    ni, nj, nk = shape[0], shape[1], shape[2]
    n = scene[0].shape[0]
    n_prompts = scene[8]
    ncj, nck = (nj + cell - 1) // cell, (nk + cell - 1) // cell
    scratch = (
        np.zeros(n_prompts, np.int64),
        np.zeros(n_prompts, np.int64),
        np.zeros(n_prompts, np.bool_),
        np.zeros((n, n_prompts), np.bool_),
        np.zeros(n, np.bool_),
    )
    irrelevant = scratch[3]
    # Status, skip flags and per-view irrelevant flags at each level: block, sub-block, cell.
    st_block = np.zeros(n_prompts, np.int8)
    st_sub = np.zeros(n_prompts, np.int8)
    st_cell = np.zeros(n_prompts, np.int8)
    skip_block = np.zeros(n, np.bool_)
    skip_sub = np.zeros(n, np.bool_)
    skip_cell = np.zeros(n, np.bool_)
    irr_block = np.zeros((n, n_prompts), np.bool_)
    irr_sub = np.zeros((n, n_prompts), np.bool_)
    unsettled = np.full(n_prompts, _BOUNDARY, np.int8)
    big = cell * factor
    # Sub-blocks of 2^3 cells settle the cells of a boundary region in fewer tests.
    mid = 2 * cell if factor > 2 else big
    for bk in range(0, nk, big):
        hi = (min(bi + big, ni) - 1, min(bj + big, nj) - 1, min(bk + big, nk) - 1)
        _box((bi, bj, bk), hi, scene, scratch, unsettled, irr_block, st_block, skip_block)
        _copy(irr_block, irrelevant)
        settled, alive = _settled_alive(st_block)
        if not alive:
            continue
        for si in range(bi, hi[0] + 1, mid):
            for sj in range(bj, hi[1] + 1, mid):
                for sk in range(bk, hi[2] + 1, mid):
                    shi = (min(si + mid, ni) - 1, min(sj + mid, nj) - 1, min(sk + mid, nk) - 1)
                    sub_settled = settled or factor == 1
                    if sub_settled:
                        _copy(st_sub, st_block)
                        _copy(skip_sub, skip_block)
                    else:
                        _box((si, sj, sk), shi, scene, scratch, st_block, irr_block, st_sub, skip_sub)
                        _copy(irr_sub, irrelevant)
                        sub_settled, alive = _settled_alive(st_sub)
                        if not alive:
                            continue
                    for ci in range(si // cell, shi[0] // cell + 1):
                        i0 = ci * cell
                        i1 = min(i0 + cell, ni) - 1
                        for cj in range(sj // cell, shi[1] // cell + 1):
                            j0 = cj * cell
                            j1 = min(j0 + cell, nj) - 1
                            for ck in range(sk // cell, shi[2] // cell + 1):
                                k0 = ck * cell
                                k1 = min(k0 + cell, nk) - 1
                                c_id = (ci * ncj + cj) * nck + ck
                                if sub_settled:
                                    _copy(st_cell, st_sub)
                                    _copy(skip_cell, skip_sub)
                                else:
                                    _box((i0, j0, k0), (i1, j1, k1), scene, scratch, st_sub, irr_sub, st_cell,
                                         skip_cell)
                                nvox = (i1 - i0 + 1) * (j1 - j0 + 1) * (k1 - k0 + 1)
                                for c in range(n_prompts):
                                    status[c_id * n_prompts + c] = st_cell[c]
                                    if st_cell[c] != _REJECT:
                                        active[c_id] = True
                                        cap[(ci * ncj + cj) * n_prompts + c] += nvox
                                for v in range(n):
                                    skip[c_id * n + v] = skip_cell[v]


def _classify(shape, cell, factor, scene, status, skip, active, cap, workers):  # pragma: no cover - compiled
    """Every block column (`_classify_column`). Compiled twice (below), like `_fuse_voxels`: on a thread
    pool, whose `workers` threads claim the columns one at a time (`_claim`; they are uneven: view 0's
    frustum crosses few of them), and on one thread (`workers` 1)."""
    big = cell * factor
    nbj = (shape[1] + big - 1) // big
    n_columns = ((shape[0] + big - 1) // big) * nbj
    next_column = np.zeros(1, np.int64)
    for _ in nb.prange(workers):
        b = _claim(next_column)
        while b < n_columns:
            _classify_column((b // nbj) * big, (b % nbj) * big, shape, cell, factor, scene, status, skip,
                             active, cap)
            b = _claim(next_column)


@nb.njit(cache=True, nogil=True)
def _active_cells(ncols, nck, active, col_ptr, active_ck):  # pragma: no cover - compiled
    """The active cells listed per (ci, cj) column (CSR: col_ptr, active_ck) for `_fuse_slab`."""
    p = 0
    for col in range(ncols):
        col_ptr[col] = p
        for ck in range(nck):
            if active[col * nck + ck]:
                active_ck[p] = ck
                p += 1
    col_ptr[ncols] = p


@nb.njit(cache=True, nogil=True)
def _taps_of(u, y_, hh, ww, h_int, w_int):  # pragma: no cover - compiled
    """Bilinear taps of a seen projection (u, y_) (problem.py): weights (wx, wy, 1 - wx, 1 - wy) and
    pixel indices (c0, c1, r0, r1), with the border clamping of grid_sample(align_corners=False)."""
    x = min(max(u - _HALF, _ZERO), ww - _ONE)
    y = min(max(y_ - _HALF, _ZERO), hh - _ONE)
    x0 = np.floor(x)
    y0 = np.floor(y)
    wx = x - x0
    wy = y - y0
    c0 = int(x0)
    r0 = int(y0)
    return wx, wy, _ONE - wx, _ONE - wy, c0, min(c0 + 1, w_int - 1), r0, min(r0 + 1, h_int - 1)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _project_cell(m, hf, wf, hs, ws, lo, dims, skip_cell, cell_scratch):  # pragma: no cover - compiled
    """Project the voxels of one cell (corner `lo`, sides `dims`, C order within the cell) into every
    view that `skip_cell` does not skip: visibility `ok` (n, V) and bilinear taps and weights, with the
    float32 operations of problem.py. Loops run along the cell's voxels, so that LLVM vectorizes them;
    an unseen voxel gets pixel (0, 0) (its samples are read, then ignored) rather than a branch."""
    fi, fj, fk, seen, ok, taps, weights = cell_scratch[:7]
    nv = dims[0] * dims[1] * dims[2]
    t = 0
    for i in range(lo[0], lo[0] + dims[0]):
        for j in range(lo[1], lo[1] + dims[1]):
            for k in range(lo[2], lo[2] + dims[2]):
                fi[t] = _F(i)
                fj[t] = _F(j)
                fk[t] = _F(k)
                seen[t] = 0
                t += 1
    for v in range(m.shape[0]):
        if skip_cell[v]:
            continue
        m00, m01, m02, m03 = m[v, 0, 0], m[v, 0, 1], m[v, 0, 2], m[v, 0, 3]
        m10, m11, m12, m13 = m[v, 1, 0], m[v, 1, 1], m[v, 1, 2], m[v, 1, 3]
        m20, m21, m22, m23 = m[v, 2, 0], m[v, 2, 1], m[v, 2, 2], m[v, 2, 3]
        hh, ww, w_int, h_int = hf[v], wf[v], ws[v], hs[v]
        xmax, ymax = ww - _ONE, hh - _ONE
        okv, a00, a01, a10, a11 = ok[v], taps[0, v], taps[1, v], taps[2, v], taps[3, v]
        wxv, wyv = weights[0, v], weights[1, v]
        for t in range(nv):
            h0 = ((fi[t] * m00 + m03) + fj[t] * m01) + fk[t] * m02
            h1 = ((fi[t] * m10 + m13) + fj[t] * m11) + fk[t] * m12
            h2 = ((fi[t] * m20 + m23) + fj[t] * m21) + fk[t] * m22
            u = h0 / h2
            y_ = h1 / h2
            vis = (h2 > _ZERO) & (u >= _ZERO) & (u < ww) & (y_ >= _ZERO) & (y_ < hh)
            u = u if vis else _ZERO
            y_ = y_ if vis else _ZERO
            x = min(max(u - _HALF, _ZERO), xmax)
            y = min(max(y_ - _HALF, _ZERO), ymax)
            x0 = np.floor(x)
            y0 = np.floor(y)
            wx = x - x0
            wy = y - y0
            c0 = np.int32(x0)
            r0 = np.int32(y0)
            c1 = min(c0 + np.int32(1), np.int32(w_int - 1))
            r1 = min(r0 + np.int32(1), np.int32(h_int - 1))
            okv[t] = vis
            seen[t] += vis
            a00[t] = r0 * np.int32(w_int) + c0
            a01[t] = r0 * np.int32(w_int) + c1
            a10[t] = r1 * np.int32(w_int) + c0
            a11[t] = r1 * np.int32(w_int) + c1
            wxv[t] = wx
            wyv[t] = wy
    return nv


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _test_cell(  # pragma: no cover - compiled
    c, nv, logits, l_off, hs, ws, skip_cell, rule, min_views, need, accepted, cell_scratch, exp_scratch, keep,
    vals
):
    """Decide prompt c for the nv voxels `_project_cell` projected (keep[t], uint8; every voxel where
    the cell is `accepted` for c) under `rule`, and give each kept voxel its value (vals[t]): the mean
    over its positive views of 1/2 + q, summed in view order, with the float32 operations of `_values`.

    Every sample's q and value term are computed, kept or not, in loops without branches that LLVM
    vectorizes (`_half_tanh_into`); a term is 0 where the view is not positive, and adding 0 leaves the
    sum in view order bit for bit the one over the positive views only. The mean rule sums q over the
    views that see the voxel the same way.
    """
    seen, ok, taps, weights, sums, ss = cell_scratch[3:]
    kc, psum, qs = sums[0], sums[1], sums[2]
    n = skip_cell.shape[0]
    q = ss[n]  # a spare row: one view's q
    for t in range(nv):
        kc[t] = _ZERO
        psum[t] = _ZERO
        qs[t] = _ZERO
    for v in range(n):
        if skip_cell[v]:
            continue
        plane = logits[l_off[v] + c * hs[v] * ws[v] : l_off[v] + (c + 1) * hs[v] * ws[v]]
        okv, b00, b01, b10, b11 = ok[v], taps[0, v], taps[1, v], taps[2, v], taps[3, v]
        wxv, wyv, sv = weights[0, v], weights[1, v], ss[v]
        for t in range(nv):
            wx, wy = wxv[t], wyv[t]
            omx = _ONE - wx
            s = (_ONE - wy) * (omx * plane[b00[t]] + wx * plane[b01[t]]) + wy * (
                omx * plane[b10[t]] + wx * plane[b11[t]]
            )
            sv[t] = s
            kc[t] += _ONE if okv[t] & (s > _ZERO) else _ZERO
        _half_tanh_into(sv, nv, exp_scratch, q)
        if rule == _MEAN:
            for t in range(nv):
                qs[t] += q[t] if okv[t] else _ZERO
        for t in range(nv):
            psum[t] += _HALF + q[t] if okv[t] & (sv[t] > _ZERO) else _ZERO
    ok0 = ok[0]
    fmin = _F(min_views)
    for t in range(nv):
        kt = ok0[t] & (kc[t] >= fmin)
        if accepted:
            kt = True
        elif rule == _VOTE:
            kt = kt & (kc[t] >= _F(need[seen[t]]))
        elif rule == _MEAN:
            kt = kt & (qs[t] >= _ZERO)
        keep[t] = kt
        vals[t] = psum[t] / kc[t]  # read only where kept


@nb.njit(cache=True, nogil=True)
def _fuse_slab(ci, shape, cell, voxel_scene, cells, out):  # pragma: no cover - compiled
    """The voxel stage of slab `ci` (one cell layer along i), in two passes over its active cells.

    1. Each cell with unsettled prompts is projected once (`_project_cell`, shared by its prompts) and
       each unsettled prompt decided voxel by voxel (`_test_cell`), into per-slab keep flags.
    2. The slab is walked in C order, row by row, visiting only the active cells of each row: accepted
       prompts' voxels are listed, unsettled prompts' kept voxels copied from the flags, so the kept
       voxels come out sorted, into the slab's regions of the output buffers.

    voxel_scene = (float32 matrices, planar logits, their per-view offsets, heights, widths, C, rule,
    min_views, need); cells = (status, skip) from `_classify`, (col_ptr, active_ck) from `_active_cells`;
    out = (out_idx, out_val, out_off, counts).
    """
    m, logits, l_off, hs, ws, n_prompts, rule, min_views, need = voxel_scene
    status, skip, col_ptr, active_ck = cells
    out_idx, out_val, out_off, counts = out
    ni, nj, nk = shape[0], shape[1], shape[2]
    n = m.shape[0]
    ncj, nck = (nj + cell - 1) // cell, (nk + cell - 1) // cell
    i0 = ci * cell
    i1 = min(i0 + cell, ni)
    p_lo, p_hi = col_ptr[ci * ncj], col_ptr[(ci + 1) * ncj]
    if p_lo == p_hi:
        return
    # Per active cell q of the slab, its accepted prompts acc_prompt[acc_first[q]:acc_first[q + 1]] and
    # its unsettled ones pair_prompt[first[q]:first[q + 1]] (one "pair" each, with its keep flags).
    n_cells = p_hi - p_lo
    acc_first = np.empty(n_cells + 1, np.int64)
    first = np.empty(n_cells + 1, np.int64)
    n_acc = 0
    n_pairs = 0
    for cj in range(ncj):
        col = ci * ncj + cj
        for p in range(col_ptr[col], col_ptr[col + 1]):
            sbase = (col * nck + active_ck[p]) * n_prompts
            acc_first[p - p_lo] = n_acc
            first[p - p_lo] = n_pairs
            for c in range(n_prompts):
                st = status[sbase + c]
                n_acc += st == _ACCEPT
                n_pairs += st == _BOUNDARY
    acc_first[n_cells] = n_acc
    first[n_cells] = n_pairs
    acc_prompt = np.empty(n_acc, np.int64)
    pair_prompt = np.empty(n_pairs, np.int64)
    nvc = cell * cell * cell
    keep = np.empty(n_pairs * nvc, np.uint8)
    vals = np.empty(n_pairs * nvc, np.float32)
    # Values of accepted prompts in cells that are projected anyway (NaN elsewhere: left to `_values`).
    acc_vals = np.empty(n_acc * nvc, np.float32)
    acc_keep = np.empty(nvc, np.uint8)
    hf = np.empty(n, np.float32)
    wf = np.empty(n, np.float32)
    for v in range(n):
        hf[v] = _F(hs[v])
        wf[v] = _F(ws[v])
    f32 = np.empty((3, nvc), np.float32)
    taps = np.empty((4, n, nvc), np.uint32)  # unsigned: numba adds no wrap-around test to the gathers
    weights = np.empty((2, n, nvc), np.float32)  # wx, wy
    sums = np.empty((3, nvc), np.float32)  # per voxel: positive views, value terms, q (mean rule)
    samples = np.empty((n + 1, nvc), np.float32)  # the last row: `_test_cell`'s q of one view
    exponent_bits = np.empty(nvc, np.int32)
    exp_scratch = (np.empty(nvc, np.float32), exponent_bits, exponent_bits.view(np.float32))
    cell_scratch = (
        f32[0], f32[1], f32[2], np.empty(nvc, np.int32), np.empty((n, nvc), np.bool_), taps, weights, sums,
        samples,
    )
    lo = np.empty(3, np.int64)
    dims = np.empty(3, np.int64)
    lo[0] = i0
    dims[0] = i1 - i0
    for cj in range(ncj):
        col = ci * ncj + cj
        lo[1] = cj * cell
        dims[1] = min(lo[1] + cell, nj) - lo[1]
        for p in range(col_ptr[col], col_ptr[col + 1]):
            q = p - p_lo
            ck = active_ck[p]
            c_id = col * nck + ck
            sbase = c_id * n_prompts
            a = acc_first[q]
            b = first[q]
            for c in range(n_prompts):
                st = status[sbase + c]
                if st == _ACCEPT:
                    acc_prompt[a] = c
                    a += 1
                elif st == _BOUNDARY:
                    pair_prompt[b] = c
                    b += 1
            if b == first[q]:
                for e in range(acc_first[q], a):
                    acc_vals[e * nvc] = np.nan
                continue
            lo[2] = ck * cell
            dims[2] = min(lo[2] + cell, nk) - lo[2]
            skip_cell = skip[c_id * n : c_id * n + n]
            nv = _project_cell(m, hf, wf, hs, ws, lo, dims, skip_cell, cell_scratch)
            for pair in range(first[q], b):
                _test_cell(
                    pair_prompt[pair], nv, logits, l_off, hs, ws, skip_cell, rule, min_views, need, False,
                    cell_scratch, exp_scratch, keep[pair * nvc : pair * nvc + nv],
                    vals[pair * nvc : pair * nvc + nv],
                )
            for e in range(acc_first[q], a):
                _test_cell(
                    acc_prompt[e], nv, logits, l_off, hs, ws, skip_cell, rule, min_views, need, True,
                    cell_scratch, exp_scratch, acc_keep, acc_vals[e * nvc : e * nvc + nv],
                )
    # Pass 2: the kept voxels in C order.
    for i in range(i0, i1):
        for cj in range(ncj):
            col = ci * ncj + cj
            j0 = cj * cell
            dj = min(j0 + cell, nj) - j0
            for j in range(j0, j0 + dj):
                row = (i * nj + j) * nk
                for p in range(col_ptr[col], col_ptr[col + 1]):
                    q = p - p_lo
                    k0 = active_ck[p] * cell
                    dk = min(k0 + cell, nk) - k0
                    # An accepted prompt implies that view 0 sees the whole cell (the accept tests
                    # require it), so every voxel is a candidate and is kept for it.
                    t0 = ((i - i0) * dj + (j - j0)) * dk
                    for e in range(acc_first[q], acc_first[q + 1]):
                        slot = ci * n_prompts + acc_prompt[e]
                        at = out_off[slot] + counts[slot]
                        known = not np.isnan(acc_vals[e * nvc])
                        for k in range(dk):
                            out_idx[at + k] = row + k0 + k
                            out_val[at + k] = acc_vals[e * nvc + t0 + k] if known else np.nan
                        counts[slot] += dk
                    for pair in range(first[q], first[q + 1]):
                        slot = ci * n_prompts + pair_prompt[pair]
                        at = out_off[slot] + counts[slot]
                        flags = pair * nvc + t0
                        for k in range(dk):
                            out_idx[at] = row + k0 + k
                            out_val[at] = vals[flags + k]
                            at += keep[flags + k]
                        counts[slot] = at - out_off[slot]


@nb.njit(cache=True, nogil=True)
def _gather(out_idx, out_val, out_off, counts, nci, n_prompts, kept_idx, kept_val, starts,
            deferred):  # pragma: no cover - compiled
    """The slabs' regions of the voxel stage's buffers, prompt by prompt, back to back into kept_idx and
    kept_val (sized to the total count); prompt c's kept voxels are kept_*[starts[c]:starts[c + 1]], and
    deferred[c] (int64) counts the values of them left to `_values` (NaN)."""
    p = 0
    for c in range(n_prompts):
        starts[c] = p
        unknown = 0
        for ci in range(nci):
            slot = ci * n_prompts + c
            src = out_off[slot]
            for t in range(counts[slot]):
                kept_idx[p] = out_idx[src + t]
                value = out_val[src + t]
                kept_val[p] = value
                unknown += np.isnan(value)
                p += 1
        deferred[c] = unknown
    starts[n_prompts] = p


def _fuse_voxels(shape, cell, voxel_scene, cells, out, slabs, workers):  # pragma: no cover - compiled
    """Every slab, in the order `slabs` lists them (int64); each writes its own region of the output
    buffers, so the order changes no result. Compiled twice (below): on a thread pool, whose `workers`
    threads claim the slabs one at a time (`_claim`), and on one thread (`workers` 1)."""
    next_slab = np.zeros(1, np.int64)
    for _ in nb.prange(workers):
        x = _claim(next_slab)
        while x < slabs.shape[0]:
            _fuse_slab(slabs[x], shape, cell, voxel_scene, cells, out)
            x = _claim(next_slab)


def _compiled(fn: Callable, suffix: str, **flags: bool) -> Callable:
    """`fn` compiled by numba under its own name: numba's on-disk cache is keyed by the function's
    qualified name and line, not by the compile flags, so two builds of one function must not share it."""
    copy = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix)
    copy.__qualname__ = fn.__qualname__ + suffix
    return nb.njit(cache=True, **flags)(copy)


_fuse_voxels_parallel = _compiled(_fuse_voxels, "_parallel", parallel=True)
# Small grids: waking a thread pool costs more than it saves.
_fuse_voxels_serial = _compiled(_fuse_voxels, "_serial", nogil=True)
_classify_parallel = _compiled(_classify, "_parallel", parallel=True)
_classify_serial = _compiled(_classify, "_serial", nogil=True)


@nb.njit(cache=True, nogil=True)
def _ingest_plane(src, dst, h, w, c, safe_positive, box):  # pragma: no cover - compiled
    """`_ingest` for prompt c's (H, W) plane: copied, its box written to box[c], (finite, tiny)."""
    finite = True
    tiny = False
    cols = np.zeros(w, np.bool_)
    r_lo, r_hi = h, -1
    for r in range(h):
        at = (c * h + r) * w
        # Row views indexed from 0: numba then knows the indices are not negative and drops its
        # wrap-around test, which had kept LLVM from vectorizing the loop (3.5x slower).
        s = src[at : at + w]
        d = dst[at : at + w]
        row = False
        row_finite = True
        row_tiny = False
        for col in range(w):
            x = s[col]
            d[col] = x
            # x - x is 0 for every finite x and NaN for NaN and +-inf: no branch, so it vectorizes.
            row_finite &= (x - x) == 0
            pos = x > 0
            row |= pos
            cols[col] |= pos
            row_tiny |= pos & (x < safe_positive)
        finite &= row_finite
        tiny |= row_tiny
        if row:
            r_lo = min(r_lo, r)
            r_hi = r
    c_lo, c_hi = w, -1
    for col in range(w):
        if cols[col]:
            c_lo = min(c_lo, col)
            c_hi = col
    box[c, 0], box[c, 1], box[c, 2], box[c, 3] = r_lo, r_hi, c_lo, c_hi
    return finite, tiny


def _ingest(src, dst, h, w, n_prompts, safe_positive, box):  # pragma: no cover - compiled
    """Copy one view's float32 logits (planar (C, H, W), flattened) from `src` to `dst`, and in the
    same pass find, per prompt, the bounding box (row lo, row hi, col lo, col hi) of the pixels with
    logit > 0, written to `box` (C, 4); (h, -1, w, -1) when there is none.

    Returns (every logit is finite, a logit lies in (0, SAFE_POSITIVE): then the strict and the safe
    tables differ). One pass instead of numpy's finite test, a copy and a pass for the boxes: for 35
    prompts on three 256^2 views, about 11 ms become 6 (docs/benchmarks.md). The boxes are meaningless
    when a logit is not finite (the caller refuses the call). Compiled twice (below), prompts shared out
    on a thread pool or run on one thread.
    """
    finite = np.empty(n_prompts, np.bool_)
    tiny = np.empty(n_prompts, np.bool_)
    for c in nb.prange(n_prompts):
        finite[c], tiny[c] = _ingest_plane(src, dst, h, w, c, safe_positive, box)
    return finite.all(), tiny.any()


def ingest(images: list[np.ndarray], n_prompts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The logits of every view in the kernels' layout, with their boxes of positive pixels.

    Parameters
    ----------
    images : list of n C-contiguous float32 arrays (C, H_v, W_v), C = `n_prompts` (never written).

    Returns
    -------
    flat : (sum_v C H_v W_v,) float32, the views back to back, each planar (C, H_v, W_v).
    boxes : (n, C, 4) int64, per view and prompt (row lo, row hi, col lo, col hi) of the pixels > 0.
    tiny : (n,) bool, a view holds a logit in (0, SAFE_POSITIVE).
    bad : the first view holding a NaN or an infinite logit, or -1 (then `flat` is complete).
    """
    sizes = [image.shape[-2:] for image in images]
    flat = np.empty(sum(n_prompts * h * w for h, w in sizes), dtype=np.float32)
    boxes = np.empty((len(images), n_prompts, 4), dtype=np.int64)
    tiny = np.zeros(len(images), dtype=np.bool_)
    start = 0
    for v, (image, (h, w)) in enumerate(zip(images, sizes)):
        length = n_prompts * h * w
        pool = _per_prompt_pool(None, n_prompts, h, w)
        finite, tiny[v] = _launch(_ingest_parallel if pool else _ingest_serial, pool, image.reshape(-1),
                                  flat[start : start + length], h, w, n_prompts, SAFE_POSITIVE, boxes[v])
        if not finite:
            return flat, boxes, tiny, v
        start += length
    return flat, boxes, tiny, -1


@nb.njit(cache=True, nogil=True)
def _table_offsets(box, off):  # pragma: no cover - compiled
    """Offsets `off` (n, C, 2) of each view's and prompt's cropped tables (`_cropped_tables`), back to back,
    and their total size."""
    total = 0
    for v in range(box.shape[0]):
        for c in range(box.shape[1]):
            off[v, c, 0] = total
            off[v, c, 1] = total
            if box[v, c, 1] >= box[v, c, 0]:
                total += (box[v, c, 1] - box[v, c, 0] + 2) * (box[v, c, 3] - box[v, c, 2] + 2)
    return total


@nb.njit(cache=True, nogil=True)
def _table_of(logits, h, w, c, safe_positive, box, tiny, off, strict, safe):  # pragma: no cover - compiled
    """Prompt c's cropped tables of one view (planar logits (C, H, W), flattened; its boxes (C, 4) and
    offsets (C, 2)), written at its offsets in `strict` and, if `tiny`, `safe`."""
    br0, br1, bc0, bc1 = box[c, 0], box[c, 1], box[c, 2], box[c, 3]
    stride = bc1 - bc0 + 2
    n_cols = bc1 - bc0 + 1
    for r in range(br0, br1 + 1):
        # Row views indexed from 0 (no wrap-around tests, as in `_ingest_plane`).
        at = off[c, 0] + (r - br0 + 1) * stride + 1
        x_row = logits[(c * h + r) * w + bc0 : (c * h + r) * w + bc0 + n_cols]
        above, here = strict[at - stride : at - stride + n_cols], strict[at : at + n_cols]
        run = 0
        for col in range(n_cols):
            run += x_row[col] > 0
            here[col] = above[col] + run
        if tiny:
            above, here = safe[at - stride : at - stride + n_cols], safe[at : at + n_cols]
            run = 0
            for col in range(n_cols):
                run += x_row[col] >= safe_positive
                here[col] = above[col] + run


def _cropped_tables(logits, l_off, hs, ws, safe_positive, box, tiny, off, workers):  # pragma: no cover
    """`problem.summed_area_tables` of every view, each prompt's cropped to its box of positive pixels.

    `logits`: every view's planar (C, H, W) logits, flattened, back to back (view v's at l_off[v]); `box`
    (n, C, 4) their boxes (`ingest`). View v's prompt c's tables are (rows + 1, cols + 1) int32 over its
    box, C order, at offsets `off[v, c]` = (strict, safe) of the two returned flat arrays. Without a logit
    in (0, SAFE_POSITIVE) in any view (`tiny` False) the two arrays are one: in a view without one, the
    safe count (>= SAFE_POSITIVE) is the strict one (> 0). Cropping makes the tables of C prompts cost the
    area of their boxes, not C images: a pixel outside the box is <= 0, which `_signs` uses directly.
    Compiled twice (below): the boxes differ in size, so the `workers` threads of the pool claim the
    (view, prompt) tables one at a time (`_claim`); on one thread, `workers` is 1.
    """
    n, n_prompts = box.shape[0], box.shape[1]
    total = _table_offsets(box, off)
    strict = np.zeros(max(total, 1), np.int32)
    safe = np.zeros(max(total, 1), np.int32) if tiny else strict
    next_table = np.zeros(1, np.int64)
    for _ in nb.prange(workers):
        task = _claim(next_table)
        while task < n * n_prompts:
            v, c = task // n_prompts, task % n_prompts
            plane = logits[l_off[v] : l_off[v] + n_prompts * hs[v] * ws[v]]
            _table_of(plane, hs[v], ws[v], c, safe_positive, box[v], tiny, off[v], strict, safe)
            task = _claim(next_table)
    return strict, safe


# Two builds each of the passes over the logits (`_ingest`: one view, by prompt; `_cropped_tables`: every
# view, by view and prompt): on numba's thread pool (many prompts), or on one thread.
_ingest_parallel = _compiled(_ingest, "_parallel", parallel=True)
_ingest_serial = _compiled(_ingest, "_serial", nogil=True)
_cropped_tables_parallel = _compiled(_cropped_tables, "_parallel", parallel=True)
_cropped_tables_serial = _compiled(_cropped_tables, "_serial", nogil=True)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _samples(voxels, shape, m, logits, l_off, hs, ws, out, seen):  # pragma: no cover - compiled
    """Every view's bilinear logit at voxels (flat indices): out[v, t] (float32, 0 where unseen) and
    seen[v, t], with the float32 operations of `_project_cell` and `_test_cell` (h as ((M3 + M0 i) +
    M1 j) + M2 k, the same test and taps), which `fluorotwin.pixels.sample_voxels` repeats in torch.
    View v's (H, W) image starts at logits[l_off[v]].

    The voxels are taken in runs that share a row (i, j): sorted input comes in long runs, whose
    partial sums are shared and whose loop over k has no branch (an unseen voxel reads pixel (0, 0),
    then gets 0), so that LLVM vectorizes all of it but the four reads.
    """
    nj, nk = shape[1], shape[2]
    n = m.shape[0]
    total = voxels.shape[0]
    fk = np.empty(min(nk, max(total, 1)), np.float32)
    hf = np.empty(n, np.float32)
    wf = np.empty(n, np.float32)
    for v in range(n):
        hf[v] = _F(hs[v])
        wf[v] = _F(ws[v])
    t = 0
    while t < total:
        ij = voxels[t] // nk
        row_start = ij * nk
        end = t + 1
        while end < total and end - t < fk.shape[0] and row_start <= voxels[end] < row_start + nk:
            end += 1
        length = end - t
        i = ij // nj
        fi = _F(i)
        fj = _F(ij - i * nj)
        for x in range(length):
            fk[x] = _F(voxels[t + x] - row_start)
        for v in range(n):
            b0 = (fi * m[v, 0, 0] + m[v, 0, 3]) + fj * m[v, 0, 1]
            b1 = (fi * m[v, 1, 0] + m[v, 1, 3]) + fj * m[v, 1, 1]
            b2 = (fi * m[v, 2, 0] + m[v, 2, 3]) + fj * m[v, 2, 1]
            m02, m12, m22 = m[v, 0, 2], m[v, 1, 2], m[v, 2, 2]
            hh, ww, w_int, h_int = hf[v], wf[v], ws[v], hs[v]
            plane = logits[l_off[v] : l_off[v] + h_int * w_int]
            out_v = out[v, t:end]
            seen_v = seen[v, t:end]
            for x in range(length):
                h2 = b2 + fk[x] * m22
                u = (b0 + fk[x] * m02) / h2
                y_ = (b1 + fk[x] * m12) / h2
                vis = (h2 > _ZERO) & (u >= _ZERO) & (u < ww) & (y_ >= _ZERO) & (y_ < hh)
                wx, wy, omx, omy, c0, c1, r0, r1 = _taps_of(u if vis else _ZERO, y_ if vis else _ZERO, hh, ww,
                                                            h_int, w_int)
                s = omy * (omx * plane[r0 * w_int + c0] + wx * plane[r0 * w_int + c1]) + wy * (
                    omx * plane[r1 * w_int + c0] + wx * plane[r1 * w_int + c1]
                )
                out_v[x] = s if vis else _ZERO
                seen_v[x] = vis
        t = end


@nb.njit(cache=True, nogil=True)
def _fill_values(voxels, values, shape, m, logits, l_off, hs, ws, c):  # pragma: no cover - compiled
    """The values of prompt c's kept voxels (flat indices) that the voxel stage left NaN, in place: the
    mean over the views where the voxel is positive of 1/2 + q, with exactly the float32 operations of
    `_project_cell` and `_test_cell` (h as ((M3 + M0 i) + M1 j) + M2 k, the same test, sample and q), so
    the value is the one the voxel stage would give.

    Every view is evaluated (`_samples`, summed in view order): the ones `_classify` lets the voxel stage
    skip see nothing of the cell or are non-positive over it, so they add neither a count nor a term.
    """
    n = m.shape[0]
    unknown = np.flatnonzero(np.isnan(values))
    s = np.empty((n, unknown.size), np.float32)
    seen = np.empty((n, unknown.size), np.bool_)
    # Prompt c's image of view v starts c planes after the view's first.
    _samples(voxels[unknown], shape, m, logits, l_off + c * hs * ws, hs, ws, s, seen)
    for q in range(unknown.size):
        psum = _ZERO
        kc = 0
        for v in range(n):
            if seen[v, q] and s[v, q] > _ZERO:
                psum += _HALF + _half_tanh(s[v, q])
                kc += 1
        values[unknown[q]] = psum / _F(kc)


def _values(kept_idx, kept_val, starts, deferred, shape, m, logits, l_off, hs, ws,
            workers):  # pragma: no cover - compiled
    """Every prompt's values (a copy of kept_val, `_gather`'s layout): those left NaN by the voxel stage
    computed (`_fill_values`) for the prompts `deferred` counts them in, one call for all prompts.

    The work is cut into chunks of VALUE_CHUNK kept voxels of one prompt, which the `workers` threads
    of the pool claim one at a time (`_claim`). Compiled twice (below), like `_fuse_voxels`.
    """
    out = kept_val.copy()
    n_tasks = 0
    for c in range(deferred.shape[0]):
        if deferred[c]:
            n_tasks += (starts[c + 1] - starts[c] + VALUE_CHUNK - 1) // VALUE_CHUNK
    task_prompt = np.empty(n_tasks, np.int64)
    task_start = np.empty(n_tasks, np.int64)
    k = 0
    for c in range(deferred.shape[0]):
        if deferred[c]:
            for a in range(starts[c], starts[c + 1], VALUE_CHUNK):
                task_prompt[k] = c
                task_start[k] = a
                k += 1
    next_task = np.zeros(1, np.int64)
    for _ in nb.prange(workers):
        x = _claim(next_task)
        while x < n_tasks:
            c = task_prompt[x]
            a = task_start[x]
            b = min(a + VALUE_CHUNK, starts[c + 1])
            _fill_values(kept_idx[a:b], out[a:b], shape, m, logits, l_off, hs, ws, c)
            x = _claim(next_task)
    return out


_values_parallel = _compiled(_values, "_parallel", parallel=True)
_values_serial = _compiled(_values, "_serial", nogil=True)


def sample_views(voxels: np.ndarray, shape: tuple[int, int, int], m32: np.ndarray,
                 images: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The compiled `fluorotwin.backproject.sample_views`: voxels (N,) int64 flat indices into `shape`,
    m32 (V, 3, 4) float32 pixel-from-index matrices, images V (H_v, W_v) float32 -> (V, N) float32
    samples (0 where unseen) and (V, N) bool seen."""
    n = len(images)
    flat = np.concatenate([np.ascontiguousarray(im, dtype=np.float32).reshape(-1) for im in images])
    sizes = [im.shape[0] * im.shape[1] for im in images]
    l_off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    hs = np.array([im.shape[0] for im in images], dtype=np.int64)
    ws = np.array([im.shape[1] for im in images], dtype=np.int64)
    out = np.empty((n, voxels.shape[0]), np.float32)
    seen = np.empty((n, voxels.shape[0]), np.bool_)
    _samples(np.ascontiguousarray(voxels, dtype=np.int64), np.array(shape, dtype=np.int64),
             np.ascontiguousarray(m32, dtype=np.float32), flat, l_off, hs, ws, out, seen)
    return out, seen


@nb.njit(cache=True, nogil=True)
def _voxel_points(voxels, shape, a, out):  # pragma: no cover - compiled
    """World points (float64) of flat voxel indices: out[t, r] = ((a[r, 0] i + a[r, 1] j) + a[r, 2] k)
    + a[r, 3]."""
    nj, nk = shape[1], shape[2]
    for t in range(voxels.shape[0]):
        ij = voxels[t] // nk
        k = voxels[t] - ij * nk
        i = ij // nj
        j = ij - i * nj
        for r in range(3):
            out[t, r] = ((a[r, 0] * i + a[r, 1] * j) + a[r, 2] * k) + a[r, 3]


@nb.njit(cache=True, nogil=True)
def _masked_moments(points, masks, counts, means, covariances):  # pragma: no cover - compiled
    """Per row q of masks (Q, N): the count, mean and covariance (centred products over the count) of the
    points where it is True, in two passes (the mean, then the products about it); zeros for none."""
    for q in range(masks.shape[0]):
        n = 0
        s0 = s1 = s2 = 0.0
        for t in range(points.shape[0]):
            if masks[q, t]:
                n += 1
                s0 += points[t, 0]
                s1 += points[t, 1]
                s2 += points[t, 2]
        counts[q] = n
        means[q] = 0.0
        covariances[q] = 0.0
        if n == 0:
            continue
        m0, m1, m2 = s0 / n, s1 / n, s2 / n
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for t in range(points.shape[0]):
            if masks[q, t]:
                r0, r1, r2 = points[t, 0] - m0, points[t, 1] - m1, points[t, 2] - m2
                c00 += r0 * r0
                c01 += r0 * r1
                c02 += r0 * r2
                c11 += r1 * r1
                c12 += r1 * r2
                c22 += r2 * r2
        means[q, 0], means[q, 1], means[q, 2] = m0, m1, m2
        cov = covariances[q]
        cov[0, 0], cov[1, 1], cov[2, 2] = c00 / n, c11 / n, c22 / n
        cov[0, 1] = cov[1, 0] = c01 / n
        cov[0, 2] = cov[2, 0] = c02 / n
        cov[1, 2] = cov[2, 1] = c12 / n


def voxel_points(voxels: np.ndarray, shape: tuple[int, int, int], world_from_index: np.ndarray) -> np.ndarray:
    """The compiled `Reconstruction.points`: (N,) int64 flat indices into `shape` and a (4, 4) float64
    affine -> (N, 3) float64 world points (mm)."""
    out = np.empty((voxels.shape[0], 3), np.float64)
    _voxel_points(np.ascontiguousarray(voxels, dtype=np.int64), np.array(shape, dtype=np.int64),
                  np.ascontiguousarray(world_from_index, dtype=np.float64), out)
    return out


def masked_moments(points: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) float64 points and (Q, N) bool masks -> per mask the count (Q,) int64, mean (Q, 3) and
    covariance (Q, 3, 3) float64 of its points (normalized by the count; zeros where it holds none)."""
    q = masks.shape[0]
    counts = np.empty(q, np.int64)
    means = np.empty((q, 3), np.float64)
    covariances = np.empty((q, 3, 3), np.float64)
    _masked_moments(np.ascontiguousarray(points, dtype=np.float64),
                    np.ascontiguousarray(masks, dtype=np.bool_), counts, means, covariances)
    return counts, means, covariances


def half_tanh(s: torch.Tensor) -> torch.Tensor:
    """The compiled q(s) of a 1-D float32 CPU tensor (bit-parity tests against `problem.half_tanh`)."""
    return torch.from_numpy(_half_tanh_array(s.contiguous().numpy()))


# Compiling the kernels takes tens of seconds (numba's typing and LLVM, on 2 cores), loading them from
# numba's on-disk cache a few: where the cache is cold, `fluorotwin.backproject.compile_numba` runs
# `warm_up_in_background` on a background thread, and the "auto" backend uses torch until `ready` is set.
ready = threading.Event()  # the kernels of `fuse` (serial voxel stage) and of post-processing are usable
_ready_parallel = threading.Event()  # and the parallel builds of the classification and the voxel stage
_warming = False  # a warm-up has started: until it has compiled the parallel stage, `fuse` stays serial


def cached() -> bool:
    """Whether numba's on-disk cache holds current builds of the kernels a call needs: then their first
    call loads them (seconds) instead of compiling them (tens of seconds). Reads numba's cache index
    through its private API, so any failure reads as "not cached" (the caller then compiles)."""
    kernels = (_ingest_serial, _cropped_tables_serial, _classify_serial, _active_cells, _fuse_voxels_serial,
               _gather, _values_serial, _samples, _voxel_points, _masked_moments, _ingest_parallel,
               _cropped_tables_parallel, _classify_parallel, _fuse_voxels_parallel, _values_parallel)
    try:
        return all(bool(k._cache._cache_file._load_index()) for k in kernels)
    except Exception:  # a private numba API: a change there must not break a call
        return False


#: Exit statuses of a child stopped by the user's Ctrl-C: SIGINT on POSIX, STATUS_CONTROL_C_EXIT on Windows.
_INTERRUPTED = (-signal.SIGINT, 0xC000013A)


def warm_up_in_background() -> None:
    """`warm_up` for a cold cache, run by `compile_numba` on its background thread: the kernels are
    compiled into numba's on-disk cache by a child Python, then loaded here (seconds).

    Why a child: numba's compiler holds the GIL for most of those tens of seconds, which slowed the
    caller's own work, and it enters `warnings.catch_warnings` while it types a function. That context
    manager swaps process-wide state, so a compilation on another thread swallowed the warnings the
    caller's thread raised meanwhile, and broke its own `catch_warnings` or `pytest.warns`. The child
    imports this package from the caller's own `sys.path` (numba's cache is keyed by the source path,
    symbolic links included). Where no child can run or it fails (a frozen application, no interpreter,
    a cache it cannot write or one this process cannot read), the kernels are compiled on this thread,
    as before. A child stopped by Ctrl-C leaves torch in use; `compile_numba(wait=True)` compiles then.
    """
    global _warming
    _warming = True
    child = None
    if not getattr(sys, "frozen", False):  # a frozen app's sys.executable is the app itself
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
            child = subprocess.run([sys.executable, "-c", "from fluorotwin._kernels import fusion_numba; "
                                    "fusion_numba.warm_up()"], env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        except OSError:  # no interpreter to start
            child = None
    if child is not None and child.returncode in _INTERRUPTED:
        _warming = False  # no parallel build is on its way: later calls decide without waiting for one
        return
    warm_up()


def warm_up() -> None:
    """Compile (or load from the cache) every kernel, by running each once on a tiny problem with the
    argument types of real calls: 8^3 voxels seen by two 8 x 8 views (u = i + 1/2, v = j + 1/2, depth 1),
    all-positive logits. Sets `ready` once the serial kernels are usable, then compiles the parallel builds.
    """
    global _warming
    _warming = True
    m = torch.tensor([[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    m = torch.stack([m, m])
    flat, boxes, tiny, _ = ingest([np.ones((1, 8, 8), dtype=np.float32)] * 2, 1)
    problem = FusionProblem(
        shape=(8, 8, 8),
        n_views=2,
        n_prompts=1,
        device=torch.device("cpu"),
        pixel_from_index64=m,
        pixel_from_index32=m.float(),
        logits=[torch.from_numpy(flat[:64]).reshape(1, -1).T, torch.from_numpy(flat[64:]).reshape(1, -1).T],
        flat_logits=flat,
        positive_boxes=boxes,
        tiny=tiny,
        sizes=[(8, 8), (8, 8)],
        rule=RULE_PAPER,
        min_views=2,
        need=(0, 1, 1),
        err=torch.zeros(2, 3, dtype=torch.float64),
        max_bytes=2**30,
    )
    for voxels, values in fuse(problem, True, parallel=False):
        values()
        sample_views(voxels.numpy(), problem.shape, problem.pixel_from_index32.numpy(),
                     [flat[:64].reshape(8, 8), flat[64:].reshape(8, 8)])
        points = voxel_points(voxels.numpy(), problem.shape, np.eye(4))
        masked_moments(points, np.ones((2, points.shape[0]), dtype=np.bool_))
    # The deferred values' kernel, with `fuse`'s argument types, whether or not the tiny problem defers one.
    sizes = np.full(2, 8, np.int64)
    none = np.zeros(0, np.int64)
    _values_serial(none, np.zeros(0, np.float32), np.zeros(2, np.int64), np.zeros(1, np.int64),
                   np.array(problem.shape, dtype=np.int64), problem.pixel_from_index32.numpy(), flat,
                   np.array([0, 64], np.int64), sizes, sizes, 1)
    ready.set()
    # The parallel stages, for the same argument types: compiled, not run on the tiny problem (numba
    # starts its thread pool as it compiles or loads a parallel kernel, as on a first large call).
    builds = ((_ingest_serial, _ingest_parallel), (_cropped_tables_serial, _cropped_tables_parallel),
              (_classify_serial, _classify_parallel), (_fuse_voxels_serial, _fuse_voxels_parallel),
              (_values_serial, _values_parallel))
    for serial, parallel in builds:
        for signature in serial.signatures:
            parallel.compile(signature)
    _ready_parallel.set()


def _use_pool(parallel: bool | None, work: int, threshold: int) -> bool:
    """Whether a stage runs its parallel build: as `parallel` says, else when its `work` reaches
    `threshold`, unless a `warm_up` under way has not compiled the parallel builds yet (waiting for it
    would cost more than the serial build)."""
    if parallel is not None:
        return parallel
    return work >= threshold and (not _warming or _ready_parallel.is_set())


def _per_prompt_pool(parallel: bool | None, n_prompts: int, h: int, w: int) -> bool:
    """Whether a view's per-prompt pass (`_ingest`) shares prompts out on the pool."""
    return n_prompts > 1 and _use_pool(parallel, n_prompts * h * w, PARALLEL_MIN_PIXELS)


_pool_lock = threading.Lock()


def _launch(kernel: Callable, pool: bool, *args):
    """`kernel(*args)`; a parallel build (`pool`) one at a time unless numba's threading layer is OpenMP
    or TBB: its fallback layer, workqueue, aborts the process when two threads launch at once (the layer
    is known once a parallel build has run, so the first launches take the lock too)."""
    if not pool:
        return kernel(*args)
    try:
        safe = nb.threading_layer() in ("omp", "tbb")
    except ValueError:  # no parallel build has run yet
        safe = False
    if safe:
        return kernel(*args)
    with _pool_lock:
        return kernel(*args)


def fuse(
    problem: FusionProblem, hierarchical: bool, cell: int = CELL, parallel: bool | None = None
) -> list[tuple[torch.Tensor, Callable[[], torch.Tensor]]]:
    """Per prompt: (voxels (N,) int64 sorted flat indices, a function computing their values (N,)
    float32), CPU tensors. The voxel stage gives the values of the voxels of every cell it projects
    (cells with an unsettled prompt); those of cells it only lists (accepted for every prompt active
    there) are left to the function (`_values`), for callers that need them.

    `cell` is the side of the cells of the per-voxel stage; the dense method culls cells of 2 * `cell`.
    `parallel`: run the cropped tables, the classification, the voxel stage and the deferred values on
    numba's thread pool; by default each does when its work is large (`PARALLEL_MIN_PIXELS`
    pixel-prompt pairs, `PARALLEL_MIN_CELL_TESTS` cell-prompt-view triples, or `PARALLEL_MIN_VOXELS`
    voxel-prompt (or voxel-view) pairs to evaluate), unless a `warm_up` under way has not compiled the
    parallel kernels yet (without a warm-up, they are compiled here).
    """
    if not hierarchical:
        cell *= 2
    n, c_count = problem.n_views, problem.n_prompts
    shape = np.array(problem.shape, dtype=np.int64)
    nci, ncj, nck = (math.ceil(s / cell) for s in problem.shape)
    ncells = nci * ncj * nck
    hs = np.array([s[0] for s in problem.sizes], dtype=np.int64)
    ws = np.array([s[1] for s in problem.sizes], dtype=np.int64)
    need = np.array(problem.need, dtype=np.int64)
    # The logits of every view, planar (C, H, W), back to back, and per view and prompt the box of
    # positive pixels (pbox), both from `ingest` (`backproject._prepare` calls it for this backend).
    if problem.flat_logits is None or problem.positive_boxes is None or problem.tiny is None:
        raise ValueError("problem: the compiled backend needs the logits ingested by `ingest` (flat_logits, "
                         "positive_boxes, tiny)")
    logits = problem.flat_logits
    pbox = problem.positive_boxes
    lengths = [c_count * h * w for h, w in problem.sizes]
    l_off = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    # For the hierarchical bounds, the summed-area tables cropped to the boxes (offsets sat_off into the
    # flat strict / safe arrays).
    sat_off = np.zeros((n, c_count, 2), dtype=np.int64)
    if hierarchical:
        pool = n * c_count > 1 and _use_pool(parallel, sum(lengths), PARALLEL_MIN_PIXELS)
        sat_strict, sat_safe = _launch(
            _cropped_tables_parallel if pool else _cropped_tables_serial, pool, logits, l_off, hs, ws,
            SAFE_POSITIVE, pbox, bool(problem.tiny.any()), sat_off, nb.get_num_threads() if pool else 1
        )
    else:
        sat_strict = sat_safe = np.zeros(1, dtype=np.int32)
    # Per cell: status (C bytes), view-skip flags (n), active flag and CSR entry (9); per slab and prompt:
    # capacity, offset and count (24).
    problem.require_bytes(ncells * (c_count + n + 9) + nci * ncj * c_count * 8 + nci * c_count * 24,
                          "the per-cell bookkeeping")
    status = np.zeros(ncells * c_count, dtype=np.int8)  # REJECT where no block reaches
    skip = np.zeros(ncells * n, dtype=np.bool_)
    active = np.zeros(ncells, dtype=np.bool_)
    col_ptr = np.zeros(nci * ncj + 1, dtype=np.int64)
    active_ck = np.empty(ncells, dtype=np.int64)
    cap_columns = np.zeros(nci * ncj * c_count, dtype=np.int64)  # per (ci, cj, prompt)
    scene = (
        problem.pixel_from_index64.numpy(),
        problem.err.numpy(),
        hs,
        ws,
        sat_strict,
        sat_safe,
        sat_off,
        pbox,
        c_count,
        problem.rule,
        problem.min_views,
        need,
        hierarchical,
    )
    pool = _use_pool(parallel, ncells * c_count * n, PARALLEL_MIN_CELL_TESTS)
    _launch(_classify_parallel if pool else _classify_serial, pool, shape, cell, BLOCK if hierarchical else 1,
            scene, status, skip, active, cap_columns, nb.get_num_threads() if pool else 1)
    _active_cells(nci * ncj, nck, active, col_ptr, active_ck)
    cap = cap_columns.reshape(nci, ncj, c_count).sum(axis=1).reshape(-1)  # per (slab, prompt)
    # Output regions ordered by prompt, then slab: each prompt's kept voxels are its slabs' in order.
    cap_by_prompt = cap.reshape(nci, c_count).T.reshape(-1)
    out_off = np.zeros(nci * c_count, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(cap_by_prompt)[:-1]]).astype(np.int64)
    out_off[:] = starts.reshape(c_count, nci).T.reshape(-1)
    total = int(cap.sum())
    problem.require_bytes(12 * total, f"the result (up to {total} voxel-prompt pairs, 12 bytes each)")
    out_idx = np.empty(total, dtype=np.int64)
    out_val = np.empty(total, dtype=np.float32)
    counts = np.zeros(nci * c_count, dtype=np.int64)
    m32 = problem.pixel_from_index32.numpy()
    voxel_scene = (m32, logits, l_off, hs, ws, c_count, problem.rule, problem.min_views, need)
    pool = _use_pool(parallel, total, PARALLEL_MIN_VOXELS)
    # The largest slabs first (by the voxel-prompt pairs of their active cells): claimed one at a time,
    # the last one to finish is then a small one.
    slabs = np.argsort(-cap.reshape(nci, c_count).sum(axis=1), kind="stable") if pool else np.arange(nci)
    cells = (status, skip, col_ptr, active_ck)
    _launch(_fuse_voxels_parallel if pool else _fuse_voxels_serial, pool, shape, cell, voxel_scene, cells,
            (out_idx, out_val, out_off, counts), slabs, nb.get_num_threads() if pool else 1)
    kept_idx = np.empty(int(counts.sum()), dtype=np.int64)
    kept_val = np.empty(kept_idx.size, dtype=np.float32)
    starts = np.empty(c_count + 1, dtype=np.int64)
    deferred = np.empty(c_count, dtype=np.int64)
    _gather(out_idx, out_val, out_off, counts, nci, c_count, kept_idx, kept_val, starts, deferred)
    out = []
    computed: list[np.ndarray] = []  # every prompt's values, computed together when one is first asked for

    def every_value() -> np.ndarray:
        if not computed:
            pool = _use_pool(parallel, int(deferred.sum()) * n, PARALLEL_MIN_VOXELS)
            computed.append(_launch(_values_parallel if pool else _values_serial, pool, kept_idx, kept_val,
                                    starts, deferred, shape, m32, logits, l_off, hs, ws,
                                    nb.get_num_threads() if pool else 1))
        return computed[0]

    for c in range(c_count):
        voxels = kept_idx[starts[c] : starts[c + 1]]

        def values(c=c) -> torch.Tensor:
            if not deferred[c]:  # the voxel stage gave every value
                return torch.from_numpy(kept_val[starts[c] : starts[c + 1]])
            return torch.from_numpy(every_value()[starts[c] : starts[c + 1]])

        out.append((torch.from_numpy(voxels), values))
    return out

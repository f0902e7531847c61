"""Fused CPU ray casters of `fluorotwin.phantom.render`, compiled with numba (optional extra `fast`).

Each ray is set up, clipped and traced in one scalar loop, tile by tile (16 x 16 pixels, `TILE`), so
nothing of ray-set or sample-set size is allocated. The kernels release the GIL: the caller runs one
per thread, each on every n-th tile (`render` uses torch's thread count). Python threads rather than
numba's ``parallel=True`` halve the first compilation, which a newcomer's first DRR waits for (about
5 s on 2 cores, twice that under load); ``cache=True`` keeps the machine code for later sessions. The
arithmetic is the torch path's, in float64 positions and sums over float32 voxels:

* `drr_slices`: Joseph's sampler (the module docstring of `render`): the sum over the voxel-centre
  planes p of the ray's dominant index axis of the bilinear, zero-padded interpolant of plane p at the
  ray's crossing, times the step 1 / |v_dominant| mm; rays clipped to the index box [-1, n].
* `mask_rays`: the exact mask projection: per slab [p - 1/2, p + 1/2] of the dominant axis the (at
  most three) voxels the ray's piece crosses, stopping at the first mask voxel.

Volumes are passed flat with their element strides, so one compiled specialization serves every axis
order and every dominant axis (numba compiles each function once per argument types). fastmath stays
off: no reassociation of the sums.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _ray(ip, wp, u, v):  # pragma: no cover - compiled
    """Index velocity (mm^-1 of travel, |world direction| = 1) of the ray through pixel point (u, v)."""
    wx = wp[0, 0] * u + wp[0, 1] * v + wp[0, 2]
    wy = wp[1, 0] * u + wp[1, 1] * v + wp[1, 2]
    wz = wp[2, 0] * u + wp[2, 1] * v + wp[2, 2]
    inv = 1.0 / math.sqrt(wx * wx + wy * wy + wz * wz)
    vx = (ip[0, 0] * u + ip[0, 1] * v + ip[0, 2]) * inv
    vy = (ip[1, 0] * u + ip[1, 1] * v + ip[1, 2]) * inv
    vz = (ip[2, 0] * u + ip[2, 1] * v + ip[2, 2]) * inv
    return vx, vy, vz


@nb.njit(cache=True, nogil=True)
def _clip(s, vel, lo, hi):  # pragma: no cover - compiled
    """Slab method: (t_near >= 0, t_far) of the ray s + t vel in the box [lo, hi]; t_far <= t_near: a miss."""
    t_near, t_far = 0.0, math.inf
    for d in range(3):
        if vel[d] == 0.0:
            if s[d] < lo[d] or s[d] > hi[d]:
                return 0.0, -1.0
            continue
        t1 = (lo[d] - s[d]) / vel[d]
        t2 = (hi[d] - s[d]) / vel[d]
        t_near = max(t_near, min(t1, t2))
        t_far = min(t_far, max(t1, t2))
    return t_near, t_far


@nb.njit(cache=True, nogil=True)
def _dominant(vel):  # pragma: no cover - compiled
    ax, ay, az = abs(vel[0]), abs(vel[1]), abs(vel[2])
    if ax >= ay and ax >= az:
        return 0, 1, 2
    if ay >= az:
        return 1, 0, 2
    return 2, 0, 1


@nb.njit(cache=True, nogil=True)
def _sample(flat, n_a, n_b, st_d, st_a, st_b, p, x, y):  # pragma: no cover - compiled
    """Bilinear sample of plane p at in-plane index (x, y), zero outside the plane (any x, y)."""
    fx, fy = math.floor(x), math.floor(y)
    wa, wb = x - fx, y - fy
    base = p * st_d + fx * st_a + fy * st_b
    in_a0, in_a1 = 0 <= fx < n_a, 0 <= fx + 1 < n_a
    in_b0, in_b1 = 0 <= fy < n_b, 0 <= fy + 1 < n_b
    v00 = flat[base] if in_a0 and in_b0 else 0.0
    v01 = flat[base + st_b] if in_a0 and in_b1 else 0.0
    v10 = flat[base + st_a] if in_a1 and in_b0 else 0.0
    v11 = flat[base + st_a + st_b] if in_a1 and in_b1 else 0.0
    lo = v00 + wb * (v01 - v00)
    hi = v10 + wb * (v11 - v10)
    return lo + wa * (hi - lo)


@nb.njit(cache=True, nogil=True)
def _interior(x0, slope, n, p_lo, p_hi):  # pragma: no cover - compiled
    """A range [p0, p1] (maybe empty) of planes where 0 <= x0 + p slope < n - 1 (both neighbours in)."""
    if slope == 0.0:
        return (p_lo, p_hi) if 0.0 <= x0 < n - 1 else (p_hi + 1, p_hi)
    e0, e1 = -x0 / slope, (n - 1 - x0) / slope
    # A plane of margin on each side; the checks below make the range exact in floating point.
    p0 = max(p_lo, math.ceil(min(e0, e1)) + 1)
    p1 = min(p_hi, math.floor(max(e0, e1)) - 1)
    while p0 <= p1 and not 0.0 <= x0 + p0 * slope < n - 1:
        p0 += 1
    while p1 >= p0 and not 0.0 <= x0 + p1 * slope < n - 1:
        p1 -= 1
    return p0, p1


@nb.njit(cache=True, nogil=True, inline="always")
def _inner_sample(flat, st_d, st_a, st_b, p, x, y):  # pragma: no cover - compiled
    """Bilinear sample of plane p at (x, y) with all four neighbours inside the plane (x, y >= 0)."""
    ia, ib = int(x), int(y)  # truncation is the floor for x, y >= 0
    wa, wb = x - ia, y - ib
    base = p * st_d + ia * st_a + ib * st_b
    v00 = flat[base]
    v01 = flat[base + st_b]
    v10 = flat[base + st_a]
    v11 = flat[base + st_a + st_b]
    near = v00 + wb * (v01 - v00)
    far = v10 + wb * (v11 - v10)
    return near + wa * (far - near)


@nb.njit(cache=True, nogil=True)
def _planes(shape, lo, hi, s, vel, ipar, par, m):  # pragma: no cover - compiled
    """Set up ray m: its dominant axis (returned) and in ``ipar[m]`` (p_lo, p_hi, q0, q1), ``par[m]``
    (a0, b0, slope_a, slope_b, |v_d|): planes p_lo..p_hi, of which q0..q1 have all four neighbours
    inside the plane (the branch-free sampler); the in-plane point of plane p is a0 + p slope_a,
    b0 + p slope_b. A ray that misses gets p_hi < p_lo.
    """
    d, a, b = _dominant(vel)
    ipar[m, 0], ipar[m, 1] = 0, -1
    t_near, t_far = _clip(s, vel, lo, hi)
    if t_far <= t_near:
        return d
    p_enter = s[d] + t_near * vel[d]
    p_exit = s[d] + t_far * vel[d]
    p_lo = max(0, min(shape[d] - 1, math.ceil(min(p_enter, p_exit))))
    p_hi = max(0, min(shape[d] - 1, math.floor(max(p_enter, p_exit))))
    slope_a, slope_b = vel[a] / vel[d], vel[b] / vel[d]
    a0, b0 = s[a] - s[d] * slope_a, s[b] - s[d] * slope_b
    ia0, ia1 = _interior(a0, slope_a, shape[a], p_lo, p_hi)
    ib0, ib1 = _interior(b0, slope_b, shape[b], p_lo, p_hi)
    ipar[m, 0], ipar[m, 1], ipar[m, 2], ipar[m, 3] = p_lo, p_hi, max(ia0, ib0), min(ia1, ib1)
    par[m, 0], par[m, 1], par[m, 2], par[m, 3], par[m, 4] = a0, b0, slope_a, slope_b, abs(vel[d])
    return d


@nb.njit(cache=True, nogil=True)
def _line_integral(flat, shape, strides, lo, hi, s, vel, ipar, par):  # pragma: no cover - compiled
    """Joseph's line integral of one ray (``ipar``, ``par``: (1, 4) and (1, 6) scratch)."""
    d = _planes(shape, lo, hi, s, vel, ipar, par, 0)
    p_lo, p_hi, q0, q1 = ipar[0, 0], ipar[0, 1], ipar[0, 2], ipar[0, 3]
    if p_hi < p_lo:
        return 0.0
    a0, b0, slope_a, slope_b = par[0, 0], par[0, 1], par[0, 2], par[0, 3]
    a, b = (1, 2) if d == 0 else ((0, 2) if d == 1 else (0, 1))
    n_a, n_b = shape[a], shape[b]
    st_d, st_a, st_b = strides[d], strides[a], strides[b]
    if q1 < q0:
        q0, q1 = p_hi + 1, p_hi
    total = 0.0
    for p in range(p_lo, q0):
        total += _sample(flat, n_a, n_b, st_d, st_a, st_b, p, a0 + p * slope_a, b0 + p * slope_b)
    for p in range(q0, q1 + 1):
        total += _inner_sample(flat, st_d, st_a, st_b, p, a0 + p * slope_a, b0 + p * slope_b)
    for p in range(max(q1 + 1, p_lo), p_hi + 1):
        total += _sample(flat, n_a, n_b, st_d, st_a, st_b, p, a0 + p * slope_a, b0 + p * slope_b)
    return total / par[0, 4]


#: Pixels per side of the image tiles that threads share out. Neighbouring rays read nearly the same
#: voxels: a 16 x 16 tile of a 256^2 view of a 512 x 512 x 133 CT reads about 1 MB, so a tile's rays
#: share the core's cache where image rows (7 MB) would go to memory each time.
TILE = 16


def n_tiles(out: np.ndarray) -> int:
    """The number of `TILE` x `TILE` tiles of an image (row-major: tile t is at row t // tiles per row)."""
    rows, cols = out.shape
    return ((rows + TILE - 1) // TILE) * ((cols + TILE - 1) // TILE)


@nb.njit(cache=True, nogil=True)
def _tile_planes(flat, shape, strides, lo, hi, s, ip, wp, r0, c0, tr, tc, out, par, ipar):  # pragma: no cover
    """The rays of one tile (one per pixel) traced plane by plane: `_line_integral` of each, same sums.

    Taking all the tile's rays at one plane before the next keeps the few cache lines that plane's
    samples read in L1 for all of them, where ray after ray would fetch each line once per ray. Needs
    one dominant axis for the whole tile: returns False (nothing written) otherwise.
    """
    rows, cols = out.shape
    vel = np.empty(3)
    n, axis = 0, -1
    for r in range(tr, min(rows, tr + TILE)):
        for c in range(tc, min(cols, tc + TILE)):
            vel[0], vel[1], vel[2] = _ray(ip, wp, c0 + c + 0.5, r0 + r + 0.5)
            d = _planes(shape, lo, hi, s, vel, ipar, par, n)
            if axis == -1:
                axis = d
            elif d != axis:
                return False
            par[n, 5] = 0.0
            n += 1
    d = axis
    a, b = (1, 2) if d == 0 else ((0, 2) if d == 1 else (0, 1))
    n_a, n_b = shape[a], shape[b]
    st_d, st_a, st_b = strides[d], strides[a], strides[b]
    p_first, p_last = shape[d], -1
    for m in range(n):
        if ipar[m, 1] >= ipar[m, 0]:
            p_first, p_last = min(p_first, ipar[m, 0]), max(p_last, ipar[m, 1])
    for p in range(p_first, p_last + 1):
        for m in range(n):
            if p < ipar[m, 0] or p > ipar[m, 1]:
                continue
            x = par[m, 0] + p * par[m, 2]
            y = par[m, 1] + p * par[m, 3]
            if ipar[m, 2] <= p <= ipar[m, 3]:
                par[m, 5] += _inner_sample(flat, st_d, st_a, st_b, p, x, y)
            else:
                par[m, 5] += _sample(flat, n_a, n_b, st_d, st_a, st_b, p, x, y)
    m = 0
    for r in range(tr, min(rows, tr + TILE)):
        for c in range(tc, min(cols, tc + TILE)):
            out[r, c] = par[m, 5] / par[m, 4] if ipar[m, 1] >= ipar[m, 0] else 0.0
            m += 1
    return True


@nb.njit(cache=True, nogil=True)
def drr_slices(flat, shape, strides, source, ip, wp, r0, c0, out, supersample, first,
               every):  # pragma: no cover - compiled
    """Fill ``out[r, c]`` with the mean line integral of the s x s rays of pixel (r0 + r, c0 + c).

    Only the tiles ``first, first + every, ...`` (of `n_tiles`) are computed: one call per thread.

    ``flat``: float32 voxels with element ``strides`` (i, j, k) and ``shape``; ``source``: (3,) index
    position of the source; ``ip`` = index_from_world[:3, :3] @ R^T K^-1 and ``wp`` = R^T K^-1, so
    that pixel point (u, v) has world direction wp (u, v, 1) and index velocity ip (u, v, 1) / |that|.
    """
    rows, cols = out.shape
    ss = supersample * supersample
    # Outside the index box [-1, n] every bilinear neighbour is zero padding.
    lo = np.full(3, -1.0)
    hi = np.empty(3)
    for d in range(3):
        hi[d] = shape[d]
    tiles_c = (cols + TILE - 1) // TILE
    vel = np.empty(3)
    par = np.empty((TILE * TILE, 6))
    ipar = np.empty((TILE * TILE, 4), dtype=np.int64)
    for tile in range(first, ((rows + TILE - 1) // TILE) * tiles_c, every):
        tr, tc = (tile // tiles_c) * TILE, (tile % tiles_c) * TILE
        if supersample == 1 and _tile_planes(flat, shape, strides, lo, hi, source, ip, wp, r0, c0, tr, tc,
                                             out, par, ipar):
            continue
        for r in range(tr, min(rows, tr + TILE)):
            for c in range(tc, min(cols, tc + TILE)):
                acc = 0.0
                for q in range(ss):
                    u = c0 + c + ((q % supersample) + 0.5) / supersample
                    v = r0 + r + ((q // supersample) + 0.5) / supersample
                    vel[0], vel[1], vel[2] = _ray(ip, wp, u, v)
                    acc += _line_integral(flat, shape, strides, lo, hi, source, vel, ipar, par)
                out[r, c] = acc / ss


@nb.njit(cache=True, nogil=True, inline="always")
def _set(flat, plane, st_a, st_b, ca, cb, lo_a, hi_a, lo_b, hi_b):  # pragma: no cover - compiled
    """Whether in-plane voxel (ca, cb) of a plane (flat offset `plane`) lies in the bounds and is set."""
    return lo_a <= ca <= hi_a and lo_b <= cb <= hi_b and flat[plane + ca * st_a + cb * st_b] != 0


@nb.njit(cache=True, nogil=True)
def _meets_mask(flat, strides, lo, hi, box_lo, box_hi, s, vel):  # pragma: no cover - compiled
    t_near, t_far = _clip(s, vel, box_lo, box_hi)
    if t_far <= t_near:
        return False
    d, a, b = _dominant(vel)
    st_d, st_a, st_b = strides[d], strides[a], strides[b]
    lo_a, hi_a, lo_b, hi_b = lo[a], hi[a], lo[b], hi[b]
    # The chord in the box, parametrized by the dominant index q: in-plane point s + (q - s_d) slope.
    q_lo = min(s[d] + t_near * vel[d], s[d] + t_far * vel[d])
    q_hi = max(s[d] + t_near * vel[d], s[d] + t_far * vel[d])
    slope_a, slope_b = vel[a] / vel[d], vel[b] / vel[d]
    a0, b0 = s[a] - s[d] * slope_a, s[b] - s[d] * slope_b
    p_lo = max(lo[d], min(hi[d], math.floor(q_lo + 0.5)))
    p_hi = max(lo[d], min(hi[d], math.floor(q_hi + 0.5)))
    # The ray's piece in slab [p - 1/2, p + 1/2] runs from the previous piece's end to q_end; within a
    # slab it moves less than one voxel in-plane, so it meets the voxels of its two ends' cells and,
    # when those are diagonal neighbours, the one on the side of their shared edge that it passes.
    ea, eb = a0 + q_lo * slope_a, b0 + q_lo * slope_b
    ia, ib = math.floor(ea + 0.5), math.floor(eb + 0.5)
    for p in range(p_lo, p_hi + 1):
        q_end = min(p + 0.5, q_hi)
        if q_end <= max(p - 0.5, q_lo):
            continue
        xa, xb = a0 + q_end * slope_a, b0 + q_end * slope_b
        oa, ob = math.floor(xa + 0.5), math.floor(xb + 0.5)
        plane = p * st_d
        if _set(flat, plane, st_a, st_b, ia, ib, lo_a, hi_a, lo_b, hi_b):
            return True
        if oa != ia or ob != ib:
            if _set(flat, plane, st_a, st_b, oa, ob, lo_a, hi_a, lo_b, hi_b):
                return True
            if oa != ia and ob != ib:
                # Diagonal neighbours: the ray crosses the a-boundary first (into (oa, ib)) or the
                # b-boundary first (into (ia, ob)); compare where along the piece the two crossings lie.
                cross_a = (0.5 * (ia + oa) - ea) / (xa - ea)
                cross_b = (0.5 * (ib + ob) - eb) / (xb - eb)
                ma, mb = (oa, ib) if cross_a < cross_b else (ia, ob)
                if _set(flat, plane, st_a, st_b, ma, mb, lo_a, hi_a, lo_b, hi_b):
                    return True
        ea, eb, ia, ib = xa, xb, oa, ob
    return False


@nb.njit(cache=True, nogil=True)
def mask_rays(flat, strides, lo, hi, source, ip, wp, r0, c0, out, first,
              every):  # pragma: no cover - compiled
    """Set ``out[r, c]`` when the ray of pixel centre (r0 + r, c0 + c) crosses a set voxel.

    ``flat``: uint8 mask voxels (strides as in `drr_slices`); ``lo``, ``hi``: (3,) int64 index
    bounds of the set voxels (inclusive), the only voxels read; tiles as in `drr_slices`.
    """
    rows, cols = out.shape
    box_lo = lo - 0.5
    box_hi = hi + 0.5
    tiles_c = (cols + TILE - 1) // TILE
    vel = np.empty(3)
    for tile in range(first, ((rows + TILE - 1) // TILE) * tiles_c, every):
        tr, tc = (tile // tiles_c) * TILE, (tile % tiles_c) * TILE
        for r in range(tr, min(rows, tr + TILE)):
            for c in range(tc, min(cols, tc + TILE)):
                vel[0], vel[1], vel[2] = _ray(ip, wp, c0 + c + 0.5, r0 + r + 0.5)
                out[r, c] = _meets_mask(flat, strides, lo, hi, box_lo, box_hi, source, vel)

"""Fused CPU ray casters of `fluorotwin.phantom.render`, compiled with numba (optional extra `fast`).

Rays are set up, clipped and traced in scalar loops, tile by tile (`TILE` x `TILE` pixels for masks;
for DRRs `TILE_PIXELS` pixels shaped per view by `tile_shape`), so nothing of ray-set or sample-set
size is allocated. The kernels release the GIL: the caller runs one per
thread, each on every n-th tile (`render` uses torch's thread count). A pixel's value depends only on
its own rays, not on the tile or thread that traced them, so images are bit-identical for any thread
count. Python threads rather than numba's ``parallel=True`` halve the first compilation, which a
newcomer's first DRR waits for; ``cache=True`` keeps the machine code for later sessions. Each kernel
has one specialization (argument types).

* `drr_slices`: Joseph's sampler (the module docstring of `render`): the sum over the voxel-centre
  planes p of the ray's dominant index axis of the bilinear, zero-padded interpolant of plane p at the
  ray's crossing, times the step 1 / |v_dominant| mm; rays clipped to the index box [-1, n], then to
  the first and last `BLOCK`-plane run where a ray of their tile can read a non-zero voxel
  (empty-space skipping: the planes cut off would add exact zeros, so the sums are unchanged). Block
  occupancy is found on first use, a block at a time, so a volume with no empty blocks costs a
  voxel's read per block.
* `mask_summary` and `mask_rays`: the exact mask projection: per slab [p - 1/2, p + 1/2] of the
  dominant axis the (at most three) voxels the ray's piece crosses, stopping at the first mask voxel;
  runs of `BLOCK` slabs whose blocks hold no mask voxel are stepped over.

Arithmetic: ray set-up and sums in float64; in-plane positions of the unchecked sampler in 32.32 fixed
point, re-anchored every `PLANES` planes; bilinear weights and interpolation of the float32 voxels in
float32 (the torch path's ``grid_sample`` works in float32 throughout). Volumes are passed flat with
their element strides, so one specialization serves every axis order and every dominant axis.
fastmath stays off: no reassociation of the sums.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: Pixels per side of the mask kernel's tiles, which threads share out. Neighbouring rays read nearly
#: the same voxels: a 16 x 16 tile of a 256^2 view of a 512 x 512 x 133 CT reads about 1 MB, so a
#: tile's rays share the core's cache where image rows (7 MB) would go to memory each time.
TILE = 16
#: Pixels of a DRR tile, shaped per view (`tile_shape`) so that its rays share cache lines: 256 x 4
#: pixels of an AP view of that CT read about a quarter of the lines per ray that 16 x 16 do, and the
#: DRR takes about 30% less time (docs/benchmarks.md).
TILE_PIXELS = 1024
#: Planes a tile's rays are traced through before the next planes: each ray runs a tight loop over
#: them while the lines they read stay in cache for its neighbours, and a ray's set-up per run
#: (fixed-point start and steps) is paid once per 64 samples.
PLANES = 64
#: Edge (voxels) of the occupancy blocks that empty-space skipping tests: 8^3 float32 voxels are 2 KB,
#: cheap to scan once per call, and a ray through air steps 8 planes per test.
BLOCK = 8
#: Occupancy of a block, filled on first use (`_footprint_nonzero`).
_UNKNOWN, _EMPTY, _OCCUPIED = 0, 1, 2
#: Voxels of slack in the tests that decide which samples are inside the volume or in empty blocks:
#: the decisions stay on the safe side whatever rounding the positions they reason about carry.
_MARGIN = 1e-6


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


@nb.njit(cache=True, nogil=True, inline="always")
def _others(d):  # pragma: no cover - compiled
    """The in-plane axes (a, b) of dominant axis d, in index order."""
    return (1, 2) if d == 0 else ((0, 2) if d == 1 else (0, 1))


@nb.njit(cache=True, nogil=True)
def _sample(flat, n_a, n_b, st_d, st_a, st_b, p, x, y):  # pragma: no cover - compiled
    """Bilinear sample of plane p at in-plane index (x, y), zero outside the plane (any x, y)."""
    fx, fy = math.floor(x), math.floor(y)
    wa, wb = np.float32(x - fx), np.float32(y - fy)
    base = p * st_d + fx * st_a + fy * st_b
    in_a0, in_a1 = 0 <= fx < n_a, 0 <= fx + 1 < n_a
    in_b0, in_b1 = 0 <= fy < n_b, 0 <= fy + 1 < n_b
    zero = np.float32(0.0)
    v00 = flat[base] if in_a0 and in_b0 else zero
    v01 = flat[base + st_b] if in_a0 and in_b1 else zero
    v10 = flat[base + st_a] if in_a1 and in_b0 else zero
    v11 = flat[base + st_a + st_b] if in_a1 and in_b1 else zero
    near = v00 + wb * (v01 - v00)
    far = v10 + wb * (v11 - v10)
    return near + wa * (far - near)


@nb.njit(cache=True, nogil=True)
def _interior(x0, slope, n, p_lo, p_hi):  # pragma: no cover - compiled
    """A range [p0, p1] (maybe empty) of planes where both neighbours of x0 + p slope are in [0, n - 1].

    `_MARGIN` inside, so that the unchecked sampler of `_trace` never reads outside the plane.
    """
    x_lo, x_hi = _MARGIN, n - 1 - _MARGIN
    if slope == 0.0:
        return (p_lo, p_hi) if x_lo <= x0 < x_hi else (p_hi + 1, p_hi)
    e0, e1 = (x_lo - x0) / slope, (x_hi - x0) / slope
    # A plane of margin on each side; the checks below make the range exact in floating point.
    p0 = max(p_lo, math.ceil(min(e0, e1)) + 1)
    p1 = min(p_hi, math.floor(max(e0, e1)) - 1)
    while p0 <= p1 and not x_lo <= x0 + p0 * slope < x_hi:
        p0 += 1
    while p1 >= p0 and not x_lo <= x0 + p1 * slope < x_hi:
        p1 -= 1
    return p0, p1


# ------------------------------------------------------------------------------------------ occupancy
@nb.njit(cache=True, nogil=True)
def _block_nonzero(flat, shape, strides, d, a, b, big_p, big_a, big_b):  # pragma: no cover - compiled
    """Whether block (big_p, big_a, big_b) of axes (d, a, b) holds a non-zero (or NaN) voxel.

    Read in (i, j, k) order, the volume's memory order (`render._flat`), one k-row at a time.
    """
    bi = big_p if d == 0 else (big_a if a == 0 else big_b)
    bj = big_p if d == 1 else (big_a if a == 1 else big_b)
    bk = big_p if d == 2 else (big_a if a == 2 else big_b)
    k0, k1 = bk * BLOCK, min(shape[2], bk * BLOCK + BLOCK)
    for i in range(bi * BLOCK, min(shape[0], bi * BLOCK + BLOCK)):
        for j in range(bj * BLOCK, min(shape[1], bj * BLOCK + BLOCK)):
            row = i * strides[0] + j * strides[1]
            nonzero = False
            for k in range(k0, k1):
                nonzero |= flat[row + k * strides[2]] != 0
            if nonzero:
                return True
    return False


@nb.njit(cache=True, nogil=True, inline="always")
def _blocks(x0, x1, v_lo, v_hi, reach):  # pragma: no cover - compiled
    """Blocks (first, last) of the in-plane voxels floor(x) .. floor(x) + reach for x between x0 and x1,
    clamped to [v_lo, v_hi]; last < first when none is inside."""
    c0 = max(v_lo, math.floor(min(x0, x1) - _MARGIN))
    c1 = min(v_hi, math.floor(max(x0, x1) + _MARGIN) + reach)
    if c1 < c0:
        return 0, -1
    return c0 // BLOCK, c1 // BLOCK


@nb.njit(cache=True, nogil=True)
def _footprint_nonzero(flat, shape, strides, occ, ost, d, par, corners, p0, p1):  # pragma: no cover
    """Whether a bilinear sample of a ray of the tile with corner rays ``corners`` (indices into
    ``par``, as `_setup` fills it) on planes p0..p1 (one block of planes) can read a non-zero voxel.

    The rays of a tile with one dominant axis d, v_d of one sign, cross plane p inside the convex hull
    of its corner rays' crossings: the crossing s + (p - s_d) v / v_d is a projective function of the
    pixel point (u, v) whose denominator v_d keeps its sign on the tile. ``occ`` (flat, element
    strides ``ost`` over the (i, j, k) blocks) remembers each block's `_block_nonzero` once tested.
    """
    a, b = _others(d)
    lo_a, hi_a, lo_b, hi_b = math.inf, -math.inf, math.inf, -math.inf
    for m in corners:
        for p in (p0, p1):
            x, y = par[m, 0] + p * par[m, 2], par[m, 1] + p * par[m, 3]
            lo_a, hi_a, lo_b, hi_b = min(lo_a, x), max(hi_a, x), min(lo_b, y), max(hi_b, y)
    first_a, last_a = _blocks(lo_a, hi_a, 0, shape[a] - 1, 1)
    first_b, last_b = _blocks(lo_b, hi_b, 0, shape[b] - 1, 1)
    big_p = p0 // BLOCK
    for big_a in range(first_a, last_a + 1):
        for big_b in range(first_b, last_b + 1):
            at = big_p * ost[d] + big_a * ost[a] + big_b * ost[b]
            if occ[at] == _UNKNOWN:
                occupied = _block_nonzero(flat, shape, strides, d, a, b, big_p, big_a, big_b)
                occ[at] = _OCCUPIED if occupied else _EMPTY
            if occ[at] == _OCCUPIED:
                return True
    return False


# ---------------------------------------------------------------------------------------------- DRR
@nb.njit(cache=True, nogil=True)
def _setup(shape, lo, hi, s, vel, ipar, par, m):  # pragma: no cover - compiled
    """Set up ray m: in ``ipar[m]`` (p_lo, p_hi, -, -, d), in ``par[m]`` (a0, b0, slope_a, slope_b,
    v_d): dominant axis d and planes p_lo..p_hi in the index box [lo, hi] (p_hi < p_lo: a miss); the
    in-plane point of plane p is (a0 + p slope_a, b0 + p slope_b), also for a ray that misses.
    """
    d, a, b = _dominant(vel)
    slope_a, slope_b = vel[a] / vel[d], vel[b] / vel[d]
    par[m, 0], par[m, 1] = s[a] - s[d] * slope_a, s[b] - s[d] * slope_b
    par[m, 2], par[m, 3], par[m, 4] = slope_a, slope_b, vel[d]
    ipar[m, 0], ipar[m, 1], ipar[m, 4] = 0, -1, d
    t_near, t_far = _clip(s, vel, lo, hi)
    if t_far <= t_near:
        return
    p_enter = s[d] + t_near * vel[d]
    p_exit = s[d] + t_far * vel[d]
    ipar[m, 0] = max(0, min(shape[d] - 1, math.ceil(min(p_enter, p_exit))))
    ipar[m, 1] = max(0, min(shape[d] - 1, math.floor(max(p_enter, p_exit))))


@nb.njit(cache=True, nogil=True)
def _trim(flat, shape, strides, occ, ost, ipar, par, n, corners):  # pragma: no cover - compiled
    """Cut the planes of the tile's n rays (`_setup`) to the first and last blocks of planes where one
    can read a non-zero voxel, and set their unchecked planes q0..q1 in ``ipar[m, 2:4]`` (all four
    neighbours inside the plane). Returns the tile's planes (first, last); last < first: none.
    """
    p_first, p_last = max(shape[0], shape[1], shape[2]), -1
    for m in range(n):
        if ipar[m, 1] >= ipar[m, 0]:
            p_first, p_last = min(p_first, ipar[m, 0]), max(p_last, ipar[m, 1])
    d = ipar[0, 4]
    uniform = True
    for m in range(n):
        uniform = uniform and ipar[m, 4] == d
    for m in corners:
        uniform = uniform and (par[m, 4] > 0) == (par[0, 4] > 0)
    if uniform:
        while p_first <= p_last:
            end = min(p_last, (p_first // BLOCK) * BLOCK + BLOCK - 1)
            if _footprint_nonzero(flat, shape, strides, occ, ost, d, par, corners, p_first, end):
                break
            p_first = end + 1
        while p_last >= p_first:
            start = max(p_first, (p_last // BLOCK) * BLOCK)
            if _footprint_nonzero(flat, shape, strides, occ, ost, d, par, corners, start, p_last):
                break
            p_last = start - 1
    for m in range(n):
        p_lo, p_hi = max(p_first, ipar[m, 0]), min(p_last, ipar[m, 1])
        if p_hi < p_lo:
            ipar[m, 0], ipar[m, 1] = 0, -1
            continue
        a, b = _others(ipar[m, 4])
        ia0, ia1 = _interior(par[m, 0], par[m, 2], shape[a], p_lo, p_hi)
        ib0, ib1 = _interior(par[m, 1], par[m, 3], shape[b], p_lo, p_hi)
        q0, q1 = max(ia0, ib0), min(ia1, ib1)
        if q1 < q0:
            q0, q1 = p_hi + 1, p_hi
        ipar[m, 0], ipar[m, 1], ipar[m, 2], ipar[m, 3] = p_lo, p_hi, q0, q1
    return p_first, p_last


#: Fixed point of the unchecked sampler: in-plane positions in units of 2^-32 voxel (int64), so that
#: a step is one integer addition and a voxel index one shift (where float64 positions cost three
#: conversions per axis and sample); over a `PLANES` run they stay within 1e-8 voxel of the float64
#: ones, far inside `_MARGIN`.
_FIXED_ONE = 2.0**32
_FIXED_FRACTION = (1 << 32) - 1
_FIXED_WEIGHT = np.float32(2.0**-32)


@nb.njit(cache=True, nogil=True, inline="always")
def _trace(flat, shape, strides, ipar, par, m, k0, k1, total):  # pragma: no cover - compiled
    """``total`` plus the samples of ray m (`_setup`, `_trim`) on planes k0..k1, in plane order."""
    p_lo, p_hi = max(k0, ipar[m, 0]), min(k1, ipar[m, 1])
    q0, q1 = ipar[m, 2], ipar[m, 3]
    d = ipar[m, 4]
    a, b = _others(d)
    n_a, n_b = shape[a], shape[b]
    st_d, st_a, st_b = strides[d], strides[a], strides[b]
    a0, b0, slope_a, slope_b = par[m, 0], par[m, 1], par[m, 2], par[m, 3]
    for p in range(p_lo, min(p_hi, q0 - 1) + 1):
        total += _sample(flat, n_a, n_b, st_d, st_a, st_b, p, a0 + p * slope_a, b0 + p * slope_b)
    i0, i1 = max(p_lo, q0), min(p_hi, q1)
    if i0 <= i1:
        # All four neighbours inside the plane: no bounds tests, and unsigned offsets spare numba's
        # negative-index handling.
        off_a, off_b = np.uint64(st_a), np.uint64(st_b)
        off_ab = off_a + off_b
        # Stepped from plane k0, a multiple of PLANES, whichever plane the ray's range starts at: a
        # ray's samples do not depend on the tile it is traced with.
        step_a = np.int64(math.floor(slope_a * _FIXED_ONE + 0.5))
        step_b = np.int64(math.floor(slope_b * _FIXED_ONE + 0.5))
        fa = np.int64(math.floor((a0 + k0 * slope_a) * _FIXED_ONE)) + (i0 - k0) * step_a
        fb = np.int64(math.floor((b0 + k0 * slope_b) * _FIXED_ONE)) + (i0 - k0) * step_b
        plane = i0 * st_d
        for _ in range(i0, i1 + 1):
            wa = np.float32(fa & _FIXED_FRACTION) * _FIXED_WEIGHT
            wb = np.float32(fb & _FIXED_FRACTION) * _FIXED_WEIGHT
            base = np.uint64(plane + (fa >> 32) * st_a + (fb >> 32) * st_b)
            v00, v01, v10, v11 = flat[base], flat[base + off_b], flat[base + off_a], flat[base + off_ab]
            near = v00 + wb * (v01 - v00)
            far = v10 + wb * (v11 - v10)
            total += near + wa * (far - near)
            fa += step_a
            fb += step_b
            plane += st_d
    for p in range(max(p_lo, q1 + 1), p_hi + 1):
        total += _sample(flat, n_a, n_b, st_d, st_a, st_b, p, a0 + p * slope_a, b0 + p * slope_b)
    return total


def n_tiles(out: np.ndarray, tile: tuple[int, int] = (TILE, TILE)) -> int:
    """The number of (rows, cols) tiles of an image (row-major: tile t is at row t // tiles per row)."""
    rows, cols = out.shape
    return ((rows + tile[0] - 1) // tile[0]) * ((cols + tile[1] - 1) // tile[1])


def tile_shape(shape: np.ndarray, strides: np.ndarray, source: np.ndarray, ip: np.ndarray,
               rows: slice, cols: slice) -> tuple[int, int]:
    """The (rows, cols) of `TILE_PIXELS`-pixel DRR tiles whose rays read the fewest cache lines per ray.

    At the window's centre pixel, per pixel step along u and v, how far the ray's crossing of the middle
    plane of its dominant axis moves along the two in-plane index axes (``ip``, ``source`` as in
    `drr_slices`). A tile of R x C pixels then spans e = |x_u| C + |x_v| R voxels along an in-plane
    axis; its rays read about (e / 16 + 1) lines per plane along an axis of unit stride (16 float32 per
    64-byte line) and (e + 1) along another, the product of the two in all. A tile longer along the
    volume's contiguous axis shares lines between more rays (C-arm image rows usually run along a CT's
    slices). The choice changes where tiles fall, not a pixel's value.

    Parameters
    ----------
    shape, strides : (3,) int64, the volume's (`render._flat`); source : (3,) float64 index position;
    ip : (3, 3) float64 index velocity of pixel points; rows, cols : the image window (pixel slices).
    """
    n_rows, n_cols = rows.stop - rows.start, cols.stop - cols.start
    u = cols.start + 0.5 * n_cols
    v = rows.start + 0.5 * n_rows
    points = np.array([[u, v, 1.0], [u + 1.0, v, 1.0], [u, v + 1.0, 1.0]])
    vel = points @ ip.T
    d = int(np.argmax(np.abs(vel[0])))
    side = math.isqrt(TILE_PIXELS)
    if not np.all(vel[:, d] != 0):
        return side, side
    plane = 0.5 * (shape[d] - 1)
    crossing = source + (plane - source[d]) * vel / vel[:, d : d + 1]
    steps = np.abs(crossing[1:] - crossing[0])  # (du, dv) x index axes
    best, best_cost = (side, side), math.inf
    for k in range(int(math.log2(TILE_PIXELS)) + 1):
        tile_r, tile_c = min(2**k, n_rows), min(TILE_PIXELS // 2**k, n_cols)
        lines = 1.0
        for axis in range(3):
            if axis != d:
                extent = steps[0, axis] * tile_c + steps[1, axis] * tile_r
                lines *= (extent / 16.0 if strides[axis] == 1 else extent) + 1.0
        cost = lines / (tile_r * tile_c)
        if cost < best_cost - 1e-12:
            best, best_cost = (2**k, TILE_PIXELS // 2**k), cost
    return best


def n_blocks(shape) -> int:
    """The number of `BLOCK`^3 blocks of a volume of this shape (in (i, j, k) order, k fastest)."""
    return math.prod((int(n) + BLOCK - 1) // BLOCK for n in shape)


@nb.njit(cache=True, nogil=True)
def drr_slices(flat, shape, strides, occ, source, ip, wp, r0, c0, out, supersample, tile_rows, tile_cols,
               first, every):  # pragma: no cover - compiled
    """Fill ``out[r, c]`` with the mean line integral of the s x s rays of pixel (r0 + r, c0 + c).

    The image is cut in tiles of ``tile_rows`` x ``tile_cols`` pixels (`tile_shape`); only the tiles
    ``first, first + every, ...`` (of `n_tiles`) are computed: one call per thread.
    ``occ``: (`n_blocks`,) uint8 zeros, shared by the calls: the blocks' occupancy, filled as tiles
    first test them. Two threads reaching a block at once may both scan it; they store the same value,
    and a pixel's value does not depend on which blocks were known when its tile was traced.

    ``flat``: float32 voxels with element ``strides`` (i, j, k) and ``shape``; ``source``: (3,) index
    position of the source; ``ip`` = index_from_world[:3, :3] @ R^T K^-1 and ``wp`` = R^T K^-1, so
    that pixel point (u, v) has world direction wp (u, v, 1) and index velocity ip (u, v, 1) / |that|.
    A tile's rays are traced `PLANES` planes at a time, each ray's samples summed in plane order.
    """
    rows, cols = out.shape
    ss = supersample * supersample
    # Outside the index box [-1, n] every bilinear neighbour is zero padding.
    lo = np.full(3, -1.0)
    hi = np.empty(3)
    for d in range(3):
        hi[d] = shape[d]
    blocks_j, blocks_k = (shape[1] + BLOCK - 1) // BLOCK, (shape[2] + BLOCK - 1) // BLOCK
    ost = np.array([blocks_j * blocks_k, blocks_k, 1], dtype=np.int64)
    tiles_c = (cols + tile_cols - 1) // tile_cols
    vel = np.empty(3)
    rays = tile_rows * tile_cols * ss
    par = np.empty((rays, 5))
    ipar = np.empty((rays, 5), dtype=np.int64)
    acc = np.empty(rays)
    corners = np.empty(4, dtype=np.int64)
    for tile in range(first, ((rows + tile_rows - 1) // tile_rows) * tiles_c, every):
        tr, tc = (tile // tiles_c) * tile_rows, (tile % tiles_c) * tile_cols
        n_r, n_c = min(rows, tr + tile_rows) - tr, min(cols, tc + tile_cols) - tc
        n = 0
        for r in range(tr, tr + n_r):
            for c in range(tc, tc + n_c):
                for q in range(ss):
                    u = c0 + c + ((q % supersample) + 0.5) / supersample
                    v = r0 + r + ((q // supersample) + 0.5) / supersample
                    vel[0], vel[1], vel[2] = _ray(ip, wp, u, v)
                    _setup(shape, lo, hi, source, vel, ipar, par, n)
                    acc[n] = 0.0
                    n += 1
        # The rays of the tile's corner sub-pixels (rays are ordered by row, column, sub-pixel row, column).
        corners[0], corners[1] = 0, (n_c - 1) * ss + supersample - 1
        corners[2], corners[3] = (n_r - 1) * n_c * ss + ss - supersample, n - 1
        p_first, p_last = _trim(flat, shape, strides, occ, ost, ipar, par, n, corners)
        for k0 in range(p_first - p_first % PLANES, p_last + 1, PLANES):
            for m in range(n):
                if ipar[m, 0] <= k0 + PLANES - 1 and ipar[m, 1] >= k0:
                    acc[m] = _trace(flat, shape, strides, ipar, par, m, k0, k0 + PLANES - 1, acc[m])
        m = 0
        for r in range(tr, tr + n_r):
            for c in range(tc, tc + n_c):
                pixel = 0.0
                for _ in range(ss):
                    if ipar[m, 1] >= ipar[m, 0]:
                        pixel += acc[m] / abs(par[m, 4])
                    m += 1
                out[r, c] = pixel / ss


# ---------------------------------------------------------------------------------------------- masks
@nb.njit(cache=True, nogil=True)
def mask_summary(flat, shape, occ, any_i, any_j, any_k, first, every):  # pragma: no cover - compiled
    """One pass over a C-ordered 0/1 uint8 mask: where its set voxels are, block and plane-wise.

    Sets ``occ[bi, bj, bk]`` for the `BLOCK`^3 blocks holding a set voxel, and in row ``first`` of
    ``any_i``, ``any_j``, ``any_k`` ((threads, n) uint8) the index planes holding one; this call covers
    the block rows bi = first, first + every, ... (one call per thread, disjoint writes).
    """
    n0, n1, n2 = shape[0], shape[1], shape[2]
    # OR over the k-rows of each block column (bj) of the block row, per k; rows in memory order.
    columns = np.empty((occ.shape[1], n2), dtype=np.uint8)
    for bi in range(first, occ.shape[0], every):
        columns[:] = 0
        for i in range(bi * BLOCK, min(n0, bi * BLOCK + BLOCK)):
            for j in range(n1):
                values = flat[(i * n1 + j) * n2 : (i * n1 + j + 1) * n2]
                # Two loops, each vectorized: a reduction, then (for the rows holding mask voxels)
                # an element-wise OR; fused, they would run a byte at a time.
                row = np.uint8(0)
                for value in values:
                    row |= value
                if row == 0:
                    continue
                any_i[first, i] = 1
                any_j[first, j] = 1
                column = columns[j // BLOCK]
                for k in range(n2):
                    column[k] |= values[k]
        for bj in range(occ.shape[1]):
            for k in range(n2):
                if columns[bj, k]:
                    any_k[first, k] = 1
                    occ[bi, bj, k // BLOCK] = 1


@nb.njit(cache=True, nogil=True, inline="always")
def _set(flat, plane, st_a, st_b, ca, cb, lo_a, hi_a, lo_b, hi_b):  # pragma: no cover - compiled
    """Whether in-plane voxel (ca, cb) of a plane (flat offset `plane`) lies in the bounds and is set."""
    return lo_a <= ca <= hi_a and lo_b <= cb <= hi_b and flat[plane + ca * st_a + cb * st_b] != 0


@nb.njit(cache=True, nogil=True)
def _slabs_empty(occ, ost, d, a, b, big_p, ea, eb, xa, xb, lo_a, hi_a, lo_b, hi_b):  # pragma: no cover
    """Whether no block that the cells floor(e + 1/2) .. floor(x + 1/2) meet holds a mask voxel."""
    first_a, last_a = _blocks(ea + 0.5, xa + 0.5, lo_a, hi_a, 0)
    first_b, last_b = _blocks(eb + 0.5, xb + 0.5, lo_b, hi_b, 0)
    for big_a in range(first_a, last_a + 1):
        for big_b in range(first_b, last_b + 1):
            if occ[big_p * ost[d] + big_a * ost[a] + big_b * ost[b]]:
                return False
    return True


@nb.njit(cache=True, nogil=True)
def _meets_mask(flat, strides, occ, ost, lo, hi, box_lo, box_hi, s, vel):  # pragma: no cover - compiled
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
    p = p_lo
    while p <= p_hi:
        if p == p_lo or p % BLOCK == 0:
            # A run of slabs up to the block's end: the cells its pieces meet lie between those of its
            # ends (the ray is straight); if none of their blocks holds a mask voxel, step over it.
            end = min(p_hi, (p // BLOCK) * BLOCK + BLOCK - 1)
            q_end = min(end + 0.5, q_hi)
            xa, xb = a0 + q_end * slope_a, b0 + q_end * slope_b
            if _slabs_empty(occ, ost, d, a, b, p // BLOCK, ea, eb, xa, xb, lo_a, hi_a, lo_b, hi_b):
                ea, eb = xa, xb
                ia, ib = math.floor(ea + 0.5), math.floor(eb + 0.5)
                p = end + 1
                continue
        q_end = min(p + 0.5, q_hi)
        if q_end > max(p - 0.5, q_lo):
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
        p += 1
    return False


@nb.njit(cache=True, nogil=True)
def mask_rays(flat, strides, occ, lo, hi, source, ip, wp, r0, c0, out, first,
              every):  # pragma: no cover - compiled
    """Set ``out[r, c]`` when the ray of pixel centre (r0 + r, c0 + c) crosses a set voxel.

    ``flat``: uint8 mask voxels (strides as in `drr_slices`); ``occ``: the blocks (I, J, K) holding
    set voxels (`mask_summary`); ``lo``, ``hi``: (3,) int64 index bounds of the set voxels
    (inclusive), the only voxels read; tiles as in `drr_slices`.
    """
    rows, cols = out.shape
    box_lo = lo - 0.5
    box_hi = hi + 0.5
    ost = np.array([occ.shape[1] * occ.shape[2], occ.shape[2], 1], dtype=np.int64)
    occ_flat = occ.reshape(-1)
    tiles_c = (cols + TILE - 1) // TILE
    vel = np.empty(3)
    for tile in range(first, ((rows + TILE - 1) // TILE) * tiles_c, every):
        tr, tc = (tile // tiles_c) * TILE, (tile % tiles_c) * TILE
        for r in range(tr, min(rows, tr + TILE)):
            for c in range(tc, min(cols, tc + TILE)):
                vel[0], vel[1], vel[2] = _ray(ip, wp, c0 + c + 0.5, r0 + r + 0.5)
                out[r, c] = _meets_mask(flat, strides, occ_flat, ost, lo, hi, box_lo, box_hi, source, vel)

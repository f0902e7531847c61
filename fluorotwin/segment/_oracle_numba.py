"""The oracle's ray-sampled ground truth as one compiled loop (optional extra `fluorotwin[fast]`).

`fluorotwin.segment.oracle.ray_label_bits` samples each pixel's ray every half voxel and ORs the
bits of the labels it meets. In numpy that is a (rays, samples) array per chunk and a dozen passes over
it; here each ray is walked once, with the same float64 arithmetic in the same order (sample k at
near + step k, index rint(o + t d) clipped to the grid), so the bits are the same, bit for bit.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def ray_bits(o, d, near, far, step, hit, flat, shape, word0, word1, out):  # pragma: no cover - compiled
    """OR into out[r] (2 uint64 words) the bits of the labels met by each ray r of `hit`.

    o, d : (R, 3) float64 ray origins and directions in index space; near, far, step : (R,) float64,
    the ray parameter's range inside the grid and its step; hit : the rays with far > near; flat : the
    label volume (C order, shape `shape`), ids read through the (128,) uint64 tables word0 and word1
    (bit of an id in each word; 0 for the background and for ids outside 1..127).
    """
    s0, s1 = shape[1] * shape[2], shape[2]
    m0, m1, m2 = shape[0] - 1, shape[1] - 1, shape[2] - 1
    for q in range(hit.shape[0]):
        r = hit[q]
        o0, o1, o2 = o[r, 0], o[r, 1], o[r, 2]
        d0, d1, d2 = d[r, 0], d[r, 1], d[r, 2]
        t0, dt, t_end = near[r], step[r], far[r]
        b0 = np.uint64(0)
        b1 = np.uint64(0)
        k = 0
        while True:
            t = t0 + dt * k
            if not t <= t_end:
                break
            i = min(max(np.int64(np.rint(o0 + t * d0)), 0), m0)
            j = min(max(np.int64(np.rint(o1 + t * d1)), 0), m1)
            c = min(max(np.int64(np.rint(o2 + t * d2)), 0), m2)
            label = flat[i * s0 + j * s1 + c]
            if 0 < label < 128:
                b0 |= word0[label]
                b1 |= word1[label]
            k += 1
        out[r, 0] = b0
        out[r, 1] = b1

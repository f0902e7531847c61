"""The shape toolkit of the parametric phantoms: a painting canvas, primitives and their rasterization.

A `Canvas` holds a label volume and a HU volume on an axis-aligned isotropic grid (world LPS mm, index
(i, j, k) along (+x, +y, +z)). Primitives return the voxels they contain as a `Hit` (indices plus a
normalized radius, the signed-distance proxy used for cortical shells), evaluated only inside their own
bounding box, vectorized in numpy:

* `superquadric`: ((|u/a|^n_xy + |v/b|^n_xy)^(n_z/n_xy) + |w/c|^n_z)^(1/n_z) <= 1 in a rotated frame;
* `tube`: a (super)ellipse swept along a smooth `Curve` (a spline through control points, sampled by
  arc length, with a moving frame and per-sample semi-axes), flat-capped.

`Canvas.paint` writes a label and HU values into the voxels of a hit; later paints overwrite earlier
ones. `orthonormal_frame` and `axis_rotation` build the rotations primitives are placed with. The
anatomy painted with these lives in `fluorotwin.phantom.torso`.

scipy (a core dependency) is imported inside the functions that need it, so importing this module is
cheap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Canvas", "Curve", "Hit", "axis_rotation", "orthonormal_frame", "superquadric", "tube"]


# --------------------------------------------------------------------------------------------- canvas
class Canvas:
    """Label and HU volumes on an axis-aligned isotropic grid.

    Parameters
    ----------
    lo : (3,) float, mm, world (LPS): the centre of voxel (0, 0, 0)
    shape : (I, J, K) int
    h : float, mm, the isotropic voxel size
    label_ids : mapping str -> int
        Structure name -> label id written by `paint`.

    Attributes
    ----------
    labels : (I, J, K) int16 array, 0 (background) at the start
    ct : (I, J, K) float32 array, HU, -1000 (air) at the start
    axes : three 1D float arrays, mm: the world coordinates of the voxel centres along x, y, z
    """

    def __init__(self, lo: np.ndarray, shape: tuple[int, int, int], h: float,
                 label_ids: Mapping[str, int]) -> None:
        self.lo = lo
        self.h = h
        self.shape = shape
        self.label_ids = label_ids
        self.labels = np.zeros(shape, dtype=np.int16)
        self.ct = np.full(shape, -1000.0, dtype=np.float32)
        self.axes = [lo[d] + h * np.arange(shape[d]) for d in range(3)]

    def box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice, slice] | None:
        """Index slices of the voxel centres inside the world box [lo, hi] (mm), or None when empty."""
        start = np.maximum(np.ceil((lo - self.lo) / self.h), 0).astype(int)
        stop = np.minimum(np.floor((hi - self.lo) / self.h) + 1, self.shape).astype(int)
        if np.any(stop <= start):
            return None
        return tuple(slice(int(a), int(b)) for a, b in zip(start, stop))  # type: ignore[return-value]

    def world(self, idx: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
        """(N, 3) float, mm, world: the centres of the voxels with index arrays `idx` (three (N,))."""
        return np.stack([self.lo[d] + self.h * idx[d] for d in range(3)], axis=-1)

    def paint(self, name: str | None, hit: Hit, hu: float | np.ndarray | None,
              where: np.ndarray | None = None) -> None:
        """Write label `name` (None: keep the labels) and `hu` (None: keep the HU) into the hit's voxels.

        `hu` is one value or one per hit voxel; `where` (bool, one per hit voxel) selects a subset.
        """
        idx, values = hit.idx, hu
        if where is not None:
            idx = tuple(i[where] for i in idx)
            if isinstance(values, np.ndarray):
                values = values[where]
        if name is not None:
            self.labels[idx] = self.label_ids[name]
        if values is not None:
            self.ct[idx] = values


@dataclass
class Hit:
    """Voxels inside a primitive: indices, normalized radius rho (< 1 inside), curve parameter."""

    idx: tuple[np.ndarray, np.ndarray, np.ndarray]
    rho: np.ndarray
    size: float  # the primitive's smallest semi-axis, mm: (1 - rho) * size ~ depth below the surface
    param: np.ndarray | None = None  # tubes: index of the nearest centre-curve sample

    def subset(self, keep: np.ndarray) -> Hit:
        return Hit(tuple(i[keep] for i in self.idx), self.rho[keep], self.size,
                   None if self.param is None else self.param[keep])

    def union(self, other: Hit) -> Hit:
        return Hit(tuple(np.concatenate([a, b]) for a, b in zip(self.idx, other.idx)),
                   np.concatenate([self.rho, other.rho]), min(self.size, other.size))



def orthonormal_frame(w: Sequence[float], hint: Sequence[float] = (1.0, 0.0, 0.0)) -> np.ndarray:
    """Rotation whose third column is the unit vector along `w` and first column is near `hint`."""
    w = np.asarray(w, dtype=float)
    w = w / np.linalg.norm(w)
    u = np.asarray(hint, dtype=float) - np.dot(hint, w) * w
    u = u / np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w], axis=1)


def axis_rotation(axis: str, degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


# ------------------------------------------------------------------------------------------ primitives
def superquadric(cv: Canvas, center: Sequence[float], axes: Sequence[float],
                 rotation: np.ndarray | None = None, n_xy: float = 2.0, n_z: float = 2.0) -> Hit:
    """Voxels with ((|u/a|^n_xy + |v/b|^n_xy)^(n_z/n_xy) + |w/c|^n_z)^(1/n_z) <= 1 in the local frame."""
    c = np.asarray(center, dtype=float)
    a = np.asarray(axes, dtype=float)
    r = np.eye(3) if rotation is None else rotation
    half = np.abs(r) @ a
    sl = cv.box(c - half, c + half)
    if sl is None:
        return Hit((np.empty(0, int),) * 3, np.empty(0), float(a.min()))
    x = (cv.axes[0][sl[0]] - c[0])[:, None, None].astype(np.float32)
    y = (cv.axes[1][sl[1]] - c[1])[None, :, None].astype(np.float32)
    z = (cv.axes[2][sl[2]] - c[2])[None, None, :].astype(np.float32)
    # Python floats keep the float32 blocks float32 (numpy scalars would promote them to float64).
    local = [(float(r[0, m]) * x + float(r[1, m]) * y + float(r[2, m]) * z) * (1.0 / float(a[m]))
             for m in range(3)]
    if n_xy == 2.0 and n_z == 2.0:
        rho2 = local[0] ** 2 + local[1] ** 2 + local[2] ** 2
        inside = rho2 <= 1.0
        rho = np.sqrt(rho2[inside])
    else:
        uv = np.abs(local[0]) ** n_xy + np.abs(local[1]) ** n_xy
        f = uv ** (n_z / n_xy) + np.abs(local[2]) ** n_z
        inside = f <= 1.0
        rho = f[inside] ** (1.0 / n_z)
    nz = np.nonzero(inside)
    idx = tuple(nz[d] + sl[d].start for d in range(3))
    return Hit(idx, rho.astype(np.float64), float(a.min()))  # type: ignore[arg-type]


@dataclass
class Curve:
    """A smooth curve densely sampled (every `step` mm) with a moving frame and per-sample semi-axes."""

    points: np.ndarray  # (M, 3)
    tangent: np.ndarray  # (M, 3)
    normal: np.ndarray  # (M, 3), the direction of semi-axis a
    binormal: np.ndarray  # (M, 3), the direction of semi-axis b
    a: np.ndarray  # (M,)
    b: np.ndarray  # (M,)
    step: float

    @classmethod
    def through(cls, control: Sequence[Sequence[float]], a: Sequence[float] | float,
                b: Sequence[float] | float, reference: Sequence[float] | Sequence[Sequence[float]],
                step: float) -> Curve:
        from scipy.interpolate import CubicSpline

        ctrl = np.asarray(control, dtype=float)
        chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))]
        spline = CubicSpline(chord, ctrl, bc_type="natural") if len(ctrl) > 2 else None
        fine = np.linspace(0.0, chord[-1], max(int(chord[-1] / (step / 4)), 8))
        if spline is not None:
            pts = spline(fine)
        else:
            pts = ctrl[0] + (fine / chord[-1])[:, None] * (ctrl[1] - ctrl[0])
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        s = np.linspace(0.0, arc[-1], max(math.ceil(arc[-1] / step) + 1, 2))
        t_of_s = np.interp(s, arc, fine)
        points = spline(t_of_s) if spline is not None else ctrl[0] + (t_of_s / chord[-1])[:, None] * (
            ctrl[1] - ctrl[0])
        tangent = np.gradient(points, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        ref = np.asarray(reference, dtype=float)
        ref = np.broadcast_to(ref, (len(ctrl), 3)) if ref.ndim == 1 else ref
        ref = np.stack([np.interp(t_of_s, chord, ref[:, d]) for d in range(3)], axis=1)
        normal = ref - np.sum(ref * tangent, axis=1, keepdims=True) * tangent
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        binormal = np.cross(tangent, normal)

        def per_sample(v: Sequence[float] | float) -> np.ndarray:
            arr = np.asarray(v, dtype=float)
            return np.full(len(s), float(arr)) if arr.ndim == 0 else np.interp(t_of_s, chord, arr)

        return cls(points, tangent, normal, binormal, per_sample(a), per_sample(b), float(s[1] - s[0]))

    def at(self, fraction: float) -> np.ndarray:
        return self.points[round(fraction * (len(self.points) - 1))]


def tube(cv: Canvas, curve: Curve, n: float = 2.0) -> Hit:
    """Voxels within the swept (super)ellipse (|u/a|^n + |v/b|^n <= 1) around `curve`, flat-capped.

    Each voxel near the curve is matched to its nearest curve sample, whose frame gives the voxel's
    cross-section coordinates (u, v) and its offset along the curve. Two matchers, by cost:

    * thin tubes (ribs, processes, vessels) touch a small part of their bounding box: the curve is cut
      into pieces about one radius long, each matching the voxels of a ball around it to its own
      samples (a small dense distance matrix); a voxel keeps its nearest sample over all pieces. A voxel
      inside the tube lies within one radius of its nearest sample, so that sample's piece ball holds it.
    * fat or flat tubes (sacrum, iliac wing, colon, paraspinal muscles) fill much of their box: one
      Euclidean distance transform over the box (scipy.ndimage, linear time) gives each voxel its nearest
      sample voxel (within half a voxel diagonal of the nearest sample).
    """
    radius = float(max(curve.a.max(), curve.b.max()))
    h = cv.h
    size = float(min(curve.a.min(), curve.b.min()))
    reach = radius + h
    sl = cv.box(curve.points.min(axis=0) - reach, curve.points.max(axis=0) + reach)
    if sl is None:
        return Hit((np.empty(0, int),) * 3, np.empty(0), size, np.empty(0, int))
    start = np.array([s.start for s in sl])
    shape = tuple(s.stop - s.start for s in sl)
    origin = cv.lo + h * start  # world of block voxel (0, 0, 0)
    piece = max(1, int(radius / curve.step))
    r_vox = (radius + piece * curve.step / 2 + h) / h
    ball = (4.0 / 3.0) * math.pi * r_vox**3
    if math.ceil(len(curve.points) / piece) * ball < 0.3 * math.prod(shape):
        local, j = _match_pieces(curve, origin, shape, h, piece, r_vox, reach)
    else:
        local, j = _match_edt(curve, origin, shape, h, reach)
    idx = tuple(local[d] + start[d] for d in range(3))
    d = cv.world(idx) - curve.points[j]  # type: ignore[arg-type]
    along = np.sum(d * curve.tangent[j], axis=1)
    u = np.sum(d * curve.normal[j], axis=1) / curve.a[j]
    v = np.sum(d * curve.binormal[j], axis=1) / curve.b[j]
    f = np.abs(u) ** n + np.abs(v) ** n if n != 2.0 else u * u + v * v
    inside = (f <= 1.0) & (np.abs(along) <= curve.step)
    rho = f[inside] ** (1.0 / n)
    return Hit(tuple(i[inside] for i in idx), rho, size, j[inside])  # type: ignore[arg-type]


def _match_pieces(curve: Curve, origin: np.ndarray, shape: tuple[int, ...], h: float, piece: int,
                  r_vox: float, reach: float) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    best = np.full(shape, np.inf, dtype=np.float32)
    nearest = np.full(shape, -1, dtype=np.int32)
    g = np.arange(-math.ceil(r_vox), math.ceil(r_vox) + 1)
    off = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    off = off[np.sum(off**2, axis=1) <= r_vox**2]
    for c0 in range(0, len(curve.points), piece):
        samples = curve.points[c0 : c0 + piece]
        middle = samples[len(samples) // 2]
        cand = np.rint((middle - origin) / h).astype(np.int64) + off
        cand = cand[np.all((cand >= 0) & (cand < shape), axis=1)]
        if len(cand) == 0:
            continue
        rel = origin + h * cand - middle  # world offsets from the piece middle (small numbers)
        srel = samples - middle
        # A C-contiguous right operand keeps matmul on its fast path (a transposed view is ~100x slower).
        cross = rel @ np.ascontiguousarray(srel.T)
        d2 = np.sum(rel * rel, axis=1)[:, None] - 2.0 * cross + np.sum(srel * srel, axis=1)[None, :]
        j = np.argmin(d2, axis=1)
        dmin = d2[np.arange(len(j)), j].astype(np.float32)
        flat = np.ravel_multi_index(tuple(cand.T), shape)
        better = dmin < best.reshape(-1)[flat]
        best.reshape(-1)[flat[better]] = dmin[better]
        nearest.reshape(-1)[flat[better]] = c0 + j[better]
    local = np.nonzero(best <= reach * reach)
    return local, nearest[local]


def _match_edt(curve: Curve, origin: np.ndarray, shape: tuple[int, ...], h: float,
               reach: float) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    from scipy import ndimage

    vox = np.rint((curve.points - origin) / h).astype(np.int64)
    ok = np.all((vox >= 0) & (vox < shape), axis=1)
    ids = np.full(shape, -1, dtype=np.int32)
    ids[tuple(vox[ok].T)] = np.flatnonzero(ok)
    dist, inds = ndimage.distance_transform_edt(ids < 0, sampling=h, return_indices=True)
    local = np.nonzero(dist <= reach + h)  # a sample voxel is within 0.87 h of its sample
    j = ids[inds[0][local], inds[1][local], inds[2][local]]
    # The nearest sample *voxel* can sit several samples along the curve from the nearest sample (the
    # distance to a curve is flat along it far from the axis): walk to the nearest sample, one sample at
    # a time (the squared distance is unimodal along a smooth curve within a tube radius).
    pts = (origin + h * np.stack(local, axis=1)).astype(np.float32)
    samples = curve.points.astype(np.float32)
    last = len(samples) - 1

    def dist2(jj: np.ndarray, where: np.ndarray) -> np.ndarray:
        d = pts[where] - samples[jj]
        return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]

    active = np.arange(len(j))
    best = dist2(j, active)
    for _ in range(math.ceil(3 * h / curve.step) + 1):
        moved = np.zeros(len(active), dtype=bool)
        for step in (-1, 1):
            jj = np.clip(j[active] + step, 0, last)
            d2 = dist2(jj, active)
            better = d2 < best[active]
            j[active[better]] = jj[better]
            best[active[better]] = d2[better]
            moved |= better
        active = active[moved]
        if len(active) == 0:
            break
    keep = best <= reach * reach
    return tuple(i[keep] for i in local), j[keep]

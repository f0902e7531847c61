"""A parametric, seeded torso phantom from mid-femur to C7, labelled with TotalSegmentator v2 ids.

`torso(seed)` paints analytic primitives onto an axis-aligned LPS grid: superquadrics (vertebral
bodies, organs, muscle bellies) and tubes swept along smooth curves with elliptical or superelliptical
cross-sections (posterior vertebral arches, ribs, costal cartilages, sacrum, iliac wings, pubic and
ischial rami, femoral shafts, aorta, colon, spinal cord, paraspinal muscles). Every primitive is
evaluated only inside its own bounding box (tubes: near their centre curve), vectorized in numpy.
Later primitives overwrite earlier ones: soft tissue first, then organs, muscles, bones last.

Anatomy (nominal adult, scaled by the seed's body factors):

* spine: T1..L5 vertebral bodies with realistic heights (lumbar 26-28 mm, thoracic 16-24 mm) and
  discs (lumbar ~10 mm, thoracic 4-7 mm) on a sagittal curve with lumbar lordosis and thoracic kyphosis;
  posterior arch, spinous and transverse processes; C7 at the top; spinal canal with the cord to L1/L2;
  sacrum (with S1 labelled ``vertebrae_S1``) tilted and curved;
* pelvis halves: iliac wing (fan toward the acetabulum) with crest, sciatic buttress, acetabular socket,
  pubic rami, ischium; femoral heads in the acetabula, necks, trochanters, shafts to mid-femur;
* thorax: 12 rib pairs as curved tubes from the costovertebral joints around to the costal cartilages and
  sternum (ribs 11-12 floating), sternum, scapulae, clavicles; lungs with oblique (and on the right
  horizontal) fissures splitting the five lobes; heart on the diaphragm; aorta; trachea; esophagus;
* abdomen: liver and spleen under the two diaphragm domes, stomach with a fundal gas bubble, kidneys at
  T12-L3, small bowel with gas, colon frame with mixed gas and stool, urinary bladder in the pelvis;
* muscles: autochthon (erector spinae), iliopsoas, gluteus maximus/medius/minimus;
* CT in HU: air -1000, subcutaneous fat -100, muscle 45, visceral fat -60, lung -850, cortical bone
  700-1300 with cancellous 180-350 HU cores (a partial-volume shell), cartilage 130, disc 90.

Frame: world LPS mm with the origin at the centre of the L3/L4 intervertebral disc (on the spine curve),
the natural isocentre for lumbar views; +z toward the head. The grid is axis-aligned, index (i, j, k)
along (+x, +y, +z), covering the body outline with a 10 mm air margin.

Variation: the seed draws body height, width and depth factors (about +-5-7 %), fat thickness,
spinal curvature, and the position, size and orientation of each organ within realistic ranges; the
draws do not depend on the voxel size, so one seed is one body at every resolution. Same arguments ->
bit-identical volumes (an in-memory cache returns copies).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..anatomy import TOTALSEGMENTATOR_V2_LABELS
from ..grid import VoxelGrid
from .phantom import Phantom
from .shapes import Canvas, Curve, Hit, axis_rotation, orthonormal_frame, superquadric, tube

__all__ = ["LABEL_IDS", "torso"]

LABEL_IDS: dict[str, int] = {name: i for i, name in TOTALSEGMENTATOR_V2_LABELS.items()}
"""Structure name -> label id used by `torso` (TotalSegmentator v2 ids)."""

_LEVELS = ["L5", "L4", "L3", "L2", "L1", *[f"T{n}" for n in range(12, 0, -1)], "C7"]
# Nominal vertebral body height, width (lateral) and depth (AP), mm, bottom (L5) to top (C7).
_BODY_H = [27, 28, 28, 27, 26, 24, 23, 22, 21, 20.5, 20, 19.5, 19, 18.5, 18, 17.5, 16.5, 14]
_BODY_W = [50, 50, 48, 46, 44, 42, 40, 37, 35, 33, 32, 31, 30, 29, 29, 29, 30, 28]
_BODY_D = [35, 35, 34, 33, 32, 30, 29, 28, 27, 26, 25, 24, 23, 21, 19, 17, 16, 16]
# Disc below each level (L5/S1, L4/L5, ..., C7/T1), mm.
_DISC_H = [11, 11, 10, 10, 9, 7, 6, 6, 5, 5, 5, 5, 4.5, 4.5, 4.5, 4, 4, 5]
# Rib ellipse half-widths (lateral), mm, ribs 1..12.
_RIB_A = [62, 86, 104, 116, 125, 132, 137, 140, 141, 139, 131, 120]
_RIB_COSTOCHONDRAL_X = [30, 42, 52, 60, 67, 74, 80, 86, 91, 96]


def _bone_hu(hit: Hit, cortex_mm: float, cortical: float, cancellous: float, h: float) -> np.ndarray:
    # Box-filtered indicator of "within cortex_mm of the surface": the voxel-mean HU of a thin cortex
    # that a coarse voxel cannot resolve, so thin shells keep their attenuation at any spacing.
    depth = (1.0 - hit.rho) * hit.size
    fraction = np.clip((cortex_mm - depth) / h + 0.5, 0.0, 1.0)
    return (cancellous + (cortical - cancellous) * fraction).astype(np.float32)


# ----------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class _Body:
    """Seeded body parameters (all mm or dimensionless factors)."""

    height: float
    width: float
    depth: float
    fat: float
    lordosis: float
    kyphosis: float
    pelvis: float
    jitter: dict[str, np.ndarray]
    seed: int  # for decorations (bowel gas); 0 when variation is 0

    @classmethod
    def draw(cls, seed: int, variation: float) -> _Body:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x70F0]))

        def n(scale: float, size: int | None = None) -> np.ndarray:
            return variation * scale * np.clip(rng.standard_normal(size), -2.5, 2.5)

        height, width, depth = 1 + n(0.05), 1 + n(0.06), 1 + n(0.06)
        fat = float(np.clip(18 + n(6.0), 6, 36))
        lordosis, kyphosis, pelvis = 1 + n(0.18), 1 + n(0.18), 1 + n(0.05)
        names = ["liver", "spleen", "stomach", "kidney_left", "kidney_right", "heart", "bladder", "bowel",
                 "colon", "diaphragm", "lung", "aorta"]
        # Per organ: offset (3, mm), log-size (3), rotation angles (3, degrees); 3 draws kept unused so
        # that adding a shape parameter later leaves the other draws of a seed unchanged.
        jitter = {name: n(1.0, 12) for name in names}
        return cls(float(height), float(width), float(depth), fat, float(lordosis), float(kyphosis),
                   float(pelvis), jitter, seed if variation > 0 else 0)

    def offset(self, organ: str, mm: float) -> np.ndarray:
        return mm * self.jitter[organ][0:3]

    def size(self, organ: str, fraction: float) -> np.ndarray:
        return np.exp(fraction * self.jitter[organ][3:6])

    def angle(self, organ: str, degrees: float) -> np.ndarray:
        return degrees * self.jitter[organ][6:9]


@dataclass
class _Vertebra:
    name: str
    center: np.ndarray
    frame: np.ndarray  # columns u (left), v (posterior), w (up the spine)
    height: float
    width: float
    depth: float
    canal: np.ndarray  # centre of the spinal canal
    canal_axes: tuple[float, float]


class _Spine:
    """Sagittal spine curve c(s) = (0, y(z), z) and the vertebrae placed along it by arc length."""

    def __init__(self, body: _Body) -> None:
        from scipy.interpolate import PchipInterpolator

        hs = body.height
        # (z, y) control points of the vertebral-body centre line, mm (nominal, before the height factor):
        # lumbar lordosis (L3 most anterior), thoracic kyphosis (T6-T8 most posterior).
        z_ctrl = np.array([-140, -100, -60, -20, 0, 40, 80, 120, 170, 220, 280, 340, 400, 460, 520.0]) * hs
        y_ctrl = np.array([48, 26, 10, 1, 0, 1, 8, 18, 30, 42, 50, 47, 36, 22, 8.0])
        lumbar = z_ctrl <= 120 * hs
        y_ctrl = np.where(lumbar, y_ctrl * body.lordosis, 18 * body.lordosis + (y_ctrl - 18) * body.kyphosis)
        self._y = PchipInterpolator(z_ctrl, y_ctrl)
        z = np.linspace(z_ctrl[0], z_ctrl[-1], 4000)
        y = self._y(z)
        arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(z), np.diff(y)))]
        arc -= np.interp(0.0, z, arc)
        self._z_of_s = lambda s: np.interp(s, arc, z)
        self.vertebrae: dict[str, _Vertebra] = {}
        self.discs: list[tuple[np.ndarray, np.ndarray, float, float, float]] = []
        ws, ds = body.width, body.depth
        heights = np.asarray(_BODY_H) * hs
        discs = np.asarray(_DISC_H) * hs
        # Arc length of each body's bottom, with the L3/L4 disc centre at s = 0; discs[i] lies below level i.
        bottoms = {"L3": discs[2] / 2}
        for i in range(3, len(_LEVELS)):
            bottoms[_LEVELS[i]] = bottoms[_LEVELS[i - 1]] + heights[i - 1] + discs[i]
        bottoms["L4"] = -discs[2] / 2 - heights[1]
        bottoms["L5"] = bottoms["L4"] - discs[1] - heights[0]
        self.s1_top = bottoms["L5"] - discs[0]
        for i, level in enumerate(_LEVELS):
            hb, wb, db = heights[i], _BODY_W[i] * ws, _BODY_D[i] * ds
            center, frame = self.frame_at(bottoms[level] + hb / 2)
            lumbar = level.startswith("L")
            canal_axes = (11.0 * ws, 8.5 * ds) if lumbar else (8.0 * ws, 8.0 * ds)
            canal = center + frame[:, 1] * (db / 2 + canal_axes[1] + 1.5)
            self.vertebrae[level] = _Vertebra(f"vertebrae_{level}", center, frame, hb, wb, db, canal,
                                              canal_axes)
            below = bottoms[level] - discs[i] / 2
            c_disc, f_disc = self.frame_at(below)
            below_w = wb if i == 0 else (_BODY_W[i - 1] * ws + wb) / 2
            below_d = db if i == 0 else (_BODY_D[i - 1] * ds + db) / 2
            self.discs.append((c_disc, f_disc, discs[i], below_w, below_d))

    def frame_at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        z = float(self._z_of_s(s))
        y = float(self._y(z))
        dy = float(self._y(z, 1))
        point = np.array([0.0, y, z])
        return point, orthonormal_frame([0.0, dy, 1.0])

    def y_at(self, z: np.ndarray | float) -> np.ndarray:
        return self._y(np.clip(z, self._y.x[0], self._y.x[-1]))

    def z_of(self, level: str) -> float:
        return float(self.vertebrae[level].center[2])


# --------------------------------------------------------------------------------------------- outline
class _Outline:
    """Body outline: a superellipse per axial slice (trunk) plus two thigh ellipses below the crotch."""

    def __init__(self, knots: list[tuple[float, float, float, float, float]], crotch: float,
                 thigh: tuple[float, float, float, float], thigh_taper: float, z_bottom: float) -> None:
        k = np.asarray(sorted(knots))
        self.kz, self.ka, self.kf, self.kb, self.kn = k.T
        self.crotch = crotch
        self.thigh = thigh  # (x offset, y centre, rx, ry) at the crotch
        self.thigh_taper = thigh_taper
        self.z_bottom = z_bottom

    def trunk(self, z: np.ndarray) -> tuple[np.ndarray, ...]:
        a = np.interp(z, self.kz, self.ka)
        front = np.interp(z, self.kz, self.kf)
        back = np.interp(z, self.kz, self.kb)
        n = np.interp(z, self.kz, self.kn)
        # Round off the bottom of the buttocks over 70 mm above the crotch.
        t = np.clip((z - self.crotch) / 70.0, 0.0, 1.0)
        shrink = np.sqrt(np.clip(1 - (1 - t) ** 2, 0.0, 1.0))
        shrink = np.where(z < self.crotch, 0.0, np.maximum(shrink, 0.0))
        yc, b = (front + back) / 2, (back - front) / 2 * np.maximum(shrink, 1e-6)
        return a * np.maximum(shrink, 1e-6), yc, b, n

    def thighs(self, z: np.ndarray) -> tuple[np.ndarray, ...]:
        x0, yc, rx, ry = self.thigh
        t = np.clip((self.crotch + 40 - z) / max(self.crotch + 40 - self.z_bottom, 1.0), 0.0, 1.0)
        scale = 1.0 - self.thigh_taper * t
        active = z <= self.crotch + 40
        return (np.full_like(z, x0), np.full_like(z, yc), np.where(active, rx * scale, 1e-6),
                np.where(active, ry * scale, 1e-6))

    def inside(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, shrink: float = 0.0) -> np.ndarray:
        """Points (arrays of one shape) inside the outline shrunk by `shrink` mm."""
        a, yc, b, n = self.trunk(z)
        a, b = np.maximum(a - shrink, 1e-6), np.maximum(b - shrink, 1e-6)
        trunk = (np.abs(x) / a) ** n + (np.abs(y - yc) / b) ** n <= 1.0
        x0, tyc, rx, ry = self.thighs(z)
        rx, ry = np.maximum(rx - shrink, 1e-6), np.maximum(ry - shrink, 1e-6)
        legs = ((np.abs(x) - x0) / rx) ** 2 + ((y - tyc) / ry) ** 2 <= 1.0
        return trunk | legs

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        z = np.linspace(self.z_bottom, self.kz[-1], 400)
        a, yc, b, _ = self.trunk(z)
        x0, tyc, rx, ry = self.thighs(z)
        xmax = max(float(a.max()), float((x0 + rx).max()))
        ymin = min(float((yc - b).min()), float((tyc - ry).min()))
        ymax = max(float((yc + b).max()), float((tyc + ry).max()))
        return np.array([-xmax, ymin, self.z_bottom]), np.array([xmax, ymax, self.kz[-1]])


def _paint_outline(cv: Canvas, outline: _Outline, fat: Callable[[np.ndarray], np.ndarray],
                   cavity_z: tuple[float, float]) -> np.ndarray:
    """Fat, muscle and visceral-fat HU inside the outline, slab by slab; returns the 'deep' mask.

    A superellipse |x/a|^n + |(y - yc)/b|^n <= 1 is, per row (j, k), the interval |x| <= X(j, k): the
    3D work is a compare per voxel and shell (no powers), and the HU come from a lookup on the number
    of shells a voxel is inside.
    """
    x, y = np.abs(cv.axes[0]).astype(np.float32), cv.axes[1]
    deep = np.zeros(cv.shape, dtype=bool)
    chunk = max(1, int(4_000_000 // (cv.shape[0] * cv.shape[1])))
    lut = np.array([-1000.0, -100.0, 45.0, -60.0], dtype=np.float32)
    lut_no_cavity = np.array([-1000.0, -100.0, 45.0, 45.0], dtype=np.float32)
    for k0 in range(0, cv.shape[2], chunk):
        z = cv.axes[2][k0 : k0 + chunk]
        a, yc, b, n = outline.trunk(z)
        x0, tyc, rx, ry = outline.thighs(z)
        level = np.zeros((cv.shape[0], cv.shape[1], len(z)), dtype=np.uint8)
        fat_z = fat(z)
        for shrink in (np.zeros_like(z), fat_z, fat_z + 12.0):
            an, bn = np.maximum(a - shrink, 1e-6), np.maximum(b - shrink, 1e-6)
            t = 1.0 - (np.abs(y[:, None] - yc[None, :]) / bn[None, :]) ** n[None, :]  # (J, K)
            x_trunk = np.where(t > 0, an[None, :] * np.clip(t, 0, 1) ** (1.0 / n[None, :]), -1.0)
            rxs, rys = np.maximum(rx - shrink * 0.8, 1e-6), np.maximum(ry - shrink * 0.8, 1e-6)
            tl = 1.0 - ((y[:, None] - tyc[None, :]) / rys[None, :]) ** 2
            half = np.where(tl > 0, rxs[None, :] * np.sqrt(np.clip(tl, 0, 1)), -1.0)
            lo_leg, hi_leg = (x0[None, :] - half).astype(np.float32), (x0[None, :] + half).astype(np.float32)
            xx = x[:, None, None]
            inside = (xx <= x_trunk.astype(np.float32)[None]) | ((xx >= lo_leg[None]) & (xx <= hi_leg[None]))
            level += inside
        in_cavity = (z > cavity_z[0]) & (z < cavity_z[1])
        ct = cv.ct[:, :, k0 : k0 + chunk]
        for kk in range(len(z)):
            ct[:, :, kk] = (lut if in_cavity[kk] else lut_no_cavity)[level[:, :, kk]]
        deep[:, :, k0 : k0 + chunk] = level >= 2
    return deep


# ----------------------------------------------------------------------------------------------- build
def _build(seed: int, spacing: float, variation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    body = _Body.draw(seed, variation)
    spine = _Spine(body)
    ws, ds, hs = body.width, body.depth, body.height
    v = spine.vertebrae
    yb = {k: float(x.center[1]) for k, x in v.items()}
    zb = {k: float(x.center[2]) for k, x in v.items()}

    # ---- landmarks
    s1_top, _ = spine.frame_at(spine.s1_top)
    # Sacral axis: down and back, ~40 deg from vertical (the sacral slope), steeper with more lordosis.
    sacral_dir = np.array([0.0, 0.64 * body.lordosis, -0.77])
    sacral_dir /= np.linalg.norm(sacral_dir)
    hip_x = 90.0 * body.pelvis * ws
    hip = np.array([0.0, s1_top[1] - 45.0 * ds, s1_top[2] - 95.0 * hs])
    hip_centers = {side: hip + np.array([side * hip_x, 0, 0]) for side in (1, -1)}
    head_r = 24.0 * body.pelvis
    z_mid_femur = hip[2] - 215.0 * hs
    crotch = hip[2] - 75.0 * hs

    # Sternum: jugular notch at T2/T3, xiphisternal joint at T9, tip at T10; y from distances to the spine.
    z_j = (zb["T2"] + zb["T3"]) / 2
    z_xs = zb["T9"]
    z_tip = zb["T10"] - 5
    def st_y(z: float) -> float:
        dist = np.interp(z, [z_tip, z_xs, zb["T6"], z_j], [112, 110, 100, 66]) * ds
        return float(spine.y_at(z)) - float(dist)

    # ---- rib geometry (needed by the outline and the lungs)
    ribs = _rib_geometry(spine, body, st_y, z_j, z_xs)
    cage_z = np.array([r["mid_z"] for r in ribs.values() if r["side"] == 1])
    cage_a = np.array([r["A"] for r in ribs.values() if r["side"] == 1])
    cage_b = np.array([r["B"] for r in ribs.values() if r["side"] == 1])
    cage_yc = np.array([r["yc"] for r in ribs.values() if r["side"] == 1])
    cage_cx = np.array([r["cx"] for r in ribs.values() if r["side"] == 1])
    order = np.argsort(cage_z)
    cage = tuple(c[order] for c in (cage_z, cage_a, cage_b, cage_yc, cage_cx))

    # ---- outline knots (z, half-width, y front, y back, exponent)
    extra = body.fat - 18.0
    c7_top = v["C7"].center[2] + v["C7"].height / 2
    knots = [
        (c7_top + 8, 62 * ws + extra, yb["C7"] - 70 - extra, yb["C7"] + 62 + extra, 2.2),
        (zb["T1"], 125 * ws + extra, yb["T1"] - 88 - extra, yb["T1"] + 72 + extra, 2.6),
        (zb["T2"], 165 * ws + extra * 0.5, st_y(z_j) - 20 - extra * 0.5, yb["T2"] + 76 + extra * 0.5, 2.7),
        (zb["T4"], 150 * ws + extra * 0.5, st_y(zb["T4"] - 30) - 22 - extra * 0.5,
         yb["T4"] + 80 + extra * 0.5, 2.5),
        (zb["T7"], 147 * ws + extra * 0.5, st_y(zb["T7"] - 40) - 24 - extra * 0.5,
         yb["T7"] + 76 + extra * 0.5, 2.4),
        (zb["T10"], 150 * ws + extra * 0.7, st_y(z_tip) - 28 - extra * 0.7,
         yb["T10"] + 74 + extra * 0.7, 2.4),
        (zb["L1"], 148 * ws + extra * 1.3, yb["L1"] - 150 * ds - extra * 1.6, yb["L1"] + 80 + extra, 2.5),
        (zb["L3"], 148 * ws + extra * 1.4, yb["L3"] - 160 * ds - extra * 1.8, yb["L3"] + 86 + extra, 2.6),
        (zb["L5"], 158 * ws + extra * 1.3, yb["L5"] - 158 * ds - extra * 1.6, yb["L5"] + 86 + extra, 2.6),
        (hip[2] + 60 * hs, 170 * ws + extra, hip[1] - 98 * ds - extra * 1.3, s1_top[1] + 105 + extra, 2.6),
        (hip[2], 180 * ws + extra, hip[1] - 78 * ds - extra, hip[1] + 145 * ds + extra * 1.2, 2.6),
        (crotch, 150 * ws + extra, hip[1] - 62 * ds - extra, hip[1] + 118 * ds + extra, 2.2),
    ]
    thigh = (hip_x + 20 * ws, hip[1] + 14, 86 * ws + extra * 0.8, 84 * ds + extra * 0.8)
    outline = _Outline(knots, crotch, thigh, 0.14, z_mid_femur - 10)

    # ---- canvas
    lo, hi = outline.bounds()
    lo, hi = lo - 10.0, hi + 10.0
    shape = tuple(math.ceil((hi[d] - lo[d]) / spacing) for d in range(3))
    cv = Canvas(lo + spacing / 2, shape, spacing, LABEL_IDS)  # type: ignore[arg-type]
    h = spacing
    # Curve samples every 0.75 voxel (at most 1.5 mm): the nearest sample is then within 0.4 voxel
    # of the true foot point along the curve, and flat caps are accurate to that.
    step = min(0.75 * h, 1.5)

    # ---- diaphragm and soft tissue
    jd = body.jitter["diaphragm"]
    dome_r = np.array([-55.0 * ws, st_y(zb["T10"]) + 70 * ds, zb["T10"] + 6 + 6 * jd[0]])
    dome_l = np.array([60.0 * ws, dome_r[1], dome_r[2] - 14 + 4 * jd[1]])

    def diaphragm(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = []
        for dome in (dome_r, dome_l):
            lateral = ((x - dome[0]) / (110 * ws)) ** 2
            out.append(dome[2] - 72 * lateral - 55 * ((y - dome[1]) / (95 * ds)) ** 2)
        return np.maximum(out[0], out[1])

    # Subcutaneous fat: thin over the chest, thickest over the hips and buttocks.
    fat_knots = ([z_mid_femur, crotch, hip[2], zb["L3"], zb["T12"], zb["T7"], c7_top],
                 np.array([0.8, 1.2, 1.25, 1.0, 0.75, 0.5, 0.45]) * body.fat)

    def fat_at(z: np.ndarray) -> np.ndarray:
        return np.interp(z, *fat_knots)

    deep = _paint_outline(cv, outline, fat_at, (crotch + 10, dome_r[2]))

    def world(hit: Hit) -> np.ndarray:
        return cv.world(hit.idx)

    def in_deep(hit: Hit) -> np.ndarray:
        return deep[hit.idx]

    # ---- lungs (five lobes)
    _paint_lungs(cv, spine, body, ribs, cage, diaphragm, st_y)

    # ---- abdominal and pelvic organs
    sym = np.array([0.0, hip[1] - 55 * ds, hip[2] - 30 * hs])
    _paint_bowel(cv, spine, body, hip, sym, in_deep, world, step)
    _paint_organs(cv, spine, body, dome_r, dome_l, diaphragm, sym, in_deep, world)

    # ---- muscles
    _paint_muscles(cv, spine, body, hip_centers, s1_top, in_deep, step)

    # ---- thoracic soft tissue: heart, great vessels, airway
    _paint_mediastinum(cv, spine, body, dome_l, diaphragm, st_y, world, step, c7_top)

    # ---- spinal cord
    top = v["C7"]
    canal_pts = [v[level].canal for level in ["L2", "L1", "T12", "T10", "T8", "T6", "T4", "T2", "T1", "C7"]]
    canal_pts = [canal_pts[0] - v["L2"].frame[:, 2] * 10, *canal_pts, top.canal + top.frame[:, 2] * 20]
    cord = Curve.through(canal_pts, 5.5 * ws, 4.5 * ds, [0, 1, 0], step)
    cv.paint("spinal_cord", tube(cv, cord), 35.0)

    # ---- bones
    _paint_spine(cv, spine, step)
    _paint_sacrum(cv, s1_top, sacral_dir, body, step)
    for side in (1, -1):
        _paint_hip(cv, side, hip_centers[side], head_r, s1_top, sym, body, step)
        _paint_femur(cv, side, hip_centers[side], head_r, z_mid_femur, step)
    _paint_scapulae_clavicles(cv, spine, body, cage, st_y, z_j, step)
    _paint_ribs(cv, ribs, step)
    _paint_sternum(cv, st_y, z_j, z_xs, z_tip, ws, step)
    return cv.labels, cv.ct, cv.lo


# ------------------------------------------------------------------------------------------------ ribs
def _rib_geometry(spine: _Spine, body: _Body, st_y: Callable[[float], float], z_j: float,
                  z_xs: float) -> dict[tuple[int, int], dict]:
    """Per rib (side, n): control points of the bony rib, its cartilage target and its ellipse."""
    ws = body.width
    out: dict[tuple[int, int], dict] = {}
    # Sternal attachment heights: rib 1 below the notch, rib 2 at the sternal angle, 3..7 down the body.
    angle = z_j - 48 * body.height
    attach = [z_j - 14, angle, *np.linspace(angle, z_xs, 6)[1:]]
    for n in range(1, 13):
        vert = spine.vertebrae[f"T{n}"]
        u, vv, w = vert.frame[:, 0], vert.frame[:, 1], vert.frame[:, 2]
        for side in (1, -1):
            head = (vert.center + side * u * (vert.width / 2 + 1) + vv * (vert.depth * 0.3)
                    + w * (vert.height * 0.3))
            tub = vert.canal + side * u * (vert.canal_axes[0] + 20) + vv * 6 + w * 2
            # Each hemithorax's rib runs on an ellipse centred cx lateral of the midline (a "stadium"
            # cross-section: flat back, the rib angle the most posterior point), reaching |x| = A.
            cx = (24.0 if n == 1 else 34.0) * ws
            A = _RIB_A[n - 1] * ws - cx
            if n <= 7:
                z_end = attach[n - 1] - 6
                y_front = st_y(attach[n - 1])
            else:
                z_end = attach[6] - 10 - 14 * (n - 7)
                y_front = st_y(attach[6]) + 6 * (n - 7)
            y_back = tub[1] + 14
            B = (y_back - y_front) / 2
            yc = y_back - B
            phi0 = math.asin(float(np.clip((abs(tub[0]) + 10 - cx) / A, 0.0, 0.95)))
            if n <= 10:
                junction = _RIB_COSTOCHONDRAL_X[n - 1] * ws
                phi1 = math.pi - math.asin(float(np.clip((junction - cx) / A, 0.0, 0.95)))
            else:
                phi1 = {11: 0.60, 12: 0.46}[n] * math.pi
            drop_full = tub[2] - z_end
            if n > 10:
                drop_full = tub[2] - (attach[6] - 40 - 10 * (n - 10))
            phis = np.linspace(phi0, phi1, 9)
            tau = (phis - phi0) / (math.pi - phi0)
            z = tub[2] - drop_full * tau**1.25
            arc = np.stack([side * (cx + A * np.sin(phis)), yc + B * np.cos(phis), z], axis=1)
            ctrl = np.vstack([head, tub, arc])
            out[side, n] = {
                "side": side, "n": n, "control": ctrl, "A": A, "B": B, "yc": yc, "cx": cx,
                "mid_z": float(tub[2] - 0.45 * drop_full), "end": arc[-1],
                "attach": (side * (14.0 if n > 1 else 20.0) * ws, st_y(attach[min(n, 7) - 1]),
                           attach[min(n, 7) - 1]),
            }
    return out


def _paint_ribs(cv: Canvas, ribs: dict, step: float) -> None:
    cartilage_curves: dict[tuple[int, int], Curve] = {}
    for (side, n), rib in sorted(ribs.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        a, b = (3.5, 7.0) if n == 1 else (5.5, 3.2) if n < 11 else (4.5, 3.0)
        curve = Curve.through(rib["control"], a, b, [0, 0, 1], step)
        hit = tube(cv, curve)
        cv.paint(f"rib_{'left' if side == 1 else 'right'}_{n}", hit, _bone_hu(hit, 1.6, 1300.0, 320.0, cv.h))
        if n <= 10:
            end = rib["end"]
            direction = curve.tangent[-1]
            if n <= 7:
                target = np.asarray(rib["attach"])
            else:
                above = cartilage_curves[side, n - 1]
                target = above.at(0.45)
            mid = end + direction * 12.0
            ctrl = [end - direction * 2.0, mid, target]
            if np.linalg.norm(target - mid) < 8:
                ctrl = [end - direction * 2.0, target]
            cart = Curve.through(ctrl, 5.0, 3.5, [0, 0, 1], step)
            cartilage_curves[side, n] = cart
            hit = tube(cv, cart)
            cv.paint("costal_cartilages", hit, 130.0, cv.labels[hit.idx] == 0)


def _paint_sternum(cv: Canvas, st_y: Callable[[float], float], z_j: float, z_xs: float, z_tip: float,
                   ws: float, step: float) -> None:
    zs = np.array([z_j + 4, z_j - 20, z_j - 48, (z_j - 48 + z_xs) / 2, z_xs, z_tip])
    ctrl = [[0.0, st_y(z), z] for z in zs]
    half_width = np.array([27, 26, 15, 16, 13, 6]) * ws
    half_thick = np.array([7, 7, 5.5, 6, 5, 3])
    curve = Curve.through(ctrl, half_width, half_thick, [1, 0, 0], step)
    hit = tube(cv, curve, n=3.0)
    cv.paint("sternum", hit, _bone_hu(hit, 1.2, 800.0, 260.0, cv.h))


# ----------------------------------------------------------------------------------------------- lungs
def _paint_lungs(cv: Canvas, spine: _Spine, body: _Body, ribs: dict, cage: tuple[np.ndarray, ...],
                 diaphragm: Callable, st_y: Callable[[float], float]) -> None:
    cage_z, cage_a, cage_b, cage_yc, cage_cx = cage
    v = spine.vertebrae
    apex_z = v["T1"].center[2] + 12 + 4 * body.jitter["lung"][0]
    width = (cage_a + cage_cx).max()
    lo = np.array([-width, (cage_yc - cage_b).min(), cage_z.min() - 80])
    hi = np.array([width, (cage_yc + cage_b).max(), apex_z + 5])
    box = cv.box(lo, hi)
    if box is None:
        return
    # Oblique fissure: from the posterior chest at T4/T5 to the anterior 6th costochondral junction.
    p_post = np.array([spine.y_at(v["T4"].center[2]) + 25, (v["T4"].center[2] + v["T5"].center[2]) / 2])
    rib6 = ribs[1, 6]["end"]
    p_ant = np.array([rib6[1], rib6[2] - 10])
    d = p_ant - p_post
    normal = np.array([-d[1], d[0]])  # in the (y, z) plane; positive side = anterior-superior
    if normal[1] < 0:
        normal = -normal
    z_horizontal = ribs[-1, 4]["end"][2] + 5
    x = cv.axes[0][box[0]][:, None, None]
    y = cv.axes[1][box[1]][None, :, None]
    # Slabs of slices bound the full-block temporaries (a few hundred MB at 1 mm otherwise).
    chunk = max(1, 2_000_000 // (x.size * y.size))
    for k0 in range(box[2].start, box[2].stop, chunk):
        sl = (box[0], box[1], slice(k0, min(k0 + chunk, box[2].stop)))
        z = cv.axes[2][sl[2]][None, None, :]
        zz = z[0, 0]
        # Inner wall of the cage: the rib stadium less ~8 mm (rib and intercostal muscle), narrowing to
        # the apex above rib 1.
        a = np.interp(zz, np.r_[cage_z, apex_z], np.r_[cage_a, 16.0]) - 8
        b = np.interp(zz, np.r_[cage_z, apex_z], np.r_[cage_b, 18.0]) - 7
        yc = np.interp(zz, np.r_[cage_z, apex_z], np.r_[cage_yc, cage_yc[-1] + 20])
        cx = np.interp(zz, cage_z, cage_cx)
        in_cage = (np.maximum(np.abs(x) - cx, 0.0) / a) ** 2 + ((y - yc) / b) ** 2 <= 1.0
        above = z > diaphragm(x, y) + 1.0
        spine_y = spine.y_at(zz)[None, None, :]
        # Mediastinum: a rounded midline band in front of the spine (trachea and great vessels above,
        # the heart's own shape below), narrowing posteriorly; the paravertebral gutters stay lung.
        t_arch = np.clip((zz - v["T8"].center[2]) / max(v["T2"].center[2] - v["T8"].center[2], 1.0), 0, 1)
        half = (26.0 + 10.0 * np.sin(np.pi * t_arch))[None, None, :]
        front = np.asarray([st_y(float(q)) for q in zz])[None, None, :]
        depth = np.clip((y - front) / np.maximum(spine_y - front, 1.0), 0, 1)
        mediastinum = (np.abs(x - 5.0) < half * (1.0 - 0.35 * depth**2)) & (y < spine_y + 5)
        near_spine = (np.abs(x) < 24.0) & (y > spine_y - 22)
        lung = in_cage & above & ~mediastinum & ~near_spine & (z < apex_z)
        upper_side = (y - p_post[0]) * normal[0] + (z - p_post[1]) * normal[1] > 0
        ct = cv.ct[sl]
        labels = cv.labels[sl]
        for side, name_upper, name_lower in ((1, "lung_upper_lobe_left", "lung_lower_lobe_left"),
                                             (-1, "lung_upper_lobe_right", "lung_lower_lobe_right")):
            this = lung & (side * x > 0)
            upper = this & upper_side
            labels[this & ~upper_side] = LABEL_IDS[name_lower]
            if side == 1:
                labels[upper] = LABEL_IDS[name_upper]
            else:
                middle = upper & (z < z_horizontal)
                labels[upper & ~middle] = LABEL_IDS[name_upper]
                labels[middle] = LABEL_IDS["lung_middle_lobe_right"]
            ct[this] = -850.0


# ----------------------------------------------------------------------------------------------- bowel
def _paint_bowel(cv: Canvas, spine: _Spine, body: _Body, hip: np.ndarray, sym: np.ndarray,
                 in_deep: Callable, world: Callable, step: float) -> None:
    v = spine.vertebrae
    ws, ds = body.width, body.depth
    yb = {k: float(x.center[1]) for k, x in v.items()}
    zb = {k: float(x.center[2]) for k, x in v.items()}
    # Small bowel: a cluster of loops in the mid and lower abdomen (an ellipsoid envelope).
    off = body.offset("bowel", 10.0)
    size = body.size("bowel", 0.08)
    center = np.array([-5.0, yb["L4"] - 78 * ds, zb["L4"] + 8]) + off
    hit = superquadric(cv, center, np.array([88 * ws, 48 * ds, 72]) * size, axis_rotation("y", 8), 2.0, 2.0)
    pts = world(hit)
    keep = in_deep(hit) & (pts[:, 1] < spine.y_at(pts[:, 2]) - 22)
    cv.paint("small_bowel", hit, 25.0, keep)
    # Gas pockets: seeded small bubbles inside the bowel (CT only).
    rng = np.random.default_rng(np.random.SeedSequence([body.seed, 0xB0]))
    for _ in range(28):
        c = center + rng.uniform(-0.8, 0.8, 3) * np.array([80, 40, 65]) * size
        bubble = superquadric(cv, c, rng.uniform(5, 11, 3), None)
        cv.paint(None, bubble, -750.0, cv.labels[bubble.idx] == LABEL_IDS["small_bowel"])
    # Colon frame: cecum, ascending, hepatic flexure, transverse, splenic flexure, descending, sigmoid,
    # rectum along the sacrum.
    co = body.offset("colon", 8.0)
    ctrl = np.array([
        [-78 * ws, yb["L5"] - 70, zb["L5"] - 10],
        [-92 * ws, yb["L4"] - 40, zb["L4"] + 10],
        [-95 * ws, yb["L2"] - 35, zb["L2"] + 5],
        [-80 * ws, yb["L1"] - 60, zb["L1"] + 20],
        [-30 * ws, yb["L2"] - 120 * ds, zb["L2"] - 15],
        [30 * ws, yb["L2"] - 120 * ds, zb["L2"]],
        [85 * ws, yb["L1"] - 50, zb["T12"] + 15],
        [98 * ws, yb["L2"] - 10, zb["L2"]],
        [96 * ws, yb["L4"] - 10, zb["L4"]],
        [80 * ws, yb["L5"] - 30, zb["L5"] - 25],
        [30 * ws, sym[1] + 40, hip[2] + 35],
        [0.0, spine.y_at(hip[2] + 5) + 25, hip[2] + 5],
        [0.0, hip[1] + 45, hip[2] - 45],
    ]) + np.r_[co[0], co[1], co[2]] * np.array([1, 1, 1])
    radii = np.array([30, 26, 25, 24, 22, 22, 22, 19, 18, 16, 15, 20, 16.0])
    curve = Curve.through(ctrl, radii, radii, [0, 0, 1], step)
    hit = tube(cv, curve)
    # Gas where the colon is anterior/superior (transverse, flexures), stool elsewhere.
    # Supine: gas rises to the anterior (-y) half of the lumen, mostly in the transverse colon and the
    # flexures; stool elsewhere.
    frac = hit.param / max(len(curve.points) - 1, 1)
    anterior = world(hit)[:, 1] < curve.points[hit.param, 1]
    transverse = (frac > 0.22) & (frac < 0.62)
    ascending = (frac > 0.05) & (frac < 0.2) & (hit.rho < 0.6)
    gas = (transverse | ascending) & anterior
    hu = np.where(gas, -850.0, -150.0).astype(np.float32)
    cv.paint("colon", hit, hu, in_deep(hit))


# ---------------------------------------------------------------------------------------------- organs
def _paint_organs(cv: Canvas, spine: _Spine, body: _Body, dome_r: np.ndarray, dome_l: np.ndarray,
                  diaphragm: Callable, sym: np.ndarray, in_deep: Callable, world: Callable) -> None:
    v = spine.vertebrae
    ws, ds = body.width, body.depth
    yb = {k: float(x.center[1]) for k, x in v.items()}
    zb = {k: float(x.center[2]) for k, x in v.items()}

    def below_diaphragm(hit: Hit, margin: float = 2.0) -> np.ndarray:
        p = world(hit)
        return (p[:, 2] < diaphragm(p[:, 0], p[:, 1]) - margin) & in_deep(hit)

    # Stomach (left upper quadrant, gas in the fundus).
    c = np.array([55 * ws, dome_l[1] - 45 * ds, dome_l[2] - 62]) + body.offset("stomach", 8.0)
    ax = np.array([42 * ws, 32 * ds, 62]) * body.size("stomach", 0.1)
    rot = axis_rotation("y", -25 + body.angle("stomach", 8)[0]) @ axis_rotation("x", 15)
    hit = superquadric(cv, c, ax, rot)
    pts = world(hit)
    hu = np.where(pts[:, 2] > c[2] + 0.45 * ax[2], -900.0, 30.0).astype(np.float32)
    cv.paint("stomach", hit, hu, below_diaphragm(hit))

    # Liver: right lobe and left lobe, cut by the right dome.
    size = body.size("liver", 0.07)
    off = body.offset("liver", 7.0)
    right = superquadric(cv, np.array([-60 * ws, dome_r[1] + 8, dome_r[2] - 72]) + off,
                         np.array([80 * ws, 78 * ds, 78]) * size,
                         axis_rotation("y", -12 + body.angle("liver", 6)[0]))
    left = superquadric(cv, np.array([22 * ws, dome_r[1] - 38 * ds, dome_r[2] - 52]) + off,
                        np.array([58 * ws, 36 * ds, 34]) * size, axis_rotation("y", 18))
    hit = right.union(left)
    cv.paint("liver", hit, 60.0, below_diaphragm(hit))

    # Spleen: posterolateral under the left dome, along the 10th rib.
    c = np.array([92 * ws, yb["T11"] + 5, dome_l[2] - 58]) + body.offset("spleen", 7.0)
    rot = axis_rotation("z", 35 + body.angle("spleen", 8)[0]) @ axis_rotation("x", -20)
    hit = superquadric(cv, c, np.array([24, 45, 55]) * body.size("spleen", 0.1), rot)
    cv.paint("spleen", hit, 50.0, below_diaphragm(hit))

    # Kidneys: retroperitoneal beside the psoas, upper pole medial and posterior; right ~15 mm lower.
    for side, name in ((1, "kidney_left"), (-1, "kidney_right")):
        z = (zb["L1"] if side == 1 else (zb["L1"] + zb["L2"]) / 2 - 8) + body.offset(name, 8.0)[2]
        c = np.array([side * 74 * ws, yb["L1"] + 22 * ds, z]) + body.offset(name, 5.0) * np.array([1, 1, 0])
        rot = (axis_rotation("z", side * (-30 + body.angle(name, 6)[0])) @ axis_rotation("y", side * -14)
               @ axis_rotation("x", 12))
        hit = superquadric(cv, c, np.array([27, 22, 55]) * body.size(name, 0.08), rot)
        cv.paint(name, hit, 35.0, in_deep(hit))

    # Urinary bladder: behind the symphysis.
    fill = body.size("bladder", 0.15)
    c = np.array([0.0, sym[1] + 42 * ds, sym[2] + 28]) + body.offset("bladder", 4.0)
    hit = superquadric(cv, c, np.array([40, 33, 30]) * fill, None, 2.0, 2.4)
    cv.paint("urinary_bladder", hit, 10.0, in_deep(hit))


def _paint_mediastinum(cv: Canvas, spine: _Spine, body: _Body, dome_l: np.ndarray, diaphragm: Callable,
                       st_y: Callable[[float], float], world: Callable, step: float, c7_top: float) -> None:
    v = spine.vertebrae
    ws = body.width
    yb = {k: float(x.center[1]) for k, x in v.items()}
    zb = {k: float(x.center[2]) for k, x in v.items()}
    db = {k: float(x.depth) for k, x in v.items()}
    # Heart: long axis from right-posterior-superior to the apex left-anterior-inferior, on the diaphragm.
    ang = body.angle("heart", 6)
    axis = axis_rotation("z", ang[0]) @ np.array([0.58, -0.45, -0.68])
    c = np.array([22 * ws, st_y(zb["T8"]) + 62, dome_l[2] + 48]) + body.offset("heart", 6.0)
    hit = superquadric(cv, c, np.array([50, 45, 66]) * body.size("heart", 0.07),
                       orthonormal_frame(axis, [0, 0, 1]))
    p = world(hit)
    cv.paint("heart", hit, 45.0, p[:, 2] > diaphragm(p[:, 0], p[:, 1]) + 1.0)
    # Aorta: root, ascending, arch over to the left of the spine, descending to the L4 bifurcation.
    def front(level: str, gap: float) -> float:
        return yb[level] - db[level] / 2 - gap

    ctrl = [
        [8, c[1] - 5, c[2] + 30], [4, c[1] - 20, zb["T5"]], [6, front("T4", 38), zb["T3"] + 6],
        [18, front("T4", 12), zb["T3"] + 4], [24, front("T5", 8), zb["T5"]], [22, front("T7", 10), zb["T7"]],
        [16, front("T10", 12), zb["T10"]], [8, front("L1", 14), zb["L1"]], [6, front("L3", 14), zb["L3"]],
        [4, front("L4", 12), zb["L4"]],
    ]
    r = [15, 15, 14, 13, 12, 12, 11, 10, 9, 9]
    hit = tube(cv, Curve.through(ctrl, r, r, [1, 0, 0], step))
    cv.paint("aorta", hit, 45.0)
    # Esophagus: behind the trachea, in front of the spine, through the hiatus into the stomach.
    ctrl = [[0, front("C7", 8), c7_top + 6], [2, front("T2", 8), zb["T2"]], [4, front("T5", 6), zb["T5"]],
            [4, front("T8", 26), zb["T8"]], [14, front("T10", 34), zb["T10"]],
            [34 * ws, front("T11", 40), zb["T11"]]]
    hit = tube(cv, Curve.through(ctrl, 8, 6, [1, 0, 0], step))
    cv.paint("esophagus", hit, 40.0)
    # Trachea to the carina at T5, with the two main bronchi (air).
    carina = np.array([0.0, front("T5", 28), zb["T5"]])
    ctrl = [[0, front("C7", 26), c7_top + 6], [0, front("T2", 28), zb["T2"]], carina]
    hit = tube(cv, Curve.through(ctrl, 9, 9, [1, 0, 0], step))
    cv.paint("trachea", hit, -1000.0)
    for side in (1, -1):
        ctrl = [carina, carina + np.array([side * 22, 4, -14]), carina + np.array([side * 42, 10, -26])]
        hit = tube(cv, Curve.through(ctrl, 6, 6, [0, 0, 1], step))
        cv.paint("trachea", hit, -1000.0)


# --------------------------------------------------------------------------------------------- muscles
def _paint_muscles(cv: Canvas, spine: _Spine, body: _Body, hip_centers: dict, s1_top: np.ndarray,
                   in_deep: Callable, step: float) -> None:
    v = spine.vertebrae
    ws, ds, hs = body.width, body.depth, body.height
    yb = {k: float(x.center[1]) for k, x in v.items()}
    zb = {k: float(x.center[2]) for k, x in v.items()}
    for side in (1, -1):
        sname = "left" if side == 1 else "right"
        hc = hip_centers[side]
        # Gluteus maximus (superficial, posterior), medius (on the outer ilium), minimus (deepest).
        hit = superquadric(cv, hc + np.array([side * -8, 72 * ds, -10 * hs]), np.array([72, 38, 92]) * ws,
                           axis_rotation("y", side * 28) @ axis_rotation("x", -15), 2.0, 2.0)
        cv.paint(f"gluteus_maximus_{sname}", hit, 48.0, in_deep(hit))
        hit = superquadric(cv, hc + np.array([side * 30 * ws, 12, 62 * hs]), np.array([22, 58, 46]) * ws,
                           axis_rotation("y", side * -22))
        cv.paint(f"gluteus_medius_{sname}", hit, 48.0, in_deep(hit))
        hit = superquadric(cv, hc + np.array([side * 14 * ws, 10, 40 * hs]), np.array([12, 40, 30]) * ws,
                           axis_rotation("y", side * -22))
        cv.paint(f"gluteus_minimus_{sname}", hit, 48.0, in_deep(hit))
        # Iliopsoas: psoas from T12 along the lumbar spine, over the pelvic brim, in front of the hip,
        # to the lesser trochanter; iliacus in the iliac fossa.
        ctrl = [
            [side * 24 * ws, yb["T12"] + 6, zb["T12"]], [side * 34 * ws, yb["L2"] + 6, zb["L2"]],
            [side * 48 * ws, yb["L4"] - 4, zb["L4"]], [side * 60 * ws, yb["L5"] - 22, zb["L5"] - 12],
            [side * 74 * ws, hc[1] - 40, hc[2] + 28], hc + np.array([side * -4, -34, -8]),
            hc + np.array([side * 4, -6, -56]),
        ]
        r = [8, 14, 20, 23, 24, 19, 11]
        hit = tube(cv, Curve.through(ctrl, r, r, [1, 0, 0], step))
        cv.paint(f"iliopsoas_{sname}", hit, 48.0, in_deep(hit))
        hit = superquadric(cv, hc + np.array([side * -8 * ws, -8, 62 * hs]), np.array([14, 38, 40]) * ws,
                           axis_rotation("y", side * 25))
        cv.paint(f"iliopsoas_{sname}", hit, 48.0, in_deep(hit) & (cv.labels[hit.idx] == 0))
        # Autochthon: lateral to the spinous processes, from the sacrum to the top.
        levels = ["L5", "L4", "L3", "L2", "L1", "T12", "T10", "T8", "T6", "T4", "T2", "C7"]
        ctrl = [s1_top + np.array([side * 24, 55, -45])]
        ctrl += [v[lv].canal + np.array([side * (30 if lv[0] == "L" else 26) * ws, 22, 0]) for lv in levels]
        ap = [16] + [24 if lv[0] == "L" else 17 for lv in levels]
        lat = [14] + [24 if lv[0] == "L" else 18 for lv in levels]
        curve = Curve.through(ctrl, np.asarray(ap) * ds, np.asarray(lat) * ws, [0, 1, 0], step)
        hit = tube(cv, curve)
        cv.paint(f"autochthon_{sname}", hit, 48.0, in_deep(hit))


# ----------------------------------------------------------------------------------------------- spine
def _paint_spine(cv: Canvas, spine: _Spine, step: float) -> None:
    for c, frame, height, width, depth in spine.discs:
        hit = superquadric(cv, c, (width / 2 * 0.97, depth / 2 * 0.96, height / 2 + 0.8), frame, 2.3, 4.0)
        cv.paint(None, hit, 90.0, cv.labels[hit.idx] == 0)
    for level, vert in spine.vertebrae.items():
        u, vv, w = vert.frame[:, 0], vert.frame[:, 1], vert.frame[:, 2]
        lumbar = level[0] == "L"
        hit = superquadric(cv, vert.center, (vert.width / 2, vert.depth / 2, vert.height / 2), vert.frame,
                           2.3, 6.0)
        cv.paint(vert.name, hit, _bone_hu(hit, 1.5, 800.0, 230.0, cv.h))
        # Posterior arch: pedicles and laminae as a ring around the canal.
        rx, ry = vert.canal_axes
        thick = 4.5 if lumbar else 3.5
        theta = np.linspace(-2.0, 2.0, 11)
        ring = [vert.canal + (rx + thick) * math.sin(t) * u + (ry + thick) * math.cos(t) * vv for t in theta]
        arch = Curve.through(ring, vert.height * 0.33, thick, w, step)
        hits = [tube(cv, arch)]
        lamina = vert.canal + (ry + thick) * vv
        # Spinous process: posterior and inferior (steep in the mid-thoracic spine).
        tilt = math.radians(15 if lumbar else 40 if level in ("T1", "T2", "C7", "T11", "T12") else 55)
        length = 32 if lumbar else 40 if level != "C7" else 36
        direction = math.cos(tilt) * vv - math.sin(tilt) * w
        sp = Curve.through([lamina - direction * 2, lamina + direction * length], 8 if lumbar else 5, 3.0,
                           w, step)
        hits.append(tube(cv, sp))
        # Transverse processes.
        length = {"L3": 30, "L2": 27, "L4": 26, "L1": 22, "L5": 24}.get(level, 24)
        for side in (1, -1):
            base = vert.canal + side * (rx + thick * 0.5) * u
            if lumbar:
                d = side * 0.95 * u + 0.3 * vv
            else:
                d = side * 0.78 * u + 0.58 * vv + 0.12 * w
            d = d / np.linalg.norm(d)
            tip = base + d * length
            hits.append(tube(cv, Curve.through([base, tip], 5.0 if lumbar else 4.5, 3.2, w, step)))
        for hit in hits:
            cv.paint(vert.name, hit, _bone_hu(hit, 1.2, 850.0, 300.0, cv.h))


def _paint_sacrum(cv: Canvas, s1_top: np.ndarray, sacral_dir: np.ndarray, body: _Body, step: float) -> None:
    ws, hs = body.width, body.height
    # Sacral axis: from the S1 endplate down and back, curving forward at the coccyx.
    down = sacral_dir
    ctrl = [s1_top - down * 2, s1_top + down * 30 * hs, s1_top + down * 60 * hs + np.array([0, 6, 0]),
            s1_top + down * 88 * hs + np.array([0, 4, -4]), s1_top + down * 110 * hs + np.array([0, -6, -14])]
    half_width = np.array([52, 46, 33, 19, 8]) * ws * body.pelvis
    half_thick = np.array([19, 16, 12, 8, 4.5])
    curve = Curve.through(ctrl, half_width, half_thick, [1, 0, 0], step)
    hit = tube(cv, curve, n=3.0)
    cv.paint("sacrum", hit, _bone_hu(hit, 1.5, 800.0, 260.0, cv.h))
    # S1: the first sacral body, labelled apart as TotalSegmentator does.
    frame = orthonormal_frame(down * -1.0, [1, 0, 0])
    hit = superquadric(cv, s1_top + down * 14 * hs, (24 * ws, 17, 14 * hs), frame, 2.3, 6.0)
    cv.paint("vertebrae_S1", hit, _bone_hu(hit, 1.5, 800.0, 240.0, cv.h))


def _paint_hip(cv: Canvas, side: int, hc: np.ndarray, head_r: float, s1_top: np.ndarray,
               sym: np.ndarray, body: _Body, step: float) -> None:
    name = "hip_left" if side == 1 else "hip_right"
    ws, ds, hs = body.width, body.depth, body.height * body.pelvis
    s = side
    hits: list[Hit] = []
    # Iliac wing: a fan of plate cross-sections from the crest toward the acetabulum.
    crest = np.array([
        [s * 38, s1_top[1] + 48 * ds, s1_top[2] - 28 * hs],  # PSIS
        [s * 70 * ws, s1_top[1] + 38 * ds, s1_top[2] + 18 * hs],
        [s * 108 * ws, hc[1] + 42 * ds, s1_top[2] + 36 * hs],  # crest top
        [s * 126 * ws, hc[1] + 2, s1_top[2] + 22 * hs],
        [s * 116 * ws, hc[1] - 42 * ds, hc[2] + 66 * hs],  # ASIS
    ])
    target = hc + np.array([s * -10, 8, 30 * hs])
    to_target = target - crest
    lengths = np.linalg.norm(to_target, axis=1)
    mid = crest + to_target * 0.5
    ref = to_target / lengths[:, None]
    wing = Curve.through(mid, lengths * 0.5 + 4, 5.0, ref, step)
    hits.append(tube(cv, wing, n=4.0))
    rim = Curve.through(crest, 6.5, 6.5, [0, 0, 1], step)
    hits.append(tube(cv, rim))
    # Sciatic buttress from the sacroiliac joint to the posterior acetabulum, and the auricular part.
    si = s1_top + np.array([s * 46 * ws, 28, -40 * hs])
    buttress = Curve.through([si, (si + hc) / 2 + np.array([s * 8, 6, 0]), hc + np.array([s * -8, 22, 12])],
                             12, 12, [0, 0, 1], step)
    hits.append(tube(cv, buttress))
    hits.append(superquadric(cv, si + np.array([s * 2, -4, 6]), (12, 24, 30), axis_rotation("x", 30)))
    # Ilium body above the acetabulum, and the acetabular socket (opening lateral, anterior, inferior).
    hits.append(superquadric(cv, hc + np.array([s * -4, 6, 34 * hs]), (18, 24, 28)))
    opening = np.array([s * 0.70, -0.35, -0.62])
    opening /= np.linalg.norm(opening)
    socket = superquadric(cv, hc, (head_r + 13,) * 3)
    d = cv.world(socket.idx) - hc
    r = np.linalg.norm(d, axis=1)
    keep = (r >= head_r + 1.5) & (d @ opening <= 0.25 * (head_r + 13))
    hits.append(socket.subset(keep))
    # Pubis: superior ramus to the symphysis, pubic body; inferior ramus to the ischial tuberosity;
    # ischium from the acetabulum down to the tuberosity.
    sup = [hc + np.array([s * -14, -22, -2]), np.array([s * 42 * ws, sym[1] + 4, sym[2] + 14]),
           np.array([s * 14, sym[1], sym[2] + 6])]
    hits.append(tube(cv, Curve.through(sup, 9, 9, [0, 0, 1], step)))
    hits.append(superquadric(cv, np.array([s * 12, sym[1], sym[2] - 6]), (9, 12, 22)))
    tuber = hc + np.array([s * -34 * ws, 26, -62 * hs])
    inf = [np.array([s * 14, sym[1] + 4, sym[2] - 22]), np.array([s * 34 * ws, sym[1] + 32, sym[2] - 44]),
           tuber]
    hits.append(tube(cv, Curve.through(inf, 7.5, 7.5, [0, 0, 1], step)))
    isch = [hc + np.array([s * -6, 20, -14]), tuber + np.array([0, -2, 10])]
    hits.append(tube(cv, Curve.through(isch, 13, 13, [1, 0, 0], step)))
    hits.append(superquadric(cv, tuber, (12, 15, 18)))
    for hit in hits:
        cv.paint(name, hit, _bone_hu(hit, 1.4, 900.0, 280.0, cv.h))


def _paint_femur(cv: Canvas, side: int, hc: np.ndarray, head_r: float, z_end: float, step: float) -> None:
    name = "femur_left" if side == 1 else "femur_right"
    s = side
    hits: list[Hit] = []
    hits.append(superquadric(cv, hc, (head_r,) * 3))
    neck = [hc, hc + np.array([s * 26, 5, -17]), hc + np.array([s * 46, 10, -34])]
    hits.append(tube(cv, Curve.through(neck, 16.5, 13.5, [0, 0, 1], step)))
    hits.append(superquadric(cv, hc + np.array([s * 62, 14, -26]), (15, 19, 24)))
    hits.append(superquadric(cv, hc + np.array([s * 30, 20, -62]), (9, 9, 11)))
    for hit in hits:
        cv.paint(name, hit, _bone_hu(hit, 1.5, 1000.0, 330.0, cv.h))
    length = hc[2] - z_end
    shaft = [hc + np.array([s * 54, 12, -38]), hc + np.array([s * 48, 6, -110]),
             np.array([hc[0] + s * (54 - 0.13 * length), hc[1] + 2, z_end])]
    curve = Curve.through(shaft, [17, 15, 14], [17, 15, 14], [1, 0, 0], step)
    hit = tube(cv, curve)
    cv.paint(name, hit, _bone_hu(hit, 5.0, 1300.0, 30.0, cv.h))


def _paint_scapulae_clavicles(cv: Canvas, spine: _Spine, body: _Body, cage: tuple[np.ndarray, ...],
                              st_y: Callable[[float], float], z_j: float, step: float) -> None:
    cage_z, cage_a, cage_b, cage_yc, cage_cx = cage
    v = spine.vertebrae
    ws = body.width
    zb = {k: float(x.center[2]) for k, x in v.items()}

    def chest_back(x: np.ndarray, z: np.ndarray) -> np.ndarray:
        a = np.interp(z, cage_z, cage_a)
        b = np.interp(z, cage_z, cage_b)
        yc = np.interp(z, cage_z, cage_yc)
        cx = np.interp(z, cage_z, cage_cx)
        return yc + b * np.sqrt(np.clip(1 - (np.maximum(np.abs(x) - cx, 0) / a) ** 2, 0, 1))

    for side in (1, -1):
        s = side
        sname = "left" if side == 1 else "right"
        # Blade: a triangle (superior angle, inferior angle, glenoid neck) draped over the posterior chest.
        sup = np.array([s * 62 * ws, zb["T2"] + 4])
        inf = np.array([s * 88 * ws, zb["T7"] - 4])
        lat = np.array([s * 128 * ws, zb["T3"] + 4])
        rows = []
        for t in np.linspace(0, 1, 14):
            left_edge = sup + t * (inf - sup)
            right_edge = lat + t * (inf - lat)
            rows.append([left_edge + q * (right_edge - left_edge) for q in np.linspace(0, 1, 12)])
        pts = np.asarray(rows).reshape(-1, 2)
        y = chest_back(pts[:, 0], pts[:, 1]) + 14
        y = np.where(np.abs(pts[:, 0]) > 100 * ws, y - (np.abs(pts[:, 0]) - 100 * ws) * 0.6, y)
        # Plate tubes along each row of the draped triangle (superior -> lateral direction).
        grid = np.stack([pts[:, 0], y, pts[:, 1]], axis=1).reshape(14, 12, 3)
        hits = []
        for row in grid[:-1]:
            if np.linalg.norm(row[-1] - row[0]) > 4:
                normal = np.cross(row[-1] - row[0], [0, 1, 0])
                hits.append(tube(cv, Curve.through([*row[::3].tolist(), row[-1].tolist()], 6.0, 3.5,
                                                   normal / np.linalg.norm(normal), step)))
        # Lateral border (thick), glenoid, spine of the scapula and acromion, coracoid.
        lat3 = np.array([lat[0], chest_back(np.array([lat[0]]), np.array([lat[1]]))[0] + 14 - 17, lat[1]])
        inf3 = grid[-1, 0]
        hits.append(tube(cv, Curve.through([lat3, (lat3 + inf3) / 2 + np.array([0, 4, 0]), inf3], 6, 6,
                                           [0, 1, 0], step)))
        glenoid = lat3 + np.array([s * 20 * ws, -14, 0])
        hits.append(superquadric(cv, glenoid, (12, 18, 20)))
        medial = grid[4, 0] + np.array([0, 2, 0])
        acromion = np.array([s * 150 * ws, glenoid[1] + 24, glenoid[2] + 30])
        spine_of_scapula = [medial, (medial + acromion) / 2 + np.array([0, 14, 8]), acromion]
        hits.append(tube(cv, Curve.through(spine_of_scapula, 7, 5, [0, 0, 1], step)))
        coracoid = [glenoid + np.array([-s * 6, -8, 18]), glenoid + np.array([-s * 16, -34, 22])]
        hits.append(tube(cv, Curve.through(coracoid, 6, 6, [0, 0, 1], step)))
        for hit in hits:
            cv.paint(f"scapula_{sname}", hit, _bone_hu(hit, 1.2, 750.0, 300.0, cv.h))
        # Clavicle: S-shaped, from the sternal notch to the acromion.
        med = np.array([s * 24 * ws, st_y(z_j) - 2, z_j + 8])
        ctrl = [med, med + np.array([s * 36 * ws, -14, 10]), med + np.array([s * 80 * ws, -4, 18]),
                acromion + np.array([-s * 22, -16, 6]), acromion + np.array([-s * 4, -6, 4])]
        hit = tube(cv, Curve.through(ctrl, [9, 8, 7, 6, 6], [8, 7, 6, 5, 5], [0, 0, 1], step))
        cv.paint(f"clavicula_{sname}", hit, _bone_hu(hit, 1.5, 950.0, 300.0, cv.h))


# ------------------------------------------------------------------------------------------------- API
@functools.lru_cache(maxsize=4)
def _cached(seed: int, spacing: float, variation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    labels, ct, lo = _build(seed, spacing, variation)
    for array in (labels, ct, lo):
        array.setflags(write=False)
    return labels, ct, lo


def torso(seed: int = 0, spacing_mm: float = 2.0, *, variation: float = 1.0, cache: bool = True) -> Phantom:
    """A seeded parametric torso phantom (mid-femur to C7), labelled with TotalSegmentator v2 names.

    Parameters
    ----------
    seed : int
        Body draw (size, proportions, fat, spinal curvature, organ positions, sizes and orientations).
        Same arguments -> bit-identical volumes; the anatomy of a seed does not depend on the spacing.
    spacing_mm : float, mm
        Isotropic voxel size (0.5 to 10). 2 mm gives about 190 x 165 x 410 voxels.
    variation : float
        Scale of the random variation: 0 gives the nominal body for every seed, 1 the realistic ranges
        (module docstring), up to 2.
    cache : bool
        Keep the last four generated volumes of spacings >= 1.5 mm in memory (returned phantoms hold
        copies); finer phantoms (0.8 GB at 1 mm) are always built afresh.

    Returns
    -------
    Phantom
        ``ct`` (HU, float32), ``labels`` (int16, TotalSegmentator v2 ids, `LABEL_IDS`) on an
        axis-aligned LPS grid with the origin at the L3/L4 disc centre.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    if isinstance(spacing_mm, bool) or not isinstance(spacing_mm, int | float) or not (
        0.5 <= float(spacing_mm) <= 10.0
    ):
        raise ValueError(f"spacing_mm: expected a voxel size in [0.5, 10] mm, got {spacing_mm!r}")
    if isinstance(variation, bool) or not isinstance(variation, int | float) or not 0.0 <= variation <= 2.0:
        raise ValueError(f"variation: expected a factor in [0, 2], got {variation!r}")
    key = (int(seed), float(spacing_mm), float(variation))
    if cache and spacing_mm >= 1.5:
        labels, ct, lo = _cached(*key)
        labels, ct = labels.copy(), ct.copy()
    else:
        labels, ct, lo = _build(*key)
    affine = torch.eye(4, dtype=torch.float64)
    affine[:3, :3] *= float(spacing_mm)
    affine[:3, 3] = torch.from_numpy(np.array(lo, dtype=np.float64))
    grid = VoxelGrid(labels.shape, affine)
    names = {i: n for i, n in TOTALSEGMENTATOR_V2_LABELS.items()}
    return Phantom(torch.from_numpy(ct), torch.from_numpy(labels), grid, names)

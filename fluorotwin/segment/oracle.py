"""A phantom oracle segmenter with a seeded, calibrated error model.

`OracleSegmenter(phantom)` returns the logits a text-prompted model would return if it knew the phantom's
ground truth, degraded by the failure modes seen with FluoroSAM on real images (Killeen et al.): ragged
boundaries, erosion or dilation, missed parts, false-positive blobs, small shifts and warps, and confusion
with neighbouring repeated structures (a vertebra level or a rib one off: DICE 0.04 and 0.02 in the paper).

Error model
-----------
Everything is computed on the signed distance `d` (pixels, positive inside) of the projected ground-truth
mask at the output resolution; logits are `clip(d / softness, -12, 12)`, so severity 0 gives the exact
mask (logit > 0 exactly on it). For severity `s` (per prompt), with `L` = sqrt(mask area) in pixels (the
object's size) and every random number drawn *before* scaling by `s` (so the error grows smoothly with `s`
for a fixed seed, which makes calibration a one-dimensional monotone search):

* confusion: with probability min(1, 0.3 s) a prompt made of numbered vertebrae or ribs is answered with
  the structure(s) one (or two) positions up or down the spine or ribcage;
* shift: a translation of 0.06 s L (normal per axis); warp: a smooth displacement field of amplitude
  0.05 s L (cubic interpolation of a 5 x 5 normal grid);
* erosion/dilation: d += 0.1 s L z, z normal; boundary noise: d += 0.06 s L n(x), n a smooth unit field;
* missed parts: each of 3 discs of radius (0.15..0.45) L centred in the mask is cut out with probability
  min(1, 0.25 s);
* false positives: each of 3 discs of radius (0.1..0.35) L anywhere in the image is added with probability
  min(1, 0.2 s);
* softness (the logit slope) grows with s: 1 + 2 s pixels.

Draws are seeded by (seed, view id, prompt): the same triple always gives the same logits, at any
resolution (the random fields live on fixed coarse grids), in any call order. A view without a `view_id`
is identified by its projection matrix.

Predicted IoU
-------------
Like FluoroSAM, the oracle reports a confidence per (view, prompt) (`segment_with_confidence`, see
`fluorotwin.segment.protocol`): an imitation of a SAM-family IoU head,

    iou = clip(dice + IOU_NOISE_SD * min(1, s) * z, 0, 1),   z ~ N(0, 1) seeded like the error draws,

where `dice` is the true 2D DICE of the returned mask (logits > 0) with the prompt's projected ground
truth at the logits' resolution (1 when both are empty: "nothing there" answered correctly). Severity 0
gives exactly 1. `IOU_NOISE_SD` = 0.4 is chosen so that over many (view, prompt) pairs of the torso
phantom with per-prompt severities calibrated to the paper's Table 1 the Pearson correlation between the
predicted IoU and the true DICE is about 0.6, inside the 0.5-0.7 of SAM-family IoU heads: 0.61 over 370
pairs (torso at 6 mm, 16 Loop-X views, 64² logits), 0.63 over 532 (8 mm, 24 views). It is lower where
the DICE varies less (one prompt at one severity). The imitation knows the truth, so an answer confused
with a neighbouring level is rated low, where a real head can be confidently wrong.

Caches
------
Ground-truth masks and error fields are cached under the camera's exact identity (the bytes of K and
`camera_from_world`, the image size), never the `view_id` alone: two views that share an id but not a
camera are two views. Every cache is guarded by a lock, so one oracle may serve several threads. The
cached masks are read-only and `ground_truth` hands out copies, so no caller can change a later answer.
"""

from __future__ import annotations

import functools
import re
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .._checks import check_image_size, clip_text
from ..backproject import numba_available
from ..geometry.camera import Camera
from ..views import View
from ._cache import LRUCache, camera_key
from .protocol import check_prompts, check_view_and_prompts, is_finite_number

#: Logit magnitude far from a boundary (sigmoid(12) = 1 - 6e-6).
LOGIT_CLIP = 12.0
#: Standard deviation of the oracle's predicted-IoU error at severity >= 1 (see the module docstring).
IOU_NOISE_SD = 0.4
#: Extra seed word of the predicted-IoU noise: an independent stream, so the error draws stay unchanged.
_IOU_STREAM = 0x10D
_SPINE = ([f"C{i}" for i in range(1, 8)] + [f"T{i}" for i in range(1, 13)]
          + [f"L{i}" for i in range(1, 6)] + ["S1"])
_VERTEBRA = re.compile(r"^vertebrae_([CTLS]\d+)$")
_RIB = re.compile(r"^rib_(left|right)_(\d+)$")


def neighbour_names(names: Iterable[str], offset: int) -> frozenset[str]:
    """TotalSegmentator names of the repeated structures `offset` positions away (vertebra levels, ribs).

    A module-level helper of the confusion error (not exported from `fluorotwin.segment`).

    Names that are not numbered vertebrae or ribs, and positions past the ends, are dropped: the result
    is empty when there is nothing to confuse the structures with.
    """
    out = set()
    for name in names:
        if (m := _VERTEBRA.match(name)) and m.group(1) in _SPINE:
            k = _SPINE.index(m.group(1)) + offset
            if 0 <= k < len(_SPINE):
                out.add(f"vertebrae_{_SPINE[k]}")
        elif m := _RIB.match(name):
            k = int(m.group(2)) + offset
            if 1 <= k <= 12:
                out.add(f"rib_{m.group(1)}_{k}")
    return frozenset(out)


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """(h, w) float32 pixels: distance to the mask boundary, positive inside, negative outside.

    A module-level helper of the error model (not exported from `fluorotwin.segment`).

    Uses pixel-centre Euclidean distances shifted by half a pixel, so `signed_distance(m) > 0` is
    exactly `m`. An empty mask gives a large negative constant; a full one a large positive constant.
    """
    m = np.asarray(mask, dtype=bool)
    big = float(sum(m.shape))
    if not m.any():
        return np.full(m.shape, -big, dtype=np.float32)
    if m.all():
        return np.full(m.shape, big, dtype=np.float32)
    from scipy import ndimage  # on first use, so that `import fluorotwin` stays light

    inside = ndimage.distance_transform_edt(m)
    outside = ndimage.distance_transform_edt(~m)
    return np.where(m, inside - 0.5, 0.5 - outside).astype(np.float32)


def _structure_names(phantom: Any) -> set[str] | None:
    """The structure names a phantom holds: `structures` (name -> ids), or `names` (ids -> name, or names)."""
    structures = getattr(phantom, "structures", None)
    if isinstance(structures, Mapping):
        return set(structures)
    names = getattr(phantom, "names", None)
    if isinstance(names, Mapping):
        return set(names.values())
    return set(names) if names is not None else None


def _stable_key(value: object) -> int:
    return zlib.crc32(repr(value).encode())


def _smooth_field(rng: np.random.Generator, nodes: int, shape: tuple[int, int]) -> np.ndarray:
    """A smooth zero-mean field of about unit std on `shape`, cubic-interpolated from a nodes² normal grid.

    The cubic-spline interpolation (`scipy.ndimage.map_coordinates`, order 3, mode "nearest") of a
    pixel grid is separable: rows and columns are each a fixed linear map of the nodes, so the field is
    `rows @ coarse @ cols.T`, equal to the 2D interpolation to within 1e-14 and 30x faster.
    """
    coarse = rng.standard_normal((nodes, nodes))
    return _cubic_weights(nodes, shape[0]) @ coarse @ _cubic_weights(nodes, shape[1]).T


@functools.lru_cache(maxsize=32)
def _cubic_weights(nodes: int, n: int) -> np.ndarray:
    """(n, nodes) float64: column j is the cubic-spline interpolation of the j-th unit vector of `nodes`
    values at n evenly spaced positions from the first node to the last (read-only: it is cached)."""
    from scipy import ndimage

    positions = [np.linspace(0, nodes - 1, n)]
    unit = np.eye(nodes)
    weights = np.stack([ndimage.map_coordinates(unit[j], positions, order=3, mode="nearest")
                        for j in range(nodes)], axis=1)
    weights.flags.writeable = False
    return weights


def ray_label_bits(labels: np.ndarray, grid: Any, camera: Camera, *, step_fraction: float = 0.5,
                   chunk: int = 4096, backend: str = "auto") -> np.ndarray:
    """(h, w, 2) uint64: per pixel, the bit set of the label ids (0 < id < 128) its ray meets.

    The ray from the source through each pixel centre is sampled every `step_fraction` voxels (nearest
    voxel) inside the grid; bit `id % 64` of word `id // 64` is set when a sample has label `id`. One
    pass serves every prompt of a view (`OracleSegmenter(ground_truth="sampled")`); a ray that crosses
    a voxel over less than the step can be missed, so boundary pixels may differ from the exact
    `render.project_mask`.

    `backend`: "numba" walks each ray in one compiled loop (extra `fast`; 4.5x faster on a 128² view of
    the torso), "numpy" samples `chunk` rays at a time as arrays; both give the same bits. "auto": numba
    when installed.
    """
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"backend: expected 'auto', 'numba' or 'numpy', got {clip_text(repr(backend))}")
    compiled = numba_available()
    if backend == "numba" and not compiled:
        raise ImportError("backend='numba' needs numba: pip install 'fluorotwin[fast]'")
    h, w = camera.image_size
    rows, cols = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    uv = torch.from_numpy(np.stack([cols, rows], -1).reshape(-1, 2))
    cam = camera.to(dtype=torch.float64, device="cpu")
    origins, dirs = cam.rays(uv)
    index_from_world = grid.index_from_world.numpy()
    o = origins.numpy() @ index_from_world[:3, :3].T + index_from_world[:3, 3]
    d = dirs.numpy() @ index_from_world[:3, :3].T
    shape = np.array(labels.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (-0.5 - o) / d
        t1 = (shape - 0.5 - o) / d
    near = np.nanmax(np.minimum(t0, t1), axis=1).clip(min=0)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    step = step_fraction / np.abs(d).max(1)  # world step per index-space step_fraction along the major axis
    out = np.zeros((h * w, 2), dtype=np.uint64)
    hit = np.flatnonzero(far > near)
    flat = labels.reshape(-1)
    strides = (shape[1] * shape[2], shape[2], 1)
    # Per label value, its bit in word 0 (ids 1..63) and in word 1 (64..127); 0 (outside) and values
    # outside 1..127 set none. Looked up per sample, they replace a shift and a select per word.
    ids = np.arange(128, dtype=np.uint64)
    words = [np.where((ids >> np.uint64(6)) == word, np.uint64(1) << (ids & np.uint64(63)), np.uint64(0))
             for word in (0, 1)]
    words[0][0] = 0
    if compiled and backend != "numpy":
        from ._oracle_numba import ray_bits

        ray_bits(np.ascontiguousarray(o), np.ascontiguousarray(d), near, far, step, hit, flat,
                 shape.astype(np.int64), words[0], words[1], out)
        return out.reshape(h, w, 2)
    for start in range(0, hit.size, chunk):
        r = hit[start:start + chunk]
        n = int(np.ceil(((far[r] - near[r]) / step[r]).max())) + 1
        t = near[r, None] + step[r, None] * np.arange(n)[None]
        valid = t <= far[r, None]
        index = np.zeros(t.shape, dtype=np.int64)
        for axis in range(3):  # per axis, so that no (rays, samples, 3) array is built
            at = np.rint(o[r, axis, None] + t * d[r, axis, None]).astype(np.int64)
            np.clip(at, 0, shape[axis] - 1, out=at)
            index += at * strides[axis]
        lab = flat[index]
        lab = np.where(valid & (lab > 0) & (lab < 128), lab, 0)
        for word in (0, 1):
            out[r, word] = np.bitwise_or.reduce(words[word][lab], axis=1)
    return out.reshape(h, w, 2)


@dataclass(frozen=True)
class _Draws:
    """Standardized random numbers for one (seed, view, prompt); the error is these scaled by severity."""

    confuse_u: float
    confuse_offset: int
    shift: np.ndarray
    dilate: float
    missed_u: np.ndarray
    missed_pos: np.ndarray
    missed_radius: np.ndarray
    false_u: np.ndarray
    false_pos: np.ndarray
    false_radius: np.ndarray
    warp_seed: int
    noise_seed: int

    @classmethod
    def draw(cls, rng: np.random.Generator) -> _Draws:
        offset = int(rng.choice([-2, -1, 1, 2], p=[0.15, 0.35, 0.35, 0.15]))
        return cls(
            confuse_u=float(rng.uniform()),
            confuse_offset=offset,
            shift=rng.standard_normal(2),
            dilate=float(rng.standard_normal()),
            missed_u=rng.uniform(size=3),
            missed_pos=rng.uniform(size=3),
            missed_radius=rng.uniform(0.15, 0.45, size=3),
            false_u=rng.uniform(size=3),
            false_pos=rng.uniform(size=(3, 2)),
            false_radius=rng.uniform(0.1, 0.35, size=3),
            warp_seed=int(rng.integers(2**31)),
            noise_seed=int(rng.integers(2**31)),
        )


@dataclass(frozen=True)
class _Fields:
    """Severity-independent arrays of one (view, prompt) error draw, float32 (h, w)."""

    distance: np.ndarray
    scale: float
    rows: np.ndarray
    cols: np.ndarray
    warp: np.ndarray
    noise: np.ndarray
    missed: list
    false: list


@functools.lru_cache(maxsize=4096)
def _canonical_or_none(prompt: str) -> str | None:
    from ..anatomy import UnknownPromptError, canonical

    try:
        return canonical(prompt)
    except UnknownPromptError:
        return None


@functools.lru_cache(maxsize=64)
def _canonical_severities(items: tuple[tuple[str, float], ...]) -> dict[str, float]:
    """A severity mapping keyed by its prompts' canonical phrases (the first key of a phrase wins)."""
    out: dict[str, float] = {}
    for key, value in items:
        canonical = _canonical_or_none(key)
        if canonical is not None:
            out.setdefault(canonical, value)
    return out


class OracleSegmenter:
    """Logits from a phantom's projected ground truth, with seeded failure modes.

    Parameters
    ----------
    phantom : object
        Has `project_mask(prompt, camera) -> (H, W) bool` (the ground truth of a prompt or of one
        TotalSegmentator structure name in a camera), e.g. `fluorotwin.phantom.torso()`.
    severity : float or mapping str -> float
        Error strength, >= 0 (0 = exact masks). A mapping gives a per-prompt severity; prompts missing
        from it use `default_severity`.
    seed : int
        With the view id and the prompt, determines every random draw.
    output_size : (h, w) int, optional
        Resolution of the logits (over the whole detector); default the view's (H, W). Lower is much
        cheaper; the logits' camera is `view.camera.resized(output_size)`.
    default_severity : float
        Severity for prompts missing from a `severity` mapping.
    resolve : callable, optional
        prompt -> iterable of TotalSegmentator names, used to find the neighbours a prompt can be
        confused with; default `fluorotwin.anatomy.resolve`. Prompts it does not know are never confused.
    cache_size : int
        How many ground-truth masks are kept (least recently used out), keyed by (camera, structure, size).
    ground_truth : "exact" | "sampled"
        The phantom's exact projection per prompt, or one ray pass per view for every prompt
        (`ray_label_bits`; needs `labels`, `grid` and `label_ids`).
    device : torch device, optional
        Where the logits are returned (default CPU).

    The view's `view_id` keys the draws; a view without one is keyed by its camera's projection matrix.
    Cached results are keyed by the camera itself (see the module docstring). Thread-safe.
    """

    def __init__(
        self,
        phantom: Any,
        severity: float | Mapping[str, float] = 0.0,
        seed: int = 0,
        *,
        output_size: Sequence[int] | None = None,
        default_severity: float = 0.0,
        resolve: Any = None,
        cache_size: int = 4096,
        ground_truth: str = "exact",
        device: torch.device | str | None = None,
    ) -> None:
        if ground_truth not in ("exact", "sampled"):
            raise ValueError(f"ground_truth: expected 'exact' or 'sampled', got {ground_truth!r}")
        needs = ("labels", "grid", "label_ids")
        if ground_truth == "sampled" and not all(hasattr(phantom, a) for a in needs):
            raise TypeError("phantom: ground_truth='sampled' needs .labels, .grid and .label_ids(prompt)")
        if not callable(getattr(phantom, "project_mask", None)):
            raise TypeError(f"phantom: expected an object with project_mask(prompt, camera), "
                            f"got {type(phantom).__name__}")
        if isinstance(severity, Mapping):
            sev = {}
            for key, value in severity.items():
                if not isinstance(key, str) or not is_finite_number(value) or value < 0:
                    raise ValueError(f"severity[{key!r}]: expected a non-negative finite number, "
                                     f"got {value!r}")
                sev[key] = float(value)
            self.severity: float | dict[str, float] = sev
        elif is_finite_number(severity) and severity >= 0:
            self.severity = float(severity)
        else:
            raise ValueError(f"severity: expected a non-negative number or a mapping prompt -> number, "
                             f"got {severity!r}")
        if not is_finite_number(default_severity) or default_severity < 0:
            raise ValueError(f"default_severity: expected a non-negative number, got {default_severity!r}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise TypeError(f"seed: expected an int, got {seed!r}")
        if not isinstance(cache_size, int) or isinstance(cache_size, bool) or cache_size < 0:
            raise ValueError(f"cache_size: expected a non-negative int, got {cache_size!r}")
        self.phantom = phantom
        self.seed = seed
        self.output_size = None if output_size is None else check_image_size(output_size, "output_size")
        self.default_severity = float(default_severity)
        self._resolve = resolve
        self.cache_size = cache_size
        self.ground_truth_mode = ground_truth
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self._masks: LRUCache[np.ndarray] = LRUCache(cache_size)
        self._bits: LRUCache[np.ndarray] = LRUCache(64)
        self._field_cache: LRUCache[_Fields] = LRUCache(64)
        self._labels: LRUCache[np.ndarray] = LRUCache(1)

    def __repr__(self) -> str:
        sev = self.severity if isinstance(self.severity, float) else f"<{len(self.severity)} prompts>"
        return f"OracleSegmenter(severity={sev}, seed={self.seed}, output_size={self.output_size})"

    def with_severity(self, severity: float | Mapping[str, float]) -> OracleSegmenter:
        """The same oracle (phantom, seed, size, shared mask cache) with another severity."""
        other = OracleSegmenter(self.phantom, severity, self.seed, output_size=self.output_size,
                                default_severity=self.default_severity, resolve=self._resolve,
                                cache_size=self.cache_size, ground_truth=self.ground_truth_mode,
                                device=self.device)
        other._masks, other._bits, other._field_cache = self._masks, self._bits, self._field_cache
        other._labels = self._labels
        return other

    def severity_of(self, prompt: str) -> float:
        """The severity used for `prompt`: its own entry, else the entry of the same structure written
        another way ("the pelvis" for "Pelvis": the keys' canonical phrases), else `default_severity`."""
        if isinstance(self.severity, float):
            return self.severity
        if prompt in self.severity:
            return self.severity[prompt]
        key = _canonical_or_none(prompt)
        return _canonical_severities(tuple(self.severity.items())).get(key, self.default_severity)

    # ------------------------------------------------------------------ ground truth
    def _draw_key(self, view: View) -> object:
        """What seeds a view's draws: its `view_id`, else its projection matrix (rounded, stable)."""
        if view.view_id is not None:
            return view.view_id
        return _stable_key(np.round(view.camera.projection_matrix.double().cpu().numpy(), 6).tobytes())

    def ground_truth(self, view: View, target: str, size: tuple[int, int] | None = None) -> np.ndarray:
        """(h, w) bool: the phantom's projected mask of a prompt or structure name.

        Parameters
        ----------
        view : View
        target : str
            A prompt or structure name the phantom's `project_mask` knows.
        size : (h, w) int, optional
            Resolution over the whole detector; default `output_size` or the view's (H, W).

        Returns
        -------
        (h, w) bool numpy array, the caller's own: a copy of the mask cached per camera, so editing it
        cannot change the oracle's later answers (the copy costs one pass over h * w bytes).
        """
        return self._truth(view, target, size).copy()

    def _truth(self, view: View, target: str, size: tuple[int, int] | None = None) -> np.ndarray:
        """`ground_truth` without the copy: the cached mask itself, read-only (for the error model)."""
        size = size or self.output_size or view.camera.image_size

        def project() -> np.ndarray:
            if self.ground_truth_mode == "sampled":
                mask = self._sampled_mask(target, view, size)
            else:
                # Resized only on a cache miss: building a Camera (validated) costs more than a cache hit.
                camera = view.camera if size == view.camera.image_size else view.camera.resized(size)
                mask = self.phantom.project_mask(target, camera)
                mask = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
                mask = mask.astype(bool)
            if mask.shape != size:
                raise ValueError(f"phantom.project_mask({target!r}, camera): expected shape {size}, "
                                 f"got {mask.shape}")
            # The array is the oracle's own (astype and the bit test allocate); locking it makes any
            # in-place edit of a cached mask by internal code fail loudly instead of corrupting answers.
            mask.setflags(write=False)
            return mask

        return self._masks.get_or_compute((camera_key(view.camera), target, size), project)

    def _sampled_mask(self, target: str, view: View, size: tuple[int, int]) -> np.ndarray:
        def labels() -> np.ndarray:
            volume = self.phantom.labels
            return volume.cpu().numpy() if isinstance(volume, torch.Tensor) else np.asarray(volume)

        def trace() -> np.ndarray:
            # Resized once per view and size: every target of the view reads the same bits.
            camera = view.camera if size == view.camera.image_size else view.camera.resized(size)
            return ray_label_bits(self._labels.get_or_compute("labels", labels), self.phantom.grid, camera)

        bits = self._bits.get_or_compute((camera_key(view.camera), size), trace)
        words = np.zeros(2, dtype=np.uint64)
        for i in self.phantom.label_ids(target):
            if not 0 < i < 128:
                raise ValueError(f"ground_truth='sampled': label ids must lie in 1..127, "
                                 f"got {i} for {target!r}")
            words[i >> 6] |= np.uint64(1) << np.uint64(i & 63)
        return ((bits & words) != 0).any(-1)

    def _neighbour_mask(
        self, view: View, prompt: str, offset: int, size: tuple[int, int]
    ) -> np.ndarray | None:
        resolve = self._resolve
        if resolve is None:
            from ..anatomy import resolve
        try:
            names = frozenset(resolve(prompt))
        except (KeyError, ValueError):
            return None
        others = neighbour_names(names, offset)
        known = _structure_names(self.phantom)
        if known is not None:
            others = frozenset(n for n in others if n in known)
        if not others or others == names:
            return None
        out = np.zeros(size, dtype=bool)
        for name in sorted(others):
            out |= self._truth(view, name, size)
        return out

    # ------------------------------------------------------------------ error model
    def _seed_words(self, view: View, prompt: str) -> list[int]:
        return [self.seed & 0xFFFFFFFF, _stable_key(self._draw_key(view)), _stable_key(prompt)]

    def _draws(self, view: View, prompt: str) -> _Draws:
        return _Draws.draw(np.random.default_rng(self._seed_words(view, prompt)))

    def logits_one(self, view: View, prompt: str, severity: float | None = None) -> np.ndarray:
        """(h, w) float32 logits of one prompt (numpy), at `severity` (default: this oracle's for it)."""
        s = self.severity_of(prompt) if severity is None else float(severity)
        size = self.output_size or view.camera.image_size
        mask = self._truth(view, prompt, size)
        if s == 0:
            return np.clip(signed_distance(mask), -LOGIT_CLIP, LOGIT_CLIP)
        draws = self._draws(view, prompt)
        confused = draws.confuse_u < min(1.0, 0.3 * s)
        f = self._fields(view, prompt, size, draws, confused)
        scale = f.scale
        # Shift and warp: resample d at displaced pixel positions.
        displacement = s * scale * (0.06 * draws.shift[:, None, None] + 0.05 * f.warp)
        coordinates = [f.rows - displacement[0], f.cols - displacement[1]]
        from scipy import ndimage

        d = ndimage.map_coordinates(f.distance, coordinates, order=1, mode="nearest")
        # Erosion/dilation and a ragged boundary: offsets of the distance level set.
        d = d + s * scale * (0.1 * draws.dilate + 0.06 * f.noise)
        for k in range(3):
            if f.missed[k] is not None and draws.missed_u[k] < min(1.0, 0.25 * s):
                d = np.minimum(d, f.missed[k] - draws.missed_radius[k] * scale)
            if draws.false_u[k] < min(1.0, 0.2 * s):
                d = np.maximum(d, draws.false_radius[k] * scale - f.false[k])
        return np.clip(d / (1.0 + 2.0 * s), -LOGIT_CLIP, LOGIT_CLIP).astype(np.float32)

    def _fields(
        self, view: View, prompt: str, size: tuple[int, int], draws: _Draws, confused: bool
    ) -> _Fields:
        """The severity-independent parts of the error model (cached: calibration re-scales them)."""
        key = (camera_key(view.camera), self._draw_key(view), prompt, size, confused)
        return self._field_cache.get_or_compute(
            key, functools.partial(self._compute_fields, view, prompt, size, draws, confused))

    def _compute_fields(
        self, view: View, prompt: str, size: tuple[int, int], draws: _Draws, confused: bool
    ) -> _Fields:
        mask = self._truth(view, prompt, size)
        if confused:
            other = self._neighbour_mask(view, prompt, draws.confuse_offset, size)
            if other is not None:
                mask = other
        h, w = size
        area = int(mask.sum())
        scale = float(np.sqrt(area)) if area >= 16 else 0.1 * min(h, w)
        rows, cols = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32),
                                 indexing="ij")
        warp_rng = np.random.default_rng(draws.warp_seed)
        warp = np.stack([_smooth_field(warp_rng, 5, size), _smooth_field(warp_rng, 5, size)])
        warp = warp.astype(np.float32)
        noise = _smooth_field(np.random.default_rng(draws.noise_seed), 12, size).astype(np.float32)
        inside = np.flatnonzero(mask)
        missed: list[np.ndarray | None] = []
        false: list[np.ndarray] = []
        for k in range(3):
            if inside.size:
                r0, c0 = divmod(int(inside[int(draws.missed_pos[k] * inside.size) % inside.size]), w)
                missed.append(np.hypot(rows - r0, cols - c0))
            else:
                missed.append(None)
            r0, c0 = draws.false_pos[k, 0] * h, draws.false_pos[k, 1] * w
            false.append(np.hypot(rows + 0.5 - r0, cols + 0.5 - c0))
        return _Fields(signed_distance(mask), scale, rows, cols, warp, noise, missed, false)

    # ------------------------------------------------------------------ predicted IoU
    def confidence_one(
        self, view: View, prompt: str, logits: np.ndarray | None = None, severity: float | None = None
    ) -> float:
        """The predicted IoU of one prompt's answer in [0, 1] (see the module docstring).

        Parameters
        ----------
        view : View
        prompt : str
        logits : (h, w) float array, optional
            The answer rated, as `logits_one(view, prompt, severity)` returns it (computed when omitted).
        severity : float, optional
            Default: this oracle's for `prompt`.
        """
        s = self.severity_of(prompt) if severity is None else float(severity)
        if s == 0:
            return 1.0
        if logits is None:
            logits = self.logits_one(view, prompt, s)
        truth = self._truth(view, prompt, tuple(logits.shape))
        dice = dice_2d(logits > 0, truth)
        quality = 1.0 if np.isnan(dice) else dice
        z = np.random.default_rng([*self._seed_words(view, prompt), _IOU_STREAM]).standard_normal()
        return float(np.clip(quality + IOU_NOISE_SD * min(1.0, s) * z, 0.0, 1.0))

    def segment_with_confidence(
        self, view: View, prompts: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits as `__call__` returns them and the predicted IoU `(len(prompts),)` float32 in [0, 1]."""
        prompts = check_view_and_prompts(view, prompts)
        maps = [self.logits_one(view, p) for p in prompts]
        confidence = [self.confidence_one(view, p, m) for p, m in zip(prompts, maps, strict=True)]
        return self._stack(view, maps), torch.tensor(confidence, dtype=torch.float32, device=self.device)

    def __call__(self, view: View, prompts: Sequence[str]) -> torch.Tensor:
        """(len(prompts), h, w) float32 logits on `device`; h, w = `output_size` or the view's (H, W)."""
        prompts = check_view_and_prompts(view, prompts)
        return self._stack(view, [self.logits_one(view, p) for p in prompts])

    def _stack(self, view: View, maps: list[np.ndarray]) -> torch.Tensor:
        size = self.output_size or view.camera.image_size
        logits = np.stack(maps) if maps else np.zeros((0, *size), dtype=np.float32)
        return torch.from_numpy(logits).to(self.device)


def dice_2d(prediction: np.ndarray, truth: np.ndarray) -> float:
    """DICE of two (h, w) bool masks; NaN when both are empty (undefined, skipped in means)."""
    total = int(prediction.sum()) + int(truth.sum())
    if total == 0:
        return float("nan")
    return 2.0 * int(np.logical_and(prediction, truth).sum()) / total


@dataclass(frozen=True)
class Calibration:
    """Result of `calibrate`: per prompt, the severity found, the target and the DICE achieved.

    Attributes
    ----------
    severity : dict str -> float
    target : dict str -> float
    achieved : dict str -> float
        Mean 2D DICE over the calibration views (those where the ground truth is not empty).
    views : int
        Number of views used (per prompt, when `calibrate` was given `max_views`).
    """

    severity: dict[str, float]
    target: dict[str, float]
    achieved: dict[str, float]
    views: int
    notes: dict[str, str] = field(default_factory=dict)

    def table(self) -> str:
        """A plain-text table prompt | target | achieved | severity."""
        lines = [f"{'prompt':32s} {'target':>7s} {'achieved':>9s} {'severity':>9s}"]
        for p in self.severity:
            lines.append(f"{p:32s} {self.target[p]:7.3f} {self.achieved[p]:9.3f} {self.severity[p]:9.3f}")
        return "\n".join(lines)


def mean_dice(oracle: OracleSegmenter, views: Sequence[View], prompt: str, severity: float) -> float:
    """Mean 2D DICE of the oracle at `severity` against the exact masks, over views where the prompt shows."""
    scores = []
    for view in views:
        truth = oracle._truth(view, prompt)
        if not truth.any():
            continue
        scores.append(dice_2d(oracle.logits_one(view, prompt, severity) > 0, truth))
    return float(np.mean(scores)) if scores else float("nan")


def calibrate(
    phantom: Any,
    prompts: Sequence[str],
    views: Sequence[View],
    target_dice: float | Mapping[str, float],
    *,
    seed: int = 0,
    output_size: Sequence[int] | None = (128, 128),
    max_severity: float = 8.0,
    iterations: int = 12,
    oracle: OracleSegmenter | None = None,
    max_views: int | None = None,
) -> Calibration:
    """Find, per prompt, the severity whose mean 2D DICE over `views` is the target.

    Parameters
    ----------
    phantom : object with `project_mask` (see `OracleSegmenter`).
    prompts : sequence of str
    views : sequence of View
        The views to average over (views where a prompt's ground truth is empty are skipped for it).
    target_dice : float or mapping prompt -> float, in (0, 1]
        E.g. the paper's Table 1 (`/reference/fluorosam_single_image.csv`).
    seed, output_size
        Of the oracle (the same seed must be used afterwards for the DICE to hold).
    max_severity : float
        Upper end of the search; targets below the DICE reached there get `max_severity` (noted).
    iterations : int
        Bisection steps (the bracket shrinks by 2^iterations).
    oracle : OracleSegmenter, optional
        Reuse an oracle (and its ground-truth cache) instead of building one from `phantom`.
    max_views : int, optional
        Per prompt, use only the first this many views in which it shows (bounds the cost).

    Returns
    -------
    Calibration
        `.severity` feeds `OracleSegmenter(phantom, severity=cal.severity, seed=seed)`.

    Notes
    -----
    The draws are fixed per (seed, view, prompt) and the error grows with severity, so the mean DICE is
    close to monotone in severity and bisection finds it; the achieved value is measured, not assumed.
    """
    prompts = check_prompts(prompts)
    views = list(views)
    if not views:
        raise ValueError("views: expected at least one View to calibrate on, got none")
    targets = {}
    for p in prompts:
        t = target_dice.get(p) if isinstance(target_dice, Mapping) else target_dice
        if not is_finite_number(t) or not 0 < t <= 1:
            raise ValueError(f"target_dice[{p!r}]: expected a DICE in (0, 1], got {t!r}")
        targets[p] = float(t)
    if oracle is None:
        oracle = OracleSegmenter(phantom, 0.0, seed, output_size=output_size)
    severity, achieved, notes = {}, {}, {}
    all_views = views
    for p in prompts:
        views = all_views
        if max_views is not None:
            views = [v for v in all_views if oracle._truth(v, p).any()][:max_views]
        lo, hi = 0.0, float(max_severity)
        d_lo = mean_dice(oracle, views, p, lo)
        if not np.isfinite(d_lo):
            severity[p], achieved[p], notes[p] = 0.0, float("nan"), "not visible in any view"
            continue
        d_hi = mean_dice(oracle, views, p, hi)
        if d_hi >= targets[p]:
            severity[p], achieved[p], notes[p] = hi, d_hi, f"target below the DICE at max_severity={hi}"
            continue
        if d_lo <= targets[p]:
            severity[p], achieved[p] = lo, d_lo
            continue
        best = (abs(d_hi - targets[p]), hi, d_hi)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            d = mean_dice(oracle, views, p, mid)
            best = min(best, (abs(d - targets[p]), mid, d))
            if d > targets[p]:
                lo = mid
            else:
                hi = mid
        severity[p], achieved[p] = best[1], best[2]
    return Calibration(severity, targets, achieved, len(all_views) if max_views is None else max_views, notes)

"""Digitally reconstructed radiographs (DRRs) and ground-truth mask projection by ray casting.

Geometry (docs/conventions.md): one ray per pixel from the source (``camera.center``) through the pixel
centre (c + 0.5, r + 0.5); volumes are indexed ``[i, j, k]`` on a `VoxelGrid` whose ``world_from_index``
maps the index of a voxel *centre* to world LPS mm; voxel (i, j, k) covers the index box
[i - 1/2, i + 1/2] x [j - 1/2, j + 1/2] x [k - 1/2, k + 1/2]. Rays are traced in index space, so oblique
and anisotropic grids need no resampling: a world ray x(t) = source + t d (t in mm, |d| = 1) is the index
ray s + t M d with M = index_from_world[:3, :3].

DRR (`drr`): the line integral ∫ mu dl of the trilinear interpolant of the volume (zero outside), with
mu in 1/mm, so the result is a dimensionless optical depth. Two samplers of that same integral:

* ``method="slices"`` (default, Joseph's method): each ray is sampled once per voxel-centre plane of its
  *dominant* index axis (the axis it advances fastest along), where trilinear interpolation reduces to
  bilinear interpolation in that slice; the step along the ray is one voxel along the dominant axis,
  1 / |(M d)_dominant| mm (for a 0.7 x 0.7 x 2.5 mm CT seen AP: 0.7 mm). The slices are sampled by
  2D ``grid_sample`` with the slice index as the batch dimension, which on CPU runs 12-30x more
  samples per second than 3D ``grid_sample`` (whole DRRs: about 10x faster than "march" at half a
  voxel; docs/benchmarks.md).
* ``method="march"``: midpoint-rule samples every ``step_mm`` (default half the smallest voxel size) by
  3D ``grid_sample``; slower, but the step is free. Used when ``step_mm`` is given.

Index coordinates map to ``grid_sample``'s normalized ones with ``align_corners=False``:
x_norm = (2 x + 1) / n - 1 sends the voxel-centre index x exactly onto the centre of sample x (it also
works for axes with a single voxel, where the ``align_corners=True`` form 2 x / (n - 1) - 1 divides by
zero). For the 5D volume ``[1, 1, I, J, K]`` the last grid dimension is ordered (x, y, z) = (k, j, i).
Rays are clipped to the index box [-1, n] per axis (where the zero-padded trilinear interpolant can be
non-zero) by the slab method, so no samples are spent outside. The interpolant ramps from 0 to the edge
voxels' value over [-1, 0]: a line through a uniform volume integrates to the length of its chord through
the voxels' union [-1/2, n - 1/2] (exactly for lines along an index axis).

Mask projection (`project_mask`) is exact: a pixel is in the mask when its ray passes through the
interior of any mask voxel's box. Each ray is cut into its pieces inside the slabs
[p - 1/2, p + 1/2] of its dominant axis; within a slab it moves at most one voxel along the other two
axes, so it meets at most three voxels: those of its entry and exit points and, when these are diagonal
neighbours, the one on the side of their shared edge that the ray passes. That exact test runs only
for the rays a first, cheap pass leaves undecided: Joseph's sampler on the mask as a float volume,
whose peak is 0 for rays that meet no mask voxel and above 3/4 only for rays through one (argued in
`_mask_block`), so it is needed in a band about a voxel wide along the silhouette. Only rays through
the projected bounding box of the mask are traced, through the mask's bounding box only.

Backends: on CPU, when numba is installed (extra ``fast``), "slices" and `project_mask` run as fused
scalar loops (`fluorotwin.phantom._render_numba`: pixel tiles shared out to torch's threads, shaped per
view so that their rays share cache lines,
float32 interpolation summed in float64, the exact test for every ray of the pixel window without the
first pass). They skip empty space: runs of 8 planes at the ends of a tile's rays whose 8^3 blocks of
voxels are all exactly zero (nothing changes in the sums; a CT converted by `hu_to_mu` has zeros only
where its air is at or below -1000 HU, so noisy air is not skipped), and for masks every run of 8 slabs
whose blocks hold no mask voxel. Else, and on CUDA, they run as batched torch kernels (``grid_sample``
in float32, ray set-up in float64). The two give the same integrals to float32 rounding and the same
masks (``backend=`` picks one; docs/benchmarks.md).
"""

from __future__ import annotations

import importlib.util
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.camera import Camera
from ..grid import VoxelGrid

Method = Literal["auto", "slices", "march"]
Backend = Literal["auto", "numba", "torch"]
DisplayMode = Literal["neglog", "intensity"]

#: Samples (rays x samples per ray) per chunk: bounds the kernel's temporaries to about
#: 20 bytes per sample (a float32 (x, y) grid point, the sampled value, the sum), ~80 MB on CPU.
_CPU_CHUNK_SAMPLES = 1 << 22
_CUDA_CHUNK_SAMPLES = 1 << 24
#: Rays set up at a time (float64 geometry, ~0.3 kB per ray of temporaries): ~20 MB.
_BLOCK_RAYS = 1 << 16

#: Default of `drr(max_bytes=...)` and `project_mask(max_bytes=...)`: 4 GiB (as `backproject`'s), far
#: above any detector (a 3000 x 3000 DRR needs 72 MB) yet below what would swap a workstation.
MAX_IMAGE_BYTES = 4 * 2**30

#: Linear attenuation coefficient of water, 1/mm, at about 70 keV effective energy (NIST XCOM:
#: 0.193 cm^2/g x 1 g/cm^3), the usual reference for converting Hounsfield units.
MU_WATER = 0.0193


def hu_to_mu(hu: torch.Tensor, mu_water: float = MU_WATER) -> torch.Tensor:
    """Linear attenuation (1/mm) of CT numbers: mu = mu_water (1 + HU / 1000), clamped at 0 (air).

    Parameters
    ----------
    hu : (...) float tensor, Hounsfield units
    mu_water : float, 1/mm
        Attenuation of water at the effective energy (default `MU_WATER`, ~70 keV).

    Returns
    -------
    (...) float tensor, 1/mm, same dtype and device (a new tensor).
    """
    if not isinstance(hu, torch.Tensor):
        raise TypeError(f"hu: expected a torch.Tensor of Hounsfield units, got {type(hu).__name__}")
    if not hu.is_floating_point():
        hu = hu.to(torch.float32)
    if not (math.isfinite(mu_water) and mu_water > 0):
        raise ValueError(f"mu_water: expected a positive attenuation in 1/mm, got {mu_water!r}")
    return (mu_water * (1.0 + hu / 1000.0)).clamp_min(0.0)


def display(
    line_integrals: torch.Tensor,
    mode: DisplayMode = "neglog",
    *,
    percentiles: tuple[float, float] = (0.5, 99.5),
) -> torch.Tensor:
    """An image in [0, 1] to look at (or to feed a segmenter) from DRR line integrals.

    Parameters
    ----------
    line_integrals : (H, W) or (C, H, W) float tensor, dimensionless optical depth (output of `drr`)
    mode : "neglog" (default) or "intensity"
        "neglog": the line integrals windowed to [0, 1] between the given percentiles — the log-converted
        radiograph as clinical systems show it, bone bright, air dark. "intensity": the Beer–Lambert
        transmitted fraction exp(-line integral), air bright, bone dark (what the detector measures).
    percentiles : (lo, hi) float, percent
        Window of "neglog", computed over each image (each channel of a (C, H, W) stack).

    Returns
    -------
    Tensor of the same shape, float, in [0, 1].
    """
    if not isinstance(line_integrals, torch.Tensor) or not line_integrals.is_floating_point():
        raise TypeError(f"line_integrals: expected a floating torch.Tensor, "
                        f"got {type(line_integrals).__name__}")
    if line_integrals.ndim not in (2, 3):
        raise ValueError(f"line_integrals: expected shape (H, W) or (C, H, W), "
                         f"got {tuple(line_integrals.shape)}")
    if not bool(torch.isfinite(line_integrals).all()):
        raise ValueError("line_integrals: expected finite values, got NaN or inf")
    if mode == "intensity":
        return torch.exp(-line_integrals)
    if mode != "neglog":
        raise ValueError(f"mode: expected 'neglog' or 'intensity', got {mode!r}")
    lo_pct, hi_pct = (float(p) for p in percentiles)
    if not 0 <= lo_pct < hi_pct <= 100:
        raise ValueError(f"percentiles: expected 0 <= lo < hi <= 100, got {percentiles!r}")
    flat = line_integrals.reshape(-1, line_integrals.shape[-2] * line_integrals.shape[-1]).to(torch.float32)
    q = torch.quantile(flat, torch.tensor([lo_pct / 100, hi_pct / 100], device=flat.device), dim=1)
    lo, hi = q[0][:, None], q[1][:, None]
    # A constant image has hi == lo: map it to 0 rather than dividing by zero.
    scale = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    out = ((flat - lo) / scale).clamp(0.0, 1.0)
    return out.reshape(line_integrals.shape).to(line_integrals.dtype)


# ---------------------------------------------------------------------------------------------- checks
def _check_volume(volume: object, name: str, grid: VoxelGrid, *, boolean: bool) -> torch.Tensor:
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    if isinstance(volume, np.ndarray):
        volume = torch.from_numpy(volume)
    if not isinstance(volume, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array [I, J, K], "
                        f"got {type(volume).__name__}")
    if volume.ndim != 3 or tuple(volume.shape) != grid.shape:
        raise ValueError(f"{name}: expected shape (I, J, K) = {grid.shape} to match grid.shape, "
                         f"got {tuple(volume.shape)}")
    if boolean:
        if volume.dtype != torch.bool:
            raise TypeError(f"{name}: expected a bool mask, got dtype {volume.dtype}")
    else:
        if volume.dtype == torch.bool or volume.is_complex():
            raise TypeError(f"{name}: expected a real floating volume (1/mm), got dtype {volume.dtype}")
    return volume


def _check_finite_result(image: torch.Tensor) -> torch.Tensor:
    # NaN or inf voxels reach the image through any ray that samples them (a zero bilinear weight
    # keeps NaN), so checking the H x W result instead of the whole volume costs no pass over it.
    if not bool(torch.isfinite(image).all()):
        raise ValueError("attenuation: expected finite attenuation values, got NaN or inf on the rays")
    return image


def _check_camera(camera: object) -> Camera:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    if camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}")
    return camera


def _check_positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


# ---------------------------------------------------------------------------------------------- rays
def _pixel_uv(image_size: tuple[int, int], supersample: int, rows: slice | None = None,
              cols: slice | None = None) -> torch.Tensor:
    """(H', W', s*s, 2) float64 (u, v) of the s x s sub-pixel centres of each pixel of a window."""
    h, w = image_size
    r = torch.arange(h, dtype=torch.float64)[rows if rows is not None else slice(None)]
    c = torch.arange(w, dtype=torch.float64)[cols if cols is not None else slice(None)]
    sub = (torch.arange(supersample, dtype=torch.float64) + 0.5) / supersample
    su, sv = torch.meshgrid(sub, sub, indexing="xy")
    offsets = torch.stack([su.reshape(-1), sv.reshape(-1)], dim=-1)  # (s*s, 2) (du, dv)
    vv, uu = torch.meshgrid(r, c, indexing="ij")
    base = torch.stack([uu, vv], dim=-1)  # (H', W', 2)
    return base[:, :, None, :] + offsets


def _index_rays(camera: Camera, grid: VoxelGrid, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Source (3,) and per-ray index velocity (R, 3), float64: index(t) = s + t v, t in mm."""
    cam = camera.to(dtype=torch.float64, device="cpu")
    _, directions = cam.rays(uv.reshape(-1, 2))
    index_from_world = grid.index_from_world
    source = index_from_world[:3, :3] @ cam.center + index_from_world[:3, 3]
    velocity = directions @ index_from_world[:3, :3].T
    return source, velocity


def _clip(source: torch.Tensor, velocity: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Slab method: (t_near, t_far) of rays in the index box [lo, hi]; t_near >= 0 (in front of the source).

    A ray misses the box when t_far <= t_near.
    """
    inv = 1.0 / velocity  # +-inf where parallel; those entries are replaced below
    t1 = (lo - source) * inv
    t2 = (hi - source) * inv
    # A ray parallel to a slab (velocity 0) is inside it for all t or for none.
    parallel = velocity == 0
    inside = (source >= lo) & (source <= hi)
    big = torch.tensor(float("inf"), dtype=velocity.dtype)
    t_min = torch.where(parallel, torch.where(inside, -big, big), torch.minimum(t1, t2))
    t_max = torch.where(parallel, torch.where(inside, big, -big), torch.maximum(t1, t2))
    t_near = t_min.amax(dim=-1).clamp_min(0.0)
    t_far = t_max.amin(dim=-1)
    return t_near, t_far


def _norm_coefficients(source_1d: float, slope: torch.Tensor, s_dominant: float, n: int):
    """Coefficients (A, B) with x_norm(p) = A + p B for the in-plane index s + (p - s_d) slope.

    x_norm = (2 x + 1) / n - 1 is grid_sample's align_corners=False normalization of index x.
    """
    a = (2.0 * (source_1d - s_dominant * slope) + 1.0) / n - 1.0
    b = 2.0 * slope / n
    return a, b


def _backend(backend: object, dev: torch.device, volume: torch.Tensor, name: str) -> str:
    """"numba" or "torch": ``backend`` checked, "auto" resolved (numba on CPU when installed, torch for a
    `volume` that requires grad: only torch's kernels are differentiable)."""
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend: expected 'auto', 'numba' or 'torch', got {backend!r}")
    if backend == "auto":
        numba = dev.type == "cpu" and importlib.util.find_spec("numba") is not None
        return "numba" if numba and not volume.requires_grad else "torch"
    if backend == "numba":
        if dev.type != "cpu":
            raise ValueError(f"backend: numba runs on CPU only, got device {dev}")
        if volume.requires_grad:
            raise ValueError(f"{name}: requires grad, which backend='numba' cannot propagate; use "
                             f"backend='torch' or 'auto', or pass {name}.detach()")
        if importlib.util.find_spec("numba") is None:
            raise ImportError("backend='numba' needs numba: pip install fluorotwin[fast]")
    return str(backend)


def _check_image_bytes(camera: Camera, bytes_per_pixel: int, max_bytes: object) -> None:
    """Refuse an image whose result and kernel output (`bytes_per_pixel` in all) exceed `max_bytes`."""
    if max_bytes is None:
        max_bytes = MAX_IMAGE_BYTES
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int | np.integer) or max_bytes < 1:
        raise ValueError(f"max_bytes: expected a positive integer number of bytes or None, got {max_bytes!r}")
    h, w = camera.image_size
    needed = h * w * bytes_per_pixel
    if needed > max_bytes:
        raise ValueError(f"camera.image_size: {(h, w)} needs {needed / 2**30:.3g} GiB ({bytes_per_pixel} "
                         f"bytes per pixel), above max_bytes = {int(max_bytes) / 2**30:.3g} GiB")


def _pixel_matrices(camera: Camera, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source in index coordinates (3,), index_from_pixel (3, 3), world_from_pixel (3, 3)), float64.

    Pixel point (u, v) has the world ray direction world_from_pixel (u, v, 1) = R^T K^-1 (u, v, 1);
    index_from_pixel = index_from_world[:3, :3] @ world_from_pixel maps it to index space.
    """
    cam = camera.to(dtype=torch.float64, device="cpu")
    world_from_pixel = cam.rotation.T @ torch.linalg.inv(cam.intrinsic)
    index_from_world = grid.index_from_world
    source = index_from_world[:3, :3] @ cam.center + index_from_world[:3, 3]
    index_from_pixel = index_from_world[:3, :3] @ world_from_pixel
    return (source.numpy().copy(), np.ascontiguousarray(index_from_pixel.numpy()),
            np.ascontiguousarray(world_from_pixel.numpy()))


def _flat(volume: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flat numpy view, shape (3,) int64, element strides (3,) int64) of a CPU tensor (C-ordered copy if
    it is not contiguous)."""
    volume = volume.contiguous()
    return (volume.reshape(-1).numpy(), np.array(volume.shape, dtype=np.int64),
            np.array(volume.stride(), dtype=np.int64))


def _workers(tasks: int) -> int:
    """Threads for a numba kernel with `tasks` independent parts: torch's thread count, at most `tasks`."""
    return max(1, min(torch.get_num_threads(), tasks))


def _threaded(kernel, workers: int, *args) -> None:
    """Run a numba kernel (`_render_numba`) on `workers` threads, call n taking parts n, n + workers, ..."""
    if workers == 1:
        kernel(*args, 0, 1)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for done in [pool.submit(kernel, *args, first, workers) for first in range(workers)]:
            done.result()


def _auto_chunk(chunk_rays: int | None, samples_per_ray: int, device: torch.device) -> int:
    if chunk_rays is not None:
        return chunk_rays
    budget = _CUDA_CHUNK_SAMPLES if device.type == "cuda" else _CPU_CHUNK_SAMPLES
    return max(1, budget // max(1, samples_per_ray))


# ---------------------------------------------------------------------------------------------- DRR
def drr(
    attenuation: torch.Tensor,
    grid: VoxelGrid,
    camera: Camera,
    *,
    method: Method = "auto",
    step_mm: float | None = None,
    device: torch.device | str | None = None,
    chunk_rays: int | None = None,
    supersample: int = 1,
    backend: Backend = "auto",
    max_bytes: int | None = None,
) -> torch.Tensor:
    """Line integrals of attenuation along the ray through each pixel centre.

    Parameters
    ----------
    attenuation : (I, J, K) float tensor or array, 1/mm
        Linear attenuation mu on `grid` (see `hu_to_mu` for CT numbers); zero outside the volume.
    grid : VoxelGrid
        Its geometry (world LPS mm of voxel centres; oblique and anisotropic affines allowed).
    camera : Camera, unbatched
        The view (source, detector, image size (H, W)).
    method : "auto", "slices" or "march"
        Sampler (module docstring): "slices" (Joseph's method, one bilinear sample per voxel-centre plane
        of the dominant axis), "march" (trilinear samples every `step_mm`); "auto" is "march" when
        `step_mm` is given, else "slices".
    step_mm : float, mm, optional
        Step of "march"; default half the smallest voxel size. Each ray uses the largest step <= step_mm
        that divides its chord into whole steps (midpoint rule), whatever `chunk_rays`.
    device : torch device, optional
        Where to compute; default the device of `attenuation`. The result lives there.
    chunk_rays : int, optional
        Rays per kernel call; default: as many as keep a chunk at about 4M samples on CPU (16M on CUDA),
        so a 1024 x 1024 DRR of a 2 mm torso needs about 100 MB beyond the volume (rays are also set
        up 64K at a time).
    supersample : int
        s: trace s x s rays per pixel at the centres of its sub-pixels and average their line integrals.
    backend : "auto", "numba" or "torch"
        Implementation of "slices" (module docstring); "auto" is numba on CPU when installed and
        `attenuation` does not require grad, else torch (whose result is differentiable in
        `attenuation`; "numba" refuses a volume that requires grad). "march" always runs on torch.
    max_bytes : int, optional
        Largest memory for the image, checked before it is allocated (default `MAX_IMAGE_BYTES`,
        4 GiB): 8 bytes per pixel (the float32 result and the kernel's float32 output).

    Returns
    -------
    (H, W) float32 tensor: dimensionless optical depth ∫ mu dl, >= 0 for non-negative mu. Rays that miss
    the volume give 0. `display` turns it into an image. NaN or inf voxels that a ray samples raise
    ValueError; the volume itself is not scanned for them (a pass as long as the DRR's own).
    """
    volume = _check_volume(attenuation, "attenuation", grid, boolean=False)
    camera = _check_camera(camera)
    supersample = _check_positive_int(supersample, "supersample")
    if chunk_rays is not None:
        chunk_rays = _check_positive_int(chunk_rays, "chunk_rays")
    if method not in ("auto", "slices", "march"):
        raise ValueError(f"method: expected 'auto', 'slices' or 'march', got {method!r}")
    if step_mm is not None:
        if isinstance(step_mm, bool) or not isinstance(step_mm, int | float) or not (
            math.isfinite(step_mm) and step_mm > 0
        ):
            raise ValueError(f"step_mm: expected a positive step in mm, got {step_mm!r}")
        if method == "slices":
            raise ValueError("step_mm: the 'slices' method samples once per voxel plane; use method='march'")
    if method == "auto":
        method = "march" if step_mm is not None else "slices"
    _check_image_bytes(camera, 8, max_bytes)
    dev = torch.device(device) if device is not None else volume.device
    use = _backend(backend, dev, volume if method == "slices" else volume.detach(), "attenuation")
    vol = volume.to(device=dev, dtype=torch.float32)

    h, w = camera.image_size
    image = torch.zeros(h, w, dtype=torch.float32, device=dev)
    shape = torch.tensor(grid.shape, dtype=torch.float64)
    # Outside the index box [-1, n] every trilinear neighbour is zero padding: clip there.
    lo, hi = torch.full((3,), -1.0, dtype=torch.float64), shape
    rows, cols = _pixel_window(grid, camera, lo, hi)
    step = float(step_mm) if step_mm is not None else 0.5 * float(grid.spacing.min())
    if rows.stop <= rows.start or cols.stop <= cols.start:
        return image
    if method == "slices" and use == "numba":
        from . import _render_numba

        source, index_from_pixel, world_from_pixel = _pixel_matrices(camera, grid)
        out = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=np.float32)
        occupancy = np.zeros(_render_numba.n_blocks(vol.shape), dtype=np.uint8)
        flat, shape, strides = _flat(vol)
        tile = _render_numba.tile_shape(shape, strides, source, index_from_pixel, rows, cols)
        _threaded(_render_numba.drr_slices, _workers(_render_numba.n_tiles(out, tile)), flat, shape, strides,
                  occupancy, source, index_from_pixel, world_from_pixel, rows.start, cols.start, out,
                  supersample, *tile)
        image[rows, cols] = torch.from_numpy(out)
        return _check_finite_result(image)
    for block in _row_blocks(rows, (cols.stop - cols.start) * supersample**2):
        uv = _pixel_uv((h, w), supersample, block, cols)
        source, velocity = _index_rays(camera, grid, uv)
        t_near, t_far = _clip(source, velocity, lo, hi)
        if method == "slices":
            values = _drr_slices(vol, source, velocity, t_near, t_far, chunk_rays)
        else:
            values = _drr_march(vol, source, velocity, t_near, t_far, step, chunk_rays)
        image[block, cols] = values.reshape(block.stop - block.start, -1, supersample**2).mean(dim=-1)
    return _check_finite_result(image)


def _row_blocks(rows: slice, rays_per_row: int):
    """Consecutive row slices of `rows` with about `_BLOCK_RAYS` rays each."""
    count = max(1, _BLOCK_RAYS // max(1, rays_per_row))
    for start in range(rows.start, rows.stop, count):
        yield slice(start, min(rows.stop, start + count))


def _dominant_groups(velocity: torch.Tensor, hit: torch.Tensor):
    """Yield (axis, ray indices) of the rays that hit, grouped by dominant axis and its direction.

    Splitting by direction keeps each group's planes in front of the source one contiguous range, even
    when the source lies between the volume's first and last planes.
    """
    dominant = velocity.abs().argmax(dim=-1)
    forward = velocity.gather(1, dominant[:, None]).squeeze(1) > 0
    for axis in range(3):
        for sign in (True, False):
            idx = torch.nonzero(hit & (dominant == axis) & (forward == sign)).squeeze(1)
            if idx.numel():
                yield axis, idx


def _drr_slices(vol, source, velocity, t_near, t_far, chunk_rays, *, peak: bool = False):
    """Joseph's sampler: per ray, the sum of samples times the step (mm), or their maximum if `peak`."""
    dev = vol.device
    out = torch.zeros(velocity.shape[0], dtype=torch.float32, device=dev)
    hit = t_far > t_near
    for axis, idx in _dominant_groups(velocity, hit):
        a, b = (d for d in range(3) if d != axis)
        n_d, n_a, n_b = vol.shape[axis], vol.shape[a], vol.shape[b]
        # (n_d, 1, n_a, n_b) view, no copy: the slice index is the batch of a 2D grid_sample.
        slices = vol.permute(axis, a, b).unsqueeze(1)
        v = velocity[idx]
        s_d = float(source[axis])
        p_enter = s_d + t_near[idx] * v[:, axis]
        p_exit = s_d + t_far[idx] * v[:, axis]
        p_lo = torch.minimum(p_enter, p_exit).ceil().clamp(0, n_d - 1)
        p_hi = torch.maximum(p_enter, p_exit).floor().clamp(0, n_d - 1)
        slope_a, slope_b = v[:, a] / v[:, axis], v[:, b] / v[:, axis]
        ca = _norm_coefficients(float(source[a]), slope_a, s_d, n_a)
        cb = _norm_coefficients(float(source[b]), slope_b, s_d, n_b)
        # grid_sample's (x, y) = (W, H) = (b, a).
        coef_a = torch.stack([cb[0], ca[0]], dim=-1).to(device=dev, dtype=torch.float32)
        coef_b = torch.stack([cb[1], ca[1]], dim=-1).to(device=dev, dtype=torch.float32)
        step = (1.0 / v[:, axis].abs()).to(device=dev, dtype=torch.float32)
        chunk = _auto_chunk(chunk_rays, n_d, dev)
        for start in range(0, idx.numel(), chunk):
            sl = slice(start, start + chunk)
            lo, hi = int(p_lo[sl].min()), int(p_hi[sl].max())
            if hi < lo:
                continue
            planes = torch.arange(lo, hi + 1, device=dev, dtype=torch.float32)
            points = torch.addcmul(coef_a[sl][None], planes[:, None, None], coef_b[sl][None])
            samples = F.grid_sample(slices[lo : hi + 1], points.unsqueeze(2), mode="bilinear",
                                    padding_mode="zeros", align_corners=False)
            if peak:
                out[idx[sl].to(dev)] = samples.amax(dim=0).reshape(-1)
            else:
                out[idx[sl].to(dev)] = samples.sum(dim=0).reshape(-1) * step[sl]
    return out


def _drr_march(vol, source, velocity, t_near, t_far, step, chunk_rays):
    dev = vol.device
    out = torch.zeros(velocity.shape[0], dtype=torch.float32, device=dev)
    length = (t_far - t_near).clamp_min(0.0)
    hit = torch.nonzero(length > 0).squeeze(1)
    if hit.numel() == 0:
        return out
    # Sort by chord length so that each chunk's rays need about the same number of samples.
    order = hit[torch.argsort(length[hit])]
    n = torch.tensor(vol.shape, dtype=torch.float64)
    # grid_sample's (x, y, z) = (W, H, D) = (k, j, i); normalized x_norm = (2 x + 1) / n - 1.
    perm = [2, 1, 0]
    start_norm = ((2.0 * (source + t_near[:, None] * velocity) + 1.0) / n - 1.0)[:, perm]
    vel_norm = (2.0 * velocity / n)[:, perm]
    volume5 = vol[None, None]
    max_samples = max(1, math.ceil(float(length[order[-1]]) / step))
    chunk = _auto_chunk(chunk_rays, max_samples, dev)
    for start in range(0, order.numel(), chunk):
        rays = order[start : start + chunk]
        chord = length[rays]
        # Per ray, the fewest equal steps <= `step` that divide its chord: each ray's integral is the same
        # whatever chunk it falls in. The chunk samples as many points as its longest ray needs; a
        # shorter ray's points past its own count are dropped from its sum.
        counts = torch.ceil(chord / step - 1e-9).clamp_min(1.0)
        count = int(counts.max())
        h = chord / counts
        first = (start_norm[rays] + 0.5 * h[:, None] * vel_norm[rays]).to(device=dev, dtype=torch.float32)
        inc = (h[:, None] * vel_norm[rays]).to(device=dev, dtype=torch.float32)
        m = torch.arange(count, device=dev, dtype=torch.float32)
        points = torch.addcmul(first[:, None, :], m[None, :, None], inc[:, None, :])
        samples = F.grid_sample(volume5, points[None, None], mode="bilinear", padding_mode="zeros",
                                align_corners=False).reshape(rays.numel(), count)
        keep = m[None, :] < counts.to(device=dev, dtype=torch.float32)[:, None]
        sums = torch.where(keep, samples, torch.zeros((), device=dev, dtype=samples.dtype)).sum(dim=1)
        out[rays.to(dev)] = sums * h.to(device=dev, dtype=torch.float32)
    return out


# ---------------------------------------------------------------------------------------------- masks
def project_mask(
    mask: torch.Tensor,
    grid: VoxelGrid,
    camera: Camera,
    *,
    device: torch.device | str | None = None,
    chunk_rays: int | None = None,
    backend: Backend = "auto",
    max_bytes: int | None = None,
) -> torch.Tensor:
    """The pixels whose ray (source -> pixel centre) passes through a voxel of a 3D mask.

    Parameters
    ----------
    mask : (I, J, K) bool tensor or array on `grid`
    grid : VoxelGrid
    camera : Camera, unbatched
    device : torch device, optional
        Where to compute; default the device of `mask`. The result lives there.
    chunk_rays : int, optional
        Rays per kernel call of the torch backend (default: about 4M slab samples per chunk on CPU).
    backend : "auto", "numba" or "torch"
        As for `drr`; both give the same mask.
    max_bytes : int, optional
        Largest memory for the image, checked before it is allocated (default `MAX_IMAGE_BYTES`,
        4 GiB): 2 bytes per pixel (the bool result and the kernel's bool output).

    Returns
    -------
    (H, W) bool tensor. Exact for voxel boxes (module docstring), up to float32 rounding for rays that
    graze a voxel's edge or face within ~1e-4 voxel; rays merely touching a box are not counted.
    """
    mask = _check_volume(mask, "mask", grid, boolean=True)
    camera = _check_camera(camera)
    if chunk_rays is not None:
        chunk_rays = _check_positive_int(chunk_rays, "chunk_rays")
    _check_image_bytes(camera, 2, max_bytes)
    dev = torch.device(device) if device is not None else mask.device
    use = _backend(backend, dev, mask, "mask")
    h, w = camera.image_size
    result = torch.zeros(h, w, dtype=torch.bool, device=dev)
    if use == "numba":
        return _project_mask_numba(mask.cpu(), grid, camera, result)
    occupied = [torch.nonzero(mask.any(dim=tuple(d for d in range(3) if d != axis))).squeeze(1)
                for axis in range(3)]
    if any(o.numel() == 0 for o in occupied):
        return result
    lo = [int(o[0]) for o in occupied]
    hi = [int(o[-1]) for o in occupied]
    crop = mask[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1].to(device=dev, dtype=torch.float32)
    offset = torch.eye(4, dtype=torch.float64)
    offset[:3, 3] = torch.tensor(lo, dtype=torch.float64)
    sub = VoxelGrid(tuple(crop.shape), grid.world_from_index @ offset)

    shape = torch.tensor(sub.shape, dtype=torch.float64)
    rows, cols = _pixel_window(sub, camera, torch.full((3,), -0.5, dtype=torch.float64), shape - 0.5)
    if rows.stop <= rows.start or cols.stop <= cols.start:
        return result
    for block in _row_blocks(rows, cols.stop - cols.start):
        result[block, cols] = _mask_block(crop, sub, camera, block, cols, chunk_rays)
    return result


def _project_mask_numba(mask, grid, camera, result):
    from . import _render_numba as kernels

    flat, shape, strides = _flat(mask.view(torch.uint8))
    # One pass over the mask (uint8, a quarter of a float volume's bytes): its 8^3 blocks' occupancy,
    # which the rays step over where empty, and the index planes holding set voxels, which bound them.
    occupancy = np.zeros(tuple(-(-int(n) // kernels.BLOCK) for n in shape), dtype=np.uint8)
    workers = _workers(occupancy.shape[0])
    planes = [np.zeros((workers, int(n)), dtype=np.uint8) for n in shape]
    _threaded(kernels.mask_summary, workers, flat, shape, occupancy, *planes)
    occupied = [np.flatnonzero(p.any(axis=0)) for p in planes]
    if any(o.size == 0 for o in occupied):
        return result
    lo = np.array([o[0] for o in occupied], dtype=np.int64)
    hi = np.array([o[-1] for o in occupied], dtype=np.int64)
    box_lo = torch.from_numpy(lo).to(torch.float64) - 0.5
    box_hi = torch.from_numpy(hi).to(torch.float64) + 0.5
    rows, cols = _pixel_window(grid, camera, box_lo, box_hi)
    if rows.stop <= rows.start or cols.stop <= cols.start:
        return result
    source, index_from_pixel, world_from_pixel = _pixel_matrices(camera, grid)
    out = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=np.bool_)
    _threaded(kernels.mask_rays, _workers(kernels.n_tiles(out)), flat, strides, occupancy, lo, hi, source,
              index_from_pixel, world_from_pixel, rows.start, cols.start, out)
    result[rows, cols] = torch.from_numpy(out)
    return result


def _mask_block(crop, sub, camera, rows, cols, chunk_rays):
    uv = _pixel_uv(camera.image_size, 1, rows, cols)
    source, velocity = _index_rays(camera, sub, uv)
    shape = torch.tensor(sub.shape, dtype=torch.float64)
    # Pass 1, Joseph's sampler on the mask: the peak of its bilinear samples is 0 when the ray meets no
    # voxel box (the support of a voxel's bilinear hat, |offset| < 1 in-plane, contains the ray's point
    # on the voxel's centre plane whenever the ray crosses the voxel), and above 3/4 only where the
    # voxel nearest that point - whose box contains it - is in the mask. Pass 2 decides the rest exactly.
    t_near, t_far = _clip(source, velocity, torch.full((3,), -1.0, dtype=torch.float64), shape)
    peak = _drr_slices(crop, source, velocity, t_near, t_far, chunk_rays, peak=True)
    inside = peak > 0.75
    unsure = torch.nonzero((peak > 0) & ~inside).squeeze(1)
    if unsure.numel():
        v = velocity[unsure.cpu()]
        t_near, t_far = _clip(source, v, torch.full((3,), -0.5, dtype=torch.float64), shape - 0.5)
        inside[unsure] = _mask_slabs(crop, source, v, t_near, t_far, chunk_rays)
    return inside.reshape(rows.stop - rows.start, cols.stop - cols.start)


def _pixel_window(grid: VoxelGrid, camera: Camera, lo: torch.Tensor, hi: torch.Tensor) -> tuple[slice, slice]:
    """Rows and columns of the pixels whose rays can meet the index box [lo, hi] (all if it spans the source).

    The box is convex: with every corner in front of the source, its image lies in the corners' bounding box.
    """
    h, w = camera.image_size
    corners = torch.stack(torch.meshgrid(*[torch.stack([lo[d], hi[d]]) for d in range(3)], indexing="ij"), -1)
    points = grid.index_to_world(corners.reshape(8, 3))
    uv, depth = camera.to(dtype=torch.float64, device="cpu").project(points)
    if not bool((depth > 0).all()):
        return slice(0, h), slice(0, w)
    u_lo, v_lo = uv.min(dim=0).values.tolist()
    u_hi, v_hi = uv.max(dim=0).values.tolist()
    # Pixel centres c + 0.5 within [u_lo, u_hi]; one pixel of margin absorbs rounding.
    c0, c1 = max(0, math.floor(u_lo) - 1), min(w, math.ceil(u_hi) + 1)
    r0, r1 = max(0, math.floor(v_lo) - 1), min(h, math.ceil(v_hi) + 1)
    return slice(r0, max(r0, r1)), slice(c0, max(c0, c1))


def _mask_slabs(crop, source, velocity, t_near, t_far, chunk_rays):
    dev = crop.device
    out = torch.zeros(velocity.shape[0], dtype=torch.bool, device=dev)
    hit = t_far > t_near
    for axis, idx in _dominant_groups(velocity, hit):
        a, b = (d for d in range(3) if d != axis)
        n_d, n_a, n_b = crop.shape[axis], crop.shape[a], crop.shape[b]
        slices = crop.permute(axis, a, b).unsqueeze(1)
        v = velocity[idx].to(dev, torch.float32)
        s = source.to(dev, torch.float32)
        tn = t_near[idx].to(dev, torch.float32)
        tf = t_far[idx].to(dev, torch.float32)
        inv = 1.0 / v[:, axis]
        p_enter = s[axis] + tn * v[:, axis]
        p_exit = s[axis] + tf * v[:, axis]
        p_lo = torch.minimum(p_enter, p_exit).round().clamp(0, n_d - 1)
        p_hi = torch.maximum(p_enter, p_exit).round().clamp(0, n_d - 1)
        plane = torch.stack([v[:, a], v[:, b]], dim=-1)  # in-plane index velocity (a, b)
        s_plane = torch.stack([s[a], s[b]])
        size = torch.tensor([n_a, n_b], device=dev, dtype=torch.float32)
        chunk = _auto_chunk(chunk_rays, 3 * n_d, dev)
        for start in range(0, idx.numel(), chunk):
            sl = slice(start, start + chunk)
            lo, hi = int(p_lo[sl].min()), int(p_hi[sl].max())
            p = torch.arange(lo, hi + 1, device=dev, dtype=torch.float32)[:, None]  # (S, 1)
            # The ray's piece in slab [p - 1/2, p + 1/2], clipped to its chord in the box.
            t0 = (p - 0.5 - s[axis]) * inv[sl]
            t1 = (p + 0.5 - s[axis]) * inv[sl]
            t_in = torch.maximum(torch.minimum(t0, t1), tn[sl])
            t_out = torch.minimum(torch.maximum(t0, t1), tf[sl])
            valid = t_out > t_in  # (S, R)
            entry = s_plane + t_in[..., None] * plane[sl]
            exit_ = s_plane + t_out[..., None] * plane[sl]
            cell_in = entry.round()
            cell_out = exit_.round()
            # Diagonal neighbours: the ray crosses the a-boundary first (into (out_a, in_b)) or the
            # b-boundary first (into (in_a, out_b)); compare the ray parameters of the two crossings.
            edge = 0.5 * (cell_in + cell_out)
            delta = exit_ - entry
            safe = torch.where(delta == 0, torch.ones_like(delta), delta)
            cross = (edge - entry) / safe
            a_first = cross[..., 0] < cross[..., 1]
            diagonal = (cell_in != cell_out).all(dim=-1)
            via_a = torch.stack([cell_out[..., 0], cell_in[..., 1]], dim=-1)
            via_b = torch.stack([cell_in[..., 0], cell_out[..., 1]], dim=-1)
            middle = torch.where((diagonal & a_first)[..., None], via_a,
                                 torch.where(diagonal[..., None], via_b, cell_in))
            cells = torch.stack([cell_in, middle, cell_out], dim=2)  # (S, R, 3, 2) (a, b)
            norm = (2.0 * cells + 1.0) / size - 1.0
            # Invalid pieces sample far outside the slice, where zero padding answers 0.
            norm = torch.where(valid[..., None, None], norm, torch.full_like(norm, -4.0))
            samples = F.grid_sample(slices[lo : hi + 1], norm.flip(-1), mode="nearest", padding_mode="zeros",
                                    align_corners=False)
            out[idx[sl].to(dev)] = samples.amax(dim=(0, 1, 3)) > 0.5
    return out

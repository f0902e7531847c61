"""Fusion of per-view segmentation logits into a sparse 3D reconstruction (the digital twin's core).

Convention (docs/conventions.md): logits are sampled bilinearly at each projected voxel centre, as
`grid_sample(align_corners=False, padding_mode="border")` with u_norm = 2u/W - 1 (edge pixels are
replicated within the half-pixel border); a view *sees* a voxel when its centre projects into the image
area, 0 <= u < W and 0 <= v < H, with depth > 0; *positive* means logit > 0 (p = sigmoid > 1/2). View 0
is the current image: only voxels it sees are candidates.

Rules, for a candidate voxel seen by the views S, positive in P (subset of S):

* ``"paper"`` (eq. 1 of the paper): |P| >= min_views and mean_{P} p >= 1/2. Every positive view has
  p > 1/2, so the second clause always holds and this is the count rule |P| >= min_views.
* ``"mean"``: |P| >= min_views and mean_{S} p >= 1/2 (negative views pull the mean down).
* ``"vote"``: |P| >= min_views and |P| >= quorum * |S| (quorum 1.0: the visual hull of the seeing views).

Kept voxels get the value mean_{P} p. docs/method.md (fusion section) says what each rule does as views
are added, and why the hierarchical method is exact.
"""

from __future__ import annotations

import importlib.util
import threading
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from ._kernels import fusion_torch
from ._kernels.problem import RULES, FusionProblem, error_bounds, need_table
from .geometry.camera import Camera
from .grid import VoxelGrid
from .pixels import pixel_from_index, sample_voxels
from .reconstruction import Reconstruction, _LazyValuesReconstruction

Rule = Literal["paper", "mean", "vote"]
Method = Literal["dense", "hierarchical", "auto"]
Backend = Literal["auto", "numba", "torch"]

#: Default of `backproject(max_bytes=...)`: 4 GiB.
MAX_BYTES = 4 * 2**30

_METHODS = ("dense", "hierarchical", "auto")
_BACKENDS = ("auto", "numba", "torch")


def numba_available() -> bool:
    """True when the optional compiled CPU backend (`pip install fluorotwin[fast]`) can be used."""
    return importlib.util.find_spec("numba") is not None


_compiling: threading.Thread | None = None
_compiling_lock = threading.Lock()


def compile_numba(wait: bool = True) -> bool:
    """Make the numba kernels ready: load them from numba's on-disk cache, or compile them in the background.

    Where the cache holds them, loading takes a few seconds: with `wait` it is done here, else left to
    their first call, as numba does. Where it does not (a fresh install, a new numba), compiling takes
    tens of seconds on a small machine: the first call starts it on a background thread (which has a
    child Python compile them into the cache, then loads them), and `backproject(backend="auto")` uses
    torch until it is done. That thread is not a daemon: a process that ends while it compiles waits for
    it, so that the next process finds the kernels in the cache.
    An application may call this at start-up; `backproject(backend="auto")` calls it with `wait=False`.

    Parameters
    ----------
    wait : bool
        Return only once the kernels are loaded or compiled.

    Returns
    -------
    bool
        Whether the kernels are ready: False without numba installed, or while they compile.
    """
    global _compiling
    if not numba_available():
        return False
    from ._kernels import fusion_numba  # imports numba (about a second)

    with _compiling_lock:
        if _compiling is None and not fusion_numba.ready.is_set():
            if fusion_numba.cached():
                fusion_numba.ready.set()
            else:
                _compiling = threading.Thread(target=fusion_numba.warm_up_in_background,
                                              name="fluorotwin-numba-compile")
                _compiling.start()
    if wait:
        if _compiling is not None:
            _compiling.join()
        # Loaded from the cache here; or compiled here where the background child was stopped (Ctrl-C).
        if _compiling is None or not fusion_numba.ready.is_set():
            fusion_numba.warm_up()
    return fusion_numba.ready.is_set()


def _await_compile() -> None:
    """An explicit ``backend="numba"`` call while the background compile runs waits for it (the child
    Python's compile, then the load) instead of compiling the same kernels beside it on this thread."""
    thread = _compiling
    if thread is not None and thread.is_alive() and thread is not threading.current_thread():
        thread.join()


def backproject(
    logits: Sequence[torch.Tensor],
    cameras: Sequence[Camera],
    grid: VoxelGrid,
    *,
    min_views: int = 2,
    rule: Rule = "paper",
    quorum: float = 0.5,
    device: torch.device | str | None = None,
    method: Method = "auto",
    backend: Backend = "auto",
    cell: int | None = None,
    max_bytes: int | None = None,
) -> Reconstruction | list[Reconstruction]:
    """Back-project per-view logits into `grid` and keep the voxels the fusion rule accepts.

    Parameters
    ----------
    logits : sequence of n tensors (H_i, W_i) or (C, H_i, W_i), float
        Segmentation logits of each view (probability = sigmoid); view 0 is the current image. All views
        have the same number C of prompts (the C prompts are fused in one pass). Finite values only.
        float32 is what the kernels compute in; float16, bfloat16 and float64 logits are converted to
        float32 (exactly for float16 and bfloat16; float64 is rounded). Integer and bool tensors are
        refused: convert them explicitly (e.g. `mask.float() * 2 - 1`).
    cameras : sequence of n unbatched `Camera`
        `cameras[i].image_size` must equal (H_i, W_i); for logits at a lower resolution than the image,
        pass `camera.resized((H_i, W_i))`.
    grid : VoxelGrid
        The voxels to test (their centres are projected).
    min_views : int >= 1
        Fewest positive views a voxel needs; n >= min_views is required.
    rule : "paper" | "mean" | "vote"
        The voxel rule (module docstring): how one voxel's samples decide whether it is kept. (The
        twin's whole configuration, rule plus post-processing, is a `fluorotwin.estimators.FusionConfig`.)
    quorum : float in (0, 1]
        Fraction of the seeing views that must be positive under "vote" (1.0 = visual hull).
    device : torch device, optional
        Where to compute and return results (default: the device of logits[0]).
    method : "dense" | "hierarchical" | "auto"
        "dense" evaluates every voxel that view 0 sees; "hierarchical" first settles whole cells with
        conservative bounds (the same voxels, exactly); "auto" is "hierarchical".
    backend : "auto" | "numba" | "torch"
        "numba": the compiled CPU kernels (`pip install fluorotwin[fast]`); "torch": pure torch, on
        any device; "auto": numba on CPU when it is installed, torch otherwise (and always on CUDA).
        Every backend keeps the same voxels with the same values, bit for bit. Compiling the numba
        kernels takes tens of seconds the first time (then numba's on-disk cache loads them in a few):
        where the cache does not hold them, "auto" has them compiled on a background thread
        (`compile_numba`) and uses torch until they are ready, so no call waits for the compiler;
        "numba" waits.
    cell : int >= 1, optional
        Side in voxels of the cells of the per-voxel stage (default: the backend's own, 4 for numba,
        8 for torch). A speed setting only: the result does not depend on it.
    max_bytes : int, optional
        The most memory (bytes) the call may allocate for its per-cell bookkeeping and for its result
        (default `MAX_BYTES`, 4 GiB). Both are estimated before they are allocated: the bookkeeping from
        the grid shape (a few bytes per cell of `cell`^3 voxels, per prompt and view), the result, once
        the cells are classified, as 12 bytes (int64 index, float32 value) per voxel and prompt of every
        cell that is not rejected (an upper bound of the kept voxels). A call over it raises ValueError
        before allocating, so a large grid with a small object keeps working while, e.g., all-positive
        logits over a 2000^3 grid are refused at once.

    Returns
    -------
    Reconstruction, for (H, W) logits; a list of C Reconstructions (prompt order) for (C, H, W) logits.
    Each holds the sorted flat indices of the kept voxels and their values (mean positive probability);
    an empty result is a valid Reconstruction with count 0.

    Raises
    ------
    TypeError, ValueError
        Naming the argument: wrong types, shapes that do not match the cameras, C differing between
        views, NaN/inf logits, fewer views than `min_views`, unknown `rule`/`method`/`backend`, `quorum`
        outside (0, 1], backend "numba" on a non-CPU device, a call that would need more than
        `max_bytes`.
    ImportError
        backend "numba" without numba installed (naming the extra).

    Inputs are never modified.
    """
    if max_bytes is None:
        max_bytes = MAX_BYTES
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int | np.integer) or max_bytes < 1:
        raise ValueError(f"max_bytes: expected a positive integer number of bytes or None, got {max_bytes!r}")
    if method not in _METHODS:
        raise ValueError(f"method: expected one of {_METHODS}, got {method!r}")
    if backend not in _BACKENDS:
        raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
    if cell is not None and (isinstance(cell, bool) or not isinstance(cell, int | np.integer) or cell < 1):
        raise ValueError(f"cell: expected an integer >= 1 or None, got {cell!r}")
    problem, batched, backend = _prepare(
        logits, cameras, grid, min_views, rule, quorum, device, backend, int(max_bytes)
    )
    hierarchical = method != "dense"
    if backend == "numba":
        from ._kernels import fusion_numba

        results = fusion_numba.fuse(problem, hierarchical, int(cell or fusion_numba.CELL))
    else:
        results = fusion_torch.fuse(problem, hierarchical, int(cell or fusion_torch.CELL))
    # The compiled backend defers the values to first use (`_LazyValuesReconstruction`): most callers
    # need only the voxels (centroid, box), and listing accepted cells costs far less than evaluating them.
    recs = [
        _LazyValuesReconstruction(grid, idx, val) if callable(val) else Reconstruction(grid, idx, val)
        for idx, val in results
    ]
    return recs if batched else recs[0]


def sample_views(
    logits: Sequence[torch.Tensor],
    cameras: Sequence[Camera],
    grid: VoxelGrid,
    voxels: torch.Tensor,
    *,
    backend: Backend = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every view's logit at voxel centres, exactly as the fusion kernels read it.

    What post-processing needs of each view at the kept voxels (`fluorotwin.estimators.view_statistics`):
    the same float32 projection and bilinear sample as the kernels (`fluorotwin.pixels.sample_voxels`),
    compiled where numba is ready, so that reading them again costs little next to the fusion.

    Parameters
    ----------
    logits : sequence of V (H_v, W_v) float tensors, one prompt per view.
    cameras : sequence of V unbatched Camera, `cameras[v].image_size == (H_v, W_v)`.
    grid : VoxelGrid of the voxels.
    voxels : (N,) int64 flat (C-order) indices into `grid.shape`, e.g. `Reconstruction.voxels`; sorted
        indices are fastest.
    backend : "auto" | "numba" | "torch", as in `backproject`; every backend gives the same bits.

    Returns
    -------
    samples : (V, N) float32 on CPU, the bilinear logit, 0 where the view does not see the voxel;
    seen : (V, N) bool on CPU, the voxel centre is in front of the source and inside the image.
    """
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    sequences = isinstance(logits, Sequence) and isinstance(cameras, Sequence)
    if isinstance(logits, torch.Tensor) or not sequences:
        raise TypeError(f"logits, cameras: expected sequences of per-view tensors and cameras, got "
                        f"{type(logits).__name__} and {type(cameras).__name__}")
    if not logits or len(logits) != len(cameras):
        raise ValueError(f"cameras: expected one camera per view of logits, got {len(logits)} logits and "
                         f"{len(cameras)} cameras")
    for i, (t, cam) in enumerate(zip(logits, cameras)):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.ndim != 2:
            raise ValueError(f"logits[{i}]: expected a floating-point (H, W) tensor, got "
                             f"{type(t).__name__} {tuple(getattr(t, 'shape', ()))}")
        if not isinstance(cam, Camera) or cam.batch_shape or cam.image_size != tuple(t.shape):
            raise ValueError(f"cameras[{i}]: expected an unbatched Camera of image size {tuple(t.shape)}, "
                             f"got {cam!r:.200}")
    if not isinstance(voxels, torch.Tensor) or voxels.ndim != 1 or voxels.is_floating_point():
        raise ValueError(f"voxels: expected a (N,) integer tensor of flat voxel indices, got "
                         f"{type(voxels).__name__} {tuple(getattr(voxels, 'shape', ()))}")
    flat = voxels.detach().cpu().to(torch.int64)
    if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) >= grid.num_voxels):
        raise ValueError(f"voxels: expected flat indices in [0, {grid.num_voxels}) of grid shape "
                         f"{grid.shape}, got [{int(flat.min())}, {int(flat.max())}]")
    if backend not in _BACKENDS:
        raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
    if backend == "auto":
        backend = "numba" if numba_available() and compile_numba(wait=False) else "torch"
    images = [t.detach().to(device="cpu", dtype=torch.float32) for t in logits]
    if backend == "numba":
        if not numba_available():
            raise ImportError("backend 'numba' needs numba: pip install 'fluorotwin[fast]' (or use 'torch')")
        _await_compile()
        from ._kernels import fusion_numba

        m32 = torch.stack([pixel_from_index(cam, grid) for cam in cameras]).to(torch.float32)
        out, seen = fusion_numba.sample_views(flat.numpy(), grid.shape, m32.numpy(),
                                              [t.numpy() for t in images])
        return torch.from_numpy(out), torch.from_numpy(seen)
    ijk = grid.unravel(flat)
    sampled = [sample_voxels(t, cam, grid, ijk) for t, cam in zip(images, cameras)]
    return torch.stack([v for v, _ in sampled]), torch.stack([s for _, s in sampled])


def _prepare(
    logits, cameras, grid, min_views, rule, quorum, device, backend="auto", max_bytes=MAX_BYTES
) -> tuple[FusionProblem, bool, str]:
    """The validated call (`FusionProblem`, the logits in the layout of the backend that runs it),
    whether the logits were (C, H, W), and that backend: `backend` resolved for the device."""
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    if isinstance(logits, torch.Tensor | np.ndarray) or not isinstance(logits, Sequence):
        raise TypeError(
            f"logits: expected a sequence (list or tuple) of per-view tensors, got {type(logits).__name__}"
        )
    if isinstance(cameras, Camera) or not isinstance(cameras, Sequence):
        raise TypeError(
            f"cameras: expected a sequence of unbatched Camera objects, got {type(cameras).__name__}"
        )
    n = len(logits)
    if n == 0:
        raise ValueError("logits: expected at least one view, got an empty sequence")
    if len(cameras) != n:
        raise ValueError(f"cameras: expected one camera per view ({n}), got {len(cameras)}")
    if isinstance(min_views, bool) or not isinstance(min_views, int | np.integer) or min_views < 1:
        raise ValueError(f"min_views: expected an integer >= 1, got {min_views!r}")
    if n < min_views:
        raise ValueError(f"logits: expected at least min_views = {min_views} views, got {n}")
    if not isinstance(rule, str) or rule not in RULES:
        raise ValueError(f"rule: expected one of {tuple(RULES)}, got {rule!r}")
    if isinstance(quorum, bool) or not isinstance(quorum, int | float | np.floating) or not 0 < quorum <= 1:
        raise ValueError(f"quorum: expected a fraction in (0, 1], got {quorum!r}")
    for i, t in enumerate(logits):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"logits[{i}]: expected a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(
                f"logits[{i}]: expected a floating-point tensor, got dtype {t.dtype} (integer or bool "
                "maps are not logits: convert them explicitly, e.g. mask.float() * 2 - 1)"
            )
    dev = torch.device(device) if device is not None else logits[0].device
    if backend == "auto":
        backend = "torch"
        # The compiled kernels are used once compiled (or loaded from numba's cache) on the background
        # thread that the first call starts; until then pure torch gives the same result.
        if dev.type == "cpu" and numba_available() and compile_numba(wait=False):
            backend = "numba"
    if backend == "numba":
        if dev.type != "cpu":
            raise ValueError(f"backend: 'numba' runs on CPU only, got device {dev}; use 'torch'")
        if not numba_available():
            raise ImportError("backend 'numba' needs numba: pip install 'fluorotwin[fast]' (or use 'torch')")
        _await_compile()
    batched = logits[0].ndim == 3
    n_prompts = logits[0].shape[0] if batched else 1
    prepared, sizes, converted = [], [], []
    for i, (t, cam) in enumerate(zip(logits, cameras)):
        if not isinstance(cam, Camera):
            raise TypeError(f"cameras[{i}]: expected a Camera, got {type(cam).__name__}")
        if cam.batch_shape:
            raise ValueError(
                f"cameras[{i}]: expected an unbatched Camera, got batch shape {tuple(cam.batch_shape)}"
            )
        if t.ndim not in (2, 3):
            raise ValueError(f"logits[{i}]: expected shape (H, W) or (C, H, W), got {tuple(t.shape)}")
        if (t.ndim == 3) != batched:
            raise ValueError(
                f"logits[{i}]: expected {'(C, H, W)' if batched else '(H, W)'} like logits[0], "
                f"got shape {tuple(t.shape)}"
            )
        if batched and t.shape[0] != n_prompts:
            raise ValueError(
                f"logits[{i}]: expected C = {n_prompts} prompts like logits[0], got {t.shape[0]}"
            )
        if batched and n_prompts == 0:
            raise ValueError("logits[0]: expected at least one prompt (C >= 1), got C = 0")
        size = tuple(t.shape[-2:])
        if size != cam.image_size:
            raise ValueError(
                f"logits[{i}]: expected (H, W) = {cam.image_size} to match cameras[{i}].image_size, "
                f"got {size}"
            )
        # The kernels read float32: float16 and bfloat16 convert exactly, float64 is rounded (and may
        # overflow, hence the check after the conversion). numpy has no bfloat16.
        t = t.detach()
        if t.dtype != torch.float32:
            t = t.to(torch.float32)
        # The compiled backend tests finiteness as it copies (below). Otherwise, on CPU numpy tests:
        # torch's intra-op threads cost more than these small images on 2 cores.
        if backend != "numba":
            finite = np.isfinite(t.numpy()).all() if t.device.type == "cpu" else bool(torch.isfinite(t).all())
            if not finite:
                raise ValueError(_not_finite(i, logits[i].dtype))
        converted.append(t)
        sizes.append(size)
    # Kernel layout: (H * W, C) float32 per view. On CPU all views share one buffer, planar (C, H, W) per
    # view (a plain copy, no transposition): the compiled backend reads it whole, and a prompt's image
    # stays compact there; the (H * W, C) tensors are transposed views of it. Elsewhere the tensors are
    # channels last and contiguous, and may share memory with the caller's (never written).
    flat = boxes = tiny = None
    if backend == "numba":
        from ._kernels import fusion_numba

        # One compiled pass per view copies, tests finiteness and finds the boxes of positive pixels.
        images = [np.ascontiguousarray(t.cpu().numpy()).reshape(n_prompts, *size)
                  for t, size in zip(converted, sizes)]
        flat, boxes, tiny, bad = fusion_numba.ingest(images, n_prompts)
        if bad >= 0:
            raise ValueError(_not_finite(bad, logits[bad].dtype))
    elif dev.type == "cpu":
        flat = np.empty(sum(n_prompts * h * w for h, w in sizes), dtype=np.float32)
        start = 0
        for t in converted:
            flat[start : start + t.numel()] = t.cpu().numpy().reshape(-1)
            start += t.numel()
    if flat is not None:
        start = 0
        for h, w in sizes:
            view = flat[start : start + n_prompts * h * w].reshape(n_prompts, -1)
            prepared.append(torch.from_numpy(view).T)
            start += n_prompts * h * w
    else:
        for t in converted:
            prepared.append(t.to(device=dev).reshape(n_prompts, -1).T.contiguous())
    world_from_index = grid.world_from_index.to(torch.float64)
    pixel_from_index = torch.stack(
        [c.projection_matrix.to(device="cpu", dtype=torch.float64) @ world_from_index for c in cameras]
    )
    problem = FusionProblem(
        shape=grid.shape,
        n_views=n,
        n_prompts=n_prompts,
        device=dev,
        pixel_from_index64=pixel_from_index,
        pixel_from_index32=pixel_from_index.to(torch.float32),
        logits=prepared,
        flat_logits=flat,
        positive_boxes=boxes,
        tiny=tiny,
        sizes=sizes,
        rule=RULES[rule],
        min_views=int(min_views),
        need=need_table(float(quorum), n),
        err=error_bounds(pixel_from_index, grid.shape),
        max_bytes=max_bytes,
    )
    return problem, batched, backend


def _not_finite(view: int, dtype: torch.dtype) -> str:
    extra = "" if dtype == torch.float32 else f" (as float32, from {dtype})"
    return f"logits[{view}]: expected finite values{extra}, got NaN or inf"

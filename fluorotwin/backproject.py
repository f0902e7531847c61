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
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from ._kernels import fusion_torch
from ._kernels.problem import RULES, FusionProblem, error_bounds, need_table
from .geometry.camera import Camera
from .grid import VoxelGrid
from .reconstruction import Reconstruction, _LazyValuesReconstruction

Rule = Literal["paper", "mean", "vote"]
Method = Literal["dense", "hierarchical", "auto"]
Backend = Literal["numba", "torch"]

_METHODS = ("dense", "hierarchical", "auto")


def numba_available() -> bool:
    """True when the optional compiled CPU backend (`pip install fluorotwin[fast]`) can be used."""
    return importlib.util.find_spec("numba") is not None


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
) -> Reconstruction | list[Reconstruction]:
    """Back-project per-view logits into `grid` and keep the voxels the fusion rule accepts.

    Parameters
    ----------
    logits : sequence of n tensors (H_i, W_i) or (C, H_i, W_i), float
        Segmentation logits of each view (probability = sigmoid); view 0 is the current image. All views
        have the same number C of prompts (the C prompts are fused in one pass). Finite values only.
    cameras : sequence of n unbatched `Camera`
        `cameras[i].image_size` must equal (H_i, W_i); for logits at a lower resolution than the image,
        pass `camera.resized((H_i, W_i))`.
    grid : VoxelGrid
        The voxels to test (their centres are projected).
    min_views : int >= 1
        Fewest positive views a voxel needs; n >= min_views is required.
    rule : "paper" | "mean" | "vote"
        The fusion rule (module docstring).
    quorum : float in (0, 1]
        Fraction of the seeing views that must be positive under "vote" (1.0 = visual hull).
    device : torch device, optional
        Where to compute and return results (default: the device of logits[0]).
    method : "dense" | "hierarchical" | "auto"
        "dense" evaluates every voxel that view 0 sees; "hierarchical" first settles whole cells with
        conservative bounds (the same voxels, exactly); "auto" is "hierarchical". On CPU the compiled
        numba backend is used when installed, else pure torch; the results are identical bit for bit.

    Returns
    -------
    Reconstruction, for (H, W) logits; a list of C Reconstructions (prompt order) for (C, H, W) logits.
    Each holds the sorted flat indices of the kept voxels and their values (mean positive probability);
    an empty result is a valid Reconstruction with count 0.

    Raises
    ------
    TypeError, ValueError
        Naming the argument: wrong types, shapes that do not match the cameras, C differing between
        views, NaN/inf logits, fewer views than `min_views`, unknown `rule`/`method`, `quorum` outside
        (0, 1]. Inputs are never modified.
    """
    return _backproject(
        logits,
        cameras,
        grid,
        min_views=min_views,
        rule=rule,
        quorum=quorum,
        device=device,
        method=method,
        backend=None,
    )


def _backproject(
    logits,
    cameras,
    grid,
    *,
    min_views=2,
    rule="paper",
    quorum=0.5,
    device=None,
    method="auto",
    backend: Backend | None = None,
    cell: int | None = None,
):
    """`backproject` with the backend ("numba" | "torch", default: numba on CPU when installed) and the cell
    size (voxels per side) selectable, for tests and benchmarks."""
    problem, batched = _prepare(logits, cameras, grid, min_views, rule, quorum, device)
    if method not in _METHODS:
        raise ValueError(f"method: expected one of {_METHODS}, got {method!r}")
    hierarchical = method != "dense"
    if backend is None:
        backend = "numba" if problem.device.type == "cpu" and numba_available() else "torch"
    if backend == "numba":
        if problem.device.type != "cpu":
            raise ValueError(f"backend: numba runs on CPU only, got device {problem.device}")
        from ._kernels import fusion_numba

        results = fusion_numba.fuse(problem, hierarchical, cell or fusion_numba.CELL)
    elif backend == "torch":
        results = fusion_torch.fuse(problem, hierarchical, cell or fusion_torch.CELL)
    else:
        raise ValueError(f"backend: expected 'numba', 'torch' or None, got {backend!r}")
    # The compiled backend defers the values to first use (`_LazyValuesReconstruction`): most callers
    # need only the voxels (centroid, box), and listing accepted cells costs far less than evaluating them.
    recs = [
        _LazyValuesReconstruction(grid, idx, val) if callable(val) else Reconstruction(grid, idx, val)
        for idx, val in results
    ]
    return recs if batched else recs[0]


def _prepare(logits, cameras, grid, min_views, rule, quorum, device) -> tuple[FusionProblem, bool]:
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
            raise TypeError(f"logits[{i}]: expected a floating-point tensor, got dtype {t.dtype}")
    dev = torch.device(device) if device is not None else logits[0].device
    batched = logits[0].ndim == 3
    n_prompts = logits[0].shape[0] if batched else 1
    prepared, sizes = [], []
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
        # On CPU numpy checks: torch's intra-op threads cost more than these small images on 2 cores.
        finite = (
            np.isfinite(t.detach().numpy()).all() if t.device.type == "cpu" else bool(torch.isfinite(t).all())
        )
        if not finite:
            raise ValueError(f"logits[{i}]: expected finite values, got NaN or inf")
        sizes.append(size)
    # Kernel layout: (H * W, C) float32 per view. On CPU all views share one buffer, planar (C, H, W) per
    # view (a plain copy, no transposition): the compiled backend reads it whole, and a prompt's image
    # stays compact there; the (H * W, C) tensors are transposed views of it. Elsewhere the tensors are
    # channels last and contiguous, and may share memory with the caller's (never written).
    flat = None
    if dev.type == "cpu":
        lengths = [h * w * n_prompts for h, w in sizes]
        flat = np.empty(sum(lengths), dtype=np.float32)
        start = 0
        for t, length in zip(logits, lengths):
            view = flat[start : start + length].reshape(n_prompts, -1)
            view[...] = t.detach().cpu().numpy().reshape(n_prompts, -1)
            prepared.append(torch.from_numpy(view).T)
            start += length
    else:
        for t in logits:
            prepared.append(
                t.detach().to(device=dev, dtype=torch.float32).reshape(n_prompts, -1).T.contiguous()
            )
    world_from_index = grid.world_from_index.to(torch.float64)
    m64 = torch.stack(
        [c.projection_matrix.to(device="cpu", dtype=torch.float64) @ world_from_index for c in cameras]
    )
    problem = FusionProblem(
        shape=grid.shape,
        n_views=n,
        n_prompts=n_prompts,
        device=dev,
        m64=m64,
        m32=m64.to(torch.float32),
        logits=prepared,
        flat_logits=flat,
        sizes=sizes,
        rule=RULES[rule],
        min_views=int(min_views),
        need=need_table(float(quorum), n),
        err=error_bounds(m64, grid.shape),
    )
    return problem, batched

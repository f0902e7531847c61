"""Meshes in world millimetres: a reconstruction's surface (marching cubes, the `mesh` extra: scikit-image),
boxes, and their export to PLY, STL, OBJ or GLB (trimesh)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..grid import VoxelGrid

if TYPE_CHECKING:
    import trimesh


def _import_trimesh() -> Any:
    import trimesh

    return trimesh


def reconstruction_mesh(source: Any, grid: VoxelGrid | None = None, *, level: float = 0.5) -> trimesh.Trimesh:
    """The surface of a reconstruction (or of a mask) by marching cubes, in world millimetres.

    Parameters
    ----------
    source : Reconstruction, or (I, J, K) bool/float volume with `grid`
        A reconstruction's `.mask`, or a volume whose `level` iso-surface is wanted.
    grid : VoxelGrid
        The volume's grid (taken from the reconstruction when `source` is one).
    level : float
        Iso-value; 0.5 puts the surface of a binary mask halfway between inside and outside voxel centres.

    Returns
    -------
    trimesh.Trimesh, vertices (V, 3) in world LPS mm, faces wound outward (positive volume); the volume
    is padded so the surface closes at the grid's edge.
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as error:
        raise ImportError("reconstruction_mesh needs scikit-image: pip install fluorotwin[mesh]") from error
    trimesh = _import_trimesh()
    if isinstance(level, bool) or not isinstance(level, int | float) or not math.isfinite(level):
        raise ValueError(f"level: expected a finite iso-value, got {level!r}")
    volume, grid, origin = _volume_and_grid(source, grid)
    inside = volume > level
    if not bool(inside.any()):
        raise ValueError(f"source: empty at level {level} (no voxel above it): there is no surface to mesh")
    # Only the voxels above the level and their neighbours shape the surface: mesh their box (one voxel
    # of margin), so the cost follows the structure, not the grid.
    occupied = [np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != d))) for d in range(3)]
    lo = [max(int(o.min()) - 1, 0) for o in occupied]
    hi = [min(int(o.max()) + 2, n) for o, n in zip(occupied, volume.shape)]
    crop = volume[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    padded = np.pad(crop.astype(np.float32), 1, constant_values=min(0.0, float(level) - 1.0))
    vertices, faces, _, _ = marching_cubes(padded, level=float(level))
    index = vertices.astype(np.float64) - 1.0 + np.asarray(lo, dtype=np.float64) + origin
    affine = grid.world_from_index.numpy()
    world = index @ affine[:3, :3].T + affine[:3, 3]
    mesh = trimesh.Trimesh(world, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _volume_and_grid(source: Any, grid: VoxelGrid | None) -> tuple[np.ndarray, VoxelGrid, np.ndarray]:
    """(volume, its grid, the index (3,) of the volume's first voxel in the grid): a reconstruction gives
    the box of its voxels only (one voxel of margin), not a grid-sized mask."""
    if hasattr(source, "indices") and hasattr(source, "grid"):
        ijk = source.indices.detach().cpu().numpy().astype(np.int64).reshape(-1, 3)
        shape = np.asarray(source.grid.shape)
        if not len(ijk):
            return np.zeros((1, 1, 1), np.float32), source.grid, np.zeros(3)
        lo = np.maximum(ijk.min(0) - 1, 0)
        hi = np.minimum(ijk.max(0) + 2, shape)
        volume = np.zeros(tuple(hi - lo), np.float32)
        volume[tuple((ijk - lo).T)] = 1.0
        return volume, source.grid, lo.astype(np.float64)
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected the VoxelGrid of the volume, got {type(grid).__name__}")
    volume = source.detach().cpu().numpy() if isinstance(source, torch.Tensor) else np.asarray(source)
    if volume.shape != grid.shape:
        raise ValueError(f"source: expected a volume of shape {grid.shape} (grid.shape), got {volume.shape}")
    return volume.astype(np.float32), grid, np.zeros(3)


def box_mesh(box: Any) -> trimesh.Trimesh:
    """A closed box mesh of an axis-aligned `Box3D` (anything with `.lo`, `.hi` (3,) in world mm)."""
    trimesh = _import_trimesh()
    lo = torch.as_tensor(box.lo, dtype=torch.float64).cpu().numpy()
    hi = torch.as_tensor(box.hi, dtype=torch.float64).cpu().numpy()
    if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
        raise ValueError(f"box: expected lo < hi, both (3,) mm, got lo={lo.tolist()} hi={hi.tolist()}")
    transform = np.eye(4)
    transform[:3, 3] = (lo + hi) / 2
    return trimesh.creation.box(extents=hi - lo, transform=transform)


def export_mesh(meshes: trimesh.Trimesh | Sequence[trimesh.Trimesh], path: str | Path) -> Path:
    """Write one or several meshes (world mm) to PLY, STL, OBJ or GLB (chosen by the suffix).

    GLB keeps the meshes as separate nodes of one scene; the other formats hold one mesh, so several are
    concatenated. Coordinates are LPS millimetres as given (3D Slicer reads PLY/STL as LPS when told so;
    its default for models is LPS since version 4.11).
    """
    trimesh = _import_trimesh()
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in ("ply", "stl", "obj", "glb"):
        raise ValueError(f"path: expected a .ply, .stl, .obj or .glb file, got {path.name!r}")
    items = [meshes] if isinstance(meshes, trimesh.Trimesh) else list(meshes)
    if not items or not all(isinstance(m, trimesh.Trimesh) for m in items):
        raise TypeError("meshes: expected a trimesh.Trimesh or a non-empty sequence of them")
    if suffix == "glb":
        scene = trimesh.Scene()
        for i, mesh in enumerate(items):
            scene.add_geometry(mesh, node_name=f"mesh_{i}", geom_name=f"mesh_{i}")
        scene.export(str(path))
    else:
        (items[0] if len(items) == 1 else trimesh.util.concatenate(items)).export(str(path))
    return path


__all__ = ["box_mesh", "export_mesh", "reconstruction_mesh"]

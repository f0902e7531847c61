"""NIfTI export of reconstructions and masks (the `io` extra: nibabel).

The grid's LPS affine becomes RAS (diag(-1, -1, 1, 1) @ world_from_index), so a mask overlays the CT in
3D Slicer or ITK-SNAP.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..grid import VoxelGrid


def save_nifti(source: Any, path: str | Path, grid: VoxelGrid | None = None, *, score: bool = False) -> Path:
    """Write a reconstruction or a volume as NIfTI with a RAS affine, to overlay the CT in 3D viewers.

    Parameters
    ----------
    source : Reconstruction, or (I, J, K) bool/int/float volume with `grid`
        A reconstruction writes its mask (uint8 0/1), or with ``score=True`` its scores (float32 in
        [0, 1], 0 outside the kept voxels).
    path : str or Path, ``.nii`` or ``.nii.gz``
    grid : VoxelGrid
        The volume's grid (taken from the reconstruction when `source` is one).

    Returns
    -------
    Path written. The affine is diag(-1, -1, 1, 1) @ world_from_index (LPS -> RAS), sform and qform
    (`fluorotwin.phantom.nifti.save_nifti`), so a mask on the CT's grid overlays the CT voxel for voxel
    and any other grid lands at the right place in millimetres.
    """
    from ..phantom.nifti import save_nifti as write

    if hasattr(source, "mask") and hasattr(source, "grid"):
        volume = source.score if score else source.mask
        return write(volume, source.grid.world_from_index, path)
    if score:
        raise ValueError("score: only a Reconstruction has scores; pass the volume itself")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid: expected the VoxelGrid of the volume, got {type(grid).__name__}")
    shape = tuple(source.shape) if hasattr(source, "shape") else np.shape(source)
    if shape != grid.shape:
        raise ValueError(f"source: expected a volume of shape {grid.shape} (grid.shape), got {shape}")
    return write(source, grid.world_from_index, path)


__all__ = ["save_nifti"]

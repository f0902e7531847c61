"""Rigid transforms as 4x4 homogeneous matrices (column vectors, `a_from_b` naming).

The one place the inverse of a rigid transform is written: cameras, interop converters and file readers
all call `invert_rigid`, so that the convention (R orthonormal, inverse = [R^T | -R^T t]) lives once.
"""

from __future__ import annotations

import torch


def invert_rigid(a_from_b: torch.Tensor) -> torch.Tensor:
    """`b_from_a` of a rigid `a_from_b`.

    Parameters
    ----------
    a_from_b : (..., 4, 4) float tensor
        Rotation in [:3, :3], translation (mm) in [:3, 3], last row (0, 0, 0, 1). Trusted: callers
        validate rigidity (`fluorotwin._checks.check_rigid`) at their public entry points.

    Returns
    -------
    (..., 4, 4) tensor of the same dtype and device: [R^T | -R^T t], exact for rigid input (no matrix
    inversion, so no round-off beyond one matrix-vector product).
    """
    rt = a_from_b[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(a_from_b)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ a_from_b[..., :3, 3:]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


__all__ = ["invert_rigid"]

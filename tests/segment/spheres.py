"""A stand-in phantom for the segmenter, twin and evaluation tests: spheres at known world points.

`project_mask` is analytic (a pixel is in when its ray passes within the radius of the centre) and
`mask` voxelizes the same spheres on `grid`, so 2D and 3D ground truths agree up to discretization.
"""

from __future__ import annotations

import torch

from fluorotwin.anatomy import resolve
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.grid import VoxelGrid
from fluorotwin.views import View

# name -> (centre mm LPS, radius mm). Three stacked "vertebrae" 35 mm apart and a big "liver".
SPHERES = {
    "vertebrae_L3": ((0.0, 30.0, 35.0), 15.0),
    "vertebrae_L4": ((0.0, 30.0, 0.0), 15.0),
    "vertebrae_L5": ((0.0, 30.0, -35.0), 15.0),
    "liver": ((-70.0, -10.0, 40.0), 45.0),
}


class SpherePhantom:
    """`project_mask(prompt, camera)`: pixels whose ray passes within the radius of a sphere's centre."""

    names = tuple(SPHERES)

    def __init__(self) -> None:
        self.calls = 0

    def project_mask(self, prompt: str, camera) -> torch.Tensor:
        self.calls += 1
        h, w = camera.image_size
        rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5,
                                    torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
        origins, dirs = camera.rays(torch.stack([cols, rows], -1))
        out = torch.zeros((h, w), dtype=torch.bool)
        for name in resolve(prompt):
            if name not in SPHERES:
                continue
            centre, radius = SPHERES[name]
            c = torch.tensor(centre, dtype=torch.float64)
            along = ((c - origins) * dirs).sum(-1, keepdim=True)
            distance = torch.linalg.norm(c - origins - along * dirs, dim=-1)
            out |= distance < radius
        return out


def make_views(n: int = 6, size: int = 64) -> list[View]:
    """n views of the world origin, alpha spread over [-60, 60] and beta over [-15, 15] degrees."""
    pose = MOBILE_CARM.replace(pixels=(size, size))
    views = []
    for i in range(n):
        p = pose.replace(alpha=-60.0 + 120.0 * i / max(1, n - 1), beta=15.0 * ((i % 3) - 1))
        views.append(View(None, p.camera(), view_id=f"v{i}", pose=p))
    return views




class GridSpheres(SpherePhantom):
    """`SpherePhantom` with a ground-truth grid (`grid`, 240 mm cube at `spacing` mm) and `mask(prompt)`."""

    def __init__(self, spacing: float = 6.0, extent: float = 240.0) -> None:
        super().__init__()
        self.grid = VoxelGrid.around((0.0, 0.0, 0.0), extent, spacing)

    def mask(self, prompt: str) -> torch.Tensor:
        x = self.grid.centers(dtype=torch.float64)
        out = torch.zeros(self.grid.shape, dtype=torch.bool)
        for name in resolve(prompt):
            if name in SPHERES:
                centre, radius = SPHERES[name]
                out |= torch.linalg.norm(x - torch.tensor(centre, dtype=torch.float64), dim=-1) < radius
        return out

"""A stand-in phantom for the segmenter tests: spheres at known world points, projected analytically."""

from __future__ import annotations

import pytest
import torch

from fluorotwin.anatomy import resolve
from fluorotwin.geometry.carm import MOBILE_CARM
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


@pytest.fixture
def phantom() -> SpherePhantom:
    return SpherePhantom()


@pytest.fixture
def views() -> list[View]:
    return make_views()

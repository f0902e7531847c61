"""fluorotwin.io.mesh and fluorotwin.io.nifti: surfaces, boxes and volumes in world millimetres."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import strategies as st

from fluorotwin import io
from fluorotwin.grid import VoxelGrid

angles = st.floats(-180, 180, allow_nan=False)
tilts = st.floats(-90, 90, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)


# ---------------------------------------------------------------------------------------------- meshes
def _sphere_grid(flip: bool = False):
    spacing = torch.tensor([2.0, 3.0, 2.5], dtype=torch.float64)
    affine = torch.eye(4, dtype=torch.float64)
    signs = torch.tensor([1.0, -1.0 if flip else 1.0, 1.0], dtype=torch.float64)
    affine[:3, :3] = torch.diag(spacing * signs)
    affine[:3, 3] = torch.tensor([-40.0, 50.0 if flip else -40.0, 60.0], dtype=torch.float64)
    grid = VoxelGrid((41, 28, 33), affine)
    center = torch.tensor([0.0, 5.0, 100.0], dtype=torch.float64)
    inside = torch.linalg.norm(grid.centers(dtype=torch.float64) - center, dim=-1) <= 20.0
    return grid, inside, center


@pytest.mark.parametrize("flip", [False, True])
def test_marching_cubes_surface_is_in_world_mm(flip):
    pytest.importorskip("skimage")
    grid, inside, center = _sphere_grid(flip)
    mesh = io.reconstruction_mesh(inside, grid)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * 20.0**3, rel=0.08)
    assert np.allclose(mesh.vertices.mean(0), center.numpy(), atol=1.0)
    radii = np.linalg.norm(mesh.vertices - center.numpy(), axis=1)
    assert radii.max() < 20.0 + 3.0 and radii.min() > 20.0 - 3.0


def test_mesh_errors():
    pytest.importorskip("skimage")
    grid, inside, _ = _sphere_grid()
    with pytest.raises(ValueError, match="empty"):
        io.reconstruction_mesh(torch.zeros_like(inside), grid)
    with pytest.raises(ValueError, match=r"grid\.shape"):
        io.reconstruction_mesh(inside[1:], grid)
    with pytest.raises(TypeError, match="grid"):
        io.reconstruction_mesh(inside)


class _Box:
    def __init__(self, lo, hi):
        self.lo, self.hi = torch.tensor(lo), torch.tensor(hi)


@pytest.mark.parametrize("suffix", ["ply", "stl", "glb", "obj"])
def test_box_and_surface_export_reload(tmp_path, suffix):
    trimesh = pytest.importorskip("trimesh")
    box = io.box_mesh(_Box([-10.0, 0.0, 5.0], [20.0, 4.0, 12.0]))
    assert box.volume == pytest.approx(30 * 4 * 7)
    assert np.allclose(box.bounds, [[-10, 0, 5], [20, 4, 12]])
    path = io.export_mesh(box, tmp_path / f"box.{suffix}")
    loaded = trimesh.load(path, force="mesh")
    assert np.allclose(loaded.bounds, box.bounds, atol=1e-5)
    assert loaded.volume == pytest.approx(box.volume, rel=1e-5)


def test_export_rejects_unknown_format(tmp_path):
    with pytest.raises(ValueError, match=r"\.ply, \.stl"):
        io.export_mesh(io.box_mesh(_Box([0.0, 0, 0], [1.0, 1, 1])), tmp_path / "x.vtk")
    with pytest.raises(ValueError, match="lo < hi"):
        io.box_mesh(_Box([0.0, 0, 0], [0.0, 1, 1]))


# ------------------------------------------------------------------------------------------ reconstructions
def test_reconstruction_round_trip_and_surface(tmp_path):
    pytest.importorskip("skimage")
    from fluorotwin.reconstruction import Reconstruction

    grid, inside, center = _sphere_grid()
    score = torch.rand(grid.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float32)
    reconstruction = Reconstruction.from_mask(grid, inside, score, prompt="liver", view_ids=("a", 2))
    loaded = io.load_json(io.save_json(reconstruction, tmp_path / "r.json"))
    assert loaded.prompt == "liver" and loaded.view_ids == ("a", 2)
    assert torch.equal(loaded.voxels, reconstruction.voxels)
    assert torch.equal(loaded.values, reconstruction.values)
    assert torch.equal(loaded.grid.world_from_index, grid.world_from_index)
    assert torch.equal(loaded.centroid, reconstruction.centroid)
    mesh = io.reconstruction_mesh(loaded)
    assert np.allclose(mesh.vertices.mean(0), center.numpy(), atol=1.0)


# ---------------------------------------------------------------------------------------------- NIfTI
def test_nifti_of_a_reconstruction_overlays_in_ras(tmp_path):
    nibabel = pytest.importorskip("nibabel")
    from fluorotwin.reconstruction import Reconstruction

    grid, inside, _ = _sphere_grid(flip=True)
    score = torch.full(grid.shape, 0.75, dtype=torch.float32)
    reconstruction = Reconstruction.from_mask(grid, inside, score)
    image = nibabel.load(io.save_nifti(reconstruction, tmp_path / "mask.nii.gz"))
    assert np.array_equal(np.asarray(image.dataobj), inside.numpy().astype(np.uint8))
    # A voxel index maps to RAS = (-x, -y, z) of its LPS world centre.
    index = torch.tensor([7.0, 3.0, 20.0], dtype=torch.float64)
    lps = grid.index_to_world(index).numpy()
    ras = image.affine @ np.r_[index.numpy(), 1.0]
    assert np.allclose(ras[:3], [-lps[0], -lps[1], lps[2]])
    scores = nibabel.load(io.save_nifti(reconstruction, tmp_path / "score.nii", score=True))
    assert np.allclose(np.asarray(scores.dataobj), np.where(inside.numpy(), 0.75, 0.0))
    with pytest.raises(ValueError, match=r"grid\.shape"):
        io.save_nifti(inside[1:], tmp_path / "bad.nii", grid)




def test_a_surface_costs_its_structure_not_its_grid():
    """The surface of a few voxels is meshed from their box: the same world vertices from a
    Reconstruction and from its dense mask, on a small grid and on a large one around it."""
    pytest.importorskip("skimage")
    from fluorotwin.reconstruction import Reconstruction

    small = VoxelGrid.around((0.0, 0.0, 0.0), 30.0, 3.0)
    large = VoxelGrid.around((0.0, 0.0, 0.0), 1500.0, 3.0)  # 500^3 voxels
    meshes = []
    for grid in (small, large):
        centre = torch.tensor([s // 2 for s in grid.shape])
        ijk = centre + torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]])
        flat = ijk[:, 0] * grid.shape[1] * grid.shape[2] + ijk[:, 1] * grid.shape[2] + ijk[:, 2]
        rec = Reconstruction(grid, flat.sort().values, torch.ones(4))
        meshes.append(io.reconstruction_mesh(rec))
        if grid is small:
            dense = io.reconstruction_mesh(rec.mask.float(), grid)
            assert np.allclose(np.sort(dense.vertices, axis=0), np.sort(meshes[0].vertices, axis=0))
    offset = (large.world_from_index[:3, 3] - small.world_from_index[:3, 3]).numpy()
    shift = np.array([large.shape[i] // 2 - small.shape[i] // 2 for i in range(3)]) * 3.0 + offset
    assert np.allclose(np.sort(meshes[1].vertices - shift, axis=0), np.sort(meshes[0].vertices, axis=0))

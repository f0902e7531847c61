"""VoxelGrid: hand-derived grids, round trips, oblique affines, shapes, errors, no mutation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.grid import VoxelGrid
from tests.strategies import points, rotations

F64 = torch.float64


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


def test_around_hand_derived() -> None:
    grid = VoxelGrid.around((10.0, 20.0, 30.0), (30.0, 20.0, 10.0), (3.0, 2.0, 1.0))
    assert grid.shape == (10, 10, 10) and grid.num_voxels == 1000
    torch.testing.assert_close(grid.spacing, t(3.0, 2.0, 1.0))
    torch.testing.assert_close(grid.center, t(10.0, 20.0, 30.0))
    # Voxel 0's centre is half a voxel inside the covered box [centre - extent/2, centre + extent/2].
    torch.testing.assert_close(grid.index_to_world(t(0.0, 0.0, 0.0)), t(10.0 - 13.5, 20.0 - 9.0, 30.0 - 4.5))
    lo, hi = grid.bounds()
    torch.testing.assert_close(lo, t(-5.0, 10.0, 25.0))
    torch.testing.assert_close(hi, t(25.0, 30.0, 35.0))
    assert grid.voxel_volume == pytest.approx(6.0)


def test_around_rounds_the_count_up_and_stays_centred() -> None:
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 10.0, 3.0)  # ceil(10 / 3) = 4 voxels covering 12 mm
    assert grid.shape == (4, 4, 4)
    lo, hi = grid.bounds()
    torch.testing.assert_close(lo, t(-6.0, -6.0, -6.0))
    torch.testing.assert_close(hi, t(6.0, 6.0, 6.0))
    assert VoxelGrid.around((0, 0, 0), 9.0, 3.0).shape == (3, 3, 3)  # exact multiples are not padded
    assert VoxelGrid.around((0, 0, 0), 0.5, 3.0).shape == (1, 1, 1)


def test_covering_contains_the_box() -> None:
    grid = VoxelGrid.covering((-10.0, 0.0, 5.0), (20.0, 7.0, 6.0), 2.0)
    lo, hi = grid.bounds()
    assert bool((lo <= t(-10.0, 0.0, 5.0)).all()) and bool((hi >= t(20.0, 7.0, 6.0)).all())
    assert grid.shape == (15, 4, 1)


def test_centers_match_index_to_world_and_transform_naming() -> None:
    grid = VoxelGrid.around((1.0, 2.0, 3.0), (12.0, 9.0, 6.0), 3.0)
    centers = grid.centers(dtype=F64)
    assert centers.shape == (*grid.shape, 3) and grid.centers().dtype == torch.float32
    i, j, k = 2, 1, 0
    torch.testing.assert_close(centers[i, j, k], grid.index_to_world(t(i, j, k)))
    # world_from_index @ (i, j, k, 1), by hand.
    expected = grid.world_from_index @ t(i, j, k, 1.0)
    torch.testing.assert_close(centers[i, j, k], expected[:3])


@settings(max_examples=40, deadline=None)
@given(rotations(), st.tuples(st.floats(0.5, 5.0), st.floats(0.5, 5.0), st.floats(0.5, 5.0)), points((6,)))
def test_oblique_grid_round_trips(rotation: torch.Tensor, spacing: tuple, x: torch.Tensor) -> None:
    affine = torch.eye(4, dtype=F64)
    affine[:3, :3] = rotation @ torch.diag(t(*spacing))
    affine[:3, 3] = t(5.0, -7.0, 11.0)
    grid = VoxelGrid((4, 5, 6), affine)
    torch.testing.assert_close(grid.index_to_world(grid.world_to_index(x)), x)
    torch.testing.assert_close(grid.spacing, t(*spacing))
    torch.testing.assert_close(grid.index_from_world @ grid.world_from_index, torch.eye(4, dtype=F64))
    assert grid.voxel_volume == pytest.approx(math.prod(spacing))
    assert grid.corners().shape == (8, 3)
    lo, hi = grid.bounds()
    assert bool((grid.corners() >= lo - 1e-9).all()) and bool((grid.corners() <= hi + 1e-9).all())


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_batch_shapes(batch: tuple[int, ...]) -> None:
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 30.0, 3.0)
    index = torch.zeros(*batch, 3, dtype=F64)
    assert grid.index_to_world(index).shape == (*batch, 3)
    assert grid.world_to_index(index).shape == (*batch, 3)
    assert grid.index_to_world(index.float()).dtype == torch.float32


def test_inputs_are_never_mutated_and_numpy_is_accepted() -> None:
    affine = np.eye(4)
    affine[:3, 3] = (1.0, 2.0, 3.0)
    copy = affine.copy()
    grid = VoxelGrid([2, 3, 4], affine)
    assert grid.shape == (2, 3, 4) and grid.world_from_index.dtype == F64
    x = torch.randn(5, 3, dtype=F64)
    x_copy = x.clone()
    grid.world_to_index(x)
    grid.index_to_world(x)
    assert np.array_equal(affine, copy) and torch.equal(x, x_copy)
    center = t(1.0, 2.0, 3.0)
    VoxelGrid.around(center, 10.0, 2.0)
    torch.testing.assert_close(center, t(1.0, 2.0, 3.0))


def test_grid_does_not_alias_the_callers_affine() -> None:
    # A float64 CPU tensor passes through `.to` unchanged: without a copy the frozen grid would move
    # when the caller edits its own tensor afterwards.
    affine = torch.eye(4, dtype=F64)
    grid = VoxelGrid((2, 3, 4), affine)
    affine[0, 0] = 5.0
    affine[:3, 3] = 100.0
    torch.testing.assert_close(grid.spacing, t(1.0, 1.0, 1.0))
    torch.testing.assert_close(grid.index_to_world(t(1.0, 1.0, 1.0)), t(1.0, 1.0, 1.0))


def test_to_dict_and_repr() -> None:
    grid = VoxelGrid.around((0.0, 0.0, 0.0), 6.0, 3.0)
    d = grid.to_dict()
    assert d["shape"] == [2, 2, 2] and torch.allclose(torch.tensor(d["world_from_index"], dtype=F64),
                                                      grid.world_from_index)
    assert "VoxelGrid(shape=(2, 2, 2)" in repr(grid)


@pytest.mark.parametrize(
    ("shape", "affine", "error", "match"),
    [
        ((0, 1, 1), torch.eye(4), ValueError, "shape"),
        ((1, 2), torch.eye(4), ValueError, "shape"),
        ((1.5, 2, 2), torch.eye(4), ValueError, "shape"),
        (3, torch.eye(4), TypeError, "shape"),
        (("a", 2, 2), torch.eye(4), TypeError, "shape: expected three positive integers"),
        ((True, 2, 2), torch.eye(4), TypeError, "shape"),
        ((2, 2, 2), torch.eye(3), ValueError, "world_from_index"),
        ((2, 2, 2), torch.eye(4).expand(2, 4, 4), ValueError, "world_from_index"),
        ((2, 2, 2), torch.diag(t(1.0, 0.0, 1.0, 1.0)), ValueError, "expected an invertible 3x3"),
        ((2, 2, 2), torch.full((4, 4), float("nan")), ValueError, "world_from_index: expected finite"),
        ((2, 2, 2), torch.eye(4) + torch.eye(4).flip(0) * 0.5, ValueError, "world_from_index"),
    ],
)
def test_grid_rejects_bad_input(shape, affine, error, match) -> None:
    with pytest.raises(error, match=match):
        VoxelGrid(shape, affine)


def test_constructors_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="extent_mm"):
        VoxelGrid.around((0, 0, 0), -1.0)
    with pytest.raises(ValueError, match="spacing_mm"):
        VoxelGrid.around((0, 0, 0), 10.0, 0.0)
    with pytest.raises(ValueError, match="spacing_mm"):
        VoxelGrid.around((0, 0, 0), 10.0, (1.0, 2.0))
    with pytest.raises(TypeError, match="extent_mm"):
        VoxelGrid.around((0, 0, 0), "big")
    with pytest.raises(ValueError, match="center"):
        VoxelGrid.around((0, 0), 10.0)
    with pytest.raises(ValueError, match="center"):
        VoxelGrid.around((0, float("nan"), 0), 10.0)
    with pytest.raises(ValueError, match="hi"):
        VoxelGrid.covering((0, 0, 0), (1, 0, 1))
    with pytest.raises(ValueError, match="hi: expected finite"):
        VoxelGrid.covering((0, 0, 0), (1, float("inf"), 1))
    grid = VoxelGrid.around((0, 0, 0), 10.0)
    with pytest.raises(ValueError, match="points"):
        grid.world_to_index(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="index"):
        grid.index_to_world(torch.zeros(4))


def test_shape_bounds_are_enforced_and_overridable(monkeypatch) -> None:
    import fluorotwin.grid as grid_module

    with pytest.raises(ValueError, match=r"MAX_AXIS = 2\^24 voxels per axis"):
        VoxelGrid((10**30, 1, 1), torch.eye(4))
    with pytest.raises(ValueError, match=r"MAX_AXIS = 2\^24 voxels per axis"):
        VoxelGrid((1, 2**24 + 1, 1), torch.eye(4))
    assert VoxelGrid((2**24, 1, 1), torch.eye(4)).num_voxels == 2**24  # the last exact float32 index fits
    with pytest.raises(ValueError, match=r"MAX_VOXELS = 1099511627776 voxels in all, got \(16777216,"):
        VoxelGrid((2**24, 2**24, 2**24), torch.eye(4))
    with pytest.raises(ValueError, match="expected three positive integers"):
        VoxelGrid((1e400, 1, 1), torch.eye(4))  # inf
    # Metadata only: a 2000^3 grid is valid (what a fusion call may allocate is bounded by backproject).
    assert VoxelGrid((2000, 2000, 2000), torch.eye(4)).num_voxels == 8 * 10**9
    monkeypatch.setattr(grid_module, "MAX_VOXELS", 1000)
    with pytest.raises(ValueError, match="MAX_VOXELS = 1000 voxels in all"):
        VoxelGrid.around((0, 0, 0), 33.0, 3.0)  # 11^3 = 1331 voxels
    assert VoxelGrid.around((0, 0, 0), 30.0, 3.0).num_voxels == 1000


def test_unravel_is_numpys_c_order_unravel_index():
    grid = VoxelGrid.around((0.0, 0.0, 0.0), (21.0, 15.0, 33.0), 3.0)
    flat = torch.tensor([0, 1, 5, 17, grid.num_voxels - 1, 1234 % grid.num_voxels])
    want = np.stack(np.unravel_index(flat.numpy(), grid.shape), -1)
    got = grid.unravel(flat)
    assert got.dtype == torch.int64 and np.array_equal(got.numpy(), want)

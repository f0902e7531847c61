"""backproject: exactness against a float64 numpy reference, hierarchical == dense, backend parity,
fusion properties (visual hull, monotonicity, rigid motion, multi-prompt), conventions and bad input.

The float64 reference is tests/reference_backproject.py. The kernels compute in float32, so a voxel may
legitimately differ from the reference only where rounding can flip its decision: where a sampled logit is
within rounding of 0, a projection within rounding of the image edge, or (rule "mean") the mean
probability within rounding of 1/2. Those ambiguous voxels are computed in float64 by
`ambiguous_voxels` and excluded, and each test checks that they are few (so the comparison is not vacuous).
"""

from __future__ import annotations

import copy
import importlib
import math
import pickle

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fluorotwin.backproject import backproject, compile_numba, numba_available, sample_views
from fluorotwin.geometry.camera import Camera
from fluorotwin.grid import VoxelGrid
from fluorotwin.reconstruction import Reconstruction
from tests.reference_backproject import (
    ambiguous_voxels,
    ellipsoid_logits,
    random_camera,
    random_ellipsoids,
    random_grid,
    reference_fuse,
    reference_samples,
    sample_border,
)

BACKENDS = ["torch", *(["numba"] if numba_available() else [])]
RULES = ["paper", "mean", "vote"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # The development machine is shared by several processes: torch's OpenMP threads spin badly under
    # load, and these grids are far too small to gain from them.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def scene(
    seed: int,
    n_views: int = 4,
    n_prompts: int = 1,
    kind: str = "smooth",
    oblique: bool = True,
    radii: tuple[float, float] = (6, 25),
):
    """Random cameras around a random (possibly oblique, anisotropic) grid, logits of ellipsoid unions.

    kind: "smooth" (closed-form ellipsoid logits), "quantized" (rounded to multiples of 1/2: many exact
    zeros), "noise" (i.i.d. normal, no smoothness), "tiny" (smooth logits scaled to 1e-38, with subnormal
    and exactly-zero pixels).
    """
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-50, 50, 3)
    shape = tuple(int(x) for x in rng.integers(6, 18, size=3))
    grid = random_grid(rng, centre, shape, float(rng.uniform(3, 7)), oblique)
    cams = [
        random_camera(rng, centre, (int(rng.integers(10, 36)), int(rng.integers(10, 36))))
        for _ in range(n_views)
    ]
    structures = [
        random_ellipsoids(rng, centre, 20, radii, int(rng.integers(1, 4))) for _ in range(n_prompts)
    ]
    logits = []
    for cam in cams:
        maps = []
        for s in structures:
            m = ellipsoid_logits(cam, s, gain=float(rng.uniform(1, 10)))
            if kind == "quantized":
                m = torch.round(m * 2) / 2
            elif kind == "noise":
                m = torch.from_numpy(rng.normal(size=cam.image_size).astype(np.float32))
            elif kind == "tiny":
                m = m * 1e-38
                m[0, :] = 0.0
            maps.append(m)
        logits.append(maps[0] if n_prompts == 1 else torch.stack(maps))
    return logits, cams, grid


def as_mask(rec: Reconstruction) -> np.ndarray:
    mask = np.zeros(rec.grid.num_voxels, dtype=bool)
    mask[rec.voxels.numpy()] = True
    return mask.reshape(rec.grid.shape)


def as_list(result):
    return result if isinstance(result, list) else [result]


def every_variant(
    logits, cams, grid, **options
) -> dict[tuple[str, str], Reconstruction | list[Reconstruction]]:
    """`backproject` with ``options`` for every backend and both methods, keyed ``(backend, method)``."""
    return {(backend, method): backproject(logits, cams, grid, method=method, backend=backend, **options)
            for backend in BACKENDS for method in ("dense", "hierarchical")}


# ======================================================================== exactness vs the reference
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["dense", "hierarchical"])
@pytest.mark.parametrize("rule", RULES)
def test_matches_float64_reference_on_random_scenes(backend, method, rule):
    compared = 0
    for seed in range(3):
        logits, cams, grid = scene(100 + seed, n_views=3 + seed, n_prompts=2)
        samples = reference_samples(logits, cams, grid)
        ref = reference_fuse(samples, rule=rule, min_views=2, quorum=0.6)
        amb = ambiguous_voxels(samples, rule)
        recs = backproject(logits, cams, grid, rule=rule, quorum=0.6, method=method, backend=backend, cell=4)
        for c, rec in enumerate(recs):
            mask = as_mask(rec)
            kept, value = ref[c]
            assert not ((mask != kept) & ~amb[c]).any(), f"seed {seed} prompt {c}: kept voxels differ"
            candidates = int(samples.seen[0].sum())
            assert amb[c].sum() <= max(3, 0.02 * candidates), (
                "too many ambiguous voxels for a meaningful test"
            )
            both = (mask & kept).reshape(-1)
            got = np.zeros(grid.num_voxels)
            got[rec.voxels.numpy()] = rec.values.numpy()
            np.testing.assert_allclose(got[both], value.reshape(-1)[both], atol=2e-5, rtol=0)
            compared += int(kept.sum())
    assert compared > 100, "the scenes kept too few voxels to test anything"


def test_reference_sampling_is_grid_sample():
    """The reference's sampler is torch's grid_sample(align_corners=False, border) at u_norm = 2u/W - 1."""
    rng = np.random.default_rng(0)
    image = rng.normal(size=(2, 7, 11))
    u = rng.uniform(-1, 12, size=50)
    v = rng.uniform(-1, 8, size=50)
    ours = sample_border(image, u, v)
    grid = torch.from_numpy(np.stack([2 * u / 11 - 1, 2 * v / 7 - 1], -1)).reshape(1, 1, -1, 2)
    theirs = torch.nn.functional.grid_sample(
        torch.from_numpy(image)[None], grid, mode="bilinear", padding_mode="border", align_corners=False
    )[0, :, 0]
    np.testing.assert_allclose(ours, theirs.numpy(), atol=1e-12)


# ======================================================================== hierarchical == dense, parity
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["smooth", "quantized", "noise", "tiny"]),
    rule=st.sampled_from(RULES),
    min_views=st.integers(1, 3),
    quorum=st.sampled_from([0.25, 0.5, 2 / 3, 0.7, 1.0]),
    n_prompts=st.integers(1, 3),
    cell=st.sampled_from([2, 3, 4, 8]),
)
def test_hierarchical_equals_dense_and_backends_agree_bitwise(
    seed, kind, rule, min_views, quorum, n_prompts, cell
):
    logits, cams, grid = scene(seed, n_views=3, n_prompts=n_prompts, kind=kind, oblique=seed % 2 == 0)
    results = {key: as_list(result) for key, result in every_variant(
        logits, cams, grid, rule=rule, min_views=min_views, quorum=quorum, cell=cell).items()}
    first = next(iter(results.values()))
    for key, recs in results.items():
        for a, b in zip(first, recs):
            assert torch.equal(a.voxels, b.voxels), f"{key}: kept voxels differ"
            assert torch.equal(a.values, b.values), f"{key}: values differ"


@pytest.mark.parametrize("rule", RULES)
def test_hierarchical_equals_dense_where_cells_settle(rule):
    """Large objects and small cells: many cells are accepted or rejected, with views of every state
    (seen or not, positive, negative, mixed), so a bound that is not conservative changes the result."""
    for seed in range(4):
        logits, cams, grid = scene(300 + seed, n_views=4 + seed % 2, radii=(25, 45), oblique=seed % 2 == 1)
        for quorum, min_views in ((1.0, 2), (0.75, 2), (0.5, 1)):
            for cell in (2, 4):
                results = list(every_variant(
                    logits, cams, grid, rule=rule, quorum=quorum, min_views=min_views, cell=cell).values())
                for other in results[1:]:
                    assert torch.equal(results[0].voxels, other.voxels), (seed, quorum, min_views, cell)
                    assert torch.equal(results[0].values, other.values)


def test_hierarchical_settles_cells_in_a_typical_scene():
    """Guards the efficiency claim: the bounds both reject and accept whole cells, for every rule."""
    from fluorotwin._kernels import fusion_torch
    from fluorotwin._kernels.problem import ACCEPT, BOUNDARY, REJECT
    from fluorotwin.backproject import _prepare

    logits, cams, grid = scene(7, n_views=3)
    logits = [
        ellipsoid_logits(c, random_ellipsoids(np.random.default_rng(1), grid.center.numpy(), 5, (25, 30), 1))
        for c in cams
    ]
    for rule in RULES:
        problem, _, _ = _prepare(logits, cams, grid, 2, rule, 0.5, None, "torch")
        _, lo, hi = fusion_torch.cell_layout(grid.shape, 2)
        status, _ = fusion_torch.classify(problem, lo, hi, True)
        counts = torch.bincount(status[:, 0].long(), minlength=3)
        assert counts[REJECT] > 0 and counts[ACCEPT] > 0 and counts[BOUNDARY] > 0, (rule, counts)


def test_compiled_probability_matches_torch_bitwise():
    if not numba_available():
        pytest.skip("numba not installed")
    from fluorotwin._kernels import fusion_numba
    from fluorotwin._kernels.problem import half_tanh

    gen = torch.Generator().manual_seed(0)
    s = torch.cat(
        [
            torch.randn(200_000, generator=gen) * 8,
            torch.randn(1000, generator=gen) * 1e-6,
            torch.tensor([0.0, -0.0, 1e-45, -1e-45, 87.0, 88.0, 100.0, -100.0, 1e30, -1e30]),
        ]
    ).float()
    ours = half_tanh(s)
    assert torch.equal(fusion_numba.half_tanh(s), ours)
    # The voxel stage's vectorized form (2^k built from its exponent bits), bit for bit, signed zeros too.
    values = s.numpy()
    bits = np.empty(values.size, np.int32)
    vectorized = np.empty_like(values)
    fusion_numba._half_tanh_into(values, values.size, (np.empty_like(values), bits, bits.view(np.float32)),
                                 vectorized)
    assert np.array_equal(vectorized.view(np.int32), ours.numpy().view(np.int32))
    exact = torch.sigmoid(s.double()) - 0.5
    assert float((ours.double() - exact).abs().max()) < 1e-7
    # q never has the wrong sign (the hierarchical accept tests rely on it); it is 0 only for |s| ~< 6e-8.
    assert bool((ours[s > 0] >= 0).all() and (ours[s <= 0] <= 0).all())
    assert bool((ours[s.abs() > 1e-7] != 0).all())


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["smooth", "quantized", "noise", "tiny"]),
       ordered=st.booleans())
def test_sample_views_reads_the_views_as_the_kernels_do(seed, kind, ordered):
    """`sample_views` (what post-processing reads at kept voxels): every backend gives the same bits,
    sorted or not, and the values are the float64 reference's where rounding cannot move a sample."""
    logits, cams, grid = scene(seed, n_views=3, kind=kind)
    rng = np.random.default_rng(seed)
    flat = np.unique(rng.integers(0, grid.num_voxels, 300))
    voxels = torch.from_numpy(flat if ordered else rng.permutation(flat))
    got = {b: sample_views(logits, cams, grid, voxels, backend=b) for b in BACKENDS}
    samples, seen = got["torch"]
    for b, (s, v) in got.items():
        assert torch.equal(s, samples) and torch.equal(v, seen), b
    ref = reference_samples(logits, cams, grid)
    idx = voxels.numpy()
    ref_seen = ref.seen.reshape(len(cams), -1)[:, idx]
    ref_logit = ref.logit.reshape(len(cams), -1)[:, idx]
    # A projection within float32 rounding of the image edge may fall either side; nowhere else.
    u = ref.u.reshape(len(cams), -1)[:, idx]
    v = ref.v.reshape(len(cams), -1)[:, idx]
    sizes = np.array(ref.sizes, dtype=float)
    edge = np.minimum.reduce([np.abs(u), np.abs(v), np.abs(u - sizes[:, 1:2]), np.abs(v - sizes[:, :1])])
    clear = ~(np.nan_to_num(edge, nan=np.inf) < 1e-3)
    assert clear.mean() > 0.9
    assert np.array_equal(seen.numpy()[clear], ref_seen[clear])
    scale = max(float(np.abs(ref_logit).max()), 1e-300)
    np.testing.assert_allclose(samples.numpy()[clear], ref_logit[clear], rtol=0, atol=1e-3 * scale)
    assert not bool(samples[~seen].any())


def test_sample_views_reads_whole_rows_and_repeated_voxels_as_single_ones():
    """The compiled sampler shares the work of a run of voxels in one row (sorted input): two whole rows,
    and one voxel repeated three rows' worth of times (a run longer than a row), give the torch
    backend's bits, the repeats all alike."""
    logits, cams, grid = scene(7, n_views=3)
    nj, nk = grid.shape[1], grid.shape[2]
    row = (grid.shape[0] // 2 * nj + nj // 2) * nk
    flat = np.concatenate([np.arange(row, row + 2 * nk), np.full(3 * nk, row + nk // 2)])
    voxels = torch.from_numpy(flat)
    got = {b: sample_views(logits, cams, grid, voxels, backend=b) for b in BACKENDS}
    samples, seen = got["torch"]
    assert bool(seen.any())
    for b, (s, v) in got.items():
        assert torch.equal(s, samples) and torch.equal(v, seen), b
        assert bool((s[:, 2 * nk :] == s[:, 2 * nk : 2 * nk + 1]).all()), b


def test_sample_views_refuses_bad_input_naming_the_argument():
    logits, cams, grid = scene(3, n_views=2)
    voxels = torch.arange(5)
    with pytest.raises(ValueError, match="voxels"):
        sample_views(logits, cams, grid, torch.tensor([grid.num_voxels]))
    with pytest.raises(ValueError, match="voxels"):
        sample_views(logits, cams, grid, voxels.float())
    with pytest.raises(ValueError, match="cameras"):
        sample_views(logits, cams[:1], grid, voxels)
    with pytest.raises(ValueError, match=r"cameras\[1\]"):
        sample_views(logits, [cams[0], cams[0].resized((3, 4))], grid, voxels)
    with pytest.raises(ValueError, match=r"logits\[0\]"):
        sample_views([logits[0][None], logits[1]], cams, grid, voxels)
    with pytest.raises(ValueError, match="backend"):
        sample_views(logits, cams, grid, voxels, backend="cuda")


@pytest.mark.skipif(not numba_available(), reason="needs numba")
def test_compiled_voxel_points_and_masked_moments_match_numpy():
    """The compiled statistics post-processing reads (world points of kept voxels, per pair of views the
    count, mean and covariance of the voxels both agree on) against numpy written out."""
    from fluorotwin._kernels import fusion_numba

    compile_numba(wait=True)
    rng = np.random.default_rng(4)
    affine = np.eye(4)
    affine[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix() * np.array([2.0, 2.5, 3.0])
    affine[:3, 3] = [-100.0, 40.0, 250.0]
    grid = VoxelGrid((17, 23, 19), torch.tensor(affine))
    voxels = np.sort(rng.choice(grid.num_voxels, 900, replace=False))
    points = fusion_numba.voxel_points(voxels, grid.shape, affine)
    ijk = np.stack(np.unravel_index(voxels, grid.shape), -1)
    np.testing.assert_allclose(points, ijk @ affine[:3, :3].T + affine[:3, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(points, grid.index_to_world(torch.from_numpy(ijk).double()).numpy(), rtol=0,
                               atol=1e-12)
    masks = rng.random((4, voxels.size)) < np.array([[0.5], [0.05], [1.0], [0.0]])
    counts, means, covariances = fusion_numba.masked_moments(points, masks)
    assert counts.tolist() == masks.sum(1).tolist()
    for q in range(3):
        chosen = points[masks[q]]
        np.testing.assert_allclose(means[q], chosen.mean(0), rtol=1e-12)
        np.testing.assert_allclose(covariances[q], np.cov(chosen.T, bias=True), rtol=1e-10, atol=1e-9)
    assert not means[3].any() and not covariances[3].any()  # an empty mask: zeros, not NaN


# ======================================================================== properties of the fusion
@pytest.mark.parametrize("backend", BACKENDS)
def test_visual_hull_contains_the_object(backend):
    """Perfect (smooth, exact-silhouette) logits, quorum 1.0: every voxel well inside the object is kept."""
    rng = np.random.default_rng(3)
    centre = np.array([10.0, -20.0, 30.0])
    objects = random_ellipsoids(rng, centre, 10, (15, 30), 3)
    cams = [random_camera(rng, centre, (128, 128), fov_mm=220.0) for _ in range(4)]
    grid = VoxelGrid.around(torch.from_numpy(centre), 130.0, 2.5)
    logits = [ellipsoid_logits(c, objects) for c in cams]
    rec = backproject(logits, cams, grid, rule="vote", quorum=1.0, min_views=4, backend=backend)
    points = []
    # Random points at Mahalanobis radius <= 0.6; rounding to the nearest voxel centre (<= 2.2 mm away,
    # semi-axes >= 15 mm) keeps them below 0.75, and the four pixel taps of their projections (~1.7 mm
    # apart at the object) below 0.9: every tap is strictly inside the silhouette, so every view is positive.
    for e in objects:
        d = rng.normal(size=(300, 3))
        d *= (0.6 * rng.uniform(size=(300, 1)) ** (1 / 3)) / np.linalg.norm(d, axis=1, keepdims=True)
        points.append(e.centre + d @ np.linalg.inv(np.linalg.cholesky(e.a)))
    idx = torch.round(grid.world_to_index(torch.from_numpy(np.concatenate(points)))).long()
    i, j, k = idx.unbind(-1)
    flat = (i * grid.shape[1] + j) * grid.shape[2] + k
    assert bool(torch.isin(flat, rec.voxels).all())
    # ...and the hull is a hull, not the whole frustum: far fewer voxels than view 0 sees.
    assert rec.count < 0.5 * int(reference_samples(logits[:1], cams[:1], grid).seen[0].sum())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rule", ["paper", "vote"])
def test_raising_logits_never_removes_a_voxel(backend, rule):
    for seed in range(4):
        logits, cams, grid = scene(200 + seed, n_views=4)
        rng = np.random.default_rng(seed)
        raised = [t + torch.from_numpy(rng.uniform(0, 3, size=t.shape).astype(np.float32)) for t in logits]
        before = backproject(logits, cams, grid, rule=rule, quorum=0.6, backend=backend)
        after = backproject(raised, cams, grid, rule=rule, quorum=0.6, backend=backend)
        assert bool(torch.isin(before.voxels, after.voxels).all())
        assert after.count > before.count


@pytest.mark.parametrize("backend", BACKENDS)
def test_rigid_motion_of_world_cameras_and_grid_moves_the_result(backend):
    logits, cams, grid = scene(11, n_views=4)
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    new_from_world = torch.eye(4, dtype=torch.float64)
    new_from_world[:3, :3] = torch.from_numpy(q)
    new_from_world[:3, 3] = torch.from_numpy(rng.uniform(-300, 300, 3))
    moved_cams = [c.in_frame(new_from_world) for c in cams]
    moved_grid = VoxelGrid(grid.shape, new_from_world @ grid.world_from_index)
    for rule in RULES:
        a = backproject(logits, cams, grid, rule=rule, backend=backend)
        b = backproject(logits, moved_cams, moved_grid, rule=rule, backend=backend)
        amb = ambiguous_voxels(reference_samples(logits, cams, grid), rule)[0]
        assert not ((as_mask(a) != as_mask(b)) & ~amb).any()
        common = torch.isin(a.voxels, b.voxels)
        np.testing.assert_allclose(
            a.values[common].numpy(), b.values[torch.isin(b.voxels, a.voxels)].numpy(), atol=1e-5
        )
        assert a.count > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_multi_prompt_equals_per_prompt_loop(backend):
    logits, cams, grid = scene(21, n_views=4, n_prompts=3)
    for method in ("dense", "hierarchical"):
        fused = backproject(logits, cams, grid, rule="mean", method=method, backend=backend, cell=4)
        assert isinstance(fused, list) and len(fused) == 3
        for c in range(3):
            single = backproject(
                [t[c] for t in logits], cams, grid, rule="mean", method=method, backend=backend, cell=4
            )
            assert torch.equal(fused[c].voxels, single.voxels)
            assert torch.equal(fused[c].values, single.values)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    rule=st.sampled_from(RULES),
    n_prompts=st.integers(4, 6),
    radii=st.sampled_from([(6, 25), (25, 45)]),
)
def test_many_prompts_in_one_pass_equal_one_pass_per_prompt(seed, rule, n_prompts, radii):
    """Random scenes with many prompts, overlapping or not, small or large (cells of one prompt accepted
    while another is unsettled): each prompt's voxels and values equal its own single-prompt call, bit
    for bit, on every backend."""
    logits, cams, grid = scene(seed, n_views=3, n_prompts=n_prompts, radii=radii, oblique=seed % 2 == 0)
    singles = {
        backend: [backproject([t[c] for t in logits], cams, grid, rule=rule, backend=backend)
                  for c in range(n_prompts)]
        for backend in BACKENDS
    }
    kept = 0
    for backend in BACKENDS:
        fused = backproject(logits, cams, grid, rule=rule, backend=backend)
        for c, (a, b) in enumerate(zip(fused, singles["torch"])):
            assert torch.equal(a.voxels, b.voxels), f"{backend} prompt {c}: kept voxels differ"
            assert torch.equal(a.values, b.values), f"{backend} prompt {c}: values differ"
            assert torch.equal(singles[backend][c].values, b.values), f"{backend} prompt {c} alone"
            kept += a.count
    assert kept > 0


def test_paper_rule_is_the_count_rule():
    """The paper's mean-over-positive-views clause never binds: "paper" equals a vote with a tiny quorum."""
    logits, cams, grid = scene(31, n_views=5)
    samples = reference_samples(logits, cams, grid)
    literal = reference_fuse(samples, rule="paper", min_views=2)[0][0]
    count_only = samples.seen[0] & ((samples.seen & (samples.logit[:, 0] > 0)).sum(0) >= 2)
    assert np.array_equal(literal, count_only)
    for backend in BACKENDS:
        a = backproject(logits, cams, grid, rule="paper", backend=backend)
        b = backproject(logits, cams, grid, rule="vote", quorum=1e-9, backend=backend)
        assert torch.equal(a.voxels, b.voxels) and a.count > 0


# ======================================================================== conventions by hand
def _pinhole(width: int, height: int) -> Camera:
    """Source at the origin looking along +z; f = 100 px/mm-ratio, principal point (W/2, H/2)."""
    k = torch.tensor(
        [[100.0, 0.0, width / 2], [0.0, 100.0, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    return Camera(k, torch.eye(4, dtype=torch.float64), (height, width))


def _row_of_voxels(x0: float, step: float, count: int, y: float = 0.0, z: float = 100.0) -> VoxelGrid:
    """A 1 x 1 x count grid whose voxel k sits at world (x0 + k step, y, z) mm."""
    affine = torch.eye(4, dtype=torch.float64)
    affine[:3, :3] = torch.tensor(
        [[0.0, 0.0, step], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
    )  # index k -> world +x
    affine[:3, 3] = torch.tensor([x0, y, z])
    return VoxelGrid((1, 1, count), affine)


@pytest.mark.parametrize("backend", BACKENDS)
def test_convention_bilinear_sample_and_half_pixel_border(backend):
    # World (x, y, 100) projects to u = x + 2, v = y + 1.5 (f = 100, depth 100) in a 4 x 3 image.
    cam = _pinhole(4, 3)
    image = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [9.0, 10.0, 11.0, 12.0]])
    grid = _row_of_voxels(-1.75, 1.0, 4)
    # Voxel k at u = 0.25 + k, v = 1.5: row 1 exactly; columns x = u - 0.5 = -0.25 (border: clamps to 0),
    # 0.75, 1.75, 2.75 -> 5, 5.75, 6.75, 7.75.
    rec = backproject([image], [cam], grid, min_views=1, backend=backend)
    expected = 1 / (1 + np.exp(-np.array([5.0, 5.75, 6.75, 7.75])))
    assert rec.voxels.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(rec.values.numpy(), expected, rtol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_convention_image_area_is_half_open(backend):
    # u = x + 2 in a 4-wide image: x = -2 -> u = 0 (seen), x = 2 -> u = 4 (not seen), x = 1.5 -> u = 3.5.
    cam = _pinhole(4, 3)
    grid = _row_of_voxels(-2.0, 0.5, 9)
    rec = backproject([torch.ones(3, 4)], [cam], grid, min_views=1, backend=backend)
    assert rec.voxels.tolist() == list(range(8))  # u = 0, 0.5, ..., 3.5 seen; u = 4 not


@pytest.mark.parametrize("backend", BACKENDS)
def test_only_voxels_view0_sees_are_candidates_and_behind_source_is_unseen(backend):
    cam0 = _pinhole(4, 3)
    behind = Camera(
        cam0.intrinsic, torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64)), (3, 4)
    )
    grid = _row_of_voxels(-1.0, 3.0, 3)  # x = -1, 2, 5: u = 1, 4 (unseen: the area is [0, 4)), 7
    ones = torch.ones(3, 4)
    assert backproject([ones, ones], [cam0, cam0], grid, backend=backend).voxels.tolist() == [0]
    # A second view looking away from the voxels (they are behind its source) adds no positive view.
    assert backproject([ones, ones], [cam0, behind], grid, backend=backend).count == 0
    assert backproject([ones, ones], [behind, cam0], grid, min_views=1, backend=backend).count == 0


# ======================================================================== API, results, errors
def test_return_types_and_empty_result():
    logits, cams, grid = scene(41, n_views=2)
    rec = backproject(logits, cams, grid)
    assert rec.count > 0
    assert (
        isinstance(rec, Reconstruction)
        and rec.voxels.dtype == torch.int64
        and rec.values.dtype == torch.float32
    )
    stacked = backproject([t[None] for t in logits], cams, grid)
    assert isinstance(stacked, list) and len(stacked) == 1 and torch.equal(stacked[0].voxels, rec.voxels)
    empty = backproject([-torch.ones_like(t) for t in logits], cams, grid)
    assert isinstance(empty, Reconstruction) and empty.count == 0
    assert backproject(logits, cams, grid, device="cpu", method="dense").voxels.equal(rec.voxels)
    # float64 logits are accepted (the kernel computes in float32).
    assert backproject([t.double() for t in logits], cams, grid).voxels.equal(rec.voxels)


def test_inputs_are_not_modified():
    logits, cams, grid = scene(43, n_views=3, n_prompts=2)
    before = (
        [t.clone() for t in logits],
        [c.camera_from_world.clone() for c in cams],
        grid.world_from_index.clone(),
    )
    for backend in BACKENDS:
        backproject(logits, cams, grid, rule="mean", backend=backend)
    assert all(torch.equal(a, b) for a, b in zip(before[0], logits))
    assert all(torch.equal(a, c.camera_from_world) for a, c in zip(before[1], cams))
    assert torch.equal(before[2], grid.world_from_index)


def _bad_inputs():
    logits, cams, grid = scene(47, n_views=2)
    nan = logits[1].clone()
    nan[0, 0] = math.nan
    inf = logits[0].clone()
    inf[1, 1] = math.inf
    small = cams[1].resized((5, 5))
    return (
        logits,
        cams,
        grid,
        [
            (dict(logits=[logits[0], nan]), ValueError, r"logits\[1\]: expected finite"),
            (dict(logits=[inf, logits[1]]), ValueError, r"logits\[0\]: expected finite"),
            (dict(cameras=[cams[0], small]), ValueError, r"logits\[1\]: expected \(H, W\) = \(5, 5\)"),
            (dict(cameras=cams[:1]), ValueError, r"cameras: expected one camera per view \(2\), got 1"),
            (
                dict(logits=logits[:1], cameras=cams[:1]),
                ValueError,
                r"logits: expected at least min_views = 2",
            ),
            (dict(logits=[]), ValueError, "logits: expected at least one view"),
            (dict(logits=logits[0]), TypeError, "logits: expected a sequence"),
            (dict(logits=[logits[0], logits[1].numpy()]), TypeError, r"logits\[1\]: expected a torch.Tensor"),
            (dict(logits=[logits[0], logits[1] > 0]), TypeError, r"logits\[1\]: expected a floating-point"),
            (
                dict(logits=[logits[0], (logits[1] * 10).to(torch.int8)]),
                TypeError,
                r"logits\[1\]: expected a floating-point tensor, got dtype torch.int8",
            ),
            (
                dict(logits=[logits[0], logits[1].double() * 1e300]),  # finite, but not as float32
                ValueError,
                r"logits\[1\]: expected finite values \(as float32, from torch.float64\)",
            ),
            (dict(backend="cuda"), ValueError, r"backend: expected one of \('auto', 'numba', 'torch'\)"),
            (dict(cell=0), ValueError, "cell: expected an integer >= 1"),
            (dict(max_bytes=0), ValueError, "max_bytes: expected a positive integer"),
            (dict(max_bytes=1.5e9), ValueError, "max_bytes: expected a positive integer"),
            (
                dict(logits=[logits[0], logits[1][None]]),
                ValueError,
                r"logits\[1\]: expected \(H, W\) like logits\[0\]",
            ),
            (
                dict(logits=[torch.stack([logits[0]] * 2), logits[1][None]]),
                ValueError,
                r"logits\[1\]: expected C = 2",
            ),
            (
                dict(logits=[logits[0][None, None], logits[1]]),
                ValueError,
                r"logits\[0\]: expected shape \(H, W\)",
            ),
            (dict(cameras=[cams[0], "camera"]), TypeError, r"cameras\[1\]: expected a Camera"),
            (dict(cameras=cams[0]), TypeError, "cameras: expected a sequence"),
            (dict(grid=grid.world_from_index), TypeError, "grid: expected a VoxelGrid"),
            (dict(rule="median"), ValueError, "rule: expected one of"),
            (dict(method="octree"), ValueError, "method: expected one of"),
            (dict(quorum=0.0), ValueError, r"quorum: expected a fraction in \(0, 1\]"),
            (dict(quorum=1.5), ValueError, r"quorum: expected a fraction in \(0, 1\]"),
            (dict(min_views=0), ValueError, "min_views: expected an integer >= 1"),
            (dict(min_views=2.0), ValueError, "min_views: expected an integer >= 1"),
        ],
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_input_raises_naming_the_argument(backend):
    """On every backend: the compiled one tests finiteness in its own pass over the logits."""
    logits, cams, grid, cases = _bad_inputs()
    for change, error, message in cases:
        kwargs = dict(logits=logits, cameras=cams, grid=grid, backend=backend) | change
        with pytest.raises(error, match=message):
            backproject(kwargs.pop("logits"), kwargs.pop("cameras"), kwargs.pop("grid"), **kwargs)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_logits_fuse_as_their_float32_values(dtype):
    """float16 and bfloat16 convert to float32 exactly: the result is the float32 one of the same values."""
    logits, cams, grid = scene(45, n_views=3, n_prompts=2)
    low = [t.to(dtype) for t in logits]
    for backend in BACKENDS:
        got = backproject(low, cams, grid, rule="mean", backend=backend)
        expected = backproject([t.float() for t in low], cams, grid, rule="mean", backend=backend)
        for a, b in zip(got, expected):
            assert a.count > 0 and torch.equal(a.voxels, b.voxels) and torch.equal(a.values, b.values)


def test_backend_choice():
    from fluorotwin.reconstruction import _LazyValuesReconstruction

    logits, cams, grid = scene(51, n_views=3)
    auto = backproject(logits, cams, grid, backend="auto")
    for backend in BACKENDS:
        rec = backproject(logits, cams, grid, backend=backend)
        assert torch.equal(rec.voxels, auto.voxels) and torch.equal(rec.values, auto.values)
    if numba_available():
        # Once its kernels are compiled (the first "auto" call started that), "auto" takes the compiled
        # backend on CPU, recognizable by its deferred values.
        assert compile_numba(wait=True)
        assert isinstance(backproject(logits, cams, grid), _LazyValuesReconstruction)
    else:
        assert not isinstance(auto, _LazyValuesReconstruction)


def test_numba_backend_refuses_a_device_it_cannot_run_on(monkeypatch):
    module = importlib.import_module("fluorotwin.backproject")  # the package re-exports the function
    logits, cams, grid = scene(53, n_views=2)
    monkeypatch.setattr(module, "numba_available", lambda: False)
    with pytest.raises(ImportError, match=r"fluorotwin\[fast\]"):
        backproject(logits, cams, grid, backend="numba")
    assert backproject(logits, cams, grid).count > 0  # "auto" falls back to torch
    with pytest.raises(ValueError, match="backend: 'numba' runs on CPU only, got device meta"):
        backproject(logits, cams, grid, backend="numba", device="meta")


def _all_positive(shape: tuple[int, int, int], spacing: float, n_views: int = 2):
    """A grid of `shape` at `spacing` mm seen whole by `n_views` cameras with all-positive logits."""
    rng = np.random.default_rng(0)
    grid = VoxelGrid.around((0.0, 0.0, 0.0), [s * spacing for s in shape], spacing)
    extent = max(shape) * spacing
    cams = [random_camera(rng, np.zeros(3), (16, 16), fov_mm=4 * extent) for _ in range(n_views)]
    return [torch.ones(c.image_size) for c in cams], cams, grid


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_result_over_max_bytes_is_refused_before_it_is_allocated(backend):
    logits, cams, grid = _all_positive((32, 32, 32), 3.0)
    rec = backproject(logits, cams, grid, backend=backend)
    assert rec.count == grid.num_voxels  # every voxel kept: 12 bytes each for index and value
    need = 12 * grid.num_voxels
    with pytest.raises(ValueError, match=r"max_bytes: the result \(up to 32768 voxel-prompt pairs"):
        backproject(logits, cams, grid, backend=backend, max_bytes=need - 1)
    with pytest.raises(ValueError, match="max_bytes: the result"):
        backproject([torch.stack([t] * 3) for t in logits], cams, grid, backend=backend, max_bytes=2 * need)
    assert backproject(logits, cams, grid, backend=backend, max_bytes=need).count == grid.num_voxels


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_huge_grid_is_refused_up_front_and_a_sparse_one_is_fused(backend):
    # 2000^3 voxels, all positive: 96 GB of result. The per-cell bookkeeping alone is over 64 MiB, so the
    # call is refused at once, before any kernel runs.
    logits, cams, grid = _all_positive((2000, 2000, 2000), 0.25)
    with pytest.raises(ValueError, match=r"max_bytes: the per-cell bookkeeping would need .* GiB"):
        backproject(logits, cams, grid, backend=backend, max_bytes=2**26)
    # A small object on a large grid (1.3e8 voxels; 1.7e7 for the slower torch backend): the hierarchical
    # method settles the empty space in blocks, and the call stays far below the default limit.
    rng = np.random.default_rng(1)
    big = VoxelGrid.around((0.0, 0.0, 0.0), 256.0, 0.5 if backend == "numba" else 1.0)
    objects = random_ellipsoids(rng, np.zeros(3), 5, (6, 10), 1)
    cams = [random_camera(rng, np.zeros(3), (64, 64), fov_mm=300.0) for _ in range(3)]
    rec = backproject([ellipsoid_logits(c, objects) for c in cams], cams, big, backend=backend)
    assert 0 < rec.count < 1e-3 * big.num_voxels


def test_batched_camera_is_rejected():
    logits, cams, grid = scene(49, n_views=2)
    with pytest.raises(ValueError, match=r"cameras\[0\]: expected an unbatched Camera"):
        backproject(logits, [Camera.stack(cams[:1]), cams[1]], grid)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu_bitwise():
    for seed, rule in ((1, "paper"), (2, "mean"), (3, "vote")):
        logits, cams, grid = scene(seed, n_views=4, n_prompts=2)
        cpu = backproject(logits, cams, grid, rule=rule, backend="torch")
        for method in ("dense", "hierarchical"):
            gpu = backproject([t.cuda() for t in logits], cams, grid, rule=rule, method=method, device="cuda")
            for a, b in zip(cpu, gpu):
                assert b.voxels.is_cuda
                assert torch.equal(a.voxels, b.voxels.cpu()) and torch.equal(a.values, b.values.cpu())


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_parallel_builds_equal_serial(monkeypatch):
    """Large problems run the compiled stages on a thread pool (the classification by block column, the
    voxel stage by slab, the per-view passes by prompt): the same output as one thread."""
    from fluorotwin._kernels import fusion_numba

    assert compile_numba(wait=True)  # else the stages stay serial until they are compiled
    cases = [scene(61 + s, n_views=3 + s, n_prompts=1 + 2 * s) for s in range(3)]
    serial = [as_list(backproject(lg, cams, g, rule="mean", backend="numba")) for lg, cams, g in cases]
    for threshold in ("PARALLEL_MIN_VOXELS", "PARALLEL_MIN_CELL_TESTS", "PARALLEL_MIN_PIXELS"):
        monkeypatch.setattr(fusion_numba, threshold, 0)
    for (lg, cams, g), expected in zip(cases, serial):
        for a, b in zip(expected, as_list(backproject(lg, cams, g, rule="mean", backend="numba"))):
            assert torch.equal(a.voxels, b.voxels) and torch.equal(a.values, b.values)
            assert a.count > 0


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_cropped_tables_count_like_full_tables():
    """The compiled backend's per-prompt tables, cropped to each prompt's box of positive pixels, decide
    "all >= SAFE_POSITIVE" and "none > 0" over any pixel rectangle as a direct count does."""
    from fluorotwin._kernels import fusion_numba
    from fluorotwin._kernels.problem import SAFE_POSITIVE

    rng = np.random.default_rng(5)
    h, w = 23, 31
    planes = rng.normal(size=(5, h, w)).astype(np.float32)
    planes[0] = -np.abs(planes[0])  # no positive pixel: empty box
    planes[1] = np.abs(planes[1])  # positive everywhere: the box is the image
    planes[2] = np.where(planes[2] > 1.5, planes[2], -1.0)  # a few positive pixels
    planes[3, 4:9, 6:20] = 1e-30  # positive but below SAFE_POSITIVE: separate safe tables
    planes[4] = np.where(planes[4] > 0, np.float32(2.0**-60), 0.0)  # exactly SAFE_POSITIVE or zero
    flat, boxes, tinies, bad = fusion_numba.ingest([planes], 5)
    box, tiny = boxes[0], bool(tinies[0])
    assert tiny and bad == -1
    assert tuple(box[0]) == (h, -1, w, -1) and tuple(box[1]) == (0, h - 1, 0, w - 1)
    # Two views: the second is the first again, so its tables are the first's at other offsets.
    flat2 = np.concatenate([flat, flat])
    sizes = np.array([h, h], np.int64), np.array([w, w], np.int64)
    l_off = np.array([0, flat.size], np.int64)
    boxes2 = np.stack([box, box])
    off2 = np.zeros((2, 5, 2), np.int64)
    tables = fusion_numba._cropped_tables_serial
    strict, safe = tables(flat2, l_off, *sizes, SAFE_POSITIVE, boxes2, tiny, off2, 1)
    assert strict.size < 2 * 5 * (h + 1) * (w + 1)
    # The thread-pool build (tables claimed by 3 workers) writes the same tables at the same offsets.
    off_pool = np.zeros((2, 5, 2), np.int64)
    tables = fusion_numba._cropped_tables_parallel
    pool = tables(flat2, l_off, *sizes, SAFE_POSITIVE, boxes2, tiny, off_pool, 3)
    assert np.array_equal(off_pool, off2) and all(np.array_equal(a, b) for a, b in zip(pool, (strict, safe)))
    for v in range(2):
        off = off2[v]
        for _ in range(200):
            r0, r1 = sorted(rng.integers(0, h, 2))
            c0, c1 = sorted(rng.integers(0, w, 2))
            for c in range(5):
                patch = planes[c, r0 : r1 + 1, c0 : c1 + 1]
                got = fusion_numba._signs(strict, safe, box[c], off[c], r0, r1, c0, c1)
                expected = (bool((patch >= SAFE_POSITIVE).all()), bool((patch <= 0).all()))
                assert got == expected, (v, c, r0, r1, c0, c1)


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize("pool", [False, True], ids=["one thread", "thread pool"])
def test_ingest_copies_tests_finiteness_and_finds_the_positive_boxes(pool, monkeypatch):
    """The compiled backend's one pass over each view: the copy is exact, the boxes are those of the
    pixels > 0 found by numpy, "tiny" says whether a logit lies in (0, SAFE_POSITIVE), and the first view
    holding a NaN or an infinity is named, wherever in the image it lies; on one thread or with the
    prompts shared out on the pool."""
    from fluorotwin._kernels import fusion_numba
    from fluorotwin._kernels.problem import SAFE_POSITIVE

    monkeypatch.setattr(fusion_numba, "PARALLEL_MIN_PIXELS", 0 if pool else 2**62)

    rng = np.random.default_rng(11)
    images = [rng.normal(size=(4, h, w)).astype(np.float32) for h, w in ((17, 29), (1, 5), (33, 8))]
    images[0][0] = -1.0  # no positive pixel
    images[1][:] = np.float32(2.0**-60)  # exactly SAFE_POSITIVE: not tiny
    images[2][3, 30, 7] = 1e-30  # positive below SAFE_POSITIVE, in a corner
    before = [im.copy() for im in images]
    flat, boxes, tiny, bad = fusion_numba.ingest(images, 4)
    assert bad == -1
    assert np.array_equal(flat, np.concatenate([im.reshape(-1) for im in images]))
    assert all(np.array_equal(a, b) for a, b in zip(images, before))
    assert tiny.tolist() == [
        bool(((im > 0) & (im < SAFE_POSITIVE)).any()) for im in images
    ] == [False, False, True]
    for v, im in enumerate(images):
        for c in range(4):
            rows, cols = np.nonzero(im[c] > 0)
            expected = (rows.min(), rows.max(), cols.min(), cols.max()) if rows.size else (
                im.shape[1], -1, im.shape[2], -1)
            assert tuple(boxes[v, c]) == tuple(int(x) for x in expected), (v, c)
    for value in (np.nan, np.inf, -np.inf):
        for where in ((0, 0, 0), (3, 32, 7), (2, 16, 4)):
            hostile = [im.copy() for im in images]
            hostile[2][where] = value
            assert fusion_numba.ingest(hostile, 4)[3] == 2, (value, where)
        hostile = [im.copy() for im in images]
        hostile[1][3, 0, 4] = value
        hostile[2][0, 0, 0] = value
        assert fusion_numba.ingest(hostile, 4)[3] == 1


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_lazy_values_equal_eager_values():
    """The compiled backend leaves values to first use: they, and everything built from them, equal the
    torch backend's eager ones bit for bit; the deferred computation is released once done."""
    from fluorotwin.reconstruction import _LazyValuesReconstruction

    logits, cams, grid = scene(71, n_views=4, n_prompts=3)
    for rule in RULES:
        lazy = backproject(logits, cams, grid, rule=rule, backend="numba")
        eager = backproject(logits, cams, grid, rule=rule, backend="torch")
        for a, b in zip(lazy, eager):
            assert isinstance(a, _LazyValuesReconstruction) and isinstance(a, Reconstruction)
            assert a.count == b.count and a.count > 0
            assert torch.equal(a.voxels, b.voxels)
            assert torch.equal(a.centroid, b.centroid) and torch.equal(a.bbox.lo, b.bbox.lo)
            assert a._values_fn is not None  # nothing evaluated yet
            assert torch.equal(a.score, b.score)
            assert a._values_fn is None and a.values is a.values
            assert torch.equal(a.values, b.values)
            assert torch.equal(a.weighted_centroid, b.weighted_centroid)
            half = torch.arange(a.count) % 2 == 0
            assert torch.equal(a.filter(half).values, b.filter(half).values)
            assert type(a.to("cpu")) is Reconstruction
    # Pickling or copying a result whose values are still deferred gives a plain, equal Reconstruction.
    fresh = backproject(logits, cams, grid, rule="vote", backend="numba")
    assert fresh[0]._values_fn is not None
    copied = pickle.loads(pickle.dumps(fresh[0]))
    assert type(copied) is Reconstruction and torch.equal(copied.values, eager[0].values)
    assert torch.equal(copy.deepcopy(fresh[1]).values, eager[1].values)


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize("outcome", ["compiled", "no interpreter", "killed", "Ctrl-C", "Ctrl-C on Windows",
                                     "frozen app"])
def test_cold_cache_compiles_in_a_child_python_then_loads(outcome, monkeypatch):
    """With a cold cache the kernels are compiled by a child Python (numba's compiler, on a thread of
    this process, held the GIL and swapped the process-wide warning filters under the caller's
    `catch_warnings`), then loaded here; where no child can start or it fails they are compiled here; a
    child stopped by Ctrl-C leaves them alone. The child imports the package from this process's path."""
    import os
    import subprocess
    import sys

    from fluorotwin._kernels import fusion_numba

    children, loads = [], []
    codes = {"killed": -9, "Ctrl-C": -2, "Ctrl-C on Windows": 0xC000013A}

    def run(command, env, **kwargs):
        children.append((command, env))
        if outcome == "no interpreter":
            raise FileNotFoundError(command[0])
        return subprocess.CompletedProcess(command, codes.get(outcome, 0))

    monkeypatch.setattr(fusion_numba.subprocess, "run", run)
    monkeypatch.setattr(fusion_numba, "warm_up", lambda: loads.append("here"))
    monkeypatch.setattr(fusion_numba, "_warming", False)
    if outcome == "frozen app":
        monkeypatch.setattr(sys, "frozen", True, raising=False)
    fusion_numba.warm_up_in_background()
    stopped = outcome.startswith("Ctrl-C")
    assert loads == ([] if stopped else ["here"])
    assert fusion_numba._warming is not stopped  # no parallel build is awaited after a stop
    if outcome == "frozen app":  # its sys.executable is the application itself
        assert children == []
        return
    ((command, env),) = children
    assert command[:2] == [sys.executable, "-c"]
    assert env["PYTHONPATH"].split(os.pathsep) == [p for p in sys.path if p]
    # The child's program imports the package and runs its warm-up.
    loads.clear()
    exec(command[2], {})
    assert loads == ["here"]


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_waiting_compiles_here_after_a_stopped_background_compile(monkeypatch):
    """`compile_numba(wait=True)` returns with the kernels ready even when the background compile gave up
    (its child stopped by Ctrl-C): it compiles them itself."""
    import threading

    from fluorotwin._kernels import fusion_numba

    bp = importlib.import_module("fluorotwin.backproject")  # the package's `backproject` is the function

    done = threading.Thread(target=lambda: None)
    done.start()
    done.join()
    ready = threading.Event()
    monkeypatch.setattr(bp, "_compiling", done)
    monkeypatch.setattr(fusion_numba, "ready", ready)
    monkeypatch.setattr(fusion_numba, "warm_up", ready.set)
    assert bp.compile_numba(wait=True) and ready.is_set()


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize(("layer", "locked"), [("workqueue", True), ("omp", False), ("tbb", False),
                                                (None, True)])
def test_parallel_builds_launch_one_at_a_time_under_the_workqueue_layer(layer, locked, monkeypatch):
    """numba's fallback threading layer (workqueue) aborts the process when two threads launch parallel
    kernels at once: launches then take a lock (and before any has run, when the layer is unknown)."""
    from fluorotwin._kernels import fusion_numba

    def threading_layer():
        if layer is None:
            raise ValueError("Threading layer is not initialized.")
        return layer

    monkeypatch.setattr(fusion_numba.nb, "threading_layer", threading_layer)
    seen = []
    assert fusion_numba._launch(lambda x: seen.append(fusion_numba._pool_lock.locked()) or x, True, 7) == 7
    assert fusion_numba._launch(lambda x: seen.append(fusion_numba._pool_lock.locked()) or x, False, 8) == 8
    assert seen == [locked, False]


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_an_explicit_numba_call_waits_for_the_background_compile(monkeypatch):
    """backend="numba" while the background compile runs joins it instead of compiling the same
    kernels beside it (the "auto" backend answers with torch meanwhile)."""
    import threading
    import time

    bp = importlib.import_module("fluorotwin.backproject")
    assert compile_numba(wait=True)
    lg, cams, g = scene(5, n_views=2, n_prompts=1)
    backproject(lg, cams, g, backend="numba")  # loaded: the timed call below is milliseconds
    finished = []
    worker = threading.Thread(target=lambda: (time.sleep(0.5), finished.append(True)))
    worker.start()
    monkeypatch.setattr(bp, "_compiling", worker)
    backproject(lg, cams, g, backend="numba")
    assert finished == [True]
    worker.join()

"""Shared hypothesis strategies for geometry tests.

Every strategy draws float64 geometry in millimetres (world = LPS) and returns fluorotwin objects or
torch tensors, so any test module can `from tests.strategies import cameras, points`.

* `rotations()` -> (3, 3) proper rotation; `rigid_transforms()` -> (4, 4) rigid transform (mm).
* `points(shape)` -> (*shape, 3) world points around the origin (mm).
* `cameras(batch_shape=(), ...)` -> a valid Camera looking at (near) the world origin from 300-1000 mm,
  like a C-arm: the origin projects inside or near the image, so projected points are useful.
* `carm_poses()` -> a valid CArmPose (angles over DICOM's full range, SID < SDD).
"""

from __future__ import annotations

import math

import torch
from hypothesis import strategies as st

from fluorotwin.geometry.camera import Camera
from fluorotwin.geometry.carm import CArmPose

_finite = {"allow_nan": False, "allow_infinity": False}


@st.composite
def unit_vectors(draw: st.DrawFn) -> torch.Tensor:
    """(3,) float64 unit vector, uniform on the sphere (uniform height z and azimuth)."""
    z = draw(st.floats(-1.0, 1.0, **_finite))
    phi = math.radians(draw(st.floats(0.0, 360.0, **_finite)))
    r = math.sqrt(max(0.0, 1.0 - z * z))
    return torch.tensor([r * math.cos(phi), r * math.sin(phi), z], dtype=torch.float64)


@st.composite
def rotations(draw: st.DrawFn) -> torch.Tensor:
    """(3, 3) float64 proper rotation (det +1), from a random axis and angle in [0, 180] degrees."""
    axis = draw(unit_vectors())
    angle = math.radians(draw(st.floats(0.0, 180.0, **_finite)))
    k = torch.tensor([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]],
                     dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


@st.composite
def rigid_transforms(draw: st.DrawFn, max_translation: float = 500.0) -> torch.Tensor:
    """(4, 4) float64 rigid transform: a proper rotation and a translation within ±max_translation mm."""
    out = torch.eye(4, dtype=torch.float64)
    out[:3, :3] = draw(rotations())
    t = draw(st.lists(st.floats(-max_translation, max_translation, **_finite), min_size=3, max_size=3))
    out[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return out


@st.composite
def points(draw: st.DrawFn, shape: tuple[int, ...] = (), bound: float = 150.0) -> torch.Tensor:
    """(*shape, 3) float64 world points (mm) in the cube [-bound, bound]^3 around the origin."""
    n = math.prod(shape) * 3
    values = draw(st.lists(st.floats(-bound, bound, **_finite), min_size=n, max_size=n))
    return torch.tensor(values, dtype=torch.float64).reshape(*shape, 3)


@st.composite
def _one_camera(
    draw: st.DrawFn,
    image_size: tuple[int, int] | None,
    mirrored: bool,
    skew: bool,
) -> Camera:
    if image_size is None:
        image_size = (draw(st.integers(8, 96)), draw(st.integers(8, 96)))
    h, w = image_size
    sdd = draw(st.floats(800.0, 1300.0, **_finite))
    du = draw(st.floats(200.0, 450.0, **_finite)) / w
    dv = du * draw(st.floats(0.8, 1.25, **_finite))
    cu = w / 2 + draw(st.floats(-0.3, 0.3, **_finite)) * w
    cv = h / 2 + draw(st.floats(-0.3, 0.3, **_finite)) * h
    s = draw(st.floats(-0.02, 0.02, **_finite)) * sdd / du if skew else 0.0
    k = torch.tensor([[sdd / du, s, cu], [0.0, sdd / dv, cv], [0.0, 0.0, 1.0]], dtype=torch.float64)
    if mirrored and draw(st.booleans()):
        # A mirrored image: negate one focal length and reflect the principal point with it.
        if draw(st.booleans()):
            k[0, 0], k[0, 1], k[0, 2] = -k[0, 0], -k[0, 1], w - k[0, 2]
        else:
            k[1, 1], k[1, 2] = -k[1, 1], h - k[1, 2]
    # Source 300-1000 mm from a target near the origin, looking at it, with a random roll.
    direction = draw(unit_vectors())
    distance = draw(st.floats(300.0, 1000.0, **_finite))
    target = torch.tensor(draw(st.lists(st.floats(-20.0, 20.0, **_finite), min_size=3, max_size=3)),
                          dtype=torch.float64)
    z = direction
    helper = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    if abs(float(z @ helper)) > 0.9:
        helper = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    x0 = torch.linalg.cross(helper, z)
    x0 = x0 / torch.linalg.norm(x0)
    y0 = torch.linalg.cross(z, x0)
    roll = math.radians(draw(st.floats(-180.0, 180.0, **_finite)))
    x = math.cos(roll) * x0 + math.sin(roll) * y0
    y = torch.linalg.cross(z, x)
    rotation = torch.stack([x, y, z])
    source = target - distance * z
    camera_from_world = torch.eye(4, dtype=torch.float64)
    camera_from_world[:3, :3] = rotation
    camera_from_world[:3, 3] = -rotation @ source
    return Camera(k, camera_from_world, (h, w))


@st.composite
def cameras(
    draw: st.DrawFn,
    batch_shape: tuple[int, ...] = (),
    image_size: tuple[int, int] | None = None,
    mirrored: bool = False,
    skew: bool = False,
) -> Camera:
    """A valid float64 Camera (batched when `batch_shape` is not ()), looking at the world origin.

    Parameters
    ----------
    batch_shape : tuple of int
        Leading batch shape of the camera's tensors.
    image_size : (H, W), optional
        Fixed image size; default: drawn in [8, 96] x [8, 96] (small, for image-resampling tests).
    mirrored : bool
        Allow mirrored images (a negative K[0, 0] or K[1, 1]).
    skew : bool
        Allow a small non-zero skew K[0, 1].
    """
    if image_size is None:
        image_size = (draw(st.integers(8, 96)), draw(st.integers(8, 96)))
    n = math.prod(batch_shape)
    if not batch_shape:
        return draw(_one_camera(image_size, mirrored, skew))
    many = [draw(_one_camera(image_size, mirrored, skew)) for _ in range(n)]
    stacked = Camera.stack(many)
    return Camera(stacked.intrinsic.reshape(*batch_shape, 3, 3),
                  stacked.camera_from_world.reshape(*batch_shape, 4, 4), image_size)


@st.composite
def carm_poses(draw: st.DrawFn, offset: bool = True) -> CArmPose:
    """A valid CArmPose: alpha in [-180, 180], beta in [-89, 89] degrees, SID < SDD, small detectors.

    `offset=True` also draws a detector offset of up to ±50 mm (a slid panel, as on Loop-X).
    """
    sid = draw(st.floats(400.0, 800.0, **_finite))
    rows, cols = draw(st.integers(8, 128)), draw(st.integers(8, 128))
    shift = (0.0, 0.0)
    if offset:
        shift = tuple(draw(st.lists(st.floats(-50.0, 50.0, **_finite), min_size=2, max_size=2)))
    return CArmPose(
        alpha=draw(st.floats(-180.0, 180.0, **_finite)),
        beta=draw(st.floats(-89.0, 89.0, **_finite)),
        isocenter=tuple(draw(st.lists(st.floats(-100.0, 100.0, **_finite), min_size=3, max_size=3))),
        sid=sid,
        sdd=sid + draw(st.floats(300.0, 700.0, **_finite)),
        detector_size=(draw(st.floats(200.0, 450.0, **_finite)), draw(st.floats(200.0, 450.0, **_finite))),
        pixels=(rows, cols),
        detector_offset=shift,
    )

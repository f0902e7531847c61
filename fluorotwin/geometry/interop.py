"""Conversions between `Camera` and the geometry layouts of peer libraries.

The peers are not dependencies: every converter produces or accepts plain numpy arrays and dicts in the
layout the peer documents, so results can be passed to it directly. Each function states the peer's
convention it relies on; tests/geometry/test_interop.py checks each against values derived from that
convention independently.

Our convention (docs/conventions.md): pixel (row r, column c) has its centre at (u, v) = (c + 0.5, r + 0.5);
K = [[f/du, s, cu], [0, f/dv, cv], [0, 0, 1]]; camera_from_world is rigid, camera +z from the source toward
the detector, +x along u, +y along v; world in mm.

| peer | functions | what differs from us |
|---|---|---|
| OpenCV | `to_opencv`, `from_opencv` | pixel centres at integers: cu, cv shifted by 0.5 |
| projection matrices | `to_projection`, `from_projection` | integer centres, detector mm, Loop-X's 4x4 |
| killeengeo / DeepDRR | `to_deepdrr`, `from_deepdrr` | nothing but `sensor_size` = (width, height) |
| DeepDRR `MobileCArm` | `to_deepdrr_angles`, `from_deepdrr_angles` | signs and Euler order of alpha/beta |
| DiffDRR | `to_diffdrr`, `from_diffdrr` | rows along camera x, columns along -y, x0/y0 in mm |
| ASTRA | `to_astra_vectors`, `from_astra_vectors` | source, detector centre and pixel steps in its units |
| TIGRE (Python) | `to_tigre`, `from_tigre` | source on +x turned by ZYZ angles; (v, u) and (z, y, x) orders |
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import torch

from .._checks import as_tensor, check_finite, check_image_size, check_rigid, check_shape, det3
from .camera import Camera, check_intrinsic
from .transforms import invert_rigid

PixelCenters = Literal["half", "integer"]
Units = Literal["pixels", "mm"]

# Pixel coordinates with integer centres (OpenCV, DeepFluoro) = ours - 0.5.
_TO_INTEGER_CENTERS = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to(device="cpu", dtype=torch.float64).numpy().copy()


def _require_camera(camera: object, name: str = "camera") -> Camera:
    if not isinstance(camera, Camera):
        raise TypeError(f"{name}: expected a Camera, got {type(camera).__name__}")
    return camera


def _positive(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a positive number (mm), got {value!r}")
    if not (math.isfinite(float(value)) and float(value) > 0):
        raise ValueError(f"{name}: expected a positive finite number (mm), got {value!r}")
    return float(value)


def _spacing(pixel_spacing: object, name: str = "pixel_spacing") -> tuple[float, float]:
    """(dv, du) mm from one value or a (row, column) pair."""
    if isinstance(pixel_spacing, numbers.Real) and not isinstance(pixel_spacing, bool):
        value = _positive(pixel_spacing, name)
        return value, value
    values = as_tensor(pixel_spacing, name, dtype=torch.float64).reshape(-1).tolist()
    if len(values) != 2 or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{name}: expected one positive spacing or (dv, du) in mm, got {pixel_spacing!r}")
    return values[0], values[1]


def _check_centers(pixel_centers: object) -> None:
    if pixel_centers not in ("half", "integer"):
        raise ValueError(f"pixel_centers: expected 'half' or 'integer', got {pixel_centers!r}")


def _canonical(camera: Camera) -> Camera:
    """The same projection with K[1, 1] > 0 (a v-mirror becomes a u-mirror and a half turn about z)."""
    return Camera.from_projection_matrix(camera.projection_matrix.to(torch.float64), camera.image_size)


def _frame(transform: object | None, name: str, *, rigid: bool) -> torch.Tensor:
    """A (4, 4) float64 transform (identity when None), validated."""
    if transform is None:
        return torch.eye(4, dtype=torch.float64)
    t = as_tensor(transform, name, dtype=torch.float64, device="cpu")
    check_shape(t, name, (4, 4), "(a 4x4 transform)")
    if t.ndim != 2:
        raise ValueError(f"{name}: expected one (4, 4) transform, got shape {tuple(t.shape)}")
    check_finite(t, name)
    if rigid:
        check_rigid(t, name)
    elif abs(float(det3(t[:3, :3]))) <= 1e-12 * float(torch.linalg.matrix_norm(t[:3, :3])) ** 3:
        raise ValueError(f"{name}: expected an invertible affine transform")
    elif not torch.equal(t[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"{name}: expected last row (0, 0, 0, 1), got {t[3].tolist()}")
    return t


# --------------------------------------------------------------------------------------------- OpenCV
def to_opencv(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's K, R, t of a camera (any batch shape).

    OpenCV puts pixel centres at integer coordinates (pixel (r, c) at (c, r)), so its principal point is
    ours minus 0.5; its camera frame (x right, y down, z forward) and `x_cam = R x_world + t` are ours.

    Returns
    -------
    K : (..., 3, 3) float64, pixels.
    R : (..., 3, 3) float64, world -> camera rotation.
    t : (..., 3) float64, mm.
    """
    camera = _require_camera(camera)
    k = _TO_INTEGER_CENTERS @ _numpy(camera.intrinsic)
    return k, _numpy(camera.rotation), _numpy(camera.translation)


def from_opencv(
    K: object, R: object, t: object, image_size: Sequence[int], *, dtype: torch.dtype = torch.float64
) -> Camera:
    """A camera from OpenCV's K (integer pixel centres), R and t (`x_cam = R x_world + t`).

    Parameters
    ----------
    K : (..., 3, 3) float, pixels, OpenCV's camera matrix.
    R : (..., 3, 3) float, proper rotation world -> camera (use `cv2.Rodrigues` on an rvec first).
    t : (..., 3) or (..., 3, 1) float, mm.
    image_size : (H, W) int
    """
    k = as_tensor(K, "K", dtype=dtype)
    r = as_tensor(R, "R", dtype=dtype)
    tt = as_tensor(t, "t", dtype=dtype)
    check_shape(k, "K", (3, 3), "(OpenCV's camera matrix)")
    check_finite(k, "K")
    check_intrinsic(k, "K")  # named after the caller's argument, not Camera's intrinsic
    check_shape(r, "R", (3, 3), "(a rotation matrix; convert an rvec with cv2.Rodrigues)")
    if tt.ndim >= 2 and tt.shape[-1] == 1 and tt.shape[-2] == 3:
        tt = tt[..., 0]
    check_shape(tt, "t", (3,), "(a translation in mm)")
    shift = torch.linalg.inv(torch.as_tensor(_TO_INTEGER_CENTERS, dtype=dtype, device=k.device))
    try:
        batch = torch.broadcast_shapes(r.shape[:-2], tt.shape[:-1])
    except RuntimeError:
        raise ValueError(f"R, t: batch shapes {tuple(r.shape[:-2])} and {tuple(tt.shape[:-1])} do not "
                         "broadcast") from None
    e = torch.zeros(*batch, 4, 4, dtype=dtype, device=k.device)
    e[..., :3, :3] = r
    e[..., :3, 3] = tt
    e[..., 3, 3] = 1.0
    check_finite(e, "R, t")
    check_rigid(e, "R")  # named after the caller's argument, not Camera's camera_from_world
    return Camera(shift @ k, e, check_image_size(image_size))


# ------------------------------------------------------------------------------- projection matrices
def to_projection(
    camera: Camera,
    *,
    units: Units = "pixels",
    pixel_spacing: object | None = None,
    pixel_centers: PixelCenters = "half",
) -> np.ndarray:
    """The 3x4 projection matrix of a camera in another pixel convention or in detector millimetres.

    Parameters
    ----------
    camera : Camera (any batch shape)
    units : "pixels" or "mm"
        "mm" maps world points to detector millimetres (x along columns, y along rows), as Loop-X
        stores it: the pixel matrix with its rows 0 and 1 multiplied by du and dv.
    pixel_spacing : float or (dv, du), mm; required for units="mm".
    pixel_centers : "half" (ours: pixel (r, c) centred at (c + 0.5, r + 0.5); detector mm measured from
        the outer corner of pixel (0, 0)) or "integer" (centred at (c, r); mm from pixel (0, 0)'s centre).

    Returns
    -------
    (..., 3, 4) float64 P with P @ (x, y, z, 1) = depth * (u, v, 1) in the requested convention.
    """
    camera = _require_camera(camera)
    _check_centers(pixel_centers)
    p = _numpy(camera.projection_matrix)
    if pixel_centers == "integer":
        p = _TO_INTEGER_CENTERS @ p
    if units == "mm":
        if pixel_spacing is None:
            raise ValueError("pixel_spacing: required (mm) for units='mm'")
        dv, du = _spacing(pixel_spacing)
        p = np.diag([du, dv, 1.0]) @ p
    elif units != "pixels":
        raise ValueError(f"units: expected 'pixels' or 'mm', got {units!r}")
    return p


def from_projection(
    projection: object,
    image_size: Sequence[int],
    *,
    units: Units = "pixels",
    pixel_spacing: object | None = None,
    pixel_centers: PixelCenters = "half",
) -> Camera:
    """A camera from a projection matrix in pixels or detector millimetres, either pixel convention.

    Parameters
    ----------
    projection : (..., 3, 4) or (..., 4, 4) float
        World (mm) homogeneous -> image homogeneous, defined up to a positive scale. A 4x4 is Loop-X's
        layout (DICOM (30BB,2073)): its rows 0, 1 and 3 form the 3x4 matrix (row 2 is a depth row).
    image_size : (H, W) int
    units, pixel_spacing, pixel_centers : as in `to_projection`.

    Returns
    -------
    Camera (canonical K: K[1, 1] > 0, K[0, 0] < 0 only for a mirrored image).
    """
    _check_centers(pixel_centers)
    p = as_tensor(projection, "projection", dtype=torch.float64)
    if p.ndim >= 2 and tuple(p.shape[-2:]) == (4, 4):
        p = p[..., [0, 1, 3], :]
    check_shape(p, "projection", (3, 4), "(a 3x4 projection matrix, or Loop-X's 4x4)")
    check_finite(p, "projection")
    if units == "mm":
        if pixel_spacing is None:
            raise ValueError("pixel_spacing: required (mm) for units='mm'")
        dv, du = _spacing(pixel_spacing)
        p = torch.diag(torch.tensor([1.0 / du, 1.0 / dv, 1.0], dtype=torch.float64)).to(p.device) @ p
    elif units != "pixels":
        raise ValueError(f"units: expected 'pixels' or 'mm', got {units!r}")
    if pixel_centers == "integer":
        p = torch.linalg.inv(torch.as_tensor(_TO_INTEGER_CENTERS, device=p.device)) @ p
    return Camera.from_projection_matrix(p, image_size)


#: Skew (pixels moved across the image) that converters to skew-free models drop as rounding: a
#: float32 camera, or a rotation accurate to 1e-7, leaves K[0, 1] of about f 1e-7 after the RQ split.
SKEW_TOL_PX = 1e-3


def _skew_px(k: torch.Tensor, image_size: tuple[int, int]) -> float:
    """The most a (3, 3) K's skew K[0, 1] moves a pixel of an (H, W) image: |K[0, 1]| * max |y / z|."""
    h, _ = image_size
    rows = max(abs(float(k[1, 2])), abs(h - float(k[1, 2])))
    return abs(float(k[0, 1])) * rows / abs(float(k[1, 1]))


# -------------------------------------------------------------------------------- killeengeo / DeepDRR
def to_deepdrr(camera: Camera) -> dict[str, object]:
    """killeengeo / DeepDRR `CameraProjection` arrays of a camera (any batch shape).

    killeengeo's `index_from_world = index_from_camera2d @ camera2d_from_camera3d @ camera3d_from_world`
    is our P = K [R | t], with pixel centres at +0.5 and the principal point of a centred detector at
    (W/2, H/2) (`CameraIntrinsicTransform.from_sizes`). Only `sensor_size` differs: it is (width, height).

    Returns
    -------
    dict with "intrinsic" (..., 3, 3), "extrinsic" (..., 4, 4) camera3d_from_world (mm),
    "index_from_world" (..., 3, 4), "sensor_size" (W, H), and "sensor_height" / "sensor_width" (H, W).
    Build killeengeo's intrinsic with the size given:
    ``CameraIntrinsicTransform(out["intrinsic"], sensor_height=out["sensor_height"],
    sensor_width=out["sensor_width"])``: without them killeengeo guesses the size from the principal
    point (twice it), which is wrong for any off-centre principal point (a slid detector, a crop).
    """
    camera = _require_camera(camera)
    h, w = camera.image_size
    return {
        "intrinsic": _numpy(camera.intrinsic),
        "extrinsic": _numpy(camera.camera_from_world),
        "index_from_world": _numpy(camera.projection_matrix),
        "sensor_size": (w, h),
        "sensor_height": h,
        "sensor_width": w,
    }


def from_deepdrr(intrinsic: object, extrinsic: object, sensor_size: Sequence[int]) -> Camera:
    """A camera from killeengeo / DeepDRR's intrinsic (index_from_camera2d), extrinsic and sensor size.

    Parameters
    ----------
    intrinsic : (..., 3, 3) float, pixels (centres at +0.5, like ours).
    extrinsic : (..., 4, 4) float, camera3d_from_world, mm.
    sensor_size : (width, height) int -- note the order, the reverse of our `image_size`.
    """
    width, height = check_image_size(sensor_size, "sensor_size")
    e = as_tensor(extrinsic, "extrinsic")
    check_shape(e, "extrinsic", (4, 4), "(camera3d_from_world, a 4x4 rigid transform)")
    check_finite(e, "extrinsic")
    check_rigid(e, "extrinsic")  # named after the caller's argument, not Camera's camera_from_world
    return Camera(as_tensor(intrinsic, "intrinsic"), e, (height, width))


#: Rotation (4x4) from DeepDRR's `MobileCArm` device frame to patient LPS implied by its documented
#: signs ("alpha > 0 is RAO", "beta > 0 is CAU", principal ray +z at alpha = beta = 0, source below):
#: device x -> feet (-z LPS), device y -> patient's left (+x), device z -> anterior (-y, up for a supine
#: patient). Use it (times a translation) as `world_from_device` so that the angles below apply.
DEEPDRR_LPS_FROM_DEVICE = np.array(
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def _angle(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected an angle in degrees, got {value!r}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name}: expected a finite angle in degrees, got {value!r}")
    return float(value)


def to_deepdrr_angles(alpha: float, beta: float) -> tuple[float, float]:
    """DeepDRR `MobileCArm` (alpha, beta) in degrees for DICOM (alpha LAO+, beta cranial+) in degrees.

    DeepDRR rotates its arm by `Rotation.from_euler("xy", [alpha, beta])` (alpha about the device x axis,
    then beta about the fixed y axis), with alpha > 0 toward RAO and beta > 0 toward caudal. DICOM tilts by
    beta first and then turns about the patient's long axis, so the two agree with opposite signs only
    when one angle is 0; in general the principal rays match through `DEEPDRR_LPS_FROM_DEVICE`:
    DeepDRR's alpha = -asin(d_y), beta = atan2(d_x, d_z) of the direction d in the device frame.

    Returns
    -------
    (alpha, beta) degrees, alpha in [-90, 90], beta in (-180, 180].
    """
    a, b = math.radians(_angle(alpha, "alpha")), math.radians(_angle(beta, "beta"))
    lps = np.array([math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b), math.sin(b)])
    x, y, z = DEEPDRR_LPS_FROM_DEVICE[:3, :3].T @ lps
    return -math.degrees(math.asin(max(-1.0, min(1.0, y)))), math.degrees(math.atan2(x, z))


def from_deepdrr_angles(alpha: float, beta: float) -> tuple[float, float]:
    """DICOM (alpha LAO+, beta cranial+) in degrees for DeepDRR `MobileCArm` angles in degrees.

    Inverse of `to_deepdrr_angles`: the principal ray R_y(beta) R_x(alpha) (0, 0, 1) of the device frame,
    mapped to LPS by `DEEPDRR_LPS_FROM_DEVICE`, read back as DICOM angles (alpha in [-180, 180], beta in
    [-90, 90]).
    """
    from .carm import angles_from_direction

    a, b = math.radians(_angle(alpha, "alpha")), math.radians(_angle(beta, "beta"))
    device = np.array([math.cos(a) * math.sin(b), -math.sin(a), math.cos(a) * math.cos(b)])
    return angles_from_direction((DEEPDRR_LPS_FROM_DEVICE[:3, :3] @ device).tolist())


# ------------------------------------------------------------------------------------------- DiffDRR
# DiffDRR (>= 0.4) places the source at its camera origin and the detector centre at (0, 0, sdd): image
# row i runs along camera +x with spacing `delx`, column j along camera +y with spacing `dely`, negated
# when `reverse_x_axis` (the default), both centred on the detector, and the detector is shifted by
# (-x0, -y0) mm. Our camera: x_ours = -y_diffdrr, y_ours = x_diffdrr, z_ours = z_diffdrr.
_OURS_FROM_DIFFDRR = torch.tensor(
    [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)


def to_diffdrr(camera: Camera, *, sdd: float) -> dict[str, object]:
    """DiffDRR `Detector` arguments and pose of an unbatched camera.

    Parameters
    ----------
    camera : Camera, unbatched, without skew.
    sdd : float, mm
        Source-detector distance (K fixes only its ratio to the pixel spacing).

    Returns
    -------
    dict with "sdd", "height", "width", "delx" (row spacing, mm), "dely" (column spacing, mm), "x0", "y0"
    (mm, the detector shift as `Detector` applies it to its target points, `target -= (x0, y0)`),
    "reverse_x_axis" (False only for a mirrored image) and "world_from_camera" (4, 4): DiffDRR's pose
    (camera -> world, column vectors, our world frame): `diffdrr.pose.RigidTransform(matrix[None])`.

    DiffDRR's sign of x0 changed between versions (its pull request #323, "Fix x0 principal offset sign
    flip"; before it the intrinsic matrix it reports shows the negated shift): pass these values to the
    constructor and check one projected point against `camera.project` once for your version.
    """
    camera = _require_camera(camera)
    if camera.batch_shape:
        raise ValueError(f"camera: expected an unbatched Camera, got batch shape {tuple(camera.batch_shape)}")
    sdd = _positive(sdd, "sdd")
    canonical = _canonical(camera)
    k = canonical.intrinsic
    fu, fv = float(k[0, 0]), float(k[1, 1])
    if _skew_px(k, camera.image_size) > SKEW_TOL_PX:
        raise ValueError(f"camera: DiffDRR has no skew, got K[0, 1] = {float(k[0, 1])} (it moves pixels by "
                         f"up to {_skew_px(k, camera.image_size):.3g} px, over {SKEW_TOL_PX:g})")
    h, w = camera.image_size
    reverse = fu > 0
    sigma = -1.0 if reverse else 1.0
    dely, delx = sdd / abs(fu), sdd / fv
    world_from_camera = canonical.world_from_camera @ _OURS_FROM_DIFFDRR
    return {
        "sdd": sdd,
        "height": h,
        "width": w,
        "delx": delx,
        "dely": dely,
        "x0": (float(k[1, 2]) - h / 2.0) * delx,
        "y0": sigma * (float(k[0, 2]) - w / 2.0) * dely,
        "reverse_x_axis": reverse,
        "world_from_camera": _numpy(world_from_camera),
    }


def from_diffdrr(
    *,
    sdd: float,
    height: int,
    width: int,
    delx: float,
    dely: float,
    world_from_camera: object,
    x0: float = 0.0,
    y0: float = 0.0,
    reverse_x_axis: bool = True,
) -> Camera:
    """A camera from DiffDRR `Detector` arguments and its pose (camera -> world, mm).

    Parameters are DiffDRR's: `delx` is the spacing along image rows (its camera x), `dely` along
    columns (its camera y), `x0`, `y0` the detector shift in mm as given to `Detector`, and
    `world_from_camera` the (4, 4) matrix of the pose (`RigidTransform.matrix[0]`, column vectors).
    The world is whatever frame the pose maps to
    (DiffDRR centres and reorients its volumes; bring that frame to ours with `Camera.in_frame`).
    """
    sdd = _positive(sdd, "sdd")
    delx, dely = _positive(delx, "delx"), _positive(dely, "dely")
    h, w = check_image_size((height, width), "(height, width)")
    for name, value in (("x0", x0), ("y0", y0)):
        if not (isinstance(value, numbers.Real) and math.isfinite(float(value))):
            raise ValueError(f"{name}: expected a finite offset in mm, got {value!r}")
    sigma = -1.0 if reverse_x_axis else 1.0
    pose = as_tensor(world_from_camera, "world_from_camera", dtype=torch.float64)
    check_shape(pose, "world_from_camera", (4, 4), "(DiffDRR's pose, camera -> world)")
    check_finite(pose, "world_from_camera")
    check_rigid(pose, "world_from_camera")
    k = torch.tensor([[-sigma * sdd / dely, 0.0, w / 2.0 + sigma * y0 / dely],
                      [0.0, sdd / delx, h / 2.0 + x0 / delx],
                      [0.0, 0.0, 1.0]], dtype=torch.float64)
    camera_from_world = _OURS_FROM_DIFFDRR.to(pose.device) @ invert_rigid(pose)
    return Camera(k.to(pose.device), camera_from_world, (h, w))


# --------------------------------------------------------------------------------------------- ASTRA
def to_astra_vectors(camera: Camera, *, sdd: float, astra_from_world: object | None = None) -> np.ndarray:
    """ASTRA `cone_vec` rows of a camera (any batch shape).

    ASTRA's row: (src, d, u, v), each 3 numbers: the source, the detector centre, the step from pixel
    (0, 0) to (0, 1) (one column) and from (0, 0) to (1, 0) (one row), in the units of its volume
    geometry. Its projection data are indexed [row, angle, column].

    Parameters
    ----------
    camera : Camera
    sdd : float, mm
        Where to put the detector (any positive distance gives the same rays; use the real one so that
        ASTRA's pixel sizes are physical).
    astra_from_world : (4, 4) affine, optional
        World mm -> ASTRA coordinates (for a volume of voxel size s centred at c: (x - c) / s, with
        ASTRA's axis order). Default: identity, i.e. world mm.

    Returns
    -------
    (..., 12) float64.
    """
    camera = _require_camera(camera)
    sdd = _positive(sdd, "sdd")
    t = _frame(astra_from_world, "astra_from_world", rigid=False)
    h, w = camera.image_size
    cam = camera.to(dtype=torch.float64, device="cpu")
    # Rays through pixel (u, v) have camera direction K^-1 (u, v, 1); at depth sdd they hit the detector.
    to_world = cam.rotation.transpose(-1, -2) @ torch.linalg.inv(cam.intrinsic) * sdd
    step_u, step_v, origin = to_world[..., 0], to_world[..., 1], to_world[..., 2]
    source = cam.center
    center = source + origin + (w / 2.0) * step_u + (h / 2.0) * step_v
    a, b = t[:3, :3], t[:3, 3]
    rows = torch.cat([source @ a.T + b, center @ a.T + b, step_u @ a.T, step_v @ a.T], dim=-1)
    return _numpy(rows)


def from_astra_vectors(
    vectors: object, image_size: Sequence[int], *, astra_from_world: object | None = None
) -> Camera:
    """Cameras from ASTRA `cone_vec` rows (see `to_astra_vectors` for the layout).

    Parameters
    ----------
    vectors : (..., 12) float, ASTRA units.
    image_size : (H, W) = (det_row_count, det_col_count).
    astra_from_world : (4, 4) affine, optional; default identity (ASTRA units are world mm).

    Returns
    -------
    Camera with batch shape `vectors.shape[:-1]`, canonical K (K[0, 0] < 0 when ASTRA's u, v, and the
    ray direction form a left-handed frame, i.e. a mirrored image).
    """
    vec = as_tensor(vectors, "vectors", dtype=torch.float64, device="cpu")
    check_shape(vec, "vectors", (12,), "(ASTRA cone_vec rows: src, d, u, v)")
    check_finite(vec, "vectors")
    h, w = check_image_size(image_size)
    t = _frame(astra_from_world, "astra_from_world", rigid=False)
    source, center, step_u, step_v = vec[..., 0:3], vec[..., 3:6], vec[..., 6:9], vec[..., 9:12]
    # A pixel (u, v) lies at center + (u - W/2) step_u + (v - H/2) step_v, so the ray from the source is
    # M (u, v, 1) with M = [step_u | step_v | center - W/2 step_u - H/2 step_v - source]; P = M^-1 [I | -src].
    m = torch.stack([step_u, step_v, center - (w / 2.0) * step_u - (h / 2.0) * step_v - source], dim=-1)
    det = det3(m)
    if not bool((det.abs() > 1e-12 * torch.linalg.matrix_norm(m) ** 3).all()):
        raise ValueError("vectors: expected a source off the detector plane and independent u, v steps")
    m_inv = torch.linalg.inv(m)
    p_astra = torch.cat([m_inv, -(m_inv @ source.unsqueeze(-1))], dim=-1)
    return Camera.from_projection_matrix(p_astra @ t, (h, w))


# --------------------------------------------------------------------------------------------- TIGRE
# TIGRE's local frame (before its angles rotate it): source at (DSO, 0, 0), detector plane x = DSO - DSD,
# pixel (v index i, u index j) centred at y = dU (j - nU/2 + 0.5) + offU, z = dV (nV/2 - 0.5 - i) + offV.
# So our camera axes in that frame are x -> +y, y -> -z, z -> -x.
_TIGRE_LOCAL_FROM_CAMERA = torch.tensor(
    [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64
)


def _zyz_matrix(angles: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) Rz(a) Ry(t) Rz(p) for angles (..., 3) = (a, t, p) radians (TIGRE's eulerZYZ)."""
    a, t, p = angles.unbind(-1)

    def rz(x: torch.Tensor) -> torch.Tensor:
        c, s, o, z = torch.cos(x), torch.sin(x), torch.ones_like(x), torch.zeros_like(x)
        return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*x.shape, 3, 3)

    c, s, o, z = torch.cos(t), torch.sin(t), torch.ones_like(t), torch.zeros_like(t)
    ry = torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).reshape(*t.shape, 3, 3)
    return rz(a) @ ry @ rz(p)


def _zyz_angles(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3) ZYZ angles (a, t, p), radians, of rotations Rz(a) Ry(t) Rz(p); exact near the gimbal lock.

    Near t = 0 only a + p is well determined (from the upper-left block, scaled by 1 + cos t), near
    t = pi only a - p; a itself comes from the third column, whose error the rotation only feels through
    sin t. At the lock itself (sin t = 0) the whole turn goes to a.
    """
    r = rotation
    theta = torch.atan2(torch.hypot(r[..., 0, 2], r[..., 1, 2]), r[..., 2, 2])
    total = torch.atan2(r[..., 1, 0] - r[..., 0, 1], r[..., 0, 0] + r[..., 1, 1])
    diff = torch.atan2(-(r[..., 1, 0] + r[..., 0, 1]), r[..., 1, 1] - r[..., 0, 0])
    alpha = torch.atan2(r[..., 1, 2], r[..., 0, 2])
    psi = torch.where(theta < math.pi / 2, total - alpha, alpha - diff)
    locked = torch.sin(theta) < 1e-14
    alpha = torch.where(locked, torch.where(theta < math.pi / 2, total, diff), alpha)
    psi = torch.where(locked, torch.zeros_like(psi), psi)
    return torch.stack([alpha, theta, psi], dim=-1)


def to_tigre(cameras: Camera, *, pixel_spacing: object, tigre_from_world: object | None = None) -> dict:
    """TIGRE geometry fields (Python layout) for a batch of cameras with one image size.

    TIGRE rotates its source (at (DSO, 0, 0)) and detector (at x = DSO - DSD) by ZYZ angles about the
    origin, shifts the detector in its plane by `offDetector` and the image by `offOrigin`. Any camera
    without skew and with the shared pixel spacing fits: its rotation centre is the foot of the
    perpendicular from the TIGRE origin onto the principal ray, and `offOrigin` puts the image (centred
    at the TIGRE origin) back in place.

    Parameters
    ----------
    cameras : Camera, batch shape (N,) (or unbatched, N = 1), not mirrored, no skew.
    pixel_spacing : float or (dv, du), mm
        The detector's pixel spacing (TIGRE's dDetector, shared by all views); DSD = K[0, 0] * du and
        must equal K[1, 1] * dv.
    tigre_from_world : (4, 4) rigid, optional
        World mm -> TIGRE's frame, whose origin is the centre of the image volume. Default identity.

    Returns
    -------
    dict with "DSD" (N,), "DSO" (N,) mm, "nDetector" (nV, nU) = (H, W), "dDetector" (dV, dU) mm,
    "sDetector" (2,) mm, "offDetector" (N, 2) (v, u) mm, "offOrigin" (N, 3) (z, y, x) mm, "angles"
    (N, 3) radians (ZYZ; TIGRE takes them as the separate `angles` argument of `Ax` and its algorithms),
    "rotDetector" (N, 3) zeros, "COR" (N,) zeros, "mode" "cone". Like every vector field of Python
    TIGRE, offOrigin and nVoxel / sVoxel / dVoxel (set those from your volume) run (z, y, x); TIGRE's
    projections come back as [view, v, u].
    """
    cameras = _require_camera(cameras, "cameras")
    if len(cameras.batch_shape) > 1:
        raise ValueError(f"cameras: expected batch shape (N,), got {tuple(cameras.batch_shape)}")
    dv, du = _spacing(pixel_spacing)
    t = _frame(tigre_from_world, "tigre_from_world", rigid=True)
    cams = cameras.to(dtype=torch.float64, device="cpu")
    cams = _canonical(cams if cams.batch_shape else Camera.stack([cams]))
    k = cams.intrinsic
    h, w = cams.image_size
    if bool((k[:, 0, 0] < 0).any()):
        raise ValueError("cameras: TIGRE cannot represent a mirrored image (flip it back first)")
    skews = [_skew_px(k[i], (h, w)) for i in range(k.shape[0])]
    if max(skews) > SKEW_TOL_PX:
        raise ValueError(f"cameras: TIGRE has no skew, got K[0, 1] moving pixels by up to "
                         f"{max(skews):.3g} px (over {SKEW_TOL_PX:g})")
    dsd = k[:, 0, 0] * du
    if not bool(((k[:, 1, 1] * dv - dsd).abs() <= 1e-6 * dsd).all()):
        raise ValueError(f"pixel_spacing: K[1, 1] * dv = {(k[:, 1, 1] * dv).tolist()} must equal "
                         f"K[0, 0] * du = {dsd.tolist()} (one SDD per view)")
    tigre_from_camera = t @ cams.world_from_camera
    rotation = tigre_from_camera[:, :3, :3] @ _TIGRE_LOCAL_FROM_CAMERA.T
    source = tigre_from_camera[:, :3, 3]
    axis = tigre_from_camera[:, :3, 2]
    dso = -(source * axis).sum(-1)
    if not bool((dso > 0).all()):
        raise ValueError("cameras: the TIGRE origin (volume centre) must lie in front of every source")
    rotation_center = source + dso.unsqueeze(-1) * axis
    off_u = (w / 2.0 - k[:, 0, 2]) * du
    off_v = (k[:, 1, 2] - h / 2.0) * dv
    n = k.shape[0]
    return {
        "DSD": _numpy(dsd),
        "DSO": _numpy(dso),
        "nDetector": np.array([h, w]),
        "dDetector": np.array([dv, du]),
        "sDetector": np.array([h * dv, w * du]),
        "offDetector": _numpy(torch.stack([off_v, off_u], dim=-1)),
        "offOrigin": _numpy(-rotation_center.flip(-1)),  # Python TIGRE orders it (z, y, x)
        "angles": _numpy(_zyz_angles(rotation)),
        "rotDetector": np.zeros((n, 3)),
        "COR": np.zeros(n),
        "mode": "cone",
    }


def _field(geometry: object, name: str, default: object = None) -> object:
    if isinstance(geometry, Mapping):
        value = geometry.get(name, default)
    else:
        value = getattr(geometry, name, default)
    if value is None:
        raise ValueError(f"geometry: missing field {name!r}")
    return value


def from_tigre(geometry: object, *, tigre_from_world: object | None = None) -> Camera:
    """Cameras (batch (N,)) from TIGRE geometry fields (a dict or a `tigre.geometry` object).

    Reads DSD, DSO, nDetector, dDetector and offDetector (Python order (v, u)), offOrigin (z, y, x) and
    angles ((N,) about z, or (N, 3) ZYZ, radians). rotDetector and COR must be absent or zero.
    """
    angles = as_tensor(_field(geometry, "angles"), "angles", dtype=torch.float64, device="cpu")
    if angles.ndim == 1:
        angles = torch.stack([angles, torch.zeros_like(angles), torch.zeros_like(angles)], dim=-1)
    if angles.ndim != 2 or angles.shape[-1] != 3:
        raise ValueError(f"angles: expected shape (N,) or (N, 3), got {tuple(angles.shape)}")
    n = angles.shape[0]

    def per_view(name: str, width: int, default: object = None) -> torch.Tensor:
        value = as_tensor(_field(geometry, name, default), name, dtype=torch.float64, device="cpu")
        shape = (n,) if width == 1 else (n, width)
        try:
            out = value.reshape(-1) if width == 1 and value.numel() == n else value
            out = torch.broadcast_to(out, shape)
        except RuntimeError as error:
            raise ValueError(f"{name}: expected one value per view or one for all, got shape "
                             f"{tuple(value.shape)} for {n} views") from error
        check_finite(out, name)
        return out

    dsd, dso = per_view("DSD", 1), per_view("DSO", 1)
    off_detector = per_view("offDetector", 2, np.zeros(2))
    off_origin = per_view("offOrigin", 3, np.zeros(3)).flip(-1)  # stored (z, y, x) in Python TIGRE
    for name in ("rotDetector", "COR"):
        value = geometry.get(name) if isinstance(geometry, Mapping) else getattr(geometry, name, None)
        if value is not None and bool(np.any(np.asarray(value) != 0)):
            raise ValueError(f"{name}: only zero is supported, got {value!r}")
    h, w = check_image_size(np.asarray(_field(geometry, "nDetector")).reshape(-1).tolist(), "nDetector")
    dv, du = _spacing(np.asarray(_field(geometry, "dDetector")).reshape(-1).tolist(), "dDetector")
    if not bool((dsd > dso).all() and (dso > 0).all()):
        raise ValueError("DSD, DSO: expected 0 < DSO < DSD for every view")
    t = _frame(tigre_from_world, "tigre_from_world", rigid=True)
    rotation = _zyz_matrix(angles)
    tigre_from_camera = torch.zeros(n, 4, 4, dtype=torch.float64)
    tigre_from_camera[:, :3, :3] = rotation @ _TIGRE_LOCAL_FROM_CAMERA
    local_source = torch.stack([dso, torch.zeros_like(dso), torch.zeros_like(dso)], dim=-1)
    tigre_from_camera[:, :3, 3] = (rotation @ local_source.unsqueeze(-1)).squeeze(-1) - off_origin
    tigre_from_camera[:, 3, 3] = 1.0
    k = torch.zeros(n, 3, 3, dtype=torch.float64)
    k[:, 0, 0] = dsd / du
    k[:, 1, 1] = dsd / dv
    k[:, 0, 2] = w / 2.0 - off_detector[:, 1] / du
    k[:, 1, 2] = h / 2.0 + off_detector[:, 0] / dv
    k[:, 2, 2] = 1.0
    return Camera(k, invert_rigid(tigre_from_camera) @ t, (h, w))

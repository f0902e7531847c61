"""C-arm poses in DICOM positioner angles, and device presets.

Convention (docs/conventions.md, DICOM PS3.3 C.8.7.5):

* primary angle alpha: LAO positive / RAO negative, rotation about the patient's long axis, [-180, 180];
* secondary angle beta: cranial positive / caudal negative, [-90, 90];
* the unit vector from the isocentre to the detector centre is (sin a cos b, -cos a cos b, sin b) in LPS:
  at alpha = beta = 0 (AP) the source is posterior and the detector anterior; LAO 90 puts the detector
  on the patient's left;
* camera axes: z = that vector, x = (-cos a, -sin a, 0), y = z x x; source = isocentre - SID z.
"""

from __future__ import annotations

import math
from typing import Annotated

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .camera import Camera, intrinsic_matrix

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


def detector_direction(alpha: float, beta: float) -> tuple[float, float, float]:
    """Unit vector from the isocentre to the detector centre (LPS) for DICOM angles in degrees."""
    a, b = math.radians(alpha), math.radians(beta)
    return (math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b), math.sin(b))


def angles_from_direction(direction: object) -> tuple[float, float]:
    """DICOM (alpha, beta) in degrees of a viewing direction (source -> detector, world LPS).

    Inverse of `detector_direction`; alpha is undefined at beta = ±90 and returned as 0 there.
    """
    d = torch.as_tensor(direction, dtype=torch.float64).reshape(-1)
    if d.numel() != 3 or not bool(torch.isfinite(d).all()) or float(torch.linalg.norm(d)) == 0:
        raise ValueError(f"direction: expected a finite non-zero 3-vector, got {direction!r}")
    d = d / torch.linalg.norm(d)
    beta = math.degrees(math.asin(max(-1.0, min(1.0, float(d[2])))))
    horizontal = math.hypot(float(d[0]), float(d[1]))
    alpha = 0.0 if horizontal < 1e-12 else math.degrees(math.atan2(float(d[0]), -float(d[1])))
    return alpha, beta


class CArmPose(BaseModel):
    """An isocentric C-arm pose and its detector, in DICOM terms.

    Parameters
    ----------
    alpha : float, degrees
        Positioner primary angle, LAO positive / RAO negative, in [-180, 180].
    beta : float, degrees
        Positioner secondary angle, cranial positive / caudal negative, in [-90, 90].
    isocenter : (3,) float, mm, world (LPS)
        The point the C-arm rotates about.
    sid : float, mm
        Source-to-isocentre distance (not DICOM's Distance Source to Patient, which is to the table).
    sdd : float, mm
        Source-to-detector distance, > sid.
    detector_size : (rows, columns) float, mm
        Physical size of the active detector area, in the (H, W) order.
    pixels : (rows, columns) int
        Pixel count, in the (H, W) order of `image_size`.
    detector_offset : (u, v) float, mm
        Where the detector centre sits relative to the foot of the principal ray, along the detector's
        column (u) and row (v) directions; non-zero on devices whose detector slides (Loop-X).

    The model is frozen and validated: use `replace(...)` to derive another pose.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    alpha: Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)] = 0.0
    beta: Annotated[float, Field(ge=-90, le=90, allow_inf_nan=False)] = 0.0
    isocenter: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    sid: Positive
    sdd: Positive
    detector_size: tuple[Positive, Positive]
    pixels: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    detector_offset: tuple[Finite, Finite] = (0.0, 0.0)

    @model_validator(mode="after")
    def _source_inside_detector(self) -> CArmPose:
        if self.sid >= self.sdd:
            raise ValueError(f"sid: expected a source-isocentre distance below sdd = {self.sdd} mm, "
                             f"got {self.sid}")
        return self

    def replace(self, **changes: object) -> CArmPose:
        """A validated copy with some fields changed, e.g. `pose.replace(alpha=30, isocenter=(0, 0, 100))`."""
        return type(self).model_validate({**self.model_dump(), **changes})

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return self.pixels

    @property
    def pixel_spacing(self) -> tuple[float, float]:
        """(row spacing dv, column spacing du), mm per pixel."""
        return (self.detector_size[0] / self.pixels[0], self.detector_size[1] / self.pixels[1])

    @property
    def magnification(self) -> float:
        """SDD / SID: the magnification of an object at the isocentre."""
        return self.sdd / self.sid

    @property
    def direction(self) -> tuple[float, float, float]:
        """Unit vector isocentre -> detector centre (LPS); the camera's +z."""
        return detector_direction(self.alpha, self.beta)

    def binned(self, factor: int) -> CArmPose:
        """The same pose with the detector read out `factor` x `factor` binned (fewer, larger pixels)."""
        if not isinstance(factor, int) or isinstance(factor, bool) or factor < 1:
            raise ValueError(f"factor: expected a positive integer binning factor, got {factor!r}")
        if self.pixels[0] % factor or self.pixels[1] % factor:
            raise ValueError(f"factor: {factor} does not divide the pixel count {self.pixels}")
        return self.replace(pixels=(self.pixels[0] // factor, self.pixels[1] // factor))

    def camera(
        self, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> Camera:
        """The pinhole camera of this pose (world = LPS, mm; image as seen from the source).

        Its principal ray runs from the source through the isocentre; K has focal lengths SDD / spacing
        and the principal point (W/2, H/2) shifted by `-detector_offset / spacing`.
        """
        a = math.radians(self.alpha)
        z = torch.tensor(self.direction, dtype=torch.float64)
        x = torch.tensor([-math.cos(a), -math.sin(a), 0.0], dtype=torch.float64)
        y = torch.linalg.cross(z, x)
        rotation = torch.stack([x, y, z])
        source = torch.tensor(self.isocenter, dtype=torch.float64) - self.sid * z
        camera_from_world = torch.eye(4, dtype=torch.float64)
        camera_from_world[:3, :3] = rotation
        camera_from_world[:3, 3] = -rotation @ source
        dv, du = self.pixel_spacing
        h, w = self.pixels
        principal_point = (w / 2.0 - self.detector_offset[0] / du, h / 2.0 - self.detector_offset[1] / dv)
        k = intrinsic_matrix(self.sdd, (dv, du), (h, w), principal_point)
        return Camera(k, camera_from_world, (h, w)).to(device=device, dtype=dtype)

    @classmethod
    def from_camera(
        cls,
        camera: Camera,
        *,
        sid: float,
        detector_size: tuple[float, float] | None = None,
        sdd: float | None = None,
    ) -> CArmPose:
        """The C-arm pose of an unbatched camera, up to the in-plane rotation of the detector.

        The pose keeps the source, the principal axis, the focal lengths and the principal point; a
        camera rolled about its principal axis (or with skew) has no exact pose: when that matters,
        compare the projection matrix of `pose.camera()` with the camera's.

        Parameters
        ----------
        camera : Camera, unbatched, with a non-mirrored K.
        sid : float, mm
            Source-isocentre distance: the isocentre is placed `sid` along the principal axis.
        detector_size : (rows, columns) mm, optional
            Physical detector size; the SDD is then K[0, 0] times the column spacing.
        sdd : float, mm, optional
            Source-detector distance, instead of `detector_size`; the spacing is then SDD / focal length.
            K alone fixes only their ratio, so exactly one of the two must be given.
        """
        if not isinstance(camera, Camera) or camera.batch_shape:
            raise TypeError("camera: expected one unbatched Camera")
        if (detector_size is None) == (sdd is None):
            raise ValueError("detector_size, sdd: expected exactly one of the physical detector size (mm) "
                             "or the source-detector distance (mm)")
        k = camera.intrinsic.to(torch.float64)
        fu, fv = float(k[0, 0]), float(k[1, 1])
        if fu <= 0 or fv <= 0:
            raise ValueError("camera: expected a non-mirrored intrinsic (flip the image back first)")
        h, w = camera.image_size
        if detector_size is None:
            du, dv = sdd / fu, sdd / fv
            detector_size = (dv * h, du * w)
        else:
            dv, du = detector_size[0] / h, detector_size[1] / w
            sdd = fu * du
            if not math.isclose(fv * dv, sdd, rel_tol=1e-6):
                # One source-detector distance: K's aspect must be the detector's.
                raise ValueError(f"detector_size: {tuple(detector_size)} mm gives K[0, 0] du = {sdd:.6g} mm "
                                 f"but K[1, 1] dv = {fv * dv:.6g} mm: K's aspect is not this detector's")
        alpha, beta = angles_from_direction(camera.principal_axis)
        axis64 = camera.principal_axis.to(torch.float64)
        if math.hypot(float(axis64[0]), float(axis64[1])) < 1e-9:
            # Straight up or down (beta = ±90): the direction holds no alpha, the detector's x axis does
            # (`camera`: x = (-cos alpha, -sin alpha, 0)).
            x = camera.camera_from_world.to(torch.float64)[0, :3]
            alpha = math.degrees(math.atan2(-float(x[1]), -float(x[0])))
        axis = camera.principal_axis.to(torch.float64)
        isocenter = camera.center.to(torch.float64) + sid * axis
        offset = ((w / 2.0 - float(k[0, 2])) * du, (h / 2.0 - float(k[1, 2])) * dv)
        return cls(alpha=alpha, beta=beta, isocenter=tuple(isocenter.tolist()), sid=sid, sdd=sdd,
                   detector_size=detector_size, pixels=(h, w), detector_offset=offset)


#: Siemens Cios Spin-like mobile C-arm at AP: SDD 1020 mm, source-isocentre 530 mm, 1536 x 1536 pixels
#: at 0.194 mm (the defaults of DeepDRR's `MobileCArm`, Killeen et al., and of the DeepFluoro dataset,
#: Grupp et al. 2020).
MOBILE_CARM = CArmPose(sid=530.0, sdd=1020.0, detector_size=(1536 * 0.194, 1536 * 0.194), pixels=(1536, 1536))

#: Brainlab Loop-X at AP, native read-out: 43.2 cm flat panel, 2880 x 2880 pixels at 0.15 mm,
#: source-detector 1247.36 mm and source-isocentre 747.09 mm when fully separated (Brainlab Loop-X
#: technical data; the digital-twin paper, Killeen et al.). The paper's images are 2x binned at 0.3 mm:
#: `LOOP_X.binned(2)`. Source and detector move independently: set `detector_offset` for a slid panel.
LOOP_X = CArmPose(sid=747.09, sdd=1247.36, detector_size=(432.0, 432.0), pixels=(2880, 2880))

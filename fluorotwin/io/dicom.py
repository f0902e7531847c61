"""DICOM X-ray images -> `View`s (the `io` extra: pydicom).

Two geometry encodings are read, chosen by the file itself:

* **Standard positioner attributes** (XA, XRF, Enhanced XA, DX; PS3.3 C.8.7.5): the positioner angles, the
  source-detector distance and the imager pixel spacing make a `CArmPose` around an isocentre the caller
  places (`sid`, `isocenter`).
* **medPhoton ImagingRing / Brainlab Loop-X** private group 30BB: the file holds a complete camera in the
  patient frame (LPS mm) of its Frame of Reference, twice: a 4x4 projection matrix in detector millimetres
  (30BB,xx73) and the source, detector origin and detector axes (30BB,xx80-xx83) in the device frame
  (x, y, z)_device = (-x, -z, -y)_patient. The reader builds the camera from the matrix and refuses the
  file when the two encodings disagree by more than `LOOPX_TOLERANCE_PX` anywhere on the image.

Finding the private elements: the elements belong to the block of the private creator
"Navigation Registration 1.0" (at (30BB,0020) in the device's files, so the block is (30BB,20xx)); they
are found through that creator wherever it sits, as pydicom's ``Dataset.private_block`` does. When no
creator slot of group 30BB holds that name, the raw tags (30BB,20xx) are read only if the slot
(30BB,0020) is empty and the Manufacturer (0008,0070) is "medPhoton" (anonymizers sometimes drop private
creators); a slot that names another creator owns its block, and the file is then not read as Loop-X.
Values stored with VR UN (as the device stores them) are parsed here: numbers as little-endian float64
arrays, text as ASCII; numeric VRs (FD, FL, DS) and text VRs are accepted too.

`write_loopx_dicom` writes a synthetic Loop-X file from any camera (tests and demos: the image is
synthetic and the navigation-registration matrices are not written).
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._checks import clip_text
from ..geometry.camera import Camera
from ..geometry.carm import CArmPose
from ..views import View

LOOPX_GROUP = 0x30BB
LOOPX_CREATOR = "Navigation Registration 1.0"
# The other two creators the device writes in group 30BB (their blocks hold nothing this reader needs).
LOOPX_OTHER_CREATORS = {0x0010: "medPhoton 1.0", 0x0011: "medPhoton 2.1"}
LOOPX_TOLERANCE_PX = 0.5

# Element offsets inside the creator's block -> (name, number of float64).
_LOOPX_GEOMETRY = {
    0x73: ("projection matrix", 16),
    0x80: ("source position", 3),
    0x81: ("detector origin", 3),
    0x82: ("detector column direction", 3),
    0x83: ("detector row direction", 3),
}
# Element offsets -> (metadata key, allowed values or None for a number, or "text").
_LOOPX_DESCRIPTIVE: dict[int, tuple[str, object]] = {
    0x70: ("loopx_view_label", "text"),
    0x84: ("loopx_source_angle", None),
    0x85: ("loopx_source_direction", ("CW", "CCW")),
    0x86: ("loopx_detector_angle", None),
    0x87: ("loopx_detector_direction", ("CW", "CCW")),
    0x88: ("loopx_gantry_tilt", None),
    0x89: ("loopx_gantry_tilt_direction", ("FW", "BW")),
}
# patient (LPS) <- device: (x, y, z)_device = (-x, -z, -y)_patient; the matrix is its own inverse.
PATIENT_FROM_DEVICE = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])

_REQUIRED_DICOM = {
    "Rows": "(0028,0010)",
    "Columns": "(0028,0011)",
    "PositionerPrimaryAngle": "(0018,1510)",
    "PositionerSecondaryAngle": "(0018,1511)",
    "DistanceSourceToDetector": "(0018,1110)",
    "ImagerPixelSpacing": "(0018,1164)",
}
_TAGS = {
    **_REQUIRED_DICOM,
    "DistanceSourceToIsocenter": "(0018,9402)",
    "PositionerPrimaryAngleIncrement": "(0018,1520)",
    "PositionerSecondaryAngleIncrement": "(0018,1521)",
    "FieldOfViewRotation": "(0018,7032)",
    "FieldOfViewHorizontalFlip": "(0018,7034)",
    "AcquisitionTime": "(0008,0032)",
    "AcquisitionDate": "(0008,0022)",
    "PatientOrientation": "(0020,0020)",
    "AcquisitionDateTime": "(0008,002A)",
    "FrameAcquisitionDateTime": "(0018,9074)",
    "FrameTime": "(0018,1063)",
    "FrameTimeVector": "(0018,1065)",
    "NumberOfFrames": "(0028,0008)",
    "PixelData": "(7FE0,0010)",
    "FrameOfReferenceUID": "(0020,0052)",
}


def _tag(offset: int, block: int) -> str:
    return f"(30BB,{block:02X}{offset:02X})"


def _pydicom() -> Any:
    try:
        import pydicom
    except ImportError as error:
        raise ImportError("reading and writing DICOM needs pydicom: pip install fluorotwin[io]") from error
    return pydicom


def _read(source: str | Path | Any, *, stop_before_pixels: bool = False) -> tuple[Any, str]:
    """(dataset, name for messages) of a path or a pydicom Dataset."""
    pydicom = _pydicom()
    if isinstance(source, pydicom.Dataset):
        return source, str(getattr(source, "filename", None) or "dataset")
    if not isinstance(source, str | Path):
        raise TypeError(f"source: expected a path or a pydicom Dataset, got {type(source).__name__}")
    where = str(source)
    if not Path(source).is_file():
        raise FileNotFoundError(f"source: no such file {where!r}")
    try:
        return pydicom.dcmread(where, stop_before_pixels=stop_before_pixels), where
    except (pydicom.errors.InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError) as error:
        raise ValueError(f"{where}: not a readable DICOM file ({type(error).__name__}: {error})") from error


# ---------------------------------------------------------------------------------------------- attributes
def _find_attribute(dataset: Any, keyword: str, frame: int = 0) -> Any:
    """The value of `keyword` for `frame`: top level, else the frame's own item of the Per-frame
    Functional Groups (Enhanced XA, where each frame has its own angles), else the Shared Functional
    Groups or any other sequence; never another frame's item."""
    if keyword in dataset:
        return dataset.data_element(keyword).value
    per_frame = dataset.get("PerFrameFunctionalGroupsSequence") or []
    scopes = [per_frame[frame]] if frame < len(per_frame) else []
    scopes += [element for element in dataset if element.keyword != "PerFrameFunctionalGroupsSequence"
               and element.VR == "SQ"]
    for scope in scopes:
        items = scope.value if hasattr(scope, "VR") else [scope]
        for item in items:
            for element in item.iterall():
                if element.keyword == keyword:
                    return element.value
    return None


def _empty(value: Any) -> bool:
    return value is None or (isinstance(value, str | bytes) and not value.strip())


def _numbers(value: Any, keyword: str, where: str, count: int | None = None) -> list[float]:
    """Finite floats of a (multi-valued) attribute, or a ValueError naming the file and the tag."""
    items = list(value) if isinstance(value, Sequence) and not isinstance(value, str | bytes) else [value]
    try:
        numbers = [float(x) for x in items]
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: {keyword} {_TAGS.get(keyword, '')}: expected numbers, got "
                         f"{str(value)[:200]!r}") from error
    if (count is not None and len(numbers) != count) or not all(math.isfinite(x) for x in numbers):
        expected = f"{count} finite number(s)" if count is not None else "finite numbers"
        raise ValueError(f"{where}: {keyword} {_TAGS.get(keyword, '')}: expected {expected}, got "
                         f"{str(value)[:200]!r}")
    return numbers


def _number(dataset: Any, keyword: str, where: str, frame: int = 0) -> float | None:
    value = _find_attribute(dataset, keyword, frame)
    return None if _empty(value) else _numbers(value, keyword, where, 1)[0]


def _seconds_of_day(value: Any, where: str, keyword: str = "AcquisitionTime") -> float | None:
    """DICOM TM 'HH[MM[SS[.FFFFFF]]]' (PS3.5 6.2: the trailing components may be left out) -> seconds since
    midnight (None when absent, a ValueError naming `keyword` when malformed)."""
    text = str(value or "").strip()
    if not text:
        return None
    digits, _, fraction = text.partition(".")
    tag = _TAGS.get(keyword, "")
    try:
        if len(digits) not in (2, 4, 6) or not digits.isdigit() or (fraction and (
                len(digits) != 6 or not fraction.isdigit() or len(fraction) > 6)):
            raise ValueError(text)
        hours, minutes = int(digits[:2]), int(digits[2:4] or 0)
        seconds = float(digits[4:] + ("." + fraction if fraction else "")) if len(digits) == 6 else 0.0
    except ValueError as error:
        raise ValueError(f"{where}: {keyword} {tag}: expected HH, HHMM or HHMMSS.FFFFFF, got "
                         f"{text[:200]!r}") from error
    if hours > 23 or minutes > 59 or not 0 <= seconds < 61:
        raise ValueError(f"{where}: {keyword} {tag}: out of range, got {text!r}")
    return 3600.0 * hours + 60.0 * minutes + seconds


#: An image's acquisition: (day, None when undated; seconds of the day, the frame's offset included).
_Acquired = tuple[datetime.date | None, float]


def _calendar_date(text: str) -> datetime.date | None:
    """The day of DICOM DA 'YYYYMMDD' (PS3.5 6.2), None when `text` is not a valid one."""
    if len(text) != 8 or not text.isdigit():
        return None
    try:
        return datetime.date(int(text[:4]), int(text[4:6]), int(text[6:]))
    except ValueError:  # month 13, February 30, ...
        return None


def _acquired(dataset: Any, where: str, frame: int = 0) -> _Acquired | None:
    """(day or None, seconds of the day) of `frame` of an image: Acquisition Date and Time
    (0008,0022 and 0008,0032), else Acquisition DateTime (0008,002A), each plus the frame's offset
    (`_frame_offset`); else the frame's own Frame Acquisition DateTime (0018,9074, Enhanced XA). None
    when none is there. A DT's time zone offset is not applied: the images of one session share it. A
    malformed value is refused naming the attribute it was read from."""
    time = _seconds_of_day(getattr(dataset, "AcquisitionTime", None), where)
    if time is not None:
        date = str(getattr(dataset, "AcquisitionDate", "") or "").strip()
        day = _calendar_date(date)
        if date and day is None:
            raise ValueError(f"{where}: AcquisitionDate {_TAGS['AcquisitionDate']}: expected YYYYMMDD, got "
                             f"{date[:200]!r}")
        return day, time + _frame_offset(dataset, frame, where)
    for keyword in ("AcquisitionDateTime", "FrameAcquisitionDateTime"):
        value = str(_find_attribute(dataset, keyword, frame) or "").strip()
        if value:
            stamp = value.split("+")[0].split("-")[0]
            day = _calendar_date(stamp[:8])
            if len(stamp) < 10 or day is None:
                raise ValueError(f"{where}: {keyword} {_TAGS[keyword]}: expected "
                                 f"YYYYMMDDHH[MM[SS[.FFFFFF]]] (a valid date), got {value[:200]!r}")
            seconds = _seconds_of_day(stamp[8:], where, keyword)
            offset = _frame_offset(dataset, frame, where) if keyword == "AcquisitionDateTime" else 0.0
            return day, seconds + offset
    return None


def _timestamp(acquired: _Acquired | None) -> float | None:
    """A view's timestamp from `_acquired`: seconds since 1970-01-01 (naive) with a date, else seconds
    of the day."""
    if acquired is None:
        return None
    day, seconds = acquired
    return seconds if day is None else (day - datetime.date(1970, 1, 1)).days * 86400.0 + seconds


def _frame_offset(dataset: Any, frame: int, where: str) -> float:
    """Seconds from the acquisition time to `frame` of a cine file (PS3.3 C.7.6.5.1.2): the Frame Time
    Vector's running sum, else Frame Time times the index, else 0."""
    if frame == 0:
        return 0.0
    vector = dataset.get("FrameTimeVector")
    if not _empty(vector):
        steps = _numbers(vector, "FrameTimeVector", where)
        if len(steps) <= frame:
            raise ValueError(f"{where}: FrameTimeVector (0018,1065): expected a value per frame, got "
                             f"{len(steps)} for frame {frame}")
        return sum(steps[: frame + 1]) / 1000.0
    step = _number(dataset, "FrameTime", where)
    return 0.0 if step is None else frame * step / 1000.0


def _increment(dataset: Any, keyword: str, frame: int, frames: int, where: str) -> float:
    """The per-frame angle increment of a cine file (0 when the attribute is absent; a ValueError when it
    holds fewer values than the file has frames: a later frame's angle would be a guess)."""
    increments = _find_attribute(dataset, keyword)
    if _empty(increments):
        return 0.0
    steps = _numbers(increments, keyword, where)
    if len(steps) < frames:
        raise ValueError(f"{where}: {keyword} {_TAGS.get(keyword, '')}: expected a value per frame "
                         f"({frames}), got {len(steps)}")
    return steps[frame]


def _frames(dataset: Any, where: str) -> int:
    value = dataset.get("NumberOfFrames")
    if _empty(value):
        return 1
    frames = _numbers(value, "NumberOfFrames", where, 1)[0]
    if frames < 1 or frames != int(frames):
        raise ValueError(f"{where}: NumberOfFrames (0028,0008): expected a positive integer, got {value!r}")
    return int(frames)


def _image(dataset: Any, frame: int, frames: int, image_size: tuple[int, int], dtype: torch.dtype,
           where: str) -> torch.Tensor:
    if "PixelData" not in dataset:
        raise ValueError(f"{where}: PixelData (7FE0,0010): missing")
    try:
        pixels = np.asarray(dataset.pixel_array)
    except (AttributeError, ValueError, TypeError, RuntimeError, NotImplementedError) as error:
        raise ValueError(f"{where}: PixelData (7FE0,0010): cannot decode ({type(error).__name__}: "
                         f"{error})") from error
    values = np.array(pixels[frame] if frames > 1 else pixels, dtype=np.float64)
    if not dtype.is_floating_point and values.size:
        # A cast to a narrower integer type wraps silently (40000 -> -25536 in int16): refuse it instead.
        info = torch.iinfo(dtype)
        if values.min() < info.min or values.max() > info.max:
            raise ValueError(f"dtype: {dtype} cannot hold the pixel values of {where} (range "
                             f"{values.min():g}..{values.max():g}); use a float dtype or a wider integer one")
    image = torch.from_numpy(values).to(dtype)
    if dtype in (torch.float16, torch.bfloat16) and values.size:
        # Half precision rounds stored values above 2048 (float16) or 256 (bfloat16) and turns those above
        # 65504 into inf (float16): refuse a cast that changes a pixel.
        changed = int((image.double().numpy() != values).sum())
        if changed:
            raise ValueError(f"dtype: {dtype} cannot hold the pixel values of {where} exactly ({changed} "
                             f"of {values.size} change; range {values.min():g}..{values.max():g}); use "
                             "torch.float32")
    if tuple(image.shape) != image_size:
        raise ValueError(f"{where}: PixelData (7FE0,0010): a frame of shape {tuple(image.shape)} does not "
                         f"match Rows x Columns {image_size}")
    return image


def _common_metadata(dataset: Any, frame: int) -> dict[str, Any]:
    uid = str(getattr(dataset, "SOPInstanceUID", "")) or None
    return {
        "source": "dicom",
        "sop_instance_uid": uid,
        "series_instance_uid": str(getattr(dataset, "SeriesInstanceUID", "")) or None,
        "frame_of_reference_uid": str(getattr(dataset, "FrameOfReferenceUID", "")) or None,
        "modality": str(getattr(dataset, "Modality", "")),
        "manufacturer": str(getattr(dataset, "Manufacturer", "")),
        "photometric_interpretation": str(getattr(dataset, "PhotometricInterpretation", "")),
        "frame": frame,
    }


# ---------------------------------------------------------------------------------------------- Loop-X
def _loopx_block(dataset: Any) -> int | None:
    """The block byte of the Loop-X geometry elements (0x20 for (30BB,20xx)), None when not a Loop-X file."""
    try:
        return dataset.private_block(LOOPX_GROUP, LOOPX_CREATOR).block_start >> 8
    except KeyError:
        pass
    manufacturer = str(getattr(dataset, "Manufacturer", "")).strip().lower()
    creator_slot = (LOOPX_GROUP << 16) | 0x0020
    if manufacturer == "medphoton" and creator_slot not in dataset:
        return 0x20 if any(int(e.tag.group) == LOOPX_GROUP and int(e.tag.element) >> 8 == 0x20
                           for e in dataset) else None
    return None


def _private_bytes(element: Any) -> bytes | None:
    value = element.value
    return bytes(value) if isinstance(value, bytes | bytearray | memoryview) else None


def _private_floats(dataset: Any, block: int, offset: int, where: str) -> np.ndarray:
    name, count = _LOOPX_GEOMETRY[offset]
    tag = _tag(offset, block)
    key = (LOOPX_GROUP << 16) | (block << 8) | offset
    if key not in dataset:
        raise ValueError(f"{where}: {tag} ({name}, Loop-X): missing")
    element = dataset[key]
    raw = _private_bytes(element)
    if raw is not None:
        if len(raw) != 8 * count:
            raise ValueError(f"{where}: {tag} ({name}, Loop-X): expected {count} little-endian float64 "
                             f"({8 * count} bytes), got {len(raw)} bytes")
        values = np.frombuffer(raw, dtype="<f8").astype(np.float64)
    else:
        values = np.asarray(_numbers(element.value, name, where), dtype=np.float64)
        if values.size != count:
            raise ValueError(f"{where}: {tag} ({name}, Loop-X): expected {count} numbers, got {values.size}")
    if not np.isfinite(values).all():
        raise ValueError(f"{where}: {tag} ({name}, Loop-X): expected finite numbers, got {values.tolist()}")
    return values


def _private_text(dataset: Any, block: int, offset: int, where: str) -> str | None:
    key = (LOOPX_GROUP << 16) | (block << 8) | offset
    if key not in dataset:
        return None
    raw = _private_bytes(dataset[key])
    if raw is None:
        return str(dataset[key].value).strip()
    try:
        return raw.decode("ascii").strip(" \x00")
    except UnicodeDecodeError as error:
        name = _LOOPX_DESCRIPTIVE[offset][0]
        raise ValueError(f"{where}: {_tag(offset, block)} ({name}, Loop-X): expected ASCII text, got "
                         f"{raw[:100]!r}") from error


def _loopx_descriptive(dataset: Any, block: int, where: str) -> dict[str, Any]:
    metadata: dict[str, Any] = {}
    for offset, (key, allowed) in _LOOPX_DESCRIPTIVE.items():
        text = _private_text(dataset, block, offset, where)
        if text is None or allowed == "text":
            metadata[key] = text
        elif allowed is None:
            try:
                number = float(text)
            except ValueError:
                number = math.nan
            if not math.isfinite(number):
                raise ValueError(f"{where}: {_tag(offset, block)} ({key}, Loop-X): expected a number of "
                                 f"degrees in ASCII, got {text[:200]!r}")
            metadata[key] = number
        elif text.upper() not in allowed:
            raise ValueError(f"{where}: {_tag(offset, block)} ({key}, Loop-X): expected one of "
                             f"{' or '.join(allowed)}, got {text[:200]!r}")
        else:
            metadata[key] = text.upper()
    return metadata


def _camera_from_vectors(source: np.ndarray, origin: np.ndarray, column: np.ndarray, row: np.ndarray,
                         spacing: tuple[float, float], image_size: tuple[int, int]) -> Camera:
    """The camera of a source and a detector plane, all in patient mm: pixel (u, v) is the detector point
    origin + u du column + v dv row, so X - source = s A (u, v, 1) with A = [du col, dv row, origin - source]
    and P = A^-1 [I | -source] (w = 1 on the detector, > 0 in front of the source)."""
    dv, du = spacing
    a = np.stack([du * column, dv * row, origin - source], axis=1)
    p = np.linalg.solve(a, np.concatenate([np.eye(3), -source[:, None]], axis=1))
    return Camera.from_projection_matrix(torch.from_numpy(p), image_size)


def _disagreement(matrix_camera: Camera, vector_camera: Camera, sdd: float) -> float:
    """Largest pixel distance between the two cameras' projections of points a quarter, half and three
    quarters of the way from the source to the detector, on the rays of the image's corners, edge middles
    and centre (NaN, a point behind the matrix camera's source, counts as infinite)."""
    h, w = vector_camera.image_size
    u, v = torch.meshgrid(torch.tensor([0.0, w / 2, w], dtype=torch.float64),
                          torch.tensor([0.0, h / 2, h], dtype=torch.float64), indexing="ij")
    uv = torch.stack([u.reshape(-1), v.reshape(-1)], -1)
    points = torch.cat([vector_camera.unproject(uv, fraction * sdd) for fraction in (0.25, 0.5, 0.75)])
    error = torch.linalg.norm(matrix_camera.project(points)[0] - vector_camera.project(points)[0], dim=-1)
    return float(error.max()) if bool(torch.isfinite(error).all()) else math.inf


def _size_and_spacing(dataset: Any, where: str) -> tuple[int, int, float, float]:
    values = {k: _find_attribute(dataset, k) for k in ("Rows", "Columns", "ImagerPixelSpacing")}
    missing = [f"{k} {_TAGS[k]}" for k, v in values.items() if _empty(v)]
    if missing:
        raise ValueError(f"{where}: cannot build the X-ray geometry, missing {', '.join(missing)}")
    rows = _numbers(values["Rows"], "Rows", where, 1)[0]
    columns = _numbers(values["Columns"], "Columns", where, 1)[0]
    dv, du = _numbers(values["ImagerPixelSpacing"], "ImagerPixelSpacing", where, 2)
    if dv <= 0 or du <= 0:
        raise ValueError(f"{where}: ImagerPixelSpacing (0018,1164): expected two positive spacings (mm), "
                         f"got {[dv, du]}")
    for keyword, value in (("Rows", rows), ("Columns", columns)):
        if value < 1 or value != int(value):
            raise ValueError(f"{where}: {keyword} {_TAGS[keyword]}: expected a positive integer, got {value}")
    return int(rows), int(columns), dv, du


def _loopx_view(dataset: Any, where: str, block: int, view_id: str | int | None, dtype: torch.dtype,
                acquired: _Acquired | None) -> View:
    from ..geometry.interop import from_projection

    frames = _frames(dataset, where)
    if frames > 1:
        raise ValueError(f"{where}: NumberOfFrames (0028,0008): {frames} frames, but a Loop-X file holds one "
                         f"projection matrix {_tag(0x73, block)}; refusing to give every frame that camera")
    rows, columns, dv, du = _size_and_spacing(dataset, where)
    tag73, tags80 = _tag(0x73, block), f"{_tag(0x80, block)}-{_tag(0x83, block)}"
    projection = _private_floats(dataset, block, 0x73, where).reshape(4, 4)
    try:
        camera = from_projection(projection, (rows, columns), units="mm", pixel_spacing=(dv, du))
    except ValueError as error:
        raise ValueError(f"{where}: {tag73} (projection matrix, Loop-X): {error}") from error
    source, origin, column, row = (PATIENT_FROM_DEVICE @ _private_floats(dataset, block, offset, where)
                                   for offset in (0x80, 0x81, 0x82, 0x83))
    for offset, axis in ((0x82, column), (0x83, row)):
        if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-3:
            raise ValueError(f"{where}: {_tag(offset, block)} ({_LOOPX_GEOMETRY[offset][0]}, Loop-X): "
                             f"expected a unit vector, got {axis.tolist()} "
                             f"(norm {float(np.linalg.norm(axis)):.6g})")
    if abs(float(column @ row)) > 1e-3:
        raise ValueError(f"{where}: {_tag(0x82, block)} and {_tag(0x83, block)} (detector column and row "
                         f"directions, Loop-X): expected perpendicular unit vectors, got a cosine of "
                         f"{float(column @ row):.6g}")
    sdd = abs(float((origin - source) @ np.cross(column, row)))
    if not sdd > 0:
        raise ValueError(f"{where}: {_tag(0x80, block)} and {_tag(0x81, block)} (source position, detector "
                         "origin, Loop-X): the source lies in the detector plane")
    try:
        reference = _camera_from_vectors(source, origin, column, row, (dv, du), (rows, columns))
    except ValueError as error:
        raise ValueError(f"{where}: {tags80} (source and detector vectors, Loop-X): {error}") from error
    gap = _disagreement(camera, reference, sdd)
    if not gap <= LOOPX_TOLERANCE_PX:
        detail = (f"up to {gap:.3g} px apart" if math.isfinite(gap) else
                  "points in front of one source are behind the other (a sign or direction error)")
        raise ValueError(f"{where}: the projection matrix {tag73} and the source and detector vectors "
                         f"{tags80} (Loop-X) describe different cameras: {detail} on the image, more than "
                         f"the "
                         f"{LOOPX_TOLERANCE_PX} px allowed; refusing rather than choosing one")
    image = _image(dataset, 0, 1, camera.image_size, dtype, where)
    uid = str(getattr(dataset, "SOPInstanceUID", "")) or None
    principal = camera.principal_point.tolist()
    metadata = {
        **_common_metadata(dataset, 0),
        "geometry": "loopx",
        "private_block": f"(30BB,{block:02X}xx)",
        "imager_pixel_spacing": [dv, du],
        "distance_source_to_detector": sdd,
        "principal_point": principal,
        "mirrored": bool(camera.intrinsic[0, 0] * camera.intrinsic[1, 1] < 0),
        "loopx_encodings_gap_px": gap,
        **_loopx_descriptive(dataset, block, where),
    }
    timestamp = _timestamp(acquired if acquired is not None else _acquired(dataset, where))
    return View(image, camera, timestamp, uid if view_id is None else view_id, None, metadata)


# ---------------------------------------------------------------------------------------------- readers
def view_from_dicom(
    source: str | Path | Any,
    *,
    sid: float | None = None,
    isocenter: Sequence[float] = (0.0, 0.0, 0.0),
    frame: int = 0,
    view_id: str | int | None = None,
    dtype: torch.dtype = torch.float32,
) -> View:
    """A `View` from a DICOM X-ray image: a Loop-X file's own camera, or the standard positioner geometry.

    **medPhoton ImagingRing / Brainlab Loop-X** files (found by their private creator, see the module
    docstring) need no argument: the camera is the 4x4 projection matrix (30BB,xx73) (rows 0, 1 and 3, a
    3x4 from patient LPS mm to detector mm, divided by the Imager Pixel Spacing (0018,1164) for pixels,
    RQ-decomposed by `Camera.from_projection_matrix`), checked against the source, detector origin and
    detector axes (30BB,xx80-xx83): the file is refused when the two disagree by more than
    `LOOPX_TOLERANCE_PX` on the image. The per-image source-detector distance, the off-centre principal
    point and the mirrored image (K[0, 0] < 0, the camera's own convention; pixels are kept as stored)
    are all in the camera. The world frame is the file's patient frame, so `sid` and `isocenter` are not
    used. ``pose`` is None: source and detector move independently, so no `CArmPose` reproduces the
    camera. ``metadata`` holds the device's source and detector angles (30BB,xx84/xx86, degrees as
    written, with their directions xx85/xx87 "CW"/"CCW"), the gantry tilt (xx88, with xx89 "FW"/"BW") and
    the view label (xx70), each None when absent; a malformed one is refused. Multi-frame Loop-X files are
    refused (one matrix cannot be every frame's camera).

    **Standard files** (XA, XRF, Enhanced XA, DX; DICOM PS3.3 C.8.7.5): Positioner Primary Angle
    (0018,1510, LAO +) and Secondary Angle (0018,1511, cranial +), Distance Source to Detector
    (0018,1110), Imager Pixel Spacing (0018,1164, row then column spacing at the detector), Rows and
    Columns, and the display's Field of View Rotation (0018,7032) and Horizontal Flip (0018,7034), which
    become camera rotations/mirrors (never silent image edits). The source-to-isocentre distance comes
    from Distance Source to Isocenter (0018,9402, Enhanced XA) or from `sid`: Distance Source to Patient
    (0018,1111) is measured to the table, not the isocentre, and is never used for it.

    Parameters
    ----------
    source : path or pydicom.Dataset
    sid : float, mm, optional
        Standard files: source-to-isocentre distance, required when the file has no (0018,9402); a value
        in the file wins only when `sid` is None.
    isocenter : (3,) float, mm, world (LPS)
        Standard files: where the isocentre sits in the world frame (DICOM XA images carry no patient
        coordinates; angles are relative to a supine, head-first patient).
    frame : int
        Frame of a multi-frame (cine) file; Positioner Primary/Secondary Angle Increments (0018,1520/1521)
        are added when present, and an Enhanced XA file's Per-frame Functional Groups give each frame
        its own attributes.
    view_id : str or int, optional
        Default: the SOP Instance UID (with ``#frame`` for multi-frame files).
    dtype : torch.dtype
        Image dtype (pixel values are kept as stored: no windowing or inversion).

    Returns
    -------
    View with image (H, W) as stored (assumed as seen from the source), its camera, timestamp = the
    acquisition time (Acquisition Date and Time, else Acquisition DateTime, else the frame's own Frame
    Acquisition DateTime; plus the frame's offset from Frame Time (0018,1063) or Frame Time Vector
    (0018,1065)) in seconds since 1970-01-01 of the file's own clock (no time zone applied) when the date
    is known, so that a session crossing midnight stays in order, in seconds of the day without a date,
    or None when absent, and the attributes used in
    ``metadata`` (``metadata["geometry"]`` is ``"loopx"`` or ``"positioner"``). Standard files get a
    `CArmPose` unless a display rotation or flip makes the camera differ from the pose's.

    Raises
    ------
    ValueError
        Naming the file and the tag: a missing or malformed attribute or private element, encodings that
        disagree, pixel data that does not match Rows x Columns or cannot be decoded.
    FileNotFoundError
        No file at `source`.
    """
    _check_reader_options(sid, isocenter, dtype)
    dataset, where = _read(source)
    return _view(dataset, where, sid=sid, isocenter=isocenter, frame=frame, view_id=view_id, dtype=dtype,
                 acquired=None)


def _view(dataset: Any, where: str, *, sid: float | None, isocenter: Sequence[float], frame: int,
          view_id: str | int | None, dtype: torch.dtype, acquired: _Acquired | None) -> View:
    """`view_from_dicom` of a dataset read and options checked. `acquired` is `_acquired`'s value for
    `frame` when the caller has it already (`views_from_dicom` reads it to order the session), None to
    read it here (after the geometry, so that a bad frame index is refused as such first)."""
    block = _loopx_block(dataset)
    if block is not None:
        if frame != 0:
            raise ValueError(f"frame: a Loop-X file has one frame, got {frame!r}")
        return _loopx_view(dataset, where, block, view_id, dtype, acquired)
    return _positioner_view(dataset, where, sid=sid, isocenter=isocenter, frame=frame, view_id=view_id,
                            dtype=dtype, acquired=acquired)


#: Patient Orientation letters (PS3.3 C.7.6.1.1.1) as LPS unit vectors.
_ORIENTATION_LETTERS = {"L": (1.0, 0.0, 0.0), "R": (-1.0, 0.0, 0.0), "P": (0.0, 1.0, 0.0),
                        "A": (0.0, -1.0, 0.0), "H": (0.0, 0.0, 1.0), "F": (0.0, 0.0, -1.0)}
#: |cos| between the file's direction and the camera's below which neither agrees nor is mirrored.
_ORIENTATION_MIN_COS = 0.3


def _pixel_directions(camera: Camera) -> np.ndarray:
    """(2, 3) world (LPS) unit directions in which +u (columns) and +v (rows) move on the detector."""
    h, w = camera.image_size
    uv = torch.tensor([[w / 2, h / 2], [w / 2 + 1.0, h / 2], [w / 2, h / 2 + 1.0]], dtype=torch.float64)
    points = camera.to(dtype=torch.float64).unproject(uv, 1.0).numpy()
    steps = points[1:] - points[0]
    return steps / np.linalg.norm(steps, axis=1, keepdims=True)


def _orientation_letters(camera: Camera) -> tuple[str, str]:
    """Patient Orientation (0020,0020) of an image of `camera`: the patient directions of its rows (+u)
    and columns (+v), each the letters of the LPS components over a quarter, in decreasing size."""
    out = []
    for direction in _pixel_directions(camera):
        order = np.argsort(-np.abs(direction))
        out.append("".join("LPH"[a] if direction[a] > 0 else "RAF"[a] for a in order
                           if abs(direction[a]) > 0.25))
    return out[0], out[1]


def _oriented(dataset: Any, camera: Camera, frame: int, where: str) -> tuple[Camera, str | None]:
    """`camera` mirrored to the pixels as Patient Orientation (0020,0020) describes them, when present.

    The geometry puts the image as seen from the source; a file whose rows or columns run the other way
    (a PA image stored as displayed, facing the patient, as the Loop-X stores its own) has its camera
    flipped along that axis. Letters that neither agree with the geometry nor mirror it (a direction
    nearly perpendicular to the camera's) are refused: the file contradicts itself."""
    value = _find_attribute(dataset, "PatientOrientation", frame)
    if _empty(value):
        return camera, None
    parts = [str(x) for x in value] if isinstance(value, Sequence) and not isinstance(value, str | bytes) \
        else str(value).split("\\")
    letters = [part.strip().upper() for part in parts]
    if len(letters) != 2 or not all(x and set(x) <= set(_ORIENTATION_LETTERS) for x in letters):
        raise ValueError(f"{where}: PatientOrientation (0020,0020): expected two values of the letters "
                         f"L, R, A, P, H, F, got {clip_text(repr(value))}")
    text = "\\".join(letters)
    given = camera
    for axis, (part, direction) in enumerate(zip(letters, _pixel_directions(camera))):
        vector = np.sum([_ORIENTATION_LETTERS[c] for c in part], axis=0)
        cos = float(vector @ direction) / float(np.linalg.norm(vector))
        if abs(cos) < _ORIENTATION_MIN_COS:
            expected = "\\".join(_orientation_letters(given))  # only for the message: it projects again
            raise ValueError(f"{where}: PatientOrientation (0020,0020) = {text!r} does not describe the "
                             f"image of its positioner geometry, whose rows and columns run {expected!r} (as "
                             "seen from the source)")
        if cos < 0:
            camera = camera.flip_u() if axis == 0 else camera.flip_v()
    return camera, text


def _check_reader_options(sid: object, isocenter: object, dtype: object) -> None:
    """Refuse the caller's own bad options by name, before a file's attributes are blamed for them."""
    real = int | float | np.integer | np.floating
    if sid is not None and (isinstance(sid, bool) or not isinstance(sid, real)
                            or not (math.isfinite(sid) and sid > 0)):
        raise ValueError(f"sid: expected a positive source-isocentre distance in mm or None, got "
                         f"{clip_text(repr(sid))}")
    if isinstance(isocenter, torch.Tensor):
        isocenter = isocenter.detach().cpu().tolist()
    point = np.asarray(isocenter, dtype=object) if isinstance(isocenter, Sequence | np.ndarray) else None
    if point is None or point.shape != (3,) or not all(
            isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)
            and math.isfinite(x) for x in point):
        raise ValueError(f"isocenter: expected 3 finite coordinates in mm (world LPS), got "
                         f"{clip_text(repr(isocenter))}")
    if not isinstance(dtype, torch.dtype) or dtype.is_complex or dtype == torch.bool:
        raise TypeError(f"dtype: expected a real torch dtype (e.g. torch.float32), got "
                        f"{clip_text(repr(dtype))}")


def _positioner_view(dataset: Any, where: str, *, sid: float | None, isocenter: Sequence[float], frame: int,
                     view_id: str | int | None, dtype: torch.dtype,
                     acquired: _Acquired | None) -> View:
    frames = _frames(dataset, where)
    if not (isinstance(frame, int) and not isinstance(frame, bool) and 0 <= frame < frames):
        raise ValueError(f"frame: expected an index in [0, {frames}), got {frame!r}")
    values = {keyword: _find_attribute(dataset, keyword, frame) for keyword in _REQUIRED_DICOM}
    missing = [f"{key} {tag}" for key, tag in _REQUIRED_DICOM.items() if _empty(values[key])]
    file_sid = _number(dataset, "DistanceSourceToIsocenter", where, frame)
    if sid is None and file_sid is None:
        missing.append("DistanceSourceToIsocenter (0018,9402) or the sid= argument (Distance Source to "
                       "Patient (0018,1111) is to the table, not the isocentre)")
    if missing:
        hint = ""
        if any(int(element.tag.group) == LOOPX_GROUP for element in dataset):
            hint = (f"; this looks like a Brainlab Loop-X file, but no private creator {LOOPX_CREATOR!r} "
                    "owns its group 30BB elements. Its geometry is a private 4x4 projection matrix "
                    "(30BB,2073) in detector mm: build the Camera with "
                    "fluorotwin.geometry.interop.from_projection(P, image_size, units=\"mm\", "
                    "pixel_spacing=(dv, du)) and the View from it")
        raise ValueError(f"{where}: cannot build the X-ray geometry, missing {', '.join(missing)}{hint}")
    rows, columns, dv, du = _size_and_spacing(dataset, where)
    alpha = _numbers(values["PositionerPrimaryAngle"], "PositionerPrimaryAngle", where, 1)[0] + _increment(
        dataset, "PositionerPrimaryAngleIncrement", frame, frames, where)
    beta = _numbers(values["PositionerSecondaryAngle"], "PositionerSecondaryAngle", where, 1)[0] + _increment(
        dataset, "PositionerSecondaryAngleIncrement", frame, frames, where)
    sdd = _numbers(values["DistanceSourceToDetector"], "DistanceSourceToDetector", where, 1)[0]
    # Field of View Rotation is clockwise, and the flip applies after it (PS3.3 C.8.7.5.1.1): the
    # detector's own rows and columns are the stored ones turned back.
    rotation_value = _number(dataset, "FieldOfViewRotation", where, frame) or 0.0
    if rotation_value % 90:
        raise ValueError(f"{where}: FieldOfViewRotation (0018,7032): expected a multiple of 90, got "
                         f"{rotation_value}")
    rotation = int(rotation_value)
    if rotation % 180:
        rows, columns, dv, du = columns, rows, du, dv
    distance = float(sid if sid is not None else file_sid)
    try:
        pose = CArmPose(alpha=alpha, beta=beta, isocenter=tuple(float(x) for x in isocenter), sid=distance,
                        sdd=sdd, detector_size=(rows * dv, columns * du), pixels=(rows, columns))
        camera = pose.camera().rot90(-(rotation // 90))
    except ValueError as error:
        # The pose checks ranges (angles, sid < sdd, ...): name the attributes they came from.
        raise ValueError(f"{where}: the geometry of PositionerPrimaryAngle (0018,1510) = {alpha}, "
                         f"PositionerSecondaryAngle (0018,1511) = {beta}, DistanceSourceToDetector "
                         f"(0018,1110) = {sdd}, source-isocentre distance = {distance} (sid= or (0018,9402)) "
                         f"and "
                         f"ImagerPixelSpacing (0018,1164) = {[dv, du]} is not a valid C-arm pose: "
                         f"{str(error)[:400]}") from error
    # Read where the rotation is read: Enhanced XA keeps both in a functional group.
    flip = str(_find_attribute(dataset, "FieldOfViewHorizontalFlip", frame) or "NO").strip().upper()
    if flip not in ("YES", "NO"):
        raise ValueError(f"{where}: FieldOfViewHorizontalFlip (0018,7034): expected YES or NO, got {flip!r}")
    flipped = flip == "YES"
    if flipped:
        camera = camera.flip_u()
    unoriented = camera
    camera, orientation = _oriented(dataset, camera, frame, where)
    mirrored = camera is not unoriented
    image = _image(dataset, frame, frames, camera.image_size, dtype, where)
    uid = str(getattr(dataset, "SOPInstanceUID", "")) or None
    if view_id is None and uid is not None:
        view_id = uid if frames == 1 else f"{uid}#{frame}"
    metadata: dict[str, Any] = {
        **_common_metadata(dataset, frame),
        "geometry": "positioner",
        "positioner_primary_angle": alpha,
        "positioner_secondary_angle": beta,
        "distance_source_to_detector": pose.sdd,
        "distance_source_to_isocenter": pose.sid,
        "imager_pixel_spacing": [dv, du],
        "field_of_view_rotation": rotation,
        "field_of_view_horizontal_flip": flipped,
        "patient_orientation": orientation,
        "patient_orientation_mirrored": mirrored,
    }
    timestamp = _timestamp(acquired if acquired is not None else _acquired(dataset, where, frame))
    return View(image, camera, timestamp, view_id,
                pose if rotation % 360 == 0 and not flipped and not mirrored else None, metadata)


_DICOMDIR_SOP_CLASS = "1.2.840.10008.1.3.10"


def _folder_files(folder: Path) -> list[Path]:
    """A folder's DICOM Part 10 files (non-recursive; hidden files, non-DICOM files and pipes skipped)."""
    files = []
    for file in sorted(folder.iterdir()):
        # Only regular files are opened: a named pipe in the folder would block the read.
        if not file.is_file() or file.name.startswith("."):
            continue
        with open(file, "rb") as handle:
            if handle.read(132)[128:] == b"DICM":
                files.append(file)
    if not files:
        raise ValueError(f"sources: no DICOM file in the folder {str(folder)!r}")
    return files


def _session_files(sources: str | Path | Iterable[str | Path]) -> list[tuple[Path, bool]]:
    """The files of a session, each with whether it was found in a folder: a folder's DICOM Part 10
    files (see `_folder_files`), a single file, or a sequence of files and folders (the files given are
    all read)."""
    if isinstance(sources, str | Path):
        sources = [sources]
    if not isinstance(sources, Iterable):
        raise TypeError(f"sources: expected a folder, a file or a sequence of files, got "
                        f"{type(sources).__name__}")
    items = [Path(s) if isinstance(s, str | Path) else s for s in sources]
    bad = [type(f).__name__ for f in items if not isinstance(f, Path)]
    if bad:
        raise TypeError(f"sources: expected paths, got {', '.join(sorted(set(bad)))}")
    if not items:
        raise ValueError("sources: expected at least one file, got none")
    return [(f, item.is_dir()) for item in items for f in (_folder_files(item) if item.is_dir() else [item])]


def _not_an_image(dataset: Any) -> bool:
    """A DICOMDIR or an object without pixel data (a dose report, a presentation state): a folder's
    files of an X-ray session include them, and they are skipped there."""
    meta = getattr(dataset, "file_meta", None)
    sop_class = str(getattr(meta, "MediaStorageSOPClassUID", "") or getattr(dataset, "SOPClassUID", "") or "")
    return sop_class == _DICOMDIR_SOP_CLASS or "PixelData" not in dataset


def views_from_dicom(
    sources: str | Path | Iterable[str | Path],
    *,
    frame_of_reference: str | None = None,
    sid: float | None = None,
    isocenter: Sequence[float] = (0.0, 0.0, 0.0),
    dtype: torch.dtype = torch.float32,
) -> list[View]:
    """The views of one imaging session, oldest first, all in one Frame of Reference.

    Parameters
    ----------
    sources : folder, file, or sequence of files and folders
        A folder gives its DICOM Part 10 images (by the "DICM" marker; not recursive; DICOMDIRs, files
        without Pixel Data such as dose reports, hidden and other files are skipped); given files are all
        read. One image per series is normal (Loop-X
        writes each image as its own series).
    frame_of_reference : str, optional
        The Frame of Reference UID (0020,0052) to keep. Images of different frames have unrelated world
        frames and are never fused silently: when the files hold several and this is None, a `ValueError`
        lists each UID with its files; given, only that frame's images are returned. Files without the
        attribute (many XA files) form the frame ``""``.
    sid, isocenter, dtype :
        As in `view_from_dicom` (used for standard files only).

    Returns
    -------
    list of View, sorted by Acquisition Date (0008,0022) and Time (0008,0032), or Acquisition DateTime
    (0008,002A), or each frame's Frame Acquisition DateTime (0018,9074) (then file name and frame),
    so the last is the current image; a multi-frame (cine) file gives one view per frame, each frame's
    time offset from Frame Time (0018,1063) or Frame Time Vector (0018,1065).

    Raises
    ------
    ValueError
        Several frames of reference and none chosen (or an unknown one chosen); an image without
        an acquisition time, or dated images mixed with undated ones (the order decides which image is
        current: never guessed); two files with one
        SOP Instance UID; anything `view_from_dicom` refuses. Every message names the files.
    """
    _check_reader_options(sid, isocenter, dtype)
    datasets = []
    for file, in_folder in _session_files(sources):
        dataset, where = _read(file)
        if not (in_folder and _not_an_image(dataset)):
            datasets.append((dataset, where))
    if not datasets:
        raise ValueError(f"sources: no image among the DICOM files of {clip_text(str(sources))} (DICOMDIRs "
                         "and files without Pixel Data (7FE0,0010) are skipped in folders)")
    groups: dict[str, list[str]] = {}
    for dataset, where in datasets:
        groups.setdefault(str(getattr(dataset, "FrameOfReferenceUID", "") or ""), []).append(where)
    if frame_of_reference is None and len(groups) > 1:
        listing = "; ".join(f"{uid or '(none)'!r}: {', '.join(names[:5])}"
                            + (" ..." if len(names) > 5 else "") for uid, names in groups.items())
        raise ValueError(f"sources: images of {len(groups)} Frames of Reference (0020,0052), which must not "
                         f"be fused; choose one with frame_of_reference= ({listing})")
    if frame_of_reference is not None:
        if frame_of_reference not in groups:
            raise ValueError(f"frame_of_reference: expected one of {sorted(groups)}, got "
                             f"{str(frame_of_reference)[:200]!r}")
        datasets = [(d, w) for d, w in datasets if str(getattr(d, "FrameOfReferenceUID", "") or "")
                    == frame_of_reference]
    # Each image's time is read once: frame 0's here, the later frames' of a cine file below.
    firsts = [_acquired(dataset, where) for dataset, where in datasets]
    untimed = [where for (_, where), first in zip(datasets, firsts) if first is None]
    if untimed:
        raise ValueError(f"sources: no AcquisitionTime (0008,0032), AcquisitionDateTime (0008,002A) or "
                         f"FrameAcquisitionDateTime (0018,9074) in {', '.join(untimed[:10])}: the "
                         "session's order (which image is current) cannot be known")
    seen: dict[str, str] = {}
    for dataset, where in datasets:
        uid = str(getattr(dataset, "SOPInstanceUID", "") or "")
        if uid and uid in seen:
            raise ValueError(f"sources: {where} and {seen[uid]} are one image (SOP Instance UID {uid})")
        seen[uid] = where
    entries = []
    for (dataset, where), first in zip(datasets, firsts):
        is_loopx = _loopx_block(dataset) is not None
        for frame in range(1 if is_loopx else _frames(dataset, where)):
            acquired = first if frame == 0 else _acquired(dataset, where, frame)
            if acquired is None:  # frame 0 timed by its own Frame Acquisition DateTime, this frame not
                raise ValueError(f"sources: frame {frame} of {where} has no FrameAcquisitionDateTime "
                                 "(0018,9074) and the file no AcquisitionTime (0008,0032) or "
                                 "AcquisitionDateTime (0008,002A): the session's order cannot be known")
            entries.append(((*acquired, where, frame), dataset))
    dated = {key[0] is not None for key, _ in entries}
    if len(dated) > 1:
        # An undated image would sort before every dated one, and could become the current image unseen.
        undated = sorted({key[2] for key, _ in entries if key[0] is None})
        raise ValueError(f"sources: some images are dated (by AcquisitionDate (0008,0022), "
                         f"AcquisitionDateTime (0008,002A) or FrameAcquisitionDateTime (0018,9074)) and "
                         f"{', '.join(undated[:10])} have none: the session's order (which image is current) "
                         "cannot be known")
    # By timestamp (mixed dated and undated images are refused above), so that a cine frame whose offset
    # carries it past midnight sorts after the next day's earlier images.
    entries.sort(key=lambda entry: (_timestamp(entry[0][:2]), *entry[0][2:]))
    return [_view(dataset, where, sid=sid, isocenter=isocenter, frame=frame, view_id=None, dtype=dtype,
                  acquired=(day, time))
            for (day, time, where, frame), dataset in entries]


# ---------------------------------------------------------------------------------------------- writer
_DX_FOR_PRESENTATION = "1.2.840.10008.5.1.4.1.1.1.1"


def _monochrome_dataset(sop_class_uid: str, modality: str, pixels: np.ndarray) -> Any:
    """A new single-frame 16-bit MONOCHROME2 dataset: file meta, fresh SOP instance UID, the pixels.

    Parameters
    ----------
    sop_class_uid : str
        Storage SOP class (e.g. Digital X-Ray For Presentation, X-Ray Angiographic Image).
    modality : str
        DICOM Modality ("DX", "XA", ...).
    pixels : (H, W) uint16
        Stored as Rows = H, Columns = W, row-major.

    Returns
    -------
    pydicom.Dataset, little-endian explicit VR; the caller adds the geometry and the other UIDs.
    """
    pydicom = _pydicom()
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class_uid
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = modality
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.PixelData = pixels.tobytes()
    return ds


def write_loopx_dicom(
    path: str | Path,
    camera: Camera,
    image: Any = None,
    *,
    pixel_spacing: float | Sequence[float] = 0.3,
    acquisition_date: str = "20240101",
    acquisition_time: str = "101500.000000",
    frame_of_reference_uid: str | None = None,
    study_instance_uid: str | None = None,
    view_label: str = "PA",
    source_angle: float = 0.0,
    source_direction: str = "CW",
    detector_angle: float = 180.0,
    detector_direction: str = "CW",
    gantry_tilt: float = 0.0,
    gantry_tilt_direction: str = "FW",
) -> Path:
    """Write a synthetic medPhoton ImagingRing / Loop-X DICOM file of `camera` (a test and demo fixture).

    The file is laid out as the device's (FACTS: a DX For Presentation image, Manufacturer "medPhoton",
    empty positioner angles, no Distance Source to Detector, the three private creators at (30BB,0010),
    (30BB,0011) and (30BB,0020)), with the geometry elements of the "Navigation Registration 1.0" block
    stored with VR UN as the device stores them: (30BB,2073) the 4x4 projection in detector mm (rows 0, 1
    and 3 = diag(du, dv, 1) P; row 2, which readers ignore, the camera-z depth row), (30BB,2080-2083) the
    source, detector origin (the outer corner of pixel (0, 0)) and unit column and row directions in the
    device frame, and (30BB,2070, 2084-2089) the label, angles, tilt and directions in ASCII. The angles
    are written as given: nothing here relates them to the camera. Navigation-registration matrices
    (2051-2055) are not written.

    Parameters
    ----------
    path : str or Path, written (replaced if it exists)
    camera : Camera, unbatched, with K[0, 1] = 0 and |K[0, 0]| du = K[1, 1] dv (a physical detector:
        square axes, one source-detector distance); a negative K[0, 0] writes a mirrored image.
    image : (H, W) array of integers in [0, 65535], optional
        Default: a ramp (row * W + column) modulo 65536.
    pixel_spacing : float or (dv, du), mm
    acquisition_date, acquisition_time : DICOM DA "YYYYMMDD" and TM "HHMMSS.FFFFFF"
    frame_of_reference_uid, study_instance_uid : str, optional; default new UIDs.
    view_label, source_angle, source_direction, detector_angle, detector_direction, gantry_tilt,
    gantry_tilt_direction : the device's descriptive elements.

    Returns
    -------
    Path written.
    """
    _pydicom()  # the ImportError naming the extra, before any work
    from pydicom.uid import generate_uid

    # The reader's own rules, so that every file written can be read back.
    descriptive = {"view_label": view_label, "source_angle": source_angle,
                   "source_direction": source_direction, "detector_angle": detector_angle,
                   "detector_direction": detector_direction,
                   "gantry_tilt": gantry_tilt, "gantry_tilt_direction": gantry_tilt_direction}
    for (name, value), (_, allowed) in zip(descriptive.items(), _LOOPX_DESCRIPTIVE.values()):
        if allowed == "text":
            if not isinstance(value, str) or not value.isascii() or "\\" in value:
                raise ValueError(f"{name}: expected ASCII text, got {clip_text(repr(value))}")
        elif allowed is None:
            real = int | float | np.integer | np.floating
            if isinstance(value, bool) or not isinstance(value, real) or not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number of degrees, got {clip_text(repr(value))}")
        elif not isinstance(value, str) or value.upper() not in allowed:
            raise ValueError(f"{name}: expected one of {' or '.join(allowed)}, got {clip_text(repr(value))}")
    date = str(acquisition_date)
    if len(date) != 8 or not date.isdigit():
        raise ValueError(f"acquisition_date: expected DICOM DA 'YYYYMMDD', got "
                         f"{clip_text(repr(acquisition_date))}")
    try:
        _seconds_of_day(acquisition_time, "acquisition_time")
    except ValueError:
        raise ValueError(f"acquisition_time: expected DICOM TM 'HHMMSS.FFFFFF', got "
                         f"{clip_text(repr(acquisition_time))}") from None
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise TypeError(f"camera: expected an unbatched Camera, got {type(camera).__name__}")
    spacing = [float(pixel_spacing)] * 2 if isinstance(pixel_spacing, int | float) else [
        float(x) for x in pixel_spacing]
    if len(spacing) != 2 or not all(math.isfinite(x) and x > 0 for x in spacing):
        raise ValueError(f"pixel_spacing: expected a positive spacing or (dv, du) in mm, got "
                         f"{pixel_spacing!r}")
    dv, du = spacing
    k = camera.intrinsic.detach().cpu().to(torch.float64)
    sdd = float(k[1, 1]) * dv
    if abs(float(k[0, 1])) > 1e-9 * abs(float(k[0, 0])) or float(k[1, 1]) <= 0 or not math.isclose(
            abs(float(k[0, 0])) * du, sdd, rel_tol=1e-9):
        raise ValueError("camera: expected zero skew, K[1, 1] > 0 and |K[0, 0]| du = K[1, 1] dv (one "
                         f"source-detector distance), got K = {k.tolist()} with (dv, du) = {(dv, du)}")
    h, w = camera.image_size
    if image is None:
        pixels = (np.arange(h * w, dtype=np.int64).reshape(h, w) % 65536).astype(np.uint16)
    else:
        values = np.asarray(image.detach().cpu() if isinstance(image, torch.Tensor) else image)
        if values.shape != (h, w):
            raise ValueError(f"image: expected shape (H, W) = {(h, w)} (camera.image_size), got "
                             f"{values.shape}")
        if not (np.isfinite(values).all() and (values == np.round(values)).all() and values.min() >= 0
                and values.max() <= 65535):
            raise ValueError("image: expected integer values in [0, 65535] (16-bit MONOCHROME2)")
        pixels = values.astype(np.uint16)

    p_mm = np.diag([du, dv, 1.0]) @ camera.projection_matrix.detach().cpu().to(torch.float64).numpy()
    projection = np.stack([p_mm[0], p_mm[1], p_mm[2], p_mm[2]])
    corners = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    on_detector = camera.to(dtype=torch.float64).unproject(corners, sdd).numpy()
    origin = on_detector[0]
    column = (on_detector[1] - origin) / du
    row = (on_detector[2] - origin) / dv
    device = {0x80: camera.center.detach().cpu().to(torch.float64).numpy(), 0x81: origin, 0x82: column,
              0x83: row}

    ds = _monochrome_dataset(_DX_FOR_PRESENTATION, "DX", pixels)
    ds.StudyInstanceUID = study_instance_uid or generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.FrameOfReferenceUID = frame_of_reference_uid or generate_uid()
    ds.Manufacturer = "medPhoton"
    ds.ManufacturerModelName = "ImagingRing"
    ds.PatientPosition = "HFS"
    ds.PatientOrientation = list(_orientation_letters(camera))
    ds.AcquisitionDate = acquisition_date
    ds.AcquisitionTime = acquisition_time
    ds.PositionerPrimaryAngle = None
    ds.PositionerSecondaryAngle = None
    ds.ImagerPixelSpacing = [dv, du]
    for element, creator in LOOPX_OTHER_CREATORS.items():
        ds.add_new((LOOPX_GROUP, element), "LO", creator)
    ds.add_new((LOOPX_GROUP, 0x0020), "LO", LOOPX_CREATOR)
    block = ds.private_block(LOOPX_GROUP, LOOPX_CREATOR)

    def ascii_bytes(text: str) -> bytes:
        data = text.encode("ascii")
        return data + b" " * (len(data) % 2)  # DICOM values have even length

    block.add_new(0x73, "UN", projection.astype("<f8").tobytes())
    for offset, vector in device.items():
        block.add_new(offset, "UN", (PATIENT_FROM_DEVICE @ vector).astype("<f8").tobytes())
    texts = {0x70: view_label, 0x84: f"{float(source_angle):.6f}", 0x85: source_direction,
             0x86: f"{float(detector_angle):.6f}", 0x87: detector_direction,
             0x88: f"{float(gantry_tilt):.6f}",
             0x89: gantry_tilt_direction}
    for offset, text in texts.items():
        block.add_new(offset, "UN", ascii_bytes(text))
    path = Path(path)
    ds.save_as(path, enforce_file_format=True)
    return path


__all__ = [
    "LOOPX_CREATOR",
    "LOOPX_GROUP",
    "LOOPX_TOLERANCE_PX",
    "PATIENT_FROM_DEVICE",
    "view_from_dicom",
    "views_from_dicom",
    "write_loopx_dicom",
]

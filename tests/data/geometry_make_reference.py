"""Write tests/data/geometry_reference.json: reference projections from implementations independent of ours.

Run from the repository root: `.venv/bin/python tests/data/geometry_make_reference.py`.

* "carm_views": C-arm views computed with plain numpy by ray-plane intersection, straight from the DICOM
  angle definitions (no matrices, no fluorotwin): the source is isocentre - SID d, the principal ray
  meets the detector at source + SDD d, the detector centre sits `detector_offset` (mm) away from it along
  the u axis (-cos a, -sin a, 0) and the v axis d x u, and a point's pixel is where the ray through it
  crosses the detector plane, in pixels from the detector's corner.
* "killeengeo": `CameraProjection.index_from_world` of killeengeo 0.0.5 (MIT) for given sizes and
  extrinsics; skipped (kept as before) when killeengeo is not installed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("geometry_reference.json")

VIEWS = [
    {"alpha": 0.0, "beta": 0.0, "isocenter": [0.0, 0.0, 0.0], "sid": 530.0, "sdd": 1020.0,
     "detector_size": [297.984, 297.984], "pixels": [64, 64], "detector_offset": [0.0, 0.0]},
    {"alpha": 90.0, "beta": 0.0, "isocenter": [10.0, -20.0, 30.0], "sid": 747.09, "sdd": 1247.36,
     "detector_size": [432.0, 432.0], "pixels": [48, 48], "detector_offset": [0.0, 0.0]},
    {"alpha": -30.0, "beta": 20.0, "isocenter": [5.0, 15.0, -40.0], "sid": 600.0, "sdd": 1100.0,
     "detector_size": [300.0, 400.0], "pixels": [30, 40], "detector_offset": [0.0, 0.0]},
    {"alpha": 45.0, "beta": -15.0, "isocenter": [0.0, 0.0, 100.0], "sid": 747.09, "sdd": 1247.36,
     "detector_size": [432.0, 432.0], "pixels": [36, 36], "detector_offset": [40.0, -25.0]},
    {"alpha": 170.0, "beta": 60.0, "isocenter": [-50.0, 30.0, 0.0], "sid": 500.0, "sdd": 900.0,
     "detector_size": [250.0, 200.0], "pixels": [25, 20], "detector_offset": [-10.0, 5.0]},
]


def carm_pixels(view: dict, points: np.ndarray) -> np.ndarray:
    a, b = math.radians(view["alpha"]), math.radians(view["beta"])
    d = np.array([math.sin(a) * math.cos(b), -math.cos(a) * math.cos(b), math.sin(b)])
    eu = np.array([-math.cos(a), -math.sin(a), 0.0])
    ev = np.cross(d, eu)
    source = np.asarray(view["isocenter"]) - view["sid"] * d
    foot = source + view["sdd"] * d
    center = foot + view["detector_offset"][0] * eu + view["detector_offset"][1] * ev
    rows, cols = view["pixels"]
    dv, du = view["detector_size"][0] / rows, view["detector_size"][1] / cols
    out = []
    for x in points:
        lam = view["sdd"] / float((x - source) @ d)
        hit = source + lam * (x - source)
        out.append([float((hit - center) @ eu) / du + cols / 2, float((hit - center) @ ev) / dv + rows / 2])
    return np.array(out)


def killeengeo_cases() -> list[dict] | None:
    try:
        import killeengeo as kg
    except ImportError:
        return None
    cases = []
    for sensor, pixel, sdd, rotvec, translation in [
        ((40, 30), (0.5, 0.6), 1000.0, (0.1, -0.2, 0.3), (5.0, -10.0, 600.0)),
        ((1536, 1536), (0.194, 0.194), 1020.0, (1.2, 0.4, -0.7), (0.0, 0.0, 530.0)),
    ]:
        from scipy.spatial.transform import Rotation

        rotation = Rotation.from_rotvec(rotvec).as_matrix()
        intrinsic = kg.CameraIntrinsicTransform.from_sizes(
            sensor_size=sensor, pixel_size=pixel, source_to_detector_distance=sdd)
        extrinsic = kg.FrameTransform.from_rt(rotation=rotation, translation=translation)
        projection = kg.CameraProjection(intrinsic, extrinsic)
        cases.append({
            "sensor_size": list(sensor), "pixel_size": list(pixel), "sdd": sdd,
            "extrinsic": np.asarray(extrinsic).tolist(),
            "index_from_world": np.asarray(projection).tolist(),
        })
    return cases


def main() -> None:
    rng = np.random.default_rng(0)
    previous = json.loads(OUT.read_text()) if OUT.exists() else {}
    views = []
    for view in VIEWS:
        points = np.asarray(view["isocenter"]) + rng.uniform(-80, 80, size=(6, 3))
        points[0] = view["isocenter"]
        views.append({"pose": view, "points": points.tolist(), "uv": carm_pixels(view, points).tolist()})
    cases = killeengeo_cases()
    data = {"carm_views": views, "killeengeo": cases if cases is not None else previous.get("killeengeo", [])}
    OUT.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {OUT} ({len(views)} C-arm views, {len(data['killeengeo'])} killeengeo cases)")


if __name__ == "__main__":
    main()

"""Files: JSON documents and sessions; DICOM, NIfTI and meshes behind optional extras.

* `fluorotwin.io.schemas` — the pydantic models of the JSON format
  (``{"format": "fluorotwin/1", "data": {"kind": ..., ...}}``).
* `fluorotwin.io.documents` — `to_json` / `from_json`, `save_json` / `load_json` for cameras, poses, grids,
  views, reconstructions, localizations and sessions (`save_session` / `load_session`); images go into one
  ``.npz`` archive per document, named after the JSON file (``s.json`` -> ``s.json.npz``); loaders accept
  only regular files inside the document's folder and raise `DocumentError` (a `ValueError`) naming the
  file and the key.
* `fluorotwin.io.dicom` (`io` extra, pydicom) — `view_from_dicom`, `views_from_dicom` (standard XA/RF/DX
  geometry and medPhoton ImagingRing / Brainlab Loop-X private geometry), `write_loopx_dicom` (a synthetic
  Loop-X file for tests and demos).
* `fluorotwin.io.nifti` (`io` extra, nibabel) — `save_nifti`, LPS grid -> RAS affine.
* `fluorotwin.io.mesh` (trimesh; marching cubes from the `mesh` extra, scikit-image) — `reconstruction_mesh`,
  `box_mesh`, `export_mesh` (PLY, STL, OBJ, GLB) in world millimetres.

Every public name of the submodules is importable from `fluorotwin.io` itself.
"""

from __future__ import annotations

from . import schemas
from .dicom import (
    LOOPX_CREATOR,
    LOOPX_GROUP,
    LOOPX_TOLERANCE_PX,
    PATIENT_FROM_DEVICE,
    view_from_dicom,
    views_from_dicom,
    write_loopx_dicom,
)
from .documents import (
    ARCHIVE_SUFFIX,
    ArchiveNotFoundError,
    DocumentError,
    archive_path,
    camera_from_json,
    camera_to_json,
    from_json,
    load_json,
    load_session,
    save_json,
    save_session,
    to_json,
)
from .mesh import box_mesh, export_mesh, reconstruction_mesh
from .nifti import save_nifti
from .schemas import *  # noqa: F403 - the pydantic models, listed once in schemas.__all__

__all__ = [
    *schemas.__all__,
    "ARCHIVE_SUFFIX",
    "LOOPX_CREATOR",
    "LOOPX_GROUP",
    "LOOPX_TOLERANCE_PX",
    "PATIENT_FROM_DEVICE",
    "ArchiveNotFoundError",
    "DocumentError",
    "archive_path",
    "box_mesh",
    "camera_from_json",
    "camera_to_json",
    "export_mesh",
    "from_json",
    "load_json",
    "load_session",
    "reconstruction_mesh",
    "save_json",
    "save_nifti",
    "save_session",
    "to_json",
    "view_from_dicom",
    "views_from_dicom",
    "write_loopx_dicom",
]

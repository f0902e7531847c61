"""From files to a 3D answer: a DICOM series and a segmenter in, localizations and their files out.

`localize_files` is what ``fluorotwin localize FILES... --prompt P --segmenter SPEC`` runs, and what a
notebook calls to do the same: read the series (`fluorotwin.io.views_from_dicom`: sorted by acquisition
time, one frame of reference), give it to a `DigitalTwin` with the user's segmenter, localize every prompt
in the current view (the newest, or the one named), and write

* ``results.json``: per prompt the mode, centroid (world LPS mm), box, the views fused and the structure's
  rectangle (pixels) in every view of the series;
* ``overlay_<view>.png``: each view with the segmentation, the rectangle and the projected box;
* ``<prompt>.nii.gz`` and ``<prompt>.ply``: the reconstruction (3D mode) as a NIfTI mask with a RAS affine
  and as a surface in world LPS millimetres.

`segmenter_from_spec` turns the command line's ``--segmenter`` into a segmenter: ``fluorosam:CKPT`` (the
released FluoroSAM, `FluoroSAMSegmenter.from_checkpoint`) or ``module:function`` (a Python callable
``(view, prompts) -> logits (len(prompts), H, W)``, wrapped by `CallableSegmenter`).
"""

from __future__ import annotations

import importlib
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ._checks import clip_text
from .twin import DigitalTwin, Localization
from .views import View


def segmenter_from_spec(spec: str, *, device: str | None = None) -> object:
    """A segmenter from ``fluorosam:CHECKPOINT`` or ``module:function`` (see the module docstring).

    Raises ValueError for a malformed spec, ImportError naming the module or package when it is missing.
    """
    from .segment import CallableSegmenter, FluoroSAMSegmenter

    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"segmenter: expected 'fluorosam:CHECKPOINT' or 'module:function', got "
                         f"{clip_text(repr(spec))}")
    head, tail = spec.split(":", 1)
    if head == "fluorosam":
        return FluoroSAMSegmenter.from_checkpoint(tail, device=device)
    try:
        module = importlib.import_module(head)
    except ImportError as error:
        raise ImportError(f"segmenter: cannot import module {head!r} of {clip_text(spec)!r} "
                          f"({error})") from error
    function = getattr(module, tail, None)
    if not callable(function):
        raise ValueError(f"segmenter: module {head!r} has no callable {clip_text(tail)!r}")
    return CallableSegmenter(function)


@dataclass
class FilesResult:
    """What `localize_files` produced.

    views : the series as read (oldest first); current : the view localized in;
    localizations : prompt -> Localization; files : every file written.
    """

    views: list[View]
    current: View
    localizations: dict[str, Localization]
    files: list[Path] = field(default_factory=list)

    def rows(self) -> list[dict]:
        """One row per prompt for `fluorotwin.demo.format_table`-style printing."""
        out = []
        for prompt, loc in self.localizations.items():
            c = [math.nan] * 3 if loc.centroid is None else [float(x) for x in loc.centroid]
            size = [math.nan] * 3 if loc.bbox is None else [float(x) for x in loc.bbox.hi - loc.bbox.lo]
            worst = math.nan if loc.uncertainty is None else float(loc.uncertainty.radii(0.9).max())
            out.append({"prompt": prompt, "mode": loc.mode, "views": len(loc.views),
                        "x": c[0], "y": c[1], "z": c[2], "sx": size[0], "sy": size[1], "sz": size[2],
                        "r90": worst})
        return out


TABLE_COLUMNS = (("prompt", "prompt", "{}"), ("mode", "mode", "{}"), ("views", "views", "{}"),
                 ("x", "x (mm)", "{:.1f}"), ("y", "y (mm)", "{:.1f}"), ("z", "z (mm)", "{:.1f}"),
                 ("sx", "box x", "{:.0f}"), ("sy", "box y", "{:.0f}"), ("sz", "box z", "{:.0f}"),
                 ("r90", "90% ± (mm)", "{:.0f}"))


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")[:60] or "prompt"


def _stems(names) -> list[str]:
    """File stems for `names`, one each: their slugs, numbered from the second use of one on ("right
    kidney" and "right-kidney", or cine frames "<64-character UID>#k", whose slugs are cut alike)."""
    stems, used = [], set()
    for name in names:
        stem, k = _slug(name), 1
        while stem in used:
            k += 1
            stem = f"{_slug(name)}_{k}"
        used.add(stem)
        stems.append(stem)
    return stems


def _localization_record(loc: Localization, views: Sequence[View]) -> dict:
    rects = {}
    for view in views:
        if loc.bbox is not None:
            rect = loc.bbox.project(view.camera)
        elif view is loc.current:
            rect = loc.rect
        else:
            continue  # 2D mode: the rectangle exists in the current view only
        rects[str(view.view_id)] = None if rect.is_empty else [rect.u0, rect.v0, rect.u1, rect.v1]
    return {
        "prompt": loc.prompt,
        "mode": loc.mode,
        "reason": loc.reason,
        "views_used": [str(v) for v in loc.views],
        "centroid_mm": None if loc.centroid is None else [float(x) for x in loc.centroid],
        "box_mm": None if loc.bbox is None else {"lo": [float(x) for x in loc.bbox.lo],
                                                   "hi": [float(x) for x in loc.bbox.hi]},
        "voxels": None if loc.reconstruction is None else loc.reconstruction.count,
        # The centroid's Gaussian: principal axes and sigmas (null sigma = unknown, the 2D depth), the
        # semi-axes of its 90% region, and the probability that the centroid lies in the box.
        "uncertainty": None if loc.uncertainty is None else {
            **loc.uncertainty.to_dict(),
            "radii90_mm": [r if math.isfinite(r) else None for r in loc.uncertainty.radii(0.9).tolist()]},
        "box_confidence": None if math.isnan(loc.box_confidence) else loc.box_confidence,
        "rects_px": rects,
    }


def localize_files(
    paths: Sequence[str | Path] | str | Path,
    prompts: Sequence[str],
    segmenter: object,
    *,
    current: str | Path | None = None,
    output: str | Path | None = None,
    figures: bool = True,
    **twin_options: object,
) -> FilesResult:
    """Read a DICOM series, localize `prompts` in its current view and write the results (module docstring).

    Parameters
    ----------
    paths : DICOM files or folders (`fluorotwin.io.views_from_dicom`).
    prompts : anatomy to localize, e.g. ["sacrum"].
    segmenter : Segmenter, or a spec string for `segmenter_from_spec`.
    current : the file to localize in (default the newest image of the series).
    output : folder for results.json, overlays, NIfTI and PLY (nothing is written when None).
    figures : write the overlay PNGs (needs matplotlib, the ``viz`` extra).
    **twin_options : passed to `DigitalTwin` (e.g. ``rule="paper"``, ``sid=``).

    Returns
    -------
    FilesResult
    """
    from .io import view_from_dicom, views_from_dicom

    if isinstance(prompts, str) or not prompts:
        raise ValueError(f"prompts: expected a non-empty list of prompts, got {clip_text(repr(prompts))}")
    if isinstance(segmenter, str):
        segmenter = segmenter_from_spec(segmenter)
    # The readers need the source-isocentre distance of standard files without (0018,9402) too.
    sid = twin_options.get("sid")
    views = views_from_dicom(paths, sid=sid)
    if not views:
        raise ValueError(f"paths: no image found in {clip_text(repr(paths))}")
    twin = DigitalTwin(segmenter, **twin_options)
    for view in views:
        twin.add(view)
    chosen = views[-1]
    if current is not None:
        wanted = view_from_dicom(current, sid=sid).view_id
        matches = [v for v in views if v.view_id == wanted]
        if not matches:
            raise ValueError(f"current: {clip_text(str(current))!r} is not one of the series' images")
        chosen = matches[0]
    found = twin.localize_many(list(prompts), current=chosen)
    result = FilesResult(views, chosen, {p: loc for p, loc in zip(prompts, found)})
    if output is not None:
        _write(result, twin, Path(output), figures)
    return result


def _write(result: FilesResult, twin: DigitalTwin, out: Path, figures: bool) -> None:
    from . import io

    out.mkdir(parents=True, exist_ok=True)
    records = [_localization_record(loc, result.views) for loc in result.localizations.values()]
    document = {"current_view": str(result.current.view_id),
                "views": [{"view_id": str(v.view_id), "timestamp": v.timestamp} for v in result.views],
                "localizations": records}
    path = out / "results.json"
    path.write_text(json.dumps(document, indent=2))
    result.files.append(path)
    for loc, stem in zip(result.localizations.values(), _stems(result.localizations)):
        if loc.reconstruction is None or loc.reconstruction.is_empty:
            continue
        result.files.append(io.save_nifti(loc.reconstruction, out / f"{stem}.nii.gz"))
        result.files.append(io.export_mesh([io.reconstruction_mesh(loc.reconstruction)], out / f"{stem}.ply"))
    if figures:
        result.files += _overlays(result, twin, out)


def _overlays(result: FilesResult, twin: DigitalTwin, out: Path) -> list[Path]:
    from . import viz

    viz._mpl()  # the `viz` extra's clear ImportError when matplotlib is missing
    import matplotlib.pyplot as plt
    written = []
    prompts = list(result.localizations)
    for view, stem in zip(result.views, _stems(str(v.view_id) for v in result.views)):
        logits = twin.segment(view, prompts)
        scores = {p: logits[i] for i, p in enumerate(prompts)}
        boxes = {p: loc.bbox for p, loc in result.localizations.items() if loc.bbox is not None}
        rects = {p: loc.rect for p, loc in result.localizations.items()
                 if loc.bbox is None and view is result.current and not loc.rect.is_empty}
        ax = viz.overlay(view, scores, box=boxes or None, rect=rects or None,
                         title=f"{view.view_id}" + (" (current)" if view is result.current else ""))
        path = out / f"overlay_{stem}.png"
        ax.figure.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(path)
    return written


__all__ = ["TABLE_COLUMNS", "FilesResult", "localize_files", "segmenter_from_spec"]

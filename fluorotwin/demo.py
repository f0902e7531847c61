"""The main job, run by ``fluorotwin demo``: 3D localization on the embedded phantom in under a minute.

It acquires a short simulated sequence of the synthetic torso (AP, lateral, an oblique) with a Loop-X-like
C-arm (the paper's device), segments each view with the phantom's oracle (exact projected masks at
severity 0; calibrated FluoroSAM-like errors above), localizes each prompt in 3D with the `DigitalTwin`,
scores the result against the phantom's ground truth restricted to the current view, as the paper
evaluates, and draws the views, a novel view the twin was never shown (collimation rectangles and
projected 3D boxes) and the reconstruction against the ground truth in 3D.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch

from .geometry.carm import LOOP_X, CArmPose

T = TypeVar("T")

#: Prompts localized by default: a bone group and three organs, all inside one Loop-X field of view.
DEFAULT_PROMPTS = ("lumbar vertebrae", "liver", "right kidney", "spleen")

#: The acquired sequence: (name, primary angle alpha (LAO+), secondary angle beta (cranial+)), degrees.
SEQUENCE = (("AP", 0.0, 0.0), ("lateral", 90.0, 0.0), ("oblique LAO 45, cranial 15", 45.0, 15.0))

#: A view the twin never sees, to show collimation and 3D boxes from a new direction.
NOVEL = ("novel view RAO 30, caudal 20", -30.0, -20.0)

#: Table columns: key, header, format.
COLUMNS = (
    ("prompt", "prompt", "{}"),
    ("mode", "mode", "{}"),
    ("views", "views", "{}"),
    ("centroid_error_mm", "centroid error (mm)", "{:.1f}"),
    ("bbox_precision", "bbox precision", "{:.2f}"),
    ("bbox_recall", "bbox recall", "{:.2f}"),
)


def progress(items: Iterable[T], *, desc: str, total: int | None = None, enabled: bool = True) -> Iterator[T]:
    """Iterate with a tqdm progress bar on a terminal when tqdm (the `progress` extra) is installed."""
    if enabled and sys.stderr.isatty():
        try:
            from tqdm import tqdm
        except ImportError:
            pass
        else:
            yield from tqdm(items, desc=desc, total=total, leave=False)
            return
    yield from items


def _status(message: str, enabled: bool) -> None:
    """One line of progress on stderr (stdout keeps only the table)."""
    if enabled:
        print(message, file=sys.stderr, flush=True)


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]] = COLUMNS) -> str:
    """A plain-text table of result rows (missing or NaN values print as "-")."""
    header = [title for _, title, _ in columns]
    body = []
    for row in rows:
        cells = []
        for key, _, fmt in columns:
            value = row.get(key)
            missing = value is None or (isinstance(value, float) and math.isnan(value))
            cells.append("-" if missing else fmt.format(value))
        body.append(cells)
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


@dataclass
class DemoResult:
    """What `run_demo` produced: one row per prompt (see `COLUMNS`), the files written, the live objects
    and the wall time of the localization of every prompt (one fused pass), seconds."""

    rows: list[dict[str, Any]]
    files: list[Path]
    twin: Any
    phantom: Any
    localizations: list[Any] = field(default_factory=list)
    seconds: float = 0.0


def run_demo(
    output: str | Path | None = "demo_output",
    *,
    prompts: Sequence[str] = DEFAULT_PROMPTS,
    seed: int = 0,
    device: str = "cpu",
    severity: float = 0.0,
    image_size: int = 256,
    spacing_mm: float = 3.0,
    grid_mm: float = 3.0,
    figure: bool = True,
    show_progress: bool = True,
) -> DemoResult:
    """Acquire, localize, score and draw (see the module docstring).

    Parameters
    ----------
    output : folder, or None to write nothing
        Receives ``demo.png`` (the figure), ``results.json`` (the table) and ``session.json`` +
        ``session.json.npz`` (the twin's views and their images, reloadable with
        `fluorotwin.io.load_session`).
    prompts : sequence of str
        Anatomy to localize (anything `fluorotwin.anatomy.resolve` knows).
    seed : int
        Phantom and segmentation-error seed.
    device : "cpu" or "cuda"
    severity : float >= 0
        Oracle segmentation error strength (0: exact projected masks).
    image_size : int
        Detector pixels per side (the Loop-X panel, 432 mm, read out at this size).
    spacing_mm : float
        Phantom voxel size, mm.
    grid_mm : float
        Voxel size of the twin's fusion grid, mm (the paper's 3 mm by default).
    figure : bool
        Draw the figure (needs matplotlib, the `viz` extra).

    Returns
    -------
    DemoResult; rows hold prompt, mode ("3d"/"2d"), views (count), centroid_error_mm (to the ground-truth
    centroid of the part of the structure the current image shows), bbox_precision and bbox_recall
    (box definition of `fluorotwin.metrics`, ground truth restricted to the current view).
    """
    from . import metrics
    from .phantom import torso
    from .segment import OracleSegmenter
    from .segment.protocol import check_prompts
    from .twin import DigitalTwin
    from .views import View

    if figure:
        from . import viz

        viz._mpl()  # the viz extra's ImportError now, not after a minute of work
    prompts = check_prompts(prompts)  # a bare string would be read letter by letter
    if not prompts:
        raise ValueError("prompts: expected at least one prompt, got none")
    if not (isinstance(image_size, int) and 16 <= image_size <= 2880):
        raise ValueError(f"image_size: expected an integer number of pixels in [16, 2880], "
                         f"got {image_size!r}")
    _status(f"building the synthetic torso phantom ({spacing_mm:g} mm voxels) ...", show_progress)
    phantom = torso(seed=seed, spacing_mm=spacing_mm)
    centroids = torch.stack([torch.as_tensor(phantom.centroid(p), dtype=torch.float64) for p in prompts])
    isocenter = tuple(centroids.mean(0).tolist())
    preset = LOOP_X.replace(pixels=(image_size, image_size), isocenter=isocenter)
    segmenter = OracleSegmenter(phantom, severity=severity, seed=seed, device=device)
    twin = DigitalTwin(segmenter, spacing_mm=grid_mm, device=device)
    views = []
    _status(f"acquiring {len(SEQUENCE)} simulated Loop-X views ({image_size} x {image_size} DRRs) ...",
            show_progress)
    for i, (name, alpha, beta) in enumerate(progress(SEQUENCE, desc="acquire", enabled=show_progress)):
        pose = preset.replace(alpha=alpha, beta=beta)
        camera = pose.camera()
        image = phantom.drr(camera)
        view = View(image, camera, timestamp=float(i), view_id=name, pose=pose)
        twin.add(view)
        views.append(view)
    current = views[-1].camera
    from .backproject import numba_available

    compile_note = ""
    if device == "cpu" and numba_available():
        from ._kernels import fusion_numba

        if not fusion_numba.cached():
            # backproject answers with its torch backend (bit-identical) while numba compiles; the process
            # waits for that compile at exit so that the next run starts with the compiled kernels.
            compile_note = (" (first run: the compiled fusion kernels are built in the background, about "
                            "half a minute, and cached for the next runs; the pure-torch kernels answer "
                            "meanwhile)")
    _status(f"localizing {len(prompts)} prompts from {len(views)} views{compile_note} ...", show_progress)
    start = time.perf_counter()
    # One fused pass for every prompt: each view is segmented once and the grid is shared.
    localizations = twin.localize_many(list(prompts))
    seconds = time.perf_counter() - start
    # Ground truth as the paper evaluates it: the structure's voxels that the current image shows.
    truths = {p: metrics.restrict_to_view(phantom.mask(p), phantom.grid, current) for p in prompts}
    rows = []
    for prompt, loc in zip(prompts, localizations):
        truth = truths[prompt]
        row = {"prompt": prompt, "mode": loc.mode, "views": len(loc.views), "centroid_error_mm": float("nan"),
               "bbox_precision": float("nan"), "bbox_recall": float("nan")}
        if loc.found and bool(truth.any()):
            true_centroid = metrics.mask_centroid(truth, phantom.grid)
            row["centroid_error_mm"] = metrics.centroid_error(loc.centroid, true_centroid)
        if loc.bbox is not None:
            pr = metrics.bbox_precision_recall(loc.bbox, truth, phantom.grid)
            row["bbox_precision"], row["bbox_recall"] = pr.precision, pr.recall
        rows.append(row)
    files: list[Path] = []
    if output is not None:
        from . import io

        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        summary = {"seed": seed, "severity": severity, "localize_seconds": seconds, "rows": rows}
        (out / "results.json").write_text(json.dumps(summary, indent=2))
        files += [out / "results.json", io.save_session(twin, out / "session.json"),
                  io.archive_path(out / "session.json")]
        if figure:
            _status("drawing the figure ...", show_progress)
            fig = demo_figure(phantom, twin, views, localizations, truths, preset,
                              show_progress=show_progress)
            fig.savefig(out / "demo.png", dpi=110)
            files.append(out / "demo.png")
    return DemoResult(rows, files, twin, phantom, localizations, seconds)


def demo_figure(phantom: Any, twin: Any, views: Sequence[Any], localizations: Sequence[Any],
                truths: dict[str, torch.Tensor], preset: CArmPose, *, show_progress: bool = False) -> Any:
    """The demo's figure: the acquired views with their segmentations, a novel view with the twin's
    collimation rectangles and projected 3D boxes over the true masks, and the 3D reconstruction against
    `truths` (prompt -> (I, J, K) bool ground truth on the phantom's grid)."""
    from matplotlib.figure import Figure

    from . import viz
    from .reconstruction import Reconstruction

    prompts = [loc.prompt for loc in localizations]
    colors = {p: viz.PALETTE[i % len(viz.PALETTE)] for i, p in enumerate(prompts)}
    fig = Figure(figsize=(16, 10.5), layout="constrained")
    grid = fig.add_gridspec(2, 3)
    for i, view in enumerate(progress(views, desc="figure", enabled=show_progress)):
        logits = twin.segment(view, prompts)
        ax = fig.add_subplot(grid[0, i])
        pose = view.pose
        viz.overlay(view, dict(zip(prompts, logits)), colors=colors, ax=ax,
                    title=f"{view.view_id} (α={pose.alpha:g}°, β={pose.beta:g}°): segmentation,\n"
                          "as seen from the source")
    name, alpha, beta = NOVEL
    novel = preset.replace(alpha=alpha, beta=beta).camera()
    truth = {p: phantom.project_mask(p, novel) for p in prompts}
    rects = {loc.prompt: twin.collimation(loc.prompt, novel) for loc in localizations if loc.found}
    boxes = {loc.prompt: loc.bbox for loc in localizations if loc.bbox is not None}
    novel_ax = fig.add_subplot(grid[1, 0])
    viz.overlay(phantom.drr(novel), truth, camera=novel, rect=rects, box=boxes, colors=colors, ax=novel_ax,
                title=f"{name}, never acquired: collimation (dashed),\n"
                      "3D boxes, 90% centroid regions (dotted), true masks")
    for loc in localizations:
        if loc.uncertainty is not None:
            viz.uncertainty_ellipse(novel_ax, loc.uncertainty, novel, color=colors[loc.prompt])
    found = [loc for loc in localizations if loc.reconstruction is not None]
    points = {loc.prompt: loc.reconstruction.points for loc in found}
    truth_sets = {p: Reconstruction.from_mask(phantom.grid, t) for p, t in truths.items() if bool(t.any())}
    viz.plot_scene([v.camera for v in views], points=points, labels=[str(v.view_id) for v in views],
                   ax=fig.add_subplot(grid[1, 1], projection="3d"),
                   title="the acquired cameras (thick edge: image top)\n"
                         "and the reconstruction (world LPS, mm)")
    viz.plot_scene(None, points=points, truth={p: r.points for p, r in truth_sets.items()},
                   box={loc.prompt: loc.bbox for loc in found},
                   truth_box={p: r.bbox for p, r in truth_sets.items()},
                   ax=fig.add_subplot(grid[1, 2], projection="3d"), elev=15, azim=125,
                   title="reconstruction vs ground truth in the current view\n"
                         "(world LPS, mm; seen from the patient's right, behind)")
    fig.suptitle("fluorotwin demo: 3D localization from three simulated C-arm views of the synthetic torso")
    return fig


__all__ = ["COLUMNS", "DEFAULT_PROMPTS", "NOVEL", "SEQUENCE", "DemoResult", "demo_figure", "format_table",
           "progress", "run_demo"]

"""Pictures (matplotlib, the `viz` extra): overlays on X-ray views, 3D scenes, per-prompt result plots.

Every plotting function draws into a new figure (or into `ax` when given) and returns the
`matplotlib.figure.Figure`; none calls `show()`, so they work the same in scripts, tests and notebooks.
For notebooks, `view_png` and `localization_png` render PNG bytes and `scene_html` an interactive
three.js view (trimesh's notebook viewer): what `View`, `Localization` and `DigitalTwin` show as their
`_repr_png_` / `_repr_html_`.

Image convention: images are drawn **as seen from the X-ray source** (the library's convention), row 0
at the top, with axes in pixels (u = column, v = row) and the continuous pixel convention: the image
covers [0, W) x [0, H), pixel (r, c) is the square [c, c+1) x [r, r+1). A logits map at a lower resolution
is stretched over the same detector area, as `fluorotwin.segment` defines logits.

3D convention: world LPS millimetres, x = patient's left, y = posterior, z = superior (head).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from io import BytesIO
from typing import Any

import numpy as np
import torch

from ._checks import check_probability
from .evaluate.tables import PAPER_TABLES, paper_table
from .geometry.camera import Camera
from .geometry.carm import angles_from_direction
from .views import View

#: Corner pairs of a box whose corner i has coordinates (lo or hi per bit of i): the 12 edges join
#: corners that differ in exactly one bit.
_BOX_EDGES = [(i, i ^ (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)]

_WORLD_LABELS = ("x (mm, patient left +)", "y (mm, posterior +)", "z (mm, head +)")


def _mpl() -> Any:
    try:
        import matplotlib
        import matplotlib.figure
        import matplotlib.lines
        import matplotlib.patches
        import matplotlib.ticker
    except ImportError as error:
        raise ImportError("fluorotwin.viz needs matplotlib: pip install fluorotwin[viz]") from error
    return matplotlib


def _numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name}: expected an array or tensor of numbers, got {type(x).__name__}") from error


def _new_axes(ax: Any, *, projection: str | None = None, figsize: tuple[float, float] = (6.0, 6.0)) -> Any:
    mpl = _mpl()
    if ax is not None:
        return ax.figure, ax
    # A bare Figure, not pyplot's: no global figure registry to leak into, no backend to switch.
    fig = mpl.figure.Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot(projection=projection)


def _image_2d(image: Any) -> np.ndarray:
    array = _numpy(image, "image")
    if array.ndim == 3:
        array = array[0] if array.shape[0] == 1 else array.mean(0)
    if array.ndim != 2:
        raise ValueError(f"image: expected shape (H, W) or (C, H, W), got {array.shape}")
    return array


def box_corners(box: Any) -> np.ndarray:
    """(8, 3) world mm: corner i of an axis-aligned box takes hi on axis b when bit b of i is set."""
    lo = _numpy(box.lo, "box.lo").reshape(3)
    hi = _numpy(box.hi, "box.hi").reshape(3)
    bits = np.array([[(i >> b) & 1 for b in range(3)] for i in range(8)], dtype=bool)
    return np.where(bits, hi, lo)


#: Colours of labelled structures, in order (blue is kept for ground truth in 3D scenes).
PALETTE = ("tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
           "tab:cyan")


def _labelled(value: Any) -> dict[str | None, Any]:
    """A single item becomes {None: item}; a mapping label -> item is kept (insertion order)."""
    if value is None:
        return {}
    if isinstance(value, Mapping):
        return dict(value)
    return {None: value}


def overlay(
    image: Any,
    scores: Any = None,
    *,
    camera: Camera | None = None,
    rect: Any = None,
    box: Any = None,
    kind: str = "auto",
    colors: Mapping[str, str] | None = None,
    title: str | None = None,
    ax: Any = None,
) -> Any:
    """An X-ray view with highlighted masks or logits, collimation rectangles and projected 3D boxes.

    Parameters
    ----------
    image : (H, W) or (C, H, W) array/tensor, or a View
        Drawn in grey, as seen from the source; with a View its camera is used for `box`.
    scores : (h, w) array/tensor, or mapping label -> (h, w), optional
        Boolean masks, logits (probability = sigmoid) or probabilities; each is drawn as a translucent
        fill whose opacity follows the probability, with its 0.5 contour. (h, w) may be lower than
        (H, W): the map covers the same detector area. Labels (e.g. prompts) name the legend entries.
    camera : Camera, optional
        Needed to project `box` (taken from the View when `image` is one).
    rect : Rect or (u0, v0, u1, v1) pixels, or mapping label -> Rect, optional
        Collimation rectangles, drawn dashed in their label's colour.
    box : Box3D (anything with `.lo`, `.hi` (3,) world mm), or mapping label -> Box3D, optional
        Projected through `camera`; the 12 edges are drawn solid (edges behind the source are left out).
    kind : "auto" | "mask" | "logits" | "probability"
        How to read `scores`; "auto": bool -> mask, values outside [0, 1] -> logits, else probability.
    colors : mapping label -> matplotlib colour, optional
        Default: `PALETTE` in order of first appearance (unlabelled items: the first colour).
    title : str, optional
        Default: "view as seen from the source".

    Returns
    -------
    matplotlib.figure.Figure
    """
    mpl = _mpl()
    if isinstance(image, View):
        camera = camera if camera is not None else image.camera
        if image.image is None:
            raise ValueError("image: the View has no image to draw (a geometry-only view)")
        image = image.image
    picture = _image_2d(image)
    h, w = picture.shape
    score_maps, rects, boxes = _labelled(scores), _labelled(rect), _labelled(box)
    if boxes and camera is None:
        raise ValueError("camera: needed to project box; pass camera= or a View as image")
    palette = dict(colors or {})
    for label in [*score_maps, *rects, *boxes]:
        if label not in palette:
            palette[label] = PALETTE[len(palette) % len(PALETTE)]
    fig, ax = _new_axes(ax)
    extent = (0.0, float(w), float(h), 0.0)
    ax.imshow(picture, cmap="gray", extent=extent, interpolation="nearest")
    for label, values in score_maps.items():
        color = palette[label]
        probability = _probability(values, kind)
        rgba = np.zeros((*probability.shape, 4))
        rgba[..., :3] = mpl.colors.to_rgb(color)
        rgba[..., 3] = 0.55 * probability
        ax.imshow(rgba, extent=extent, interpolation="nearest")
        ph, pw = probability.shape
        if probability.max() > 0.5 > probability.min():
            # Contour on the pixel centres of the (h, w) map, in image pixel coordinates.
            us = (np.arange(pw) + 0.5) * w / pw
            vs = (np.arange(ph) + 0.5) * h / ph
            ax.contour(us, vs, probability, levels=[0.5], colors=[color], linewidths=1.0)
    for label, r in rects.items():
        u0, v0, u1, v1 = _rect(r)
        ax.add_patch(mpl.patches.Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, ec=palette[label],
                                           lw=1.6, ls="--"))
    for label, b in boxes.items():
        corners = torch.as_tensor(box_corners(b), dtype=camera.dtype, device=camera.device)
        uv = camera.project(corners)[0].detach().cpu().numpy()
        for p, q in _BOX_EDGES:
            ax.plot(uv[[p, q], 0], uv[[p, q], 1], color=palette[label], lw=1.2)
    handles = [mpl.patches.Patch(color=palette[label], alpha=0.7, label=label or "segmentation")
               for label in dict.fromkeys([*score_maps, *rects, *boxes])]
    if rects:
        handles.append(mpl.lines.Line2D([], [], color="white", ls="--", label="collimation"))
    if boxes:
        handles.append(mpl.lines.Line2D([], [], color="white", label="3D box, projected"))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_xlabel("u (pixels, column)")
    ax.set_ylabel("v (pixels, row)")
    ax.set_title(title if title is not None else "view as seen from the source")
    if handles:
        _image_legend(ax, handles)
    return fig


def _image_legend(ax: Any, handles: list) -> None:
    """A small legend in the image's lower right corner, white on translucent black."""
    legend = ax.legend(handles=handles, loc="lower right", fontsize="x-small", framealpha=0.6,
                       facecolor="black", labelcolor="white")
    legend.get_frame().set_edgecolor("none")


def _probability(scores: Any, kind: str) -> np.ndarray:
    is_bool = (isinstance(scores, torch.Tensor) and scores.dtype == torch.bool) or (
        isinstance(scores, np.ndarray) and scores.dtype == bool)
    values = _numpy(scores, "scores")
    if values.ndim == 3 and values.shape[0] == 1:
        values = values[0]
    if values.ndim != 2:
        raise ValueError(f"scores: expected one (h, w) map, got shape {values.shape}")
    if kind == "auto":
        kind = "mask" if is_bool else "logits" if (values.min() < 0 or values.max() > 1) else "probability"
    if kind == "logits":
        return 1.0 / (1.0 + np.exp(-np.clip(values, -60, 60)))
    if kind in ("mask", "probability"):
        return np.clip(values, 0.0, 1.0)
    raise ValueError(f"kind: expected 'auto', 'mask', 'logits' or 'probability', got {kind!r}")


def _rect(rect: Any) -> tuple[float, float, float, float]:
    if all(hasattr(rect, k) for k in ("u0", "v0", "u1", "v1")):
        values = (rect.u0, rect.v0, rect.u1, rect.v1)
    else:
        values = tuple(rect)
    if len(values) != 4:
        raise ValueError(f"rect: expected (u0, v0, u1, v1) in pixels, got {rect!r}")
    return tuple(float(v) for v in values)  # type: ignore[return-value]


def plot_scene(
    cameras: Camera | Sequence[Camera] | Sequence[View] | None,
    *,
    points: Any = None,
    truth: Any = None,
    box: Any = None,
    truth_box: Any = None,
    frustum_depth: float | None = None,
    max_points: int = 4000,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    ax: Any = None,
    seed: int = 0,
    elev: float | None = None,
    azim: float | None = None,
) -> Any:
    """The cameras (sources and viewing frusta) and a reconstruction against ground truth, in 3D.

    Parameters
    ----------
    cameras : Camera (batched or not), a sequence of Cameras or Views, or None
        Each is drawn as its source (a dot) and the four edges of its frustum, from the source through
        the image corners to `frustum_depth`; the thick edge is the image's top row (v = 0). None draws
        the anatomy alone, zoomed on it.
    points : (N, 3) world mm, or mapping label -> (N, 3), optional
        Reconstruction points (e.g. `Reconstruction.points`).
    truth : (M, 3) world mm, or mapping label -> (M, 3), optional
        Ground-truth points (e.g. the phantom's mask voxel centres), drawn small and translucent.
    box, truth_box : Box3D, or mapping label -> Box3D, optional
        Reconstructed (solid) and true (dashed) bounding boxes.
    frustum_depth : float, mm, optional
        Default: the depth of the points' centroid along each principal axis (or 1000 mm).
    max_points : int
        Point clouds are randomly subsampled to this many (seeded) to keep the figure light.
    labels : sequence of str, optional
        One label per camera (default "view 0", "view 1", ...).
    elev, azim : float, degrees, optional
        Viewpoint of the 3D axes (matplotlib's `view_init`; azim 90 looks from posterior, +y).

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    One unlabelled structure is drawn orange (reconstruction) against blue (truth); labelled ones (e.g.
    per prompt) take one `PALETTE` colour each for the reconstruction and its boxes, with the truth
    voxels in grey and the true boxes dashed.
    """
    mpl = _mpl()
    cams = _camera_list(cameras) if cameras is not None else []
    if not cams and points is None and truth is None and box is None and truth_box is None:
        raise ValueError("cameras, points, truth, box, truth_box: expected something to draw, got nothing")
    fig, ax = _new_axes(ax, projection="3d", figsize=(7.0, 6.5))
    rng = np.random.default_rng(seed)
    recon, true, boxes, true_boxes = _labelled(points), _labelled(truth), _labelled(box), _labelled(truth_box)
    labels_3d = list(dict.fromkeys([*recon, *true, *boxes, *true_boxes]))
    single = labels_3d == [None]
    # One structure: reconstruction orange, truth blue. Several: one colour per structure for the
    # reconstruction and its boxes, the truth voxels in grey, truth boxes dashed in the structure's colour.
    if single:
        palette, truth_color = {None: "tab:orange"}, "tab:blue"
    else:
        palette, truth_color = {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(labels_3d)}, "0.45"
    clouds = []
    for which, items in (("truth", true), ("points", recon)):
        for label, cloud in items.items():
            xyz = _numpy(cloud, which).reshape(-1, 3)
            clouds.append(xyz)
            if len(xyz) > max_points:
                xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
            if which == "truth":
                ax.scatter(*xyz.T, color=truth_color, s=2.0, alpha=0.2, depthshade=False)
            else:
                ax.scatter(*xyz.T, color=palette[label], s=3, alpha=0.3, depthshade=False)
    nonempty = [c for c in clouds if len(c)]
    target = np.concatenate(nonempty).mean(0) if nonempty else None
    for items, style in ((true_boxes, "--"), (boxes, "-")):
        for label, b in items.items():
            color = truth_color if single and style == "--" else palette[label]
            corners = box_corners(b)
            for p, q in _BOX_EDGES:
                ax.plot(*corners[[p, q]].T, color=color, lw=1.2, ls=style)
    handles = [] if single else [mpl.patches.Patch(color=palette[k], label=k) for k in labels_3d]
    if recon or boxes:
        color = palette[None] if single else "0.1"
        handles.append(mpl.lines.Line2D([], [], color=color, marker="o", ms=4, ls="-" if boxes else "",
                                        label="reconstruction" + (" (dots, solid box)" if boxes else "")))
    if true or true_boxes:
        handles.append(mpl.lines.Line2D([], [], color=truth_color, marker="o" if true else "", ms=3,
                                        ls="--" if true_boxes else "",
                                        label="ground truth" + (" (dashed box)" if true_boxes else "")))
    # Dark2 keeps camera colours apart from the blue truth and orange reconstruction.
    colors = mpl.colormaps["Dark2"]
    names = list(labels) if labels is not None else [f"view {i}" for i in range(len(cams))]
    if len(names) != len(cams):
        raise ValueError(f"labels: expected {len(cams)} labels (one per camera), got {len(names)}")
    for i, cam in enumerate(cams):
        source = _numpy(cam.center, "camera.center")
        depth = frustum_depth if frustum_depth is not None else _frustum_depth(cam, target)
        far = _frustum_far_corners(cam, depth)
        color = colors(i % 8)
        ax.scatter(*source, color=color, s=25, marker="o")
        handles.append(mpl.lines.Line2D([], [], color=color, marker="o", ms=4,
                                        label=f"{names[i]}: source, frustum"))
        for corner in far:
            ax.plot(*np.stack([source, corner]).T, color=color, lw=0.7, alpha=0.8)
        ax.plot(*np.concatenate([far, far[:1]]).T, color=color, lw=1.0)
        # Mark the image's first row (v = 0, the top of the picture) so orientation can be read off.
        ax.plot(*far[:2].T, color=color, lw=3.0)
    _equal_aspect(ax)
    if elev is not None or azim is not None:
        ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel(_WORLD_LABELS[0])
    ax.set_ylabel(_WORLD_LABELS[1])
    ax.set_zlabel(_WORLD_LABELS[2])
    # matplotlib's default 3D ticks overlap in a figure panel (e.g. "150 50 0 -50 -150-200"); five suffice.
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(mpl.ticker.MaxNLocator(5))
    if title is None:
        title = ("cameras (thick edge = image top) and anatomy, world LPS" if cams else
                 "reconstruction vs ground truth, world LPS")
    ax.set_title(title)
    ax.legend(handles=handles, loc="upper left", fontsize="x-small", framealpha=0.7)
    return fig


def _frustum_depth(camera: Camera, target: np.ndarray | None) -> float:
    """Camera depth (mm, along the principal axis) of `target` (3,) world mm; 1000 mm without one."""
    if target is None:
        return 1000.0
    return float((target - _numpy(camera.center, "camera.center")) @ _numpy(camera.principal_axis, "axis"))


def _frustum_far_corners(camera: Camera, depth: float) -> np.ndarray:
    """(4, 3) world mm: image corners (0, 0), (W, 0), (W, H), (0, H) at camera depth `depth` (mm)."""
    h, w = camera.image_size
    corners_uv = torch.tensor([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]], dtype=torch.float64)
    return _numpy(camera.unproject(corners_uv, torch.tensor(depth, dtype=torch.float64)), "corners")


def _camera_list(cameras: Any) -> list[Camera]:
    if isinstance(cameras, Camera):
        return list(cameras) if cameras.batch_shape else [cameras]
    if isinstance(cameras, View):
        return [cameras.camera]
    out = []
    for i, c in enumerate(cameras):
        cam = c.camera if isinstance(c, View) else c
        if not isinstance(cam, Camera) or cam.batch_shape:
            raise TypeError(f"cameras[{i}]: expected an unbatched Camera or a View, got {type(c).__name__}")
        out.append(cam)
    if not out:
        raise ValueError("cameras: expected at least one camera, got none")
    return out


def _equal_aspect(ax: Any) -> None:
    """Equal mm per unit on all three axes (matplotlib 3D stretches each axis by default)."""
    limits = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    center = limits.mean(1)
    radius = (limits[:, 1] - limits[:, 0]).max() / 2
    for setter, c in zip((ax.set_xlim3d, ax.set_ylim3d, ax.set_zlim3d), center):
        setter(c - radius, c + radius)
    ax.set_box_aspect((1, 1, 1))


def plot_per_prompt(
    results: Mapping[str, Any],
    *,
    metric: str = "centroid_error_mm",
    paper: str | None = "3d",
    label: str = "fluorotwin",
    title: str | None = None,
    ax: Any = None,
) -> Any:
    """The paper-style per-prompt bar plot: mean ± standard deviation per prompt, ours beside the paper's.

    Parameters
    ----------
    results : mapping prompt -> per-trial values (list or array of float) or a (mean, std) tuple
        Our numbers for `metric`; NaN trials are left out of the mean.
    metric : str
        "centroid_error_mm", "bbox_precision", "bbox_recall" (paper "3d") or "dice",
        "centroid_error_mm" (paper "2d"); it names the axis and picks the paper column
        ``<metric>_mean`` / ``<metric>_std``.
    paper : "3d", "2d" or None
        Which of the paper's tables to draw beside ours (prompts matched case-insensitively; a prompt the
        paper does not list gets no paper bar).

    Returns
    -------
    matplotlib.figure.Figure, prompts sorted by our mean, horizontal bars with error bars.
    """
    if not results:
        raise ValueError("results: expected at least one prompt, got none")
    ours = {prompt: _mean_std(values, f"results[{prompt!r}]") for prompt, values in results.items()}
    reference: dict[str, tuple[float, float]] = {}
    if paper is not None:
        table = {k.lower(): v for k, v in paper_table(paper).items()}
        column = f"{metric}_mean"
        for prompt in ours:
            row = table.get(prompt.lower())
            if row is not None and column in row:
                reference[prompt] = (row[column], row.get(f"{metric}_std", float("nan")))
    order = sorted(ours, key=lambda p: (math.isnan(ours[p][0]), ours[p][0]))
    n = len(order)
    fig, ax = _new_axes(ax, figsize=(7.5, 1.2 + 0.32 * n))
    y = np.arange(n)
    height = 0.38 if reference else 0.7
    means = [ours[p][0] for p in order]
    stds = [ours[p][1] for p in order]
    ax.barh(y - (height / 2 if reference else 0), means, height, xerr=stds, color="tab:orange",
            label=label, capsize=2, error_kw={"lw": 0.8})
    if reference:
        ref_means = [reference.get(p, (np.nan, np.nan))[0] for p in order]
        ref_stds = [reference.get(p, (np.nan, np.nan))[1] for p in order]
        ax.barh(y + height / 2, ref_means, height, xerr=ref_stds, color="tab:gray",
                label=f"paper ({'3D twin, Table 2' if paper == '3d' else 'single image'})",
                capsize=2, error_kw={"lw": 0.8})
    ax.set_yticks(y, order, fontsize="small")
    ax.invert_yaxis()
    unit = " (mm)" if metric.endswith("_mm") else ""
    ax.set_xlabel(metric.replace("_mm", "").replace("_", " ") + unit + ", mean ± std")
    if not metric.endswith("_mm"):
        ax.set_xlim(0, 1.05)
    else:
        ax.set_xlim(left=0)
    ax.set_title(title if title is not None else f"per prompt: {ax.get_xlabel()}")
    if ax is fig.axes[0] and len(fig.axes) == 1:
        fig.legend(loc="outside lower center", ncols=2, fontsize="small")
    else:
        ax.legend(fontsize="small")
    ax.grid(axis="x", alpha=0.3)
    return fig


def _mean_std(values: Any, name: str) -> tuple[float, float]:
    if isinstance(values, tuple) and len(values) == 2 and all(isinstance(v, int | float) for v in values):
        return float(values[0]), float(values[1])
    array = _numpy(values, name).reshape(-1)
    array = array[np.isfinite(array)]
    if array.size == 0:
        return float("nan"), float("nan")
    return float(array.mean()), float(array.std())


# ============================================================================================ notebooks
def _png(fig: Any, max_size: int) -> bytes:
    """PNG bytes of a figure rendered with its larger side `max_size` pixels."""
    dpi = max_size / max(fig.get_size_inches())
    buffer = BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def _check_max_size(max_size: object) -> int:
    if isinstance(max_size, bool) or not isinstance(max_size, int | np.integer) or max_size < 64:
        raise ValueError(f"max_size: expected an int >= 64 (pixels), got {max_size!r}")
    return int(max_size)


def _picture_of(view: View) -> Any:
    """The view's image, or a black detector of its camera's size for a geometry-only view."""
    return view.image if view.image is not None else np.zeros(view.camera.image_size)


def _view_caption(view: View) -> str:
    """'view <id> · t = <s> s · alpha <deg>, beta <deg>' (angles of the pose, else of the principal axis)."""
    # Long ids (a DICOM SOP Instance UID) keep their distinctive end.
    name = str(view.view_id)
    name = name if len(name) <= 24 else f"…{name[-20:]}"
    parts = [f"view {name}" if view.view_id is not None else "view"]
    if view.timestamp is not None:
        parts.append(f"t = {view.timestamp:g} s")
    if view.pose is not None:
        alpha, beta = view.pose.alpha, view.pose.beta
    else:
        alpha, beta = angles_from_direction(view.camera.principal_axis.detach().cpu())
    parts.append(f"α {alpha:+.1f}°, β {beta:+.1f}°")
    if view.image is None:
        parts.append("no image")
    return " · ".join(parts)


def view_png(view: View, *, max_size: int = 512) -> bytes:
    """A view as a PNG picture: its image as seen from the source, captioned with id, time and angles.

    Parameters
    ----------
    view : View
        A geometry-only view (no image) is drawn as a black detector of its camera's size.
    max_size : int, pixels
        The PNG's larger side.

    Returns
    -------
    bytes, a PNG file. The angles are the pose's DICOM (alpha, beta) in degrees when the view has a pose,
    else those of the camera's principal axis (`fluorotwin.geometry.carm.angles_from_direction`).
    """
    if not isinstance(view, View):
        raise TypeError(f"view: expected a View, got {type(view).__name__}")
    max_size = _check_max_size(max_size)
    fig = overlay(_picture_of(view), camera=view.camera, title=_view_caption(view))
    return _png(fig, max_size)


def uncertainty_ellipse(ax: Any, uncertainty: Any, camera: Camera, *, level: float = 0.9, color: Any = "w",
                        label: str | None = None) -> Any:
    """Draw a centroid's `level` region projected into `camera`'s image (an ellipse, pixels).

    The 3D Gaussian (`fluorotwin.uncertainty.Uncertainty`) is carried through the projection's Jacobian at
    its mean; an unknown direction (the 2D fallback's depth) is left out, so a 2D answer draws its lateral
    error only. Returns the matplotlib patch, or None when the mean is behind the source.
    """
    mpl = _mpl()
    mean = uncertainty.mean.to(torch.float64)
    cam = camera.to(dtype=torch.float64, device="cpu")
    uv0, depth = cam.project(mean)
    if not float(depth) > 0:
        return None
    step = 1e-3  # mm: the projection is smooth; a central difference is exact to ~1e-9 px here
    jacobian = torch.stack([(cam.project(mean + step * e)[0] - cam.project(mean - step * e)[0]) / (2 * step)
                            for e in torch.eye(3, dtype=torch.float64)], -1)
    finite = torch.isfinite(uncertainty.sigmas)
    axes, sigmas = uncertainty.axes[:, finite], uncertainty.sigmas[finite]
    covariance = jacobian @ (axes * sigmas**2) @ axes.T @ jacobian.T
    values, vectors = torch.linalg.eigh(covariance)
    # The chi-square quantile with 2 degrees of freedom.
    scale = math.sqrt(-2.0 * math.log(1.0 - check_probability(level, "level")))
    width, height = (2 * scale * values.clamp(min=0).sqrt()).tolist()[::-1]
    angle = math.degrees(math.atan2(float(vectors[1, 1]), float(vectors[0, 1])))
    patch = mpl.patches.Ellipse(tuple(uv0.tolist()), width, height, angle=angle, fill=False, ls=":", lw=1.5,
                                color=color, label=label)
    ax.add_patch(patch)
    return patch


def localization_png(loc: Any, view: View, *, scores: Any = None, max_size: int = 512) -> bytes:
    """A localization drawn on a view as a PNG: the collimation rectangle, the projected box and centroid.

    Parameters
    ----------
    loc : Localization
        Drawn: the collimation rectangle (dashed: `loc.rect` in the localization's current view —
        `loc.current`, else the one whose `view_id` is `loc.views[0]` —, in any other view `loc.bbox`
        projected into it; none for a 2D result in another view), `loc.bbox` projected through
        `view.camera` (3D mode), and `loc.centroid` projected (a cross). Nothing found: the caption
        says why (`loc.reason`).
    view : View
        The picture (a geometry-only view gives a black detector).
    scores : (h, w) mask, logits or probabilities, optional
        The current view's segmentation of `loc.prompt`, overlaid when given (`overlay`).
    max_size : int, pixels
        The PNG's larger side.

    Returns
    -------
    bytes, a PNG file.
    """
    if not isinstance(view, View):
        raise TypeError(f"view: expected a View, got {type(view).__name__}")
    for attribute in ("prompt", "mode", "views", "centroid", "bbox", "rect"):
        if not hasattr(loc, attribute):
            raise TypeError(f"loc: expected a Localization (with .{attribute}), got {type(loc).__name__}")
    max_size = _check_max_size(max_size)
    label = loc.prompt
    found = loc.centroid is not None
    caption = (f"{label}: {loc.mode.upper()} from {len(loc.views)} view(s)" if found
               else f"{label}: not found" + (f" ({loc.reason})" if getattr(loc, "reason", "") else ""))
    # loc.rect is in the current view's pixels; another view's rectangle is the box projected into it.
    # The view itself when the localization knows it: two views without a view_id compare equal by id.
    current = getattr(loc, "current", None)
    is_current = view is current if current is not None else (
        bool(loc.views) and view.view_id is not None and view.view_id == loc.views[0])
    rect = loc.rect if is_current else (loc.bbox.project(view.camera) if loc.bbox is not None else None)
    fig = overlay(_picture_of(view), {label: scores} if scores is not None else None, camera=view.camera,
                  rect={label: rect} if rect is not None and not rect.is_empty else None,
                  box={label: loc.bbox} if loc.bbox is not None else None,
                  title=f"{caption}\n{_view_caption(view)}")
    if found:
        uv, depth = view.camera.project(loc.centroid.to(view.camera.dtype).to(view.camera.device))
        if float(depth) > 0:  # a centroid behind the source has no place in the picture
            ax = fig.axes[0]
            u, v = _numpy(uv, "uv")
            (marker,) = ax.plot([u], [v], marker="+", ms=14, mew=2.0, color=PALETTE[0], ls="",
                                label="centroid")
            handles = [marker]
            if getattr(loc, "uncertainty", None) is not None:
                region = uncertainty_ellipse(ax, loc.uncertainty, view.camera, color=PALETTE[0],
                                             label="90% region")
                handles += [region] if region is not None else []
            legend = ax.get_legend()
            _image_legend(ax, [*(legend.legend_handles if legend is not None else []), *handles])
    return _png(fig, max_size)


def scene_html(
    cameras: Camera | Sequence[Camera] | Sequence[View],
    box: Any = None,
    mesh: Any = None,
    *,
    points: Any = None,
    frustum_depth: float | None = None,
    height: int = 500,
) -> str:
    """An interactive 3D view (three.js, through trimesh's notebook viewer) of cameras, a box and anatomy.

    Parameters
    ----------
    cameras : Camera (batched or not), or a sequence of Cameras or Views
        Each is drawn as its frustum's edges from the source to the image corners at `frustum_depth`.
    box : Box3D (anything with `.lo`, `.hi` (3,) world mm), optional
        Drawn as its 12 edges.
    mesh : trimesh.Trimesh, optional
        A surface in world mm (e.g. a reconstruction's mesh).
    points : (N, 3) world mm, optional
        A point cloud (e.g. `Reconstruction.points`).
    frustum_depth : float, mm, optional
        Default: the camera depth of the centre of what is drawn (box, mesh, points), else 1000 mm.
    height : int, pixels
        Height of the viewer in the notebook.

    Returns
    -------
    str, an HTML fragment: an iframe whose document embeds the scene as a base64 GLB (world LPS mm) and
    the three.js viewer; geometry names "camera <i>", "box", "mesh", "points".
    """
    # trimesh is a core dependency, imported here because it takes about a second to import.
    import trimesh
    from trimesh.viewer.notebook import scene_to_html

    cams = _camera_list(cameras)
    if isinstance(height, bool) or not isinstance(height, int) or height < 50:
        raise ValueError(f"height: expected an int >= 50 (pixels), got {height!r}")
    scene = trimesh.Scene()
    centres = []
    if box is not None:
        corners = box_corners(box)
        scene.add_geometry(trimesh.load_path(corners[np.array(_BOX_EDGES)]), geom_name="box")
        centres.append(corners.mean(0))
    if mesh is not None:
        if not isinstance(mesh, trimesh.Trimesh):
            raise TypeError(f"mesh: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        scene.add_geometry(mesh, geom_name="mesh")
        centres.append(np.asarray(mesh.bounds).mean(0))
    if points is not None:
        cloud = _numpy(points, "points").reshape(-1, 3)
        if len(cloud):
            scene.add_geometry(trimesh.PointCloud(cloud, colors=[255, 127, 14, 255]), geom_name="points")
            centres.append(cloud.mean(0))
    target = np.mean(centres, 0) if centres else None
    colors = _mpl().colormaps["Dark2"]
    for i, cam in enumerate(cams):
        depth = frustum_depth if frustum_depth is not None else _frustum_depth(cam, target)
        far = _frustum_far_corners(cam, depth)
        source = _numpy(cam.center, "camera.center")
        # The four rays, the far rectangle: one path per camera, in its colour.
        segments = [np.stack([source, c]) for c in far] + [far[[k, (k + 1) % 4]] for k in range(4)]
        path = trimesh.load_path(np.stack(segments))
        rgba = np.round(np.array(colors(i % 8)) * 255).astype(np.uint8)
        path.colors = np.tile(rgba, (len(path.entities), 1))
        scene.add_geometry(path, geom_name=f"camera {i}")
    document = scene_to_html(scene, escape_quotes=True)
    return (f'<div><iframe srcdoc="{document}" width="100%" height="{height}px" style="border:none;">'
            "</iframe></div>")


__all__ = [
    "PALETTE",
    "PAPER_TABLES",
    "box_corners",
    "localization_png",
    "overlay",
    "paper_table",
    "plot_per_prompt",
    "plot_scene",
    "scene_html",
    "uncertainty_ellipse",
    "view_png",
]

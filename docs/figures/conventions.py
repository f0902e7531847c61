"""Draw docs/figures/conventions.png: world axes, source, detector and its u/v axes for AP and LAO 90°,
plus the pixel convention of the image.

Run from the repository root: `.venv/bin/python docs/figures/conventions.py` (needs the `viz` extra).
The geometry comes from fluorotwin itself (`CArmPose.camera()`), so the figure shows what the code does.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from fluorotwin.geometry.carm import CArmPose

OUT = Path(__file__).with_suffix(".png")
# A small detector keeps the drawing readable; distances are the mobile C-arm's (SID 530, SDD 1020 mm).
POSE = CArmPose(sid=530.0, sdd=1020.0, detector_size=(400.0, 400.0), pixels=(6, 6))
COLORS = {"x": "tab:red", "y": "tab:green", "z": "tab:blue", "u": "tab:orange", "v": "tab:purple"}


def plot(ax, *points, **style) -> None:
    """Draw a polyline through world points (mm), mapped to the plot frame of `to_plot`."""
    xyz = np.array([to_plot(p) for p in points])
    ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], **style)


def to_plot(p) -> np.ndarray:
    """World LPS -> plot axes (x, z, -y): the plot's vertical axis is anterior, as a supine patient lies."""
    p = np.asarray(p, dtype=float)
    return np.array([p[0], p[2], -p[1]])


def arrow(ax, start, vector, color, label, offset=1.12, shift=(0.0, 0.0, 0.0)) -> None:
    """An arrow from a world point along a world vector (mm), labelled past its tip (+ `shift`, plot mm)."""
    s, v = to_plot(start), to_plot(np.asarray(start) + np.asarray(vector)) - to_plot(start)
    ax.quiver(*s, *v, color=color, arrow_length_ratio=0.18, linewidth=2)
    tip = s + offset * v + np.asarray(shift)
    ax.text(*tip, label, color=color, fontsize=9, ha="center", va="center", weight="bold")


def anatomical(direction) -> str:
    """The patient direction (LPS words) closest to a world unit vector."""
    names = (("the patient's left", "the patient's right"), ("posterior", "anterior"),
             ("the head", "the feet"))
    axis = int(np.argmax(np.abs(direction)))
    return names[axis][0 if direction[axis] > 0 else 1]


def draw_view(ax, pose: CArmPose, title: str) -> None:
    cam = pose.camera()
    # Read the u and v directions off the camera itself, so the caption cannot drift from the code.
    rotation = cam.rotation.numpy()
    title = f"{title}\n+u toward {anatomical(rotation[0])}, +v toward {anatomical(rotation[1])}"
    h, w = cam.image_size
    source = cam.center.numpy()
    corner = lambda u, v: cam.unproject(torch.tensor([u, v], dtype=torch.float64), pose.sdd).numpy()  # noqa: E731
    c00, c10, c11, c01 = corner(0, 0), corner(w, 0), corner(w, h), corner(0, h)
    center = corner(w / 2, h / 2)

    # Patient: a torso box, head end marked.
    half = np.array([170.0, 110.0, 320.0])
    for a in (-1, 1):
        for b in (-1, 1):
            for axis in range(3):
                p, q = np.zeros(3), np.zeros(3)
                others = [i for i in range(3) if i != axis]
                p[others], q[others] = [a * half[others[0]], b * half[others[1]]], [a * half[others[0]],
                                                                                     b * half[others[1]]]
                p[axis], q[axis] = -half[axis], half[axis]
                plot(ax, p, q, color="0.75", linewidth=0.8)
    ax.text(*to_plot((-half[0], half[1], -half[2] - 40)), "patient (supine)", color="0.45", fontsize=7,
            ha="center")

    # World axes at the isocentre.
    arrow(ax, (0, 0, 0), (280, 0, 0), COLORS["x"], "+x left", offset=1.0, shift=(0.0, 0.0, -70.0))
    arrow(ax, (0, 0, 0), (0, 280, 0), COLORS["y"], "+y posterior", offset=1.3)
    arrow(ax, (0, 0, 0), (0, 0, 280), COLORS["z"], "+z head", offset=1.35)

    # Source, principal ray, detector with its u (columns) and v (rows) axes from pixel (0, 0)'s corner.
    ax.scatter(*to_plot(source), color="black", s=40, marker="*", depthshade=False)
    ax.text(*(to_plot(source) + np.array([0, 0, 60])), "source", fontsize=9, ha="center")
    plot(ax, source, center, color="black", linestyle="--", linewidth=1)
    plot(ax, c00, c10, c11, c01, c00, color="0.2", linewidth=1.5)
    poly = np.array([to_plot(c) for c in (c00, c10, c11, c01)])
    ax.add_collection3d(Poly3DCollection([poly], facecolor="0.85", alpha=0.5, edgecolor="none"))
    # Label the panel by its corner opposite pixel (0, 0), away from the u and v arrows drawn from there.
    label = to_plot(c11) + 0.25 * (to_plot(c11) - to_plot(center))
    ax.text(*label, "detector", fontsize=9, ha="center", color="0.3")
    arrow(ax, c00, 0.85 * (c10 - c00), COLORS["u"], "+u (column c)", offset=1.3)
    arrow(ax, c00, 0.85 * (c01 - c00), COLORS["v"], "+v (row r)", offset=1.3)
    ax.scatter(*to_plot(c00), color="black", s=14, depthshade=False)
    ax.text(*(to_plot(c00) + 0.6 * (to_plot(c00) - to_plot(center))), "pixel (0, 0)", fontsize=7,
            ha="center")

    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (mm): right → left", fontsize=8)
    ax.set_ylabel("z (mm): feet → head", fontsize=8)
    ax.set_zlabel("−y (mm): posterior → anterior", fontsize=8)
    ax.tick_params(labelsize=6)
    lim = 620
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-lim, lim)
    ax.set_box_aspect((1, 1, 1))


def draw_pixels(ax) -> None:
    w, h = 4, 3
    for r in range(h):
        for c in range(w):
            ax.add_patch(plt.Rectangle((c, r), 1, 1, fill=False, edgecolor="0.5"))
            ax.plot(c + 0.5, r + 0.5, "k.", markersize=4)
    ax.annotate("pixel (r=1, c=2)\ncentre (u, v) = (2.5, 1.5)", xy=(2.5, 1.5), xytext=(3.2, 3.55),
                fontsize=8, arrowprops={"arrowstyle": "->", "color": "0.3"}, ha="center")
    ax.plot(w / 2, h / 2, marker="+", color="tab:red", markersize=12, mew=2)
    ax.annotate("(W/2, H/2): centred\nprincipal point", xy=(w / 2, h / 2), xytext=(0.9, 3.55), fontsize=8,
                color="tab:red", arrowprops={"arrowstyle": "->", "color": "tab:red"}, ha="center")
    ax.annotate("", xy=(1.3, -0.25), xytext=(0, -0.25),
                arrowprops={"arrowstyle": "->", "color": COLORS["u"], "lw": 2})
    ax.text(1.45, -0.25, "+u (column c)", color=COLORS["u"], va="center", fontsize=9, weight="bold")
    ax.annotate("", xy=(-0.25, 1.3), xytext=(-0.25, 0),
                arrowprops={"arrowstyle": "->", "color": COLORS["v"], "lw": 2})
    ax.text(-0.25, 1.45, "+v (row r)", color=COLORS["v"], ha="center", va="top", rotation=90, fontsize=9,
            weight="bold")
    ax.text(0, -0.6, "(0, 0): corner of pixel (0, 0)", fontsize=7, ha="left", va="center")
    ax.text(w + 0.05, h + 0.05, "(W, H)", fontsize=7, ha="left", va="top")
    ax.text(w / 2, -1.1, "grid_sample(align_corners=False): u_norm = 2u/W − 1 = −1 at u = 0, +1 at u = W",
            fontsize=7, ha="center")
    ax.set_xlim(-0.9, w + 0.6)
    ax.set_ylim(h + 1.0, -1.4)  # rows grow downward, as the image is stored
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title("Pixels: image[..., r, c], W = 4, H = 3", fontsize=11)


def main() -> None:
    fig = plt.figure(figsize=(15, 5.6))
    ax1 = fig.add_subplot(1, 3, 1, projection="3d")
    draw_view(ax1, POSE, "AP: α = 0°, β = 0°\nsource posterior, detector anterior")
    ax2 = fig.add_subplot(1, 3, 2, projection="3d")
    draw_view(ax2, POSE.replace(alpha=90.0), "LAO 90°: α = 90°, β = 0°\ndetector on the patient's left")
    for ax in (ax1, ax2):
        ax.view_init(elev=30, azim=-62)
    draw_pixels(fig.add_subplot(1, 3, 3))
    fig.suptitle("fluorotwin conventions: world = patient LPS (mm); camera at the source, +z toward the "
                 "detector; the image as seen from the source", fontsize=12, y=0.99)
    fig.tight_layout(rect=(0, 0.03, 1, 0.93))
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

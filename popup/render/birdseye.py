"""The bird's-eye plot of a scene (matplotlib, Agg backend): road, trajectories, boxes, camera, collisions.

World frame of :mod:`popup.geometry` seen from above, metres, equal axes:
the road's carriageway (grey, lane lines dashed), each actor's path in its
track colour with its box outline every second (its position at the first
time filled), the camera's path with a view wedge at the first time, and
each collision as a red cross labelled with its time and actors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..scene import EGO, Scene
from ..scene_builder.collisions import footprints
from .style import TRACK_COLOURS

EGO_COLOUR = "#4060ff"
BOX_EVERY = 1.0
"""Seconds between drawn box outlines."""


def _offset(line: NDArray, d: float) -> NDArray[np.float64]:
    """The polyline ``(m, 2)`` shifted ``d`` [m] to its left."""
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return line + d * np.column_stack([-tangent[:, 1], tangent[:, 0]])


def plot_birdseye(scene: Scene, path: Path, title: str | None = None) -> Path:
    """Write the bird's-eye PNG of ``scene`` to ``path`` and return it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    road = scene.road
    left, right = _offset(road.centerline, road.lanes_left * road.lane_width), \
        _offset(road.centerline, -road.lanes_right * road.lane_width)
    extent = np.vstack([left, right, scene.camera.position[:, :2]] +
                       [a.pose[a.present, :2] for a in scene.actors])
    span = np.ptp(extent, axis=0) + 10.0
    fig, ax = plt.subplots(figsize=(11, float(np.clip(11 * span[1] / span[0] + 1.2, 3.5, 9))), dpi=110)
    ax.add_patch(Polygon(np.vstack([left, right[::-1]]), closed=True, color="#d8d8d8", zorder=0, label="road"))
    for lane in range(-road.lanes_right + 1, road.lanes_left):
        line = _offset(road.centerline, lane * road.lane_width)
        ax.plot(line[:, 0], line[:, 1], color="white" if lane else "#f0c000", lw=1, ls="--", zorder=1)

    every = max(int(round(BOX_EVERY * scene.rate)), 1)
    cars = [a for a in scene.actors if a.kind != EGO]
    for actor in scene.actors:
        colour = EGO_COLOUR if actor.kind == EGO else _rgb(TRACK_COLOURS[cars.index(actor) % len(TRACK_COLOURS)])
        present = np.flatnonzero(actor.present)
        if not len(present):
            continue
        xy = actor.pose[present, :2]
        ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=1.5, zorder=3, path_effects=_outline(3.0), label=actor.id)
        prints = footprints(actor)
        for j, k in enumerate(present[::every]):
            ax.add_patch(Polygon(prints[k], closed=True, fill=j == 0, facecolor=colour, edgecolor="black"
                                 if j == 0 else colour, lw=1.2, zorder=4, path_effects=_outline(2.2)))
        ax.annotate(actor.id, xy[0], textcoords="offset points", xytext=(4, 6), fontsize=8, zorder=6)

    cam = scene.camera.position[:, :2]
    ax.plot(cam[:, 0], cam[:, 1], color="black", lw=1, ls=":", zorder=2)
    fwd = scene.camera.rotation[0][:2, 2]
    half_fov = np.arctan2(0.5 * scene.camera.camera.width, scene.camera.camera.f)
    heading = np.arctan2(fwd[1], fwd[0])
    reach = 0.25 * float(np.ptp(np.concatenate([road.centerline[:, 0], cam[:, 0]])) or 20.0)
    wedge = [cam[0]] + [cam[0] + reach * np.array([np.cos(a), np.sin(a)])
                        for a in (heading + half_fov, heading - half_fov)]
    ax.add_patch(Polygon(np.array(wedge), closed=True, color="black", alpha=0.12, zorder=2))
    ax.plot(*cam[0], marker="^", color="black", ms=8, zorder=5, ls="none", label="camera")
    for c in scene.collisions:
        ax.plot(*c.position, marker="x", color="red", ms=12, mew=3, zorder=7, ls="none")
        ax.annotate(f"collision {c.actors[0]} / {c.actors[1]}\nt = {c.time:.1f} s", tuple(c.position),
                    textcoords="offset points", xytext=(8, -18), color="red", fontsize=8, zorder=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (camera forward at the first frame)")
    ax.set_ylabel("y [m] (left)")
    ax.set_title(title or f"bird's-eye view, boxes every {BOX_EVERY:g} s")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def _rgb(bgr: tuple[int, int, int]) -> tuple[float, float, float]:
    """An OpenCV BGR colour as matplotlib RGB in [0, 1]."""
    return bgr[2] / 255, bgr[1] / 255, bgr[0] / 255


def _outline(width: float) -> list:
    """A dark stroke of ``width`` [pt] under a line, so light colours read on the grey road."""
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=width, foreground="#202020")]

"""The bird's-eye plot of a scene (matplotlib, Agg backend): road, trajectories, boxes, camera, collisions.

World frame of :mod:`popup.geometry` seen from above, metres, equal axes:
the road's carriageway (grey, lane lines dashed), each actor's path in its
track colour with its box outline every second (its position at the first
time filled), the camera's path with a view wedge at the first time, and
each collision as a red cross, labelled with its time and actors in the lower left corner.

A scene with joint posterior samples also shows, per actor, a fan of up to
:data:`FAN` sample paths (thin, translucent) and the 2-sigma ellipse of its
bottom centre over the samples every second; its contacts are labelled with
their probability and first-contact range (a contact of the mean alone, of
unknown probability, says so), in red when likely (:data:`popup.scene.LIKELY_CONTACT`) and grey when not.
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
FAN = 30
"""Most sample paths drawn per actor."""
SIGMAS = 2.0
"""The uncertainty ellipses' size: this many standard deviations."""
WEDGE_MIN_M = 20.0
"""The view wedge's least depth [m], for scenes whose actors are all near the camera."""


def ellipse(cov: NDArray, sigmas: float = SIGMAS, points: int = 48) -> NDArray[np.float64]:
    """The ``sigmas`` ellipse ``(points, 2)`` [m] about the origin of a 2-D covariance ``cov`` [m^2]."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    a = np.linspace(0, 2 * np.pi, points)
    return (v * (sigmas * np.sqrt(np.maximum(w, 0.0)))) @ np.stack([np.cos(a), np.sin(a)])  # (2, points)


def view_wedge(scene: Scene) -> NDArray[np.float64]:
    """The camera's horizontal field of view at the first time as a triangle ``(3, 2)`` [m] (world x, y):
    from the camera, as deep as the farthest actor it saw (so the wedge reaches every car drawn), at least
    :data:`WEDGE_MIN_M`."""
    cam = scene.camera.position[0, :2]
    fwd = scene.camera.rotation[0][:2, 2]
    half_fov = np.arctan2(0.5 * scene.camera.camera.width, scene.camera.camera.f)
    heading = np.arctan2(fwd[1], fwd[0])
    seen = [a.pose[a.present, :2] for a in scene.actors if a.kind != EGO and a.present.any()]
    far = max((float(np.max(np.linalg.norm(xy - cam, axis=1))) for xy in seen), default=0.0)
    # The triangle's far side is reach cos(half_fov) deep: this keeps an actor ``far`` away inside it.
    reach = max(far, WEDGE_MIN_M) / np.cos(half_fov)
    return np.array([cam] + [cam + reach * np.array([np.cos(a), np.sin(a)])
                             for a in (heading + half_fov, heading - half_fov)])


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
        cov = actor.cov_xy()
        if actor.samples is not None and cov is not None:
            for sample in actor.samples[:FAN]:
                ax.plot(sample[present, 0], sample[present, 1], color=colour, lw=0.6, alpha=0.3, zorder=2.5)
            for k in present[::every]:
                ring = ellipse(cov[k]).T + actor.pose[k, :2]
                ax.plot(ring[:, 0], ring[:, 1], color=colour, lw=1.0, ls="-", zorder=4.5,
                        path_effects=_outline(1.8))
        prints = footprints(actor)
        for j, k in enumerate(present[::every]):
            ax.add_patch(Polygon(prints[k], closed=True, fill=j == 0, facecolor=colour, edgecolor="black"
                                 if j == 0 else colour, lw=1.2, zorder=4, path_effects=_outline(2.2)))
        ax.annotate(actor.id, xy[0], textcoords="offset points", xytext=(4, 6), fontsize=8, zorder=6)

    cam = scene.camera.position[:, :2]
    ax.plot(cam[:, 0], cam[:, 1], color="black", lw=1, ls=":", zorder=2)
    ax.add_patch(Polygon(view_wedge(scene), closed=True, color="black", alpha=0.12, zorder=2))
    ax.plot(*cam[0], marker="^", color="black", ms=8, zorder=5, ls="none", label="camera")
    for i, c in enumerate(scene.collisions):
        colour = "red" if c.likely else "dimgray"  # an unlikely contact is listed, not alarmed
        ax.plot(*c.position, marker="x", color=colour, ms=12 if c.likely else 7, mew=3 if c.likely else 1.5,
                zorder=7, ls="none")
        if c.probability is None:
            label = f"contact {c.actors[0]} / {c.actors[1]} (mean only, probability unknown)\nt = {c.time:.1f} s"
        else:
            lo, hi = c.time_range or (c.time, c.time)
            unlikely = "" if c.likely else ", unlikely"
            label = (f"contact {c.actors[0]} / {c.actors[1]}: p = {c.probability:.2f}{unlikely}\n"
                     f"t = {c.time:.2f} s (10-90%: {lo:.2f}-{hi:.2f} s)")
            if c.position_std is not None:
                ring = ellipse(np.diag(np.asarray(c.position_std) ** 2)).T + c.position
                ax.plot(ring[:, 0], ring[:, 1], color=colour, lw=1.0, ls=":", zorder=7)
        # In the lower left corner, a thin line to the contact: beside it, the label hid the cars in contact.
        ax.annotate(label, tuple(c.position), xytext=(0.01, 0.02 + 0.11 * i), textcoords="axes fraction",
                    color=colour, fontsize=8, zorder=7, va="bottom",
                    arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.6, "shrinkB": 6},
                    bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "alpha": 0.85, "edgecolor": colour})
    # The road, the camera and the actors set the view; the wedge and the labels are clipped to it.
    lo, hi = extent.min(axis=0) - 5.0, extent.max(axis=0) + 5.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (camera forward at the first frame)")
    ax.set_ylabel("y [m] (left)")
    sampled = scene.samples is not None
    ax.set_title(title or f"bird's-eye view, boxes every {BOX_EVERY:g} s" +
                 (f"; {min(FAN, scene.samples.size)} of {scene.samples.size} joint samples and "
                  f"{SIGMAS:g}-sigma ellipses" if sampled and scene.samples is not None else ""))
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

"""What the estimators see of one target: its kept lines grouped by frame, and the paper's state bounds."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..annotations import Annotations
from ..errors import InputError

BOUNDS = ((-30.0, 30.0), (-4.0, 4.0), (1.0, 140.0), (0.0, np.pi), (500.0, 1000.0))
"""The paper's bounds: x, y, z [m], yaw [rad], f [px]."""
KITTI_WIDTH_PX = 1242
"""The width of KITTI's frames [px], the images the paper's focal bounds were set for."""


def focal_bounds(width_px: float) -> tuple[float, float]:
    """The focal length's prior range [px] for frames ``width_px`` wide: the paper's 500-1000 px on KITTI's
    1242-px frames scaled with the width, i.e. a horizontal field of view of 63.7-102.3 deg at any
    resolution (a 1920-px dash-cam: 773-1546 px)."""
    lo, hi = BOUNDS[4]
    return lo * width_px / KITTI_WIDTH_PX, hi * width_px / KITTI_WIDTH_PX


class FrameLines(NamedTuple):
    """The lines kept for one target in one frame.

    ``points (M, 2, 2)`` [px], ``entries (M,)`` index ENTRIES, ``sets (M,)``
    numbers the annotation set (worker) each line came from.
    """

    frame: int
    time: float
    points: NDArray[np.float64]
    entries: NDArray[np.int64]
    sets: NDArray[np.int64]

    def subset(self, mask: NDArray[np.bool_]) -> FrameLines:
        return self._replace(points=self.points[mask], entries=self.entries[mask], sets=self.sets[mask])

    @property
    def present(self) -> NDArray[np.bool_]:
        """Which entries (length, width, height) have at least one line."""
        return np.array([np.any(self.entries == e) for e in range(3)])


def frame_lines(ann: Annotations, target: str) -> list[FrameLines]:
    """The target's kept lines grouped by frame, for every frame of the video in order."""
    out = []
    for fr in ann.video.frames:
        subs = [s for s in ann.submissions if s.frame == fr.index and s.target == target]
        pts = [ln.points for s in subs for ln in s.lines]
        out.append(FrameLines(
            frame=fr.index, time=fr.time,
            points=np.array(pts, dtype=float).reshape(-1, 2, 2),
            entries=np.array([ln.entry for s in subs for ln in s.lines], dtype=np.int64),
            sets=np.array([i for i, s in enumerate(subs) for _ in s.lines], dtype=np.int64),
        ))
    return out


def check_config(config: NamedTuple, least: dict[str, int], positive: tuple[str, ...]) -> None:
    """An estimator configuration's integers at least ``least[name]`` and ``positive`` numbers finite and > 0."""
    for name, lo in least.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            flag = "--" + name if name in ("particles", "window") else name
            raise InputError(None, flag, f"expected an integer >= {lo}, found {value!r}")
    for name in positive:
        value = getattr(config, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise InputError(None, name, f"expected a positive number, found {value!r}")

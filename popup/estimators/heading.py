"""The front of a box from the workers' answers: dimension lines alone cannot tell front from back.

A worker who draws a length line may say which end is the vehicle's front
(``front_end``).  For a state, each such answer votes for the yaw as estimated
or for the yaw turned by pi: the line's front end should lie nearer the
projected centre of the box's front face than of its back face.  States with
more votes against flip; states without answers follow the nearest state with
answers (a vehicle does not turn round between frames).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..annotations import Submission
from ..geometry import FRONT_FACE, Camera, Dimensions, ground_cuboid_corners, project_points

BACK_FACE = np.array([3, 2, 6, 7], dtype=np.intp)
"""Corners of the back face (KITTI devkit order), opposite :data:`popup.geometry.FRONT_FACE`."""


def front_votes(states: NDArray, dims: Dimensions, camera: Camera, answers: list[list[NDArray]],
                ground: NDArray | None = None) -> NDArray[np.int64]:
    """Per state ``(n, 5)``: answers for the yaw as it is minus answers for it turned by pi.

    ``answers[i]`` holds, for state i, each answered length line as ``(2, 2)`` [px] with its front end first;
    ``ground`` is the camera-from-ground rotation the boxes stand upright in (None: a level camera).
    """
    votes = np.zeros(len(states), dtype=np.int64)
    for i, lines in enumerate(answers):
        if not lines or not np.all(np.isfinite(states[i])):
            continue
        x, y, z, yaw, f = states[i]
        corners = ground_cuboid_corners(x, y, z, yaw, dims, ground)
        if corners[:, 2].min() <= 0.1:
            continue
        px = project_points(corners, f, camera.cx, camera.cy)
        front, back = px[FRONT_FACE].mean(axis=0), px[BACK_FACE].mean(axis=0)
        for line in lines:
            as_is = np.linalg.norm(line[0] - front) + np.linalg.norm(line[1] - back)
            turned = np.linalg.norm(line[0] - back) + np.linalg.norm(line[1] - front)
            votes[i] += 1 if as_is < turned else -1
    return votes


def answered_lines(submissions: list[Submission], frames: NDArray) -> list[list[NDArray]]:
    """The answered length lines of one target's submissions by state, front end first."""
    row = {int(f): i for i, f in enumerate(frames)}
    out: list[list[NDArray]] = [[] for _ in frames]
    for s in submissions:
        for ln in s.lines:
            if ln.entry == 0 and ln.front_end is not None and s.frame in row:
                out[row[s.frame]].append(ln.points[[ln.front_end, 1 - ln.front_end]])
    return out


def apply_front_answers(states: NDArray, votes: NDArray) -> NDArray[np.float64]:
    """``states`` with yaw turned by pi where the answers say so (and, without answers, as the nearest
    state with answers was turned)."""
    out = np.array(states, dtype=float)
    answered = np.flatnonzero(votes != 0)
    if not len(answered):
        return out
    for i in range(len(out)):
        j = i if votes[i] != 0 else answered[np.argmin(np.abs(answered - i))]
        if votes[j] < 0:
            out[i, 3] = np.mod(out[i, 3] + np.pi, 2 * np.pi)
    return out

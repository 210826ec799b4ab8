"""The front of a box from the workers' answers: dimension lines alone cannot tell front from back.

A worker who draws a length line may say which end is the vehicle's front
(``front_end``).  For a state, each such answer votes for the yaw as estimated
or for the yaw turned by pi: the line's front end should lie nearer the
projected centre of the box's front face than of its back face.  A vehicle does
not turn round between frames, so the votes are pooled over the track: its yaw is
first made continuous (no step of more than 90 degrees between states), then the
whole track turns by pi when more answers are against it than for it.  Per state,
a car seen end-on (its length line nearly along the line of sight) gets few and
fragile votes: kitti-0001's parked kitti-4 had 3 against at its first frame and
21 for over its seven frames.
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


def continuous_yaw(yaw: NDArray) -> NDArray[np.float64]:
    """``yaw`` [rad] with each finite value turned by pi where that brings it within 90 degrees of the
    previous finite one (NaN kept), in [0, 2 pi)."""
    out = np.array(yaw, dtype=float)
    prev = np.nan
    for i, y in enumerate(out):
        if not np.isfinite(y):
            continue
        if np.isfinite(prev) and abs(np.angle(np.exp(1j * (y - prev)))) > np.pi / 2:
            y += np.pi
        out[i] = prev = np.mod(y, 2 * np.pi)
    return out


def apply_front_answers(states: NDArray, votes: NDArray) -> NDArray[np.float64]:
    """``states`` with a continuous yaw (:func:`continuous_yaw`), the whole track turned by pi when its
    states' ``votes`` (:func:`front_votes`) sum below zero; unchanged without answers."""
    out = np.array(states, dtype=float)
    if not np.any(votes):
        return out
    yaw = continuous_yaw(out[:, 3])
    # A state turned round to be continuous counts its votes the other way.
    turned = np.abs(np.angle(np.exp(1j * (yaw - out[:, 3])))) > np.pi / 2
    out[:, 3] = np.where(np.isfinite(yaw), yaw, out[:, 3])
    if np.sum(np.where(turned, -votes, votes)) < 0:
        out[:, 3] = np.mod(out[:, 3] + np.pi, 2 * np.pi)
    return out

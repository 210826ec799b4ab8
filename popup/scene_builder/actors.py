"""Tracks to actors: camera-frame states moved to the world, the front resolved, resampled to the scene rate."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator

from ..geometry import Dimensions, yaw_world_from_camera
from ..scene import CAR, EGO, Actor
from ..tracks import FRONT_ANSWERS, Track
from .placement import ok_states

EGO_DIMENSIONS = Dimensions(4.77, 1.82, 1.52)
"""The ego vehicle's box [m]: KITTI's recording car, a VW Passat B6 Variant."""
EGO_CAMERA_AHEAD = 0.3
"""How far the camera sits ahead of the ego box's centre [m] (KITTI: roof rack above the front seats)."""
MOVING_SPEED = 1.0
"""Above this speed [m/s] the direction of travel decides which end of a box is the front."""
TRAVEL_WINDOW = 1.0
"""Time span [s] over which the direction of travel is measured (longer than annotation jitter)."""


def _pchip(t_key: NDArray, values: NDArray, t_out: NDArray) -> tuple[NDArray, NDArray]:
    """Values and time derivatives at ``t_out`` (constant for one key, linear for two)."""
    if len(t_key) == 1:
        return np.repeat(values, len(t_out), axis=0), np.zeros((len(t_out),) + values.shape[1:])
    f = PchipInterpolator(t_key, values, axis=0)
    return f(t_out), f.derivative()(t_out)


def _resolve_front(yaw: NDArray, velocity: NDArray, moving: NDArray) -> NDArray[np.float64]:
    """Yaw [rad], flipped by pi where needed so the heading points along travel where ``moving``,
    then unwrapped.  Where the box barely moves, the end continuous with the nearest moving state is
    the front.
    """
    yaw = np.array(yaw, dtype=float)
    travel = np.arctan2(velocity[:, 1], velocity[:, 0])
    flip = np.cos(yaw - travel) < 0
    yaw[moving & flip] += np.pi
    order = np.argsort(np.where(moving, 0, 1), kind="stable")  # moving states first, then fill outwards
    fixed = moving.copy()
    for i in order:
        if fixed[i]:
            continue
        near = np.flatnonzero(fixed)
        ref = yaw[near[np.argmin(np.abs(near - i))]] if len(near) else (yaw[i - 1] if i > 0 else yaw[i])
        if np.cos(yaw[i] - ref) < 0:
            yaw[i] += np.pi
        fixed[i] = True
    return np.unwrap(yaw)


def track_actor(track: Track, world_from_cam: NDArray, key_index: NDArray, scene_times: NDArray,
                ground: NDArray | None = None) -> Actor | None:
    """One track as an actor; ``world_from_cam[i]`` is the camera pose at the track's i-th usable state and
    ``ground`` the camera-from-ground rotation its yaw is measured in (None: a level camera)."""
    t_key, s, sd = ok_states(track)
    if not len(t_key):
        return None
    rot = world_from_cam[key_index, :3, :3]
    pos = np.einsum("nij,nj->ni", rot, s[:, :3]) + world_from_cam[key_index, :3, 3]
    # The box's bottom centre is on its bottom face; the heading is taken onto the ground.
    yaw = yaw_world_from_camera(s[:, 3], rot if ground is None else rot @ ground)
    ahead, _ = _pchip(t_key, pos[:, :2], np.clip(t_key + TRAVEL_WINDOW / 2, t_key[0], t_key[-1]))
    behind, _ = _pchip(t_key, pos[:, :2], np.clip(t_key - TRAVEL_WINDOW / 2, t_key[0], t_key[-1]))
    span = np.minimum(t_key + TRAVEL_WINDOW / 2, t_key[-1]) - np.maximum(t_key - TRAVEL_WINDOW / 2, t_key[0])
    travel = (ahead - behind) / np.where(span > 0, span, np.inf)[:, None]
    # Moving: faster than MOVING_SPEED and than three times the speed the states' own noise could fake
    # (a distant parked car's depth wanders by metres between frames).
    noise = 3.0 * np.sqrt(2.0) * np.hypot(sd[:, 0], sd[:, 2]) / np.where(span > 0, span, np.inf)
    moving = np.linalg.norm(travel, axis=1) > np.maximum(MOVING_SPEED, np.nan_to_num(noise))
    if moving.any():
        heading = "motion"
        yaw = _resolve_front(np.asarray(yaw), travel, moving)
    else:
        heading = FRONT_ANSWERS if track.heading == FRONT_ANSWERS else "ambiguous"
        yaw = np.unwrap(np.asarray(yaw, dtype=float))

    n = len(scene_times)
    present = (scene_times >= t_key[0] - 1e-9) & (scene_times <= t_key[-1] + 1e-9)
    t_out = np.clip(scene_times[present], t_key[0], t_key[-1])
    p_out, v_out = _pchip(t_key, pos, t_out)
    y_out, w_out = _pchip(t_key, yaw, t_out)

    # World-frame 1-sigma of x, y from the camera-frame covariance diag(sx^2, sy^2, sz^2).
    cov_xy = np.einsum("nij,nj,nij->ni", rot[:, :2], sd[:, :3] ** 2, rot[:, :2])
    # A yaw that may be turned by pi is reported with its std doubled (and at least 90 degrees).
    yaw_sd = sd[:, 3] if heading != "ambiguous" else np.maximum(2 * np.nan_to_num(sd[:, 3]), np.pi / 2)
    std_key = np.column_stack([np.sqrt(cov_xy), yaw_sd])
    std_out = np.column_stack([np.interp(t_out, t_key, std_key[:, j]) for j in range(3)])

    pose = np.full((n, 4), np.nan)
    pose[present] = np.column_stack([p_out, y_out])
    speed = np.full(n, np.nan)
    speed[present] = v_out[:, 0] * np.cos(y_out) + v_out[:, 1] * np.sin(y_out)
    yaw_rate = np.full(n, np.nan)
    yaw_rate[present] = w_out
    std = np.full((n, 3), np.nan)
    std[present] = std_out
    return Actor(track.target, CAR, track.dimensions, present, pose, speed, yaw_rate, std, heading)


def ego_actor(world_from_cam: NDArray, scene_times: NDArray, height: float) -> Actor:
    """The camera's vehicle: its box centre :data:`EGO_CAMERA_AHEAD` behind the camera, on the ground."""
    forward = world_from_cam[:, :3, 2]
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    along = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = world_from_cam[:, :2, 3] - EGO_CAMERA_AHEAD * along
    z = world_from_cam[:, 2, 3] - height
    pos = np.column_stack([xy, z])
    _, vel = _pchip(scene_times, pos[:, :2], scene_times)
    _, yaw_rate = _pchip(scene_times, yaw, scene_times)
    speed = np.sum(vel * along, axis=1)
    n = len(scene_times)
    return Actor(EGO, EGO, EGO_DIMENSIONS, np.ones(n, bool), np.column_stack([pos, yaw]), speed, yaw_rate,
                 np.full((n, 3), np.nan))

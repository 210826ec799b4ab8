"""Scenes with a known answer for the scene-builder and exporter tests.

A junction crash seen by an elevated static camera: world-frame truth, and
the camera-frame tracks an estimator would report for it at 2 Hz.
"""

from __future__ import annotations

import math

import numpy as np

from popup.geometry import Camera, Dimensions, world_from_camera_rotation, yaw_camera_from_world
from popup.tracks import OK, Track, Tracks

CAMERA = Camera(f=720.0, cx=620.0, cy=180.0, width=1242, height=375)
HEIGHT = 6.0  # [m]
PITCH = 0.25  # [rad], positive looking down (popup.geometry.world_from_camera_rotation): down at the junction
A_DIMS = Dimensions(4.2, 1.8, 1.5)
B_DIMS = Dimensions(4.6, 1.9, 1.6)


def truth(t: np.ndarray) -> dict[str, tuple[Dimensions, np.ndarray]]:
    """World poses (x, y, z, yaw) of the two cars at times ``t`` [s]: A drives north, B east, they meet at t = 3 s."""
    a = np.column_stack([np.full_like(t, 30.0), -24.0 + 8.0 * t, np.zeros_like(t), np.full_like(t, math.pi / 2)])
    b = np.column_stack([-1.0 + 10.0 * t, np.full_like(t, -1.75), np.zeros_like(t), np.zeros_like(t)])
    return {"car-a": (A_DIMS, a), "car-b": (B_DIMS, b)}


def first_contact_time(step: float = 0.01) -> float:
    """The first time [s] the two axis-aligned footprints of :func:`truth` overlap (to ``step``)."""
    t = np.arange(0.0, 6.0, step)
    poses = truth(t)
    (da, a), (db, b) = poses["car-a"], poses["car-b"]
    dx = np.abs(a[:, 0] - b[:, 0]) < (da.width + db.length) / 2
    dy = np.abs(a[:, 1] - b[:, 1]) < (da.length + db.width) / 2
    return float(t[np.argmax(dx & dy)])


def tracks_from_world(times: np.ndarray, flip: tuple[int, ...] = (), height: float = HEIGHT,
                      pitch: float = PITCH, roll: float = 0.0) -> Tracks:
    """The camera-frame tracks of :func:`truth` at ``times``; states in ``flip`` have the box turned by pi."""
    R = world_from_camera_rotation(pitch, roll)
    C = np.array([0.0, 0.0, height])
    out = []
    for target, (dims, pose) in truth(times).items():
        p_cam = (pose[:, :3] - C) @ R
        yaw_cam = np.asarray(yaw_camera_from_world(pose[:, 3], R))
        yaw_cam[list(flip)] += math.pi
        states = np.column_stack([p_cam, yaw_cam, np.full(len(times), CAMERA.f)])
        std = np.tile([0.1, 0.05, 0.4, 0.05, 0.0], (len(times), 1))
        frames = np.rint(times * 10).astype(np.int64)
        out.append(Track(target, dims, frames, times.astype(float), states, std, (OK,) * len(times),
                         np.full(len(times), 12)))
    return Tracks("pf", {"seed": 0}, CAMERA, tuple(out))

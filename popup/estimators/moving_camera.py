"""The filter's world for a camera whose motion is known (``popup reconstruct --ego-poses``).

Vehicles move, or stand, in the world, not in the frame of a camera that drives past them: seen from a
car doing 10 m/s a parked car does 10 m/s towards the camera, and a filter in the camera frame cannot
tell it from a car that moves.  With the camera's poses given, the filter's particles live in one world
-- the ground frame (:mod:`popup.geometry`) of the first video frame -- and each frame's lines are
weighed with the particles moved into that frame's ground frame (:class:`FramePose`).  A vehicle that
stands still can then be filtered as one (``parked`` in :mod:`popup.estimators.pf`), and its depth at
50 m is pinned by the frames where the camera has come close.

The motion is kept planar over the ground: each frame's ground frame is the first's turned about the
ground normal by a heading and moved by a position (:class:`popup.tracks.CameraMotion`).  The camera's
pitch and roll over the road (its mounting) stay those of the shared ground; a road's climb shows in the
position's normal component, its slope under the car is not modelled.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..tracks import CameraMotion


def heading_rotation(heading: NDArray | float) -> NDArray[np.float64]:
    """Rotations ``(..., 3, 3)`` about the ground normal (ground frame y) by ``heading`` [rad]: a frame's
    ground-frame vectors into the world.  The sign is a yaw's: the x axis turns towards -z."""
    h = np.asarray(heading, dtype=float)
    c, s = np.cos(h), np.sin(h)
    out = np.zeros(h.shape + (3, 3))
    out[..., 0, 0] = out[..., 2, 2] = c
    out[..., 0, 2] = s
    out[..., 2, 0] = -s
    out[..., 1, 1] = 1.0
    return out


def camera_motion(world_from_camera: NDArray, camera_from_ground: NDArray) -> CameraMotion:
    """The planar motion of the ground frame under camera poses ``(K, 4, 4)`` (camera frame to any
    world), relative to the first: each frame's heading [rad] and position [m] in the first's ground frame."""
    first_from_k = np.linalg.inv(world_from_camera[0]) @ world_from_camera
    g = np.asarray(camera_from_ground, dtype=float)
    turn = g.T @ first_from_k[:, :3, :3] @ g  # frame k's ground frame into the first's
    heading = np.arctan2(turn[:, 0, 2], turn[:, 0, 0])
    position = first_from_k[:, :3, 3] @ g  # g.T @ t, row-wise
    return CameraMotion(heading, position)


class FramePose(NamedTuple):
    """One frame's ground frame in the filter's world: ``rotation`` (3, 3) its vectors into the world,
    its origin at ``position`` (3,) [m], turned by ``heading`` [rad]."""

    rotation: NDArray[np.float64]
    position: NDArray[np.float64]
    heading: float

    def to_frame(self, points: NDArray, vectors: bool = False) -> NDArray[np.float64]:
        """World points ``(3, n)`` [m] (or ``vectors``) in this frame's ground frame."""
        return self.rotation.T @ (points if vectors else points - self.position[:, None])

    def from_frame(self, points: NDArray, vectors: bool = False) -> NDArray[np.float64]:
        """This frame's ground-frame points ``(3, n)`` [m] (or ``vectors``) in the world."""
        out = self.rotation @ points
        return out if vectors else out + self.position[:, None]


def frame_poses(motion: CameraMotion) -> tuple[FramePose, ...]:
    """Each frame's :class:`FramePose`."""
    rot = heading_rotation(motion.heading)
    return tuple(FramePose(rot[k], motion.position[k], float(motion.heading[k])) for k in range(len(rot)))


def states_in_frames(position: NDArray, motion: CameraMotion, vectors: bool = False) -> NDArray[np.float64]:
    """World points ``(..., K, 3)`` [m] of frames ``0 .. K-1`` (or ``vectors``), each in its frame's ground frame."""
    rot = heading_rotation(motion.heading)
    p = position if vectors else position - motion.position
    return np.einsum("kji,...kj->...ki", rot, p)


def covariances_in_frames(cov: NDArray, motion: CameraMotion) -> NDArray[np.float64]:
    """World covariances ``(K, 3, 3)`` of frames ``0 .. K-1``, each in its frame's ground frame."""
    rot = heading_rotation(motion.heading)
    return np.einsum("kji,kjl,klm->kim", rot, cov, rot)

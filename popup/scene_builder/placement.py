"""Where the camera is: ego poses read, a static camera's attitude, and the level world frame."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..annotations import load_annotations
from ..egomotion import annotated_egomotion, ego_poses, frames_folder
from ..errors import InputError
from ..geometry import cuboid_corners, homogeneous, rotation_zyx, world_from_camera_rotation
from ..kitti import read_oxts_poses
from ..poses import EgoPoses, read_pose_csv
from ..tracks import Track, Tracks

GROUND_SIGMA = 0.1
"""1-sigma of a tracked box's bottom corner about the ground plane, for the attitude fit [m]."""
LEVEL_PRIOR = math.radians(10.0)
"""1-sigma of the pull of an estimated camera pitch and roll towards level [rad]."""
KITTI_CAMERA_HEIGHT = 1.65
"""Height of KITTI's camera 2 above the road [m] (Geiger et al., IJRR 2013)."""


def read_ego_poses(path: Path, calib_path: Path | None = None) -> EgoPoses:
    """A KITTI oxts file (``.txt``) or a pose CSV (``.csv``)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "", "file not found")
    return read_pose_csv(path) if path.suffix.lower() == ".csv" else read_oxts_poses(path, calib_path)


def checked_camera_height(height: float | None) -> float | None:
    """``--camera-height`` [m] when it is a height above the ground (> 0), else a one-line error; None passes."""
    if height is not None and (not math.isfinite(height) or height <= 0):
        raise InputError(None, "--camera-height", f"expected a height above the ground > 0 m, found {height}")
    return height


def auto_ego_poses(tracks: Tracks, tracks_path: Path, camera_height: float | None,
                   progress: bool = True) -> tuple[EgoPoses, float | None]:
    """``--ego-poses auto``: the camera's motion estimated from the video frames the annotations point at
    (:func:`popup.egomotion.annotated_egomotion`).

    Returns the poses and the camera height [m] their scale rests on when it is known (``camera_height``,
    else the annotations' ``camera.height``); None when it was assumed (KITTI's rig,
    :data:`KITTI_CAMERA_HEIGHT`: the road's distance below the camera sets the metric scale)."""
    named = tracks.params.get("annotations")
    if not isinstance(named, str):
        raise InputError(tracks_path, "params.annotations", "--ego-poses auto needs the annotations the tracks "
                                                           "came from (popup reconstruct records them)")
    ann = load_annotations(Path(tracks_path).parent / named)
    known = camera_height or ann.camera.height
    motion = annotated_egomotion(ann, tracks, known or KITTI_CAMERA_HEIGHT, progress)
    return ego_poses(motion, frames_folder(ann), tracks.camera.f), known


def ok_states(track: Track) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Times, states ``(m, 5)`` and std ``(m, 5)`` of a track's usable states, one per distinct time."""
    ok = track.has_pose & np.all(np.isfinite(track.states[:, :4]), axis=1)
    t, s, sd = track.times[ok], track.states[ok], track.std[ok]
    times, first = np.unique(t, return_index=True)
    return times, s[first], sd[first]


def estimate_attitude(tracks: Tracks, height: float) -> tuple[float, float]:
    """Camera pitch and roll [rad] that put every box's bottom face on the plane ``height`` below the camera."""
    points = []
    for tr in tracks.tracks:
        _, s, _ = ok_states(tr)
        if len(s):
            points.append(cuboid_corners(s[:, 0], s[:, 1], s[:, 2], s[:, 3], tr.dimensions)[:, :4].reshape(-1, 3))
    p = np.concatenate(points)

    def residuals(a: NDArray) -> NDArray:
        up = world_from_camera_rotation(a[0], a[1])[2]  # world +z in camera coordinates
        return np.concatenate([(p @ up + height) / GROUND_SIGMA, a / LEVEL_PRIOR])

    fit = least_squares(residuals, np.zeros(2))
    return float(fit.x[0]), float(fit.x[1])


def level_frame(camera_pose: NDArray, height: float) -> NDArray[np.float64]:
    """4x4 transform from a z-up source frame to Popup's world: ground under the camera, +x its forward."""
    forward = camera_pose[:3, :3] @ np.array([0.0, 0.0, 1.0])
    psi = math.atan2(forward[1], forward[0])
    rot = rotation_zyx(np.zeros(1), np.zeros(1), np.array([-psi]))[0]
    origin = camera_pose[:3, 3] - np.array([0.0, 0.0, height])
    return homogeneous(rot, -rot @ origin)

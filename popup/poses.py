"""Camera poses by source-video frame, and the pose CSV that carries them between tools.

An :class:`EgoPoses` holds ``world_from_camera`` 4x4 transforms in *any*
right-handed, z-up world of the source (GPS/IMU, visual odometry); the scene
builder levels them into Popup's world frame (:mod:`popup.geometry`).

The pose CSV has the header ``frame,x,y,z,roll,pitch,yaw`` and one row per
source-video frame: ``x, y, z`` [m] the camera's optical centre; ``roll,
pitch, yaw`` [rad] the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of a body frame
whose x axis is the optical axis, y points left and z up (all zero: a level
camera looking along world +x).  Lines before the header that start with ``#`` are comments, but for
``# scale_focal_px: 705.0``: the poses' metric scale was set through that focal length [px] (visual
odometry scaled by the road at a camera height, :mod:`popup.egomotion`), so the parked cars' parallax
cannot tell f (:func:`popup.estimators.reconstruct.reconstruct`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from .errors import InputError
from .files import write_text
from .geometry import homogeneous, rotation_zyx, world_from_camera_rotation

CSV_COLUMNS = ("frame", "x", "y", "z", "roll", "pitch", "yaw")


class EgoPoses(NamedTuple):
    """Camera poses by source-video frame: ``world_from_camera`` ``(n, 4, 4)`` in a z-up frame of the source."""

    frames: NDArray[np.int64]
    world_from_camera: NDArray[np.float64]
    path: Path
    scale_focal_px: float | None = None  # the f [px] the metric scale was set through; None: its own (GPS/IMU)


def read_pose_csv(path: Path) -> EgoPoses:
    """Camera poses from a pose CSV (see the module docstring)."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(path, "", f"cannot read poses: {exc.strerror}") from None
    comments = 0
    scale_focal_px = None
    while comments < len(lines) and lines[comments].lstrip().startswith("#"):
        key, _, value = lines[comments].lstrip()[1:].partition(":")
        if key.strip() == "scale_focal_px":
            scale_focal_px = _positive_number(value)
            if scale_focal_px is None:
                raise InputError(path, "scale_focal_px", f"expected a focal length > 0 [px], found {value.strip()!r}")
        comments += 1
    header = [h.strip() for h in lines[comments].split(",")] if comments < len(lines) else []
    columns = list(CSV_COLUMNS)
    if header != columns:
        raise InputError(path, f"line {comments + 1}", f"expected the header '{','.join(columns)}'")
    rows = []
    for n, line in enumerate(lines[comments + 1:], comments + 2):
        try:
            values = [float(v) for v in line.split(",")]
        except ValueError:
            raise InputError(path, f"line {n}", "expected 7 numbers") from None
        if len(values) != 7 or not all(map(math.isfinite, values)):
            raise InputError(path, f"line {n}", "expected 7 finite numbers")
        rows.append(values)
    if not rows:
        raise InputError(path, "", "no poses in file")
    data = np.array(rows)
    frames = data[:, 0].astype(np.int64)
    if np.any(np.diff(frames) <= 0):
        raise InputError(path, "frame", "expected increasing frame numbers")
    body = rotation_zyx(data[:, 4], data[:, 5], data[:, 6])
    return EgoPoses(frames, homogeneous(body @ world_from_camera_rotation(), data[:, 1:4]), path, scale_focal_px)


def _positive_number(text: str) -> float | None:
    """``text`` as a finite number > 0, else None."""
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0 else None


def write_pose_csv(poses: EgoPoses, path: str | Path) -> Path:
    """Write ``poses`` as a pose CSV (atomically); the inverse of :func:`read_pose_csv`."""
    body = poses.world_from_camera[:, :3, :3] @ world_from_camera_rotation().T
    # Rz(yaw) Ry(pitch) Rx(roll) = body: the ZYX Euler angles of each rotation.
    pitch = np.arcsin(np.clip(-body[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(body[:, 2, 1], body[:, 2, 2])
    yaw = np.arctan2(body[:, 1, 0], body[:, 0, 0])
    rows = [] if poses.scale_focal_px is None else [f"# scale_focal_px: {poses.scale_focal_px:.9g}"]
    rows.append(",".join(CSV_COLUMNS))
    for k, frame in enumerate(poses.frames):
        x, y, z = poses.world_from_camera[k, :3, 3]
        rows.append(f"{int(frame)}," + ",".join(f"{v:.9g}" for v in (x, y, z, roll[k], pitch[k], yaw[k])))
    write_text(Path(path), "\n".join(rows) + "\n")
    return Path(path)


def interpolate_poses(poses: EgoPoses, frames: NDArray, needed_by: str = "the tracks") -> NDArray[np.float64]:
    """Poses ``world_from_camera`` at (fractional) ``frames``: linear in position, spherical-linear in rotation;
    exact at the frames ``poses`` holds.  Frames outside them are an error naming ``needed_by``."""
    lo, hi = poses.frames[0], poses.frames[-1]
    outside = (frames < lo - 1e-9) | (frames > hi + 1e-9)
    if outside.any():
        raise InputError(poses.path, "", f"poses cover frames {lo}..{hi}, {needed_by} need frame "
                                         f"{frames[outside][0]:g}")
    if len(poses.frames) == 1:
        return np.repeat(poses.world_from_camera, len(frames), axis=0)
    slerp = Slerp(poses.frames.astype(float), Rotation.from_matrix(poses.world_from_camera[:, :3, :3]))
    position = np.stack([np.interp(frames, poses.frames, poses.world_from_camera[:, i, 3]) for i in range(3)], -1)
    return homogeneous(slerp(frames).as_matrix(), position)

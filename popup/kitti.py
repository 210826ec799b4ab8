"""Readers for KITTI tracking data: ``label_02``, ``calib`` and ``oxts``.

KITTI is © Geiger, Lenz, Urtasun (KIT / TTI-C), CC BY-NC-SA 3.0.  Labels are
in rectified camera-0 coordinates; :func:`truth_tracks` adds the camera-2
offset from ``P2`` so the states are in Popup's camera frame
(:mod:`popup.geometry`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Camera, Dimensions, homogeneous, rotation_zyx
from .poses import EgoPoses
from .tracks import OK, Track, Tracks

# KITTI image sizes by focal length: the tracking benchmark's four recording days.
_KITTI_IMAGE_SIZE = {721.5377: (1242, 375), 707.0493: (1224, 370), 718.3351: (1238, 374), 718.856: (1241, 376)}


class KittiCalib(NamedTuple):
    """Camera 2 of a KITTI calibration file.

    ``P2`` is the 3x4 projection from rectified camera-0 coordinates;
    ``t_cam2`` [m] the position of rectified camera 0's origin in camera 2
    (add it to a KITTI ``location`` to get the camera-frame state);
    ``camera`` the pinhole with the image size of the recording day.
    """

    P2: NDArray[np.float64]
    t_cam2: NDArray[np.float64]
    camera: Camera


def kitti_calib_from_P2(P2: NDArray, image_size: tuple[int, int] | None = None) -> KittiCalib:
    """Split ``P2 = K [I | t]`` into the pinhole and ``t`` [m]."""
    P2 = np.asarray(P2, dtype=float).reshape(3, 4)
    K = P2[:, :3]
    t = np.linalg.solve(K, P2[:, 3])
    f = float(K[0, 0])
    if image_size is None:
        image_size = min(_KITTI_IMAGE_SIZE.items(), key=lambda kv: abs(kv[0] - f))[1]
    camera = Camera(f=f, cx=float(K[0, 2]), cy=float(K[1, 2]), width=image_size[0], height=image_size[1])
    return KittiCalib(P2=P2, t_cam2=t, camera=camera)


def read_kitti_calib(path: str | Path, image_size: tuple[int, int] | None = None) -> KittiCalib:
    """Read ``P2`` from a KITTI tracking (``P2:``) or object (``P2:``) calib file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(path, "", f"cannot read calibration: {exc.strerror}") from None
    for line in text.splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "P2":
            try:
                numbers = [float(v) for v in values.split()]
            except ValueError:
                raise InputError(path, "P2", "expected 12 numbers") from None
            if len(numbers) != 12:
                raise InputError(path, "P2", f"expected 12 numbers, found {len(numbers)}")
            return kitti_calib_from_P2(np.array(numbers), image_size)
    raise InputError(path, "P2", "no P2 line in the calibration file")


class KittiLabels(NamedTuple):
    """All rows of one ``label_02`` file as columns (KITTI tracking format, 17 columns)."""

    frame: NDArray[np.int64]
    track_id: NDArray[np.int64]
    kind: NDArray[np.str_]
    truncated: NDArray[np.float64]
    occluded: NDArray[np.int64]
    alpha: NDArray[np.float64]
    bbox: NDArray[np.float64]  # (n, 4) left, top, right, bottom [px]
    dimensions: NDArray[np.float64]  # (n, 3) length, width, height [m] (reordered from KITTI's h, w, l)
    location: NDArray[np.float64]  # (n, 3) bottom centre in camera 0 [m]
    rotation_y: NDArray[np.float64]

    def select(self, mask: NDArray[np.bool_]) -> KittiLabels:
        return KittiLabels._make(col[mask] for col in self)


def read_labels(path: str | Path) -> KittiLabels:
    """Read a KITTI tracking label file."""
    path = Path(path)
    rows = []
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(path, "", f"cannot read labels: {exc.strerror}") from None
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 17:
            raise InputError(path, f"line {n}", f"expected 17 columns, found {len(parts)}")
        rows.append(parts[:17])
    if not rows:
        raise InputError(path, "", "no labels in file")
    cols = list(zip(*rows))
    num = lambda i: np.array(cols[i], dtype=float)  # noqa: E731
    hwl = np.stack([num(10), num(11), num(12)], axis=1)
    return KittiLabels(
        frame=num(0).astype(np.int64),
        track_id=num(1).astype(np.int64),
        kind=np.array(cols[2]),
        truncated=num(3),
        occluded=num(4).astype(np.int64),
        alpha=num(5),
        bbox=np.stack([num(6), num(7), num(8), num(9)], axis=1),
        dimensions=hwl[:, [2, 1, 0]],
        location=np.stack([num(13), num(14), num(15)], axis=1),
        rotation_y=num(16),
    )


def read_oxts(path: str | Path) -> NDArray[np.float64]:
    """Read a KITTI oxts file: one row of 30 numbers per frame, shape ``(n, 30)``.

    Columns 0-5 are lat [deg], lon [deg], alt [m], roll, pitch, yaw [rad].
    """
    path = Path(path)
    try:
        data = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(path, "", f"cannot read oxts poses: {exc}") from None
    if data.shape[1] < 30:
        raise InputError(path, "line 1", f"expected 30 columns, found {data.shape[1]}")
    return data


class SequencePaths(NamedTuple):
    labels: Path
    calib: Path
    oxts: Path
    images: Path


def sequence_paths(root: str | Path, sequence: str) -> SequencePaths:
    """Paths of one tracking sequence under a KITTI tracking root folder."""
    root = Path(root)
    seq = f"{int(sequence):04d}"
    return SequencePaths(root / "label_02" / f"{seq}.txt", root / "calib" / f"{seq}.txt",
                         root / "oxts" / f"{seq}.txt", root / "image_02" / seq)


def truth_tracks(labels: KittiLabels, calib: KittiCalib, track_ids: list[int], frames: list[int],
                 fps: float = 10.0) -> Tracks:
    """Ground truth for the given KITTI track ids at the given frames (``popup.truth/1``).

    A frame where a track is not labelled is ``underdetermined`` in the truth.
    States are in Popup's camera frame (camera 2).
    """
    frames_arr = np.asarray(frames, dtype=np.int64)
    out = []
    for tid in track_ids:
        rows = labels.select(labels.track_id == tid)
        if len(rows.frame) == 0:
            raise InputError(None, f"track {tid}", "no such track id in the labels")
        dims = Dimensions(*np.median(rows.dimensions, axis=0))
        states = np.full((len(frames_arr), 5), np.nan)
        status = []
        for i, fr in enumerate(frames_arr):
            hit = np.flatnonzero(rows.frame == fr)
            if len(hit):
                k = hit[0]
                states[i, :3] = rows.location[k] + calib.t_cam2
                states[i, 3] = rows.rotation_y[k]
                states[i, 4] = calib.camera.f
                status.append(OK)
            else:
                status.append("underdetermined")
        out.append(Track(f"kitti-{tid}", dims, frames_arr.copy(), (frames_arr - frames_arr[0]) / fps, states,
                         np.full_like(states, np.nan), tuple(status), np.zeros(len(frames_arr), dtype=np.int64)))
    return Tracks("kitti-ground-truth", {}, calib.camera, tuple(out), format="popup.truth/1")


# --- oxts: camera-2 poses ----------------------------------------------------

def _calib_rows(path: Path) -> dict[str, NDArray[np.float64]]:
    rows = {}
    for line in path.read_text().splitlines():
        parts = line.replace(":", " ").split()
        if parts:
            try:
                rows[parts[0]] = np.array([float(v) for v in parts[1:]])
            except ValueError:
                raise InputError(path, parts[0], "expected numbers") from None
    return rows


def camera_from_imu(calib_path: Path) -> NDArray[np.float64]:
    """4x4 transform from the KITTI IMU frame to camera 2 (``t_cam2 · R_rect · Tr_velo_cam · Tr_imu_velo``)."""
    rows = _calib_rows(calib_path)
    need = {"R_rect": 9, "Tr_velo_cam": 12, "Tr_imu_velo": 12}
    for key, size in need.items():
        alt = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}[key]
        values = rows.get(key, rows.get(alt))
        if values is None or len(values) != size:
            raise InputError(calib_path, key, f"expected {size} numbers")
        rows[key] = values
    rect = np.eye(4)
    rect[:3, :3] = rows["R_rect"].reshape(3, 3)
    velo = np.vstack([rows["Tr_velo_cam"].reshape(3, 4), [0, 0, 0, 1]])
    imu = np.vstack([rows["Tr_imu_velo"].reshape(3, 4), [0, 0, 0, 1]])
    shift = np.eye(4)
    shift[:3, 3] = read_kitti_calib(calib_path).t_cam2
    return shift @ rect @ velo @ imu


def read_oxts_poses(path: Path, calib_path: Path | None = None) -> EgoPoses:
    """Camera-2 poses from a KITTI oxts file (one row per frame), as the devkit's ``convertOxtsToPose``.

    The calibration defaults to ``../calib/<same name>`` (the tracking
    benchmark's layout).
    """
    path = Path(path)
    calib_path = Path(calib_path) if calib_path else path.parent.parent / "calib" / path.name
    if not calib_path.exists():
        raise InputError(calib_path, "", "no KITTI calibration beside the oxts poses (give --calib)")
    oxts = read_oxts(path)
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    earth = 6378137.0
    scale = math.cos(math.radians(lat[0]))
    t = np.stack([scale * np.radians(lon) * earth, scale * earth * np.log(np.tan(np.radians(90 + lat) / 2)), alt], -1)
    world_from_imu = homogeneous(rotation_zyx(oxts[:, 3], oxts[:, 4], oxts[:, 5]), t - t[0])
    return EgoPoses(np.arange(len(oxts)), world_from_imu @ np.linalg.inv(camera_from_imu(calib_path)), path)

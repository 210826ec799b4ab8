"""Readers for KITTI tracking data: ``label_02``, ``calib`` and ``oxts``.

KITTI is © Geiger, Lenz, Urtasun (KIT / TTI-C), CC BY-NC-SA 3.0.  Labels are
in rectified camera-0 coordinates; :func:`truth_tracks` adds the camera-2
offset from ``P2`` so the states are in Popup's camera frame
(:mod:`popup.geometry`).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Dimensions, KittiCalib, read_kitti_calib
from .tracks import OK, Track, Tracks

__all__ = ["KittiLabels", "read_labels", "read_oxts", "read_kitti_calib", "sequence_paths", "truth_tracks"]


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
        return KittiLabels(*(col[mask] for col in self))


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

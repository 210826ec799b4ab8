"""KITTI tracking labels: the scene's vehicles as ``label_02`` lines, with a calib file and camera poses.

What is converted, once, here:

- **Frames**: one label block per source-video frame (integer ``frame``
  indices spanned by the scene); a frame between two scene times gets the
  linear interpolation of the two poses (yaw unwrapped).
- **Coordinates**: world bottom centre to the source camera's frame at that
  frame, ``p_cam = R^T (p_world - C)``: KITTI ``location`` (x right, y down,
  z forward, the bottom centre, metres).  The calib's ``P0..P3`` are all
  ``K [I | 0]``, so the rectified reference camera *is* the source camera.
- **Angles**: world yaw to ``rotation_y`` about the camera's y axis
  (:func:`popup.geometry.yaw_camera_from_world`); ``alpha = rotation_y -
  atan2(x, z)``, wrapped to (-pi, pi].
- **Boxes**: ``bbox`` is the projected 3D box clipped to the image,
  ``truncated`` the fraction of the projected box outside the image,
  ``occluded`` 3 ("unknown").  Vehicles behind the camera, and the ego
  vehicle, get no line.  Dimensions are written KITTI's way: height, width,
  length.

Files: ``label_02/<seq>.txt``, ``calib/<seq>.txt`` (tracking devkit keys),
``poses/<seq>.txt`` (per frame, the 12 numbers of the 3x4 world-from-camera
matrix, in Popup's world frame) and ``popup_kitti.json`` (track ids, times).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from popup.errors import InputError
from popup.export import Exporter
from popup.files import read_marker, write_json, write_text
from popup.geometry import (
    Dimensions,
    cuboid_corners,
    project_points,
    wrap_angle,
    yaw_camera_from_world,
    yaw_world_from_camera,
)
from popup.scene import CAR, ActorPoses, Scene, camera_at, source_frames

NAME = "kitti"
MARKER = "popup_kitti.json"
MIN_DEPTH = 0.5
"""A box whose bottom centre is nearer than this in front of the camera gets no label [m]."""


def _at_frames(scene: Scene, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene-step positions ``u`` of times [s], and the camera's rotation and centre there (slerp, linear)."""
    rot, centre = camera_at(scene.camera, scene.times, times)
    return np.interp(times, scene.times, np.arange(len(scene.times))), rot, centre


def export(scene: Scene, out: Path, sequence: str = "0000", **opts: Any) -> Path:
    """Write KITTI tracking labels, calib and poses for ``scene``; returns the label file."""
    out = Path(out)
    cam = scene.camera.camera
    frames, times = source_frames(scene)
    u, rot, centre = _at_frames(scene, times)
    steps = np.arange(len(scene.times))
    cars = [a for a in scene.actors if a.kind == CAR]
    ids = {a.id: i for i, a in enumerate(cars)}
    lines = []
    for i, f in enumerate(frames):
        for a in cars:
            ok = a.present
            if not (steps[ok][0] - 1e-6 <= u[i] <= steps[ok][-1] + 1e-6):
                continue
            pose = np.array([np.interp(u[i], steps[ok], a.pose[ok, j]) for j in range(4)])
            p = (pose[:3] - centre[i]) @ rot[i]
            if p[2] < MIN_DEPTH:
                continue
            ry = float(yaw_camera_from_world(pose[3], rot[i]))
            corners = project_points(cuboid_corners(p[0], p[1], p[2], ry, a.dimensions), cam.f, cam.cx, cam.cy)
            lo, hi = corners.min(axis=0), corners.max(axis=0)
            clo = np.clip(lo, 0, [cam.width, cam.height])
            chi = np.clip(hi, 0, [cam.width, cam.height])
            full = np.prod(hi - lo)
            if np.any(chi - clo <= 0):
                continue
            truncated = float(np.clip(1 - np.prod(chi - clo) / full, 0, 1)) if full > 0 else 1.0
            alpha = float(wrap_angle(ry - math.atan2(p[0], p[2])))
            L, W, H = a.dimensions
            lines.append(f"{f} {ids[a.id]} Car {truncated:.2f} 3 {alpha:.6f} {clo[0]:.2f} {clo[1]:.2f} {chi[0]:.2f} "
                         f"{chi[1]:.2f} {H:.4f} {W:.4f} {L:.4f} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {ry:.6f}")
    if not lines:
        raise InputError(None, "actors", "no vehicle is in front of the camera in any frame: nothing to label")
    write_text(out / "label_02" / f"{sequence}.txt", "\n".join(lines) + "\n")

    p_mat = " ".join(f"{v:.12e}" for v in np.hstack([cam.K, np.zeros((3, 1))]).ravel())
    velo = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=float)  # x fwd, y left, z up -> camera
    calib = [f"P{i}: {p_mat}" for i in range(4)]
    calib += [f"R_rect {' '.join(f'{v:.12e}' for v in np.eye(3).ravel())}",
              f"Tr_velo_cam {' '.join(f'{v:.12e}' for v in velo.ravel())}",
              f"Tr_imu_velo {' '.join(f'{v:.12e}' for v in np.hstack([np.eye(3), np.zeros((3, 1))]).ravel())}"]
    write_text(out / "calib" / f"{sequence}.txt", "\n".join(calib) + "\n")
    poses = [" ".join(f"{v:.9e}" for v in np.hstack([rot[i], centre[i][:, None]]).ravel()) for i in range(len(frames))]
    write_text(out / "poses" / f"{sequence}.txt", "\n".join(poses) + "\n")
    write_json(out / MARKER, {
        "exporter": NAME, "sequence": sequence, "first_frame": int(frames[0]),
        "image_size": [cam.width, cam.height],
        "tracks": {str(i): aid for aid, i in ids.items()},
        "frame_times": {str(int(f)): float(t) for f, t in zip(frames, times)},
    })
    return out / "label_02" / f"{sequence}.txt"


def read_back(out: Path) -> dict[str, ActorPoses]:
    """The labels back to world poses per actor id, at the source frames' times."""
    from popup.kitti import read_labels

    out = Path(out)
    meta = read_marker(out, MARKER, "KITTI")
    seq = meta["sequence"]
    labels = read_labels(out / "label_02" / f"{seq}.txt")
    poses = np.loadtxt(out / "poses" / f"{seq}.txt", ndmin=2).reshape(-1, 3, 4)
    result = {}
    for tid, aid in meta["tracks"].items():
        rows = labels.select(labels.track_id == int(tid))
        if not len(rows.frame):
            continue
        m = poses[rows.frame - meta["first_frame"]]
        rot, centre = m[:, :, :3], m[:, :, 3]
        world = np.einsum("nij,nj->ni", rot, rows.location) + centre
        yaw = np.unwrap(yaw_world_from_camera(rows.rotation_y, rot))
        times = np.array([meta["frame_times"][str(int(f))] for f in rows.frame])
        result[aid] = ActorPoses(times, np.column_stack([world, yaw]))
    return result


def dimensions(out: Path) -> dict[str, Dimensions]:
    """Box sizes per actor id as written in the labels (KITTI's h, w, l reordered)."""
    from popup.kitti import read_labels

    meta = read_marker(out, MARKER, "KITTI")
    labels = read_labels(Path(out) / "label_02" / f"{meta['sequence']}.txt")
    return {aid: Dimensions(*labels.dimensions[labels.track_id == int(tid)][0])
            for tid, aid in meta["tracks"].items() if np.any(labels.track_id == int(tid))}


EXPORTER = Exporter(NAME, "all", (), export, read_back, title="KITTI labels")

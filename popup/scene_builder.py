"""The scene builder: camera-frame tracks to a world-frame :class:`~popup.scene.Scene`.

:func:`build_scene` is the entry point.  It

1. places the camera in the world frame of :mod:`popup.geometry` (origin on
   the ground under the camera at the first frame, +x its forward direction
   on the ground, z up):

   - *static camera* (a traffic camera): at ``camera_height`` [m] above the
     ground with the given ``pitch`` / ``roll`` [rad], or with the attitude
     that puts the bottom faces of all tracked boxes on one ground plane
     (least squares, with a weak pull towards a level camera so that a
     degenerate layout stays level);
   - *moving camera*: from per-frame ego poses, a KITTI ``oxts`` file (chained
     through the sequence's ``calib`` file to camera 2) or a CSV of camera
     poses (:func:`read_pose_csv`); the ego vehicle then becomes an actor;

2. turns each track into an :class:`~popup.scene.Actor`: the annotated states
   are moved to the world, the front/back ambiguity of dimension lines is
   resolved from the direction of travel, and position and unwrapped yaw are
   resampled to the scene rate with monotone cubic (PCHIP) interpolation,
   which is continuous in velocity and never overshoots between frames;
   speed (along the heading) and yaw rate are its derivatives, and the
   world-frame uncertainty is interpolated linearly between annotated frames;

3. lays a road (a straight, flat road whose lanes cover every actor's path,
   or the user's SUMO network / OpenDRIVE file) and runs the scene's own
   collision analysis (:func:`popup.scene.scene_collisions`).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import (Camera, Dimensions, cuboid_corners, read_kitti_calib, world_from_camera_rotation,
                       yaw_world_from_camera)
from .scene import CAR, EGO, Actor, CameraTrack, Road, Scene, save_scene, scene_collisions
from .tracks import Track, Tracks, load_tracks

LANE_WIDTH = 3.5
"""Lane width of a generated road [m]."""
ROAD_MARGIN = 30.0
"""Road length added before and after the actors' paths [m]."""
KITTI_CAMERA_HEIGHT = 1.65
"""Height of KITTI's camera 2 above the road [m] (Geiger et al., IJRR 2013)."""
EGO_DIMENSIONS = Dimensions(4.77, 1.82, 1.52)
"""The ego vehicle's box [m]: KITTI's recording car, a VW Passat B6 Variant."""
EGO_CAMERA_AHEAD = 0.3
"""How far the camera sits ahead of the ego box's centre [m] (KITTI: roof rack above the front seats)."""
MOVING_SPEED = 1.0
"""Above this speed [m/s] the direction of travel decides which end of a box is the front."""
TRAVEL_WINDOW = 1.0
"""Time span [s] over which the direction of travel is measured (longer than annotation jitter)."""
GROUND_SIGMA = 0.1
"""1-sigma of a tracked box's bottom corner about the ground plane, for the attitude fit [m]."""
LEVEL_PRIOR = math.radians(10.0)
"""1-sigma of the pull of an estimated camera pitch and roll towards level [rad]."""


class EgoPoses(NamedTuple):
    """Camera poses by source-video frame: ``world_from_camera`` ``(n, 4, 4)`` in a z-up frame of the source."""

    frames: NDArray[np.int64]
    world_from_camera: NDArray[np.float64]
    path: Path


# --- ego poses ---------------------------------------------------------------------

def _rot_zyx(roll: NDArray, pitch: NDArray, yaw: NDArray) -> NDArray[np.float64]:
    """Rotations ``Rz(yaw) Ry(pitch) Rx(roll)``, shape ``(n, 3, 3)``."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def _homogeneous(rotation: NDArray, translation: NDArray) -> NDArray[np.float64]:
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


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
    from .kitti import read_oxts

    path = Path(path)
    calib_path = Path(calib_path) if calib_path else path.parent.parent / "calib" / path.name
    if not calib_path.exists():
        raise InputError(calib_path, "", "no KITTI calibration beside the oxts poses (give --calib)")
    oxts = read_oxts(path)
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    earth = 6378137.0
    scale = math.cos(math.radians(lat[0]))
    t = np.stack([scale * np.radians(lon) * earth, scale * earth * np.log(np.tan(np.radians(90 + lat) / 2)), alt], -1)
    world_from_imu = _homogeneous(_rot_zyx(oxts[:, 3], oxts[:, 4], oxts[:, 5]), t - t[0])
    return EgoPoses(np.arange(len(oxts)), world_from_imu @ np.linalg.inv(camera_from_imu(calib_path)), path)


def read_pose_csv(path: Path) -> EgoPoses:
    """Camera poses from a CSV with the header ``frame,x,y,z,roll,pitch,yaw``.

    One row per source-video frame: ``x, y, z`` [m] the camera's optical
    centre in any right-handed, z-up world; ``roll, pitch, yaw`` [rad] the
    rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of a body frame whose x axis is
    the optical axis, y points left and z up (all zero: a level camera
    looking along world +x).
    """
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(path, "", f"cannot read poses: {exc.strerror}") from None
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    columns = ["frame", "x", "y", "z", "roll", "pitch", "yaw"]
    if header != columns:
        raise InputError(path, "line 1", f"expected the header '{','.join(columns)}'")
    rows = []
    for n, line in enumerate(lines[1:], 2):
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
    body = _rot_zyx(data[:, 4], data[:, 5], data[:, 6])
    return EgoPoses(frames, _homogeneous(body @ world_from_camera_rotation(), data[:, 1:4]), path)


def read_ego_poses(path: Path, calib_path: Path | None = None) -> EgoPoses:
    """A KITTI oxts file (``.txt``) or a pose CSV (``.csv``)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "", "file not found")
    return read_pose_csv(path) if path.suffix.lower() == ".csv" else read_oxts_poses(path, calib_path)


# --- camera placement ----------------------------------------------------------------

def _ok_states(track: Track) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Times, states ``(m, 5)`` and std ``(m, 5)`` of a track's usable states, one per distinct time."""
    ok = track.ok & np.all(np.isfinite(track.states[:, :4]), axis=1)
    t, s, sd = track.times[ok], track.states[ok], track.std[ok]
    times, first = np.unique(t, return_index=True)
    return times, s[first], sd[first]


def estimate_attitude(tracks: Tracks, height: float) -> tuple[float, float]:
    """Camera pitch and roll [rad] that put every box's bottom face on the plane ``height`` below the camera."""
    from scipy.optimize import least_squares

    points = []
    for tr in tracks.tracks:
        _, s, _ = _ok_states(tr)
        if len(s):
            points.append(cuboid_corners(s[:, 0], s[:, 1], s[:, 2], s[:, 3], tr.dimensions)[:, :4].reshape(-1, 3))
    p = np.concatenate(points)

    def residuals(a: NDArray) -> NDArray:
        up = world_from_camera_rotation(a[0], a[1])[2]  # world +z in camera coordinates
        return np.concatenate([(p @ up + height) / GROUND_SIGMA, a / LEVEL_PRIOR])

    fit = least_squares(residuals, np.zeros(2))
    return float(fit.x[0]), float(fit.x[1])


def _level_frame(camera_pose: NDArray, height: float) -> NDArray[np.float64]:
    """4x4 transform from a z-up source frame to Popup's world: ground under the camera, +x its forward."""
    forward = camera_pose[:3, :3] @ np.array([0.0, 0.0, 1.0])
    psi = math.atan2(forward[1], forward[0])
    rot = _rot_zyx(np.zeros(1), np.zeros(1), np.array([-psi]))[0]
    origin = camera_pose[:3, 3] - np.array([0.0, 0.0, height])
    return _homogeneous(rot, -rot @ origin)


def _interpolate_poses(poses: EgoPoses, frames: NDArray) -> NDArray[np.float64]:
    """Poses at fractional frames: linear in position, spherical-linear in rotation."""
    from scipy.spatial.transform import Rotation, Slerp

    lo, hi = poses.frames[0], poses.frames[-1]
    outside = (frames < lo - 1e-9) | (frames > hi + 1e-9)
    if outside.any():
        raise InputError(poses.path, "", f"poses cover frames {lo}..{hi}, the tracks need frame "
                                         f"{frames[outside][0]:g}")
    if len(poses.frames) == 1:
        return np.repeat(poses.world_from_camera, len(frames), axis=0)
    slerp = Slerp(poses.frames.astype(float), Rotation.from_matrix(poses.world_from_camera[:, :3, :3]))
    position = np.stack([np.interp(frames, poses.frames, poses.world_from_camera[:, i, 3]) for i in range(3)], -1)
    return _homogeneous(slerp(frames).as_matrix(), position)


# --- actors ------------------------------------------------------------------------

def _pchip(t_key: NDArray, values: NDArray, t_out: NDArray) -> tuple[NDArray, NDArray]:
    """Values and time derivatives at ``t_out`` (constant for one key, linear for two)."""
    from scipy.interpolate import PchipInterpolator

    if len(t_key) == 1:
        return np.repeat(values, len(t_out), axis=0), np.zeros((len(t_out),) + values.shape[1:])
    f = PchipInterpolator(t_key, values, axis=0)
    return f(t_out), f.derivative()(t_out)


def _resolve_front(yaw: NDArray, velocity: NDArray) -> NDArray[np.float64]:
    """Yaw [rad], flipped by pi where needed so the heading points along travel, then unwrapped.

    Where the box barely moves, the end continuous with the nearest moving
    state is the front.
    """
    yaw = np.array(yaw, dtype=float)
    moving = np.linalg.norm(velocity, axis=1) > MOVING_SPEED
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


def _track_actor(track: Track, world_from_cam: NDArray, key_index: NDArray, scene_times: NDArray,
                 ) -> Actor | None:
    """One track as an actor; ``world_from_cam[i]`` is the camera pose at the track's i-th usable state."""
    t_key, s, sd = _ok_states(track)
    if not len(t_key):
        return None
    rot = world_from_cam[key_index, :3, :3]
    pos = np.einsum("nij,nj->ni", rot, s[:, :3]) + world_from_cam[key_index, :3, 3]
    # The box's bottom centre is on its bottom face; the heading is taken onto the ground.
    yaw = yaw_world_from_camera(s[:, 3], rot)
    ahead, _ = _pchip(t_key, pos[:, :2], np.clip(t_key + TRAVEL_WINDOW / 2, t_key[0], t_key[-1]))
    behind, _ = _pchip(t_key, pos[:, :2], np.clip(t_key - TRAVEL_WINDOW / 2, t_key[0], t_key[-1]))
    span = np.minimum(t_key + TRAVEL_WINDOW / 2, t_key[-1]) - np.maximum(t_key - TRAVEL_WINDOW / 2, t_key[0])
    travel = (ahead - behind) / np.where(span > 0, span, np.inf)[:, None]
    yaw = _resolve_front(yaw, travel)

    n = len(scene_times)
    present = (scene_times >= t_key[0] - 1e-9) & (scene_times <= t_key[-1] + 1e-9)
    t_out = np.clip(scene_times[present], t_key[0], t_key[-1])
    p_out, v_out = _pchip(t_key, pos, t_out)
    y_out, w_out = _pchip(t_key, yaw, t_out)

    # World-frame 1-sigma of x, y from the camera-frame covariance diag(sx^2, sy^2, sz^2).
    cov_xy = np.einsum("nij,nj,nij->ni", rot[:, :2], sd[:, :3] ** 2, rot[:, :2])
    std_key = np.column_stack([np.sqrt(cov_xy), sd[:, 3]])
    std_out = np.column_stack([np.interp(t_out, t_key, std_key[:, j]) for j in range(3)])

    pose = np.full((n, 4), np.nan)
    pose[present] = np.column_stack([p_out, y_out])
    speed = np.full(n, np.nan)
    speed[present] = v_out[:, 0] * np.cos(y_out) + v_out[:, 1] * np.sin(y_out)
    yaw_rate = np.full(n, np.nan)
    yaw_rate[present] = w_out
    std = np.full((n, 3), np.nan)
    std[present] = std_out
    return Actor(track.target, CAR, track.dimensions, present, pose, speed, yaw_rate, std)


def _ego_actor(world_from_cam: NDArray, scene_times: NDArray, height: float) -> Actor:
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


# --- road --------------------------------------------------------------------------

def generated_road(actors: tuple[Actor, ...] | list[Actor]) -> Road:
    """A straight, flat road along the actors' main direction whose lanes cover all their footprints."""
    pts = np.concatenate([a.pose[a.present, :2] for a in actors])
    speeds = np.concatenate([np.abs(a.speed[a.present]) for a in actors])
    yaws = np.concatenate([a.pose[a.present, 3] for a in actors])
    centre = pts.mean(axis=0)
    moving = speeds > MOVING_SPEED
    if moving.any():  # the mean direction (modulo pi) of the moving traffic, weighted by speed
        w = speeds[moving]
        angle = 0.5 * math.atan2(np.sum(w * np.sin(2 * yaws[moving])), np.sum(w * np.cos(2 * yaws[moving])))
        axis = np.array([math.cos(angle), math.sin(angle)])
    elif len(pts) > 1 and np.ptp(pts, axis=0).max() > 1.0:
        axis = np.linalg.svd(pts - centre, full_matrices=False)[2][0]
    else:
        axis = np.array([math.cos(yaws[0]), math.sin(yaws[0])])
    # Point the road along the traffic that moves along it.
    if np.sum(speeds * np.cos(yaws - math.atan2(axis[1], axis[0]))) < 0:
        axis = -axis
    normal = np.array([-axis[1], axis[0]])  # to the left of the road's direction
    reach = max(math.hypot(a.dimensions.length, a.dimensions.width) / 2 for a in actors)
    along = (pts - centre) @ axis
    lateral = (pts - centre) @ normal
    centreline = centre + np.outer([along.min() - ROAD_MARGIN, along.max() + ROAD_MARGIN], axis)
    lanes_left = max(1, math.ceil((max(lateral.max(), 0.0) + reach) / LANE_WIDTH))
    lanes_right = max(1, math.ceil((max(-lateral.min(), 0.0) + reach) / LANE_WIDTH))
    return Road(centreline, LANE_WIDTH, lanes_left, lanes_right, None)


def road_from_file(path: Path) -> Road:
    """The road of a user's SUMO network (``.net.xml``) or OpenDRIVE file (``.xodr``), kept as its source.

    The centreline is the longest road's reference line (SUMO: its edge
    shape; OpenDRIVE: its plan view), with its lane counts and width.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(path, "", f"cannot read the road: {exc}") from None
    if root.tag == "net":
        return _road_from_sumo(root, path)
    if root.tag == "OpenDRIVE":
        return _road_from_opendrive(root, path)
    raise InputError(path, root.tag, "expected a SUMO network (<net>) or an OpenDRIVE file (<OpenDRIVE>)")


def _polyline_length(p: NDArray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _road_from_sumo(root: ET.Element, path: Path) -> Road:
    loc = root.find("location")
    offset = np.array([float(v) for v in loc.get("netOffset", "0,0").split(",")]) if loc is not None else np.zeros(2)
    best = None
    for edge in root.iter("edge"):
        if edge.get("function") == "internal":
            continue
        lanes = edge.findall("lane")
        if not lanes:
            continue
        shapes = [np.array([[float(v) for v in xy.split(",")[:2]] for xy in ln.get("shape", "").split()])
                  for ln in lanes]
        if any(len(s) < 2 for s in shapes):
            continue
        length = _polyline_length(shapes[0])
        if best is None or length > best[0]:
            width = float(lanes[0].get("width", 3.2))
            # Lane 0 is the rightmost: the edge's left border is half a lane left of the last lane.
            last = shapes[-1]
            d = np.gradient(last, axis=0)
            left = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
            best = (length, last + 0.5 * width * left, len(lanes), width)
    if best is None:
        raise InputError(path, "net", "no edge with lanes in the SUMO network")
    _, line, n, width = best
    return Road(line - offset, width, 0, n, str(path))


def _road_from_opendrive(root: ET.Element, path: Path) -> Road:
    best = None
    for road in root.iter("road"):
        pts = []
        for g in road.iter("geometry"):
            x, y, hdg, length = (float(g.get(k, 0)) for k in ("x", "y", "hdg", "length"))
            s = np.linspace(0.0, length, max(2, int(length // 2) + 2))
            arc = g.find("arc")
            k = float(arc.get("curvature")) if arc is not None else 0.0
            if abs(k) < 1e-12:
                seg = np.column_stack([x + s * math.cos(hdg), y + s * math.sin(hdg)])
            else:
                seg = np.column_stack([x + (np.sin(hdg + k * s) - math.sin(hdg)) / k,
                                       y - (np.cos(hdg + k * s) - math.cos(hdg)) / k])
            pts.append(seg if not pts else seg[1:])
        if not pts:
            continue
        line = np.concatenate(pts)
        section = road.find("lanes/laneSection")
        if section is None:
            continue
        left = section.findall("left/lane")
        right = section.findall("right/lane")
        width_el = section.find(".//lane/width")
        width = float(width_el.get("a")) if width_el is not None else LANE_WIDTH
        length = _polyline_length(line)
        if best is None or length > best[0]:
            best = (length, Road(line, width, len(left), len(right), str(path)))
    if best is None or best[1].lanes_left + best[1].lanes_right == 0:
        raise InputError(path, "OpenDRIVE", "no road with a plan view and lanes")
    return best[1]


# --- the builder -------------------------------------------------------------------

def build_scene(tracks: Tracks, *, camera_height: float | None = None, pitch: float | None = None,
                roll: float | None = None, ego_poses: EgoPoses | Path | None = None, rate: float = 10.0,
                road: Road | Path | None = None, source: dict[str, Any] | None = None,
                tracks_path: Path | None = None) -> Scene:
    """A world-frame scene from camera-frame tracks.

    Parameters
    ----------
    camera_height : float, optional
        Camera height above the ground [m]; required for a static camera,
        for a moving one it defaults to :data:`KITTI_CAMERA_HEIGHT`.
    pitch, roll : float, optional
        Static camera attitude [rad] (pitch positive looking down, as in
        :func:`popup.geometry.world_from_camera_rotation`); estimated from the
        tracks' bottom faces when not given.
    ego_poses : EgoPoses or path, optional
        Per-frame camera poses (a moving camera); see :func:`read_ego_poses`.
    rate : float
        Scene rate [Hz].
    road : Road or path, optional
        A SUMO ``.net.xml`` or OpenDRIVE ``.xodr``; default a generated road.
    """
    where = tracks_path
    if not math.isfinite(rate) or rate <= 0:
        raise InputError(None, "--rate", f"expected a positive rate [Hz], found {rate}")
    if camera_height is not None and (not math.isfinite(camera_height) or camera_height <= 0):
        raise InputError(None, "--camera-height", f"expected a height above the ground > 0 m, found {camera_height}")
    if ego_poses is None and camera_height is None:
        raise InputError(None, "--camera-height", "a static camera needs its height above the ground")
    keyed = [(tr, *_ok_states(tr)) for tr in tracks.tracks]
    usable = [k for k in keyed if len(k[1])]
    if not usable:
        raise InputError(where, "tracks", "no usable states: every state is underdetermined")

    t_all = np.concatenate([k[1] for k in usable])
    t0, t1 = float(t_all.min()), float(t_all.max())
    steps = int(math.floor((t1 - t0) * rate + 1e-6)) + 1
    times = t0 + np.arange(steps) / rate
    frame_of = {}
    for tr in tracks.tracks:
        for t, f in zip(tr.times, tr.frames):
            frame_of.setdefault(float(t), float(f))
    ft = np.array(sorted(frame_of))
    ff = np.array([frame_of[t] for t in ft])
    frames = np.interp(times, ft, ff) if len(ft) > 1 else np.full(steps, ff[0])
    f_est = tracks.camera.f
    if not math.isfinite(f_est):
        f_est = float(np.nanmedian(np.concatenate([k[2][:, 4] for k in usable])))
    intrinsics = Camera(float(f_est), tracks.camera.cx, tracks.camera.cy, tracks.camera.width, tracks.camera.height)

    actors: list[Actor] = []
    info: dict[str, Any] = {}
    if ego_poses is None:
        ground = "given"
        if pitch is None or roll is None:
            est_pitch, est_roll = estimate_attitude(tracks, camera_height)
            ground = "estimated"
            pitch = est_pitch if pitch is None else pitch
            roll = est_roll if roll is None else roll
        pose = _homogeneous(world_from_camera_rotation(pitch, roll), np.array([0.0, 0.0, camera_height]))
        cam_at_times = np.repeat(pose[None], steps, axis=0)
        info.update(camera="static", camera_height=camera_height, pitch=pitch, roll=roll, attitude=ground)

        def cam_at(t_key: NDArray) -> NDArray:
            return np.repeat(pose[None], len(t_key), axis=0)
    else:
        poses = ego_poses if isinstance(ego_poses, EgoPoses) else read_ego_poses(Path(ego_poses))
        height = KITTI_CAMERA_HEIGHT if camera_height is None else camera_height
        frame_span = np.concatenate([frames, ff])
        _interpolate_poses(poses, frame_span)  # raises when the poses do not cover the frames
        level = _level_frame(_interpolate_poses(poses, frames[:1])[0], height)
        cam_at_times = level @ _interpolate_poses(poses, frames)
        info.update(camera="moving", ego_poses=str(poses.path), camera_height=height)

        def cam_at(t_key: NDArray) -> NDArray:
            return level @ _interpolate_poses(poses, np.interp(t_key, ft, ff))

        actors.append(_ego_actor(cam_at_times, times, height))

    for tr, t_key, _, _ in usable:
        actor = _track_actor(tr, cam_at(t_key), np.arange(len(t_key)), times)
        if actor is not None:
            actors.append(actor)
    cars = [a for a in actors if a.kind == CAR]
    actors = cars + [a for a in actors if a.kind == EGO]

    if road is None:
        the_road = generated_road(actors)
    elif isinstance(road, Road):
        the_road = road
    else:
        the_road = road_from_file(Path(road))

    src = {"tracks": None if tracks_path is None else str(tracks_path), "method": tracks.method,
           "params": tracks.params, "fps": _fps(ft, ff), **info, **(source or {})}
    return Scene(float(rate), times, frames, CameraTrack(intrinsics, cam_at_times[:, :3, 3], cam_at_times[:, :3, :3]),
                 tuple(actors), the_road, scene_collisions(actors, times), src)


def _fps(times: NDArray, frames: NDArray) -> float | None:
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    return round(float((frames[-1] - frames[0]) / (times[-1] - times[0])), 6)


def build_scene_cli(tracks_path: Path, out: Path, *, camera_height: float | None = None,
                    ego_poses: Path | None = None, pitch_deg: float | None = None, roll_deg: float | None = None,
                    rate: float = 10.0, road: Path | None = None, calib: Path | None = None) -> Path:
    """``popup scene``: read tracks, build the scene, write ``out`` atomically; angles in degrees."""
    tracks = load_tracks(tracks_path)
    for name, value in (("--pitch", pitch_deg), ("--roll", roll_deg)):
        if value is not None and (not math.isfinite(value) or abs(value) >= 90):
            raise InputError(None, name, f"expected an angle in (-90, 90) degrees, found {value}")
    poses = read_ego_poses(ego_poses, calib) if ego_poses is not None else None
    scene = build_scene(tracks, camera_height=camera_height,
                        pitch=None if pitch_deg is None else math.radians(pitch_deg),
                        roll=None if roll_deg is None else math.radians(roll_deg),
                        ego_poses=poses, rate=rate, road=road,
                        # Recorded relative to the scene file, so the pair can move together.
                        tracks_path=Path(os.path.relpath(Path(tracks_path).resolve(), Path(out).resolve().parent)))
    return save_scene(scene, out)

"""Ego-motion of a moving camera from its own video (a dash-cam without GPS).

:func:`estimate_egomotion` is the entry point; :func:`egomotion_cli` reads a
video or a folder of frames and writes the pose CSV of :mod:`popup.poses`.

Method:

1. *Feature tracks over every frame.*  Corners (``cv2.goodFeaturesToTrack``,
   with a second, more sensitive pass on the road ahead, whose texture is
   weak) are followed from frame to frame with pyramidal Lucas-Kanade, and
   back again: a track whose round trip misses by more than
   :data:`FB_MAX_PX` ends.  Empty parts of the image get new corners every
   frame.  Annotated vehicles (the boxes of ``tracks``, interpolated between
   their sampled frames and grown by :data:`VEHICLE_MARGIN`) are masked out:
   they move.  Points are undistorted through the lens (:mod:`popup.lens`).
2. *A first guess, step by step.*  The essential matrix of each pair of
   consecutive frames (``cv2.findEssentialMat``, RANSAC, ``cv2.recoverPose``)
   gives the rotation and the direction of travel; the road gives the step's
   length: tracks in the ground region (within :data:`GROUND_HALF_WIDTH_M`
   of the optical axis, :data:`GROUND_NEAR_M` to :data:`GROUND_FAR_M` ahead)
   obey the homography ``H = R + t n^T / h`` of the ground plane, normal
   ``n`` (camera frame, pointing down) at the camera height ``h``; the
   length ``|t|`` is fitted robustly (Cauchy loss on the pixel error).
3. *Bundle adjustment.*  All poses and the points of tracks seen in at least
   :data:`MIN_TRACK_LENGTH` frames are refined together on their pixel
   errors (Levenberg-Marquardt with the Schur complement, Cauchy-robust).
   This makes the steps' lengths consistent with each other over the clip.
4. *Scale from the road.*  Every track, short ones too, is triangulated
   again with the adjusted poses; those seen on the lane ahead
   (:data:`ROAD_HALF_WIDTH_M`, :data:`ROAD_NEAR_M` to :data:`ROAD_FAR_M`) give
   a robust plane (its normal held perpendicular to the direction of travel,
   which fixes the pitch) whose distance from the camera is set to ``h``.
   Pitch and roll over the road come out of the same fit unless given.
5. The first camera is placed in the world frame of :mod:`popup.geometry`:
   at ``(0, 0, h)`` over the origin, yaw 0, with that pitch and roll.

The camera height is the one number the metric scale rests on: an error of
x% in it is an error of x% in every distance.  The annotated vehicles only
mask features; their known sizes do not (yet) enter the scale.  A camera
that stands still for the whole clip has no direction of travel and no
parallax: its poses are not measurable this way.  Give every frame of the
video: the road right ahead, which carries the scale, is crossed in a few
frames.  On kitti-0001 (10 fps, 1.1 m per frame) every second frame put the
scale 10% short, every fifth left no road track at all (an error).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from .annotations import Annotations
from .errors import InputError
from .geometry import Camera, homogeneous, world_from_camera_rotation
from .lens import Distortion, undistort_points
from .poses import EgoPoses, write_pose_csv
from .tracks import Tracks

FB_MAX_PX = 1.0
"""Largest forward-backward Lucas-Kanade round-trip error of a kept track [px]."""
RANSAC_PX = 0.75
"""Inlier threshold of the essential-matrix RANSAC [px]."""
MIN_INLIERS = 30
"""Fewest essential-matrix inliers for a step to count as estimated."""
MIN_GROUND_POINTS = 12
"""Fewest ground-region tracks for a step's own scale."""
GROUND_HALF_WIDTH_M = 3.0
"""Half-width of the ground region about the optical axis [m] (about a lane each side): the sensitive
corner detection and the first guess's step lengths use it."""
GROUND_NEAR_M, GROUND_FAR_M = 3.0, 25.0
"""Nearest and farthest distance ahead of that ground region [m]."""
ROAD_HALF_WIDTH_M, ROAD_NEAR_M, ROAD_FAR_M = 2.0, 4.0, 15.0
"""The narrower region whose points measure the camera's height (the scale): the lane ahead [m]."""
ROAD_FIT_PX = 2.0
"""A track measures the road only if all its observations fit the adjusted poses within this [px]."""
SCALE_BOOTSTRAP = 40
"""Bootstrap resamples of the road's tracks for the scale's uncertainty."""
MAX_ROAD_TILT_DEG = 20.0
"""A fitted road plane tilted more than this from a level camera's [deg] is a failed fit, not a road."""
GROUND_SIGMA = 0.03
"""Scale of the Cauchy loss of the road-plane fit, as a fraction of the camera height."""
GROUND_LOSS_PX = 1.0
"""Scale of the Cauchy loss of the ground-homography fit [px]."""
MIN_MASK_DEPTH_M = 0.3
"""Box corners nearer than this ahead of the camera [m] are left out of a vehicle's mask."""
VEHICLE_MARGIN = 0.15
"""Masked vehicle boxes grow by this fraction of their size on each side."""
MAX_CORNERS = 1500
"""Most corners detected per frame in the whole image (and as many again on the road)."""
MIN_DISTANCE_PX = 8
"""Least distance between two tracked corners [px]."""
BA_MAX_ITERATIONS = 15
"""Most Levenberg-Marquardt iterations of the bundle adjustment."""
BA_LOSS_PX = 1.0
"""Scale of the Cauchy loss of the bundle adjustment [px]."""
GAUGE_WEIGHT = 100.0
"""Weight [1/m] of the residual that holds the (arbitrary) scale during the bundle adjustment."""
MIN_TRACK_LENGTH = 3
"""Fewest frames a track must span to enter the bundle adjustment."""
MAX_POINTS = 2000
"""The longest tracks of the clip in the bundle adjustment..."""
POINTS_PER_FRAME = 20
"""...and each frame's longest tracks, so that every frame of a long video keeps its share."""


class EgoMotion(NamedTuple):
    """Estimated camera poses and what they rest on.

    ``world_from_camera`` ``(n, 4, 4)`` maps the camera frame of
    :mod:`popup.geometry` (x right, y down, z forward, metres) to a z-up world
    whose origin is on the road under the first frame's camera, +x its
    optical axis on the road; ``step_m`` ``(n - 1,)`` the length of each step
    [m]; ``inliers`` ``(n - 1,)`` the essential-matrix inliers per step;
    ``ground_points`` the observations of the road that measured the scale;
    ``scale_interpolated`` how many steps of the first guess took their
    length from their neighbours; ``pitch``, ``roll`` [rad] the camera's
    attitude over the road (estimated unless given); ``scale_std`` the
    relative 1-sigma of the metric scale, statistical only (bootstrap over
    the road's tracks: no error of the camera height, no bias of the road
    fit; on KITTI's clips the scale was off by -2.1..+1.2% against 0.2-0.6%
    here); ``rms_px`` the bundle adjustment's RMS reprojection error of its
    inliers (under 3 px) [px].
    """

    frames: NDArray[np.int64]
    world_from_camera: NDArray[np.float64]
    step_m: NDArray[np.float64]
    inliers: NDArray[np.int64]
    ground_points: int
    scale_interpolated: int
    pitch: float
    roll: float
    scale_std: float
    rms_px: float


def ground_normal(pitch: float, roll: float) -> NDArray[np.float64]:
    """The unit ground normal (pointing down) in the camera frame of a camera at ``pitch``, ``roll`` [rad]."""
    return world_from_camera_rotation(pitch, roll).T @ np.array([0.0, 0.0, -1.0])


def attitude_from_normal(normal: NDArray) -> tuple[float, float]:
    """Pitch and roll [rad] of a camera that sees the ground's downward unit normal as ``normal``."""
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    return float(np.arcsin(np.clip(n[2], -1, 1))), float(np.arctan2(n[0], n[1]))


class _VehicleBoxes:
    """Image boxes ``(u0, v0, u1, v1)`` [px] of the annotated vehicles at any source frame.

    Each track's projected box is grown by :data:`VEHICLE_MARGIN` and interpolated between its
    annotated frames; half a sampling gap before the first and after the last it keeps its end box.
    """

    def __init__(self, tracks: Tracks | None, camera: Camera):
        from .geometry import ground_cuboid_corners, project_points

        self._items: list[tuple[NDArray, NDArray, NDArray, float]] = []
        size = np.array([camera.width, camera.height], dtype=float)
        ground = tracks.camera_from_ground if tracks is not None else None
        for track in tracks.tracks if tracks is not None else ():
            ok = track.ok & np.all(np.isfinite(track.states[:, :4]), axis=1)
            s = track.states[ok]
            corners = ground_cuboid_corners(s[:, 0], s[:, 1], s[:, 2], s[:, 3], track.dimensions, ground)
            # Corners behind the camera do not project; a box wholly behind it masks nothing.
            corners[corners[..., 2] < MIN_MASK_DEPTH_M] = np.nan
            px = project_points(corners, camera.f, camera.cx, camera.cy)
            seen = np.any(np.isfinite(px[..., 0]), axis=1)
            if not np.any(seen):
                continue
            lo, hi = np.nanmin(px[seen], axis=1), np.nanmax(px[seen], axis=1)
            grow = VEHICLE_MARGIN * (hi - lo)
            lo, hi = np.clip(lo - grow, 0, size), np.clip(hi + grow, 0, size)
            key = track.frames[ok][seen].astype(float)
            gap = float(np.median(np.diff(key))) if len(key) > 1 else 1.0
            self._items.append((key, lo, hi, gap))

    def at(self, frame: int) -> list[tuple[int, int, int, int]]:
        out = []
        for key, lo, hi, gap in self._items:
            if key[0] - 0.5 * gap <= frame <= key[-1] + 0.5 * gap:
                box = [np.interp(frame, key, a[:, j]) for a in (lo, hi) for j in range(2)]
                out.append((int(round(box[0])), int(round(box[1])), int(round(box[2])), int(round(box[3]))))
        return out


def _ground_region(camera: Camera, normal: NDArray, height_m: float, half_width_m: float = 0.0,
                   near_m: float = 0.0, far_m: float = 0.0) -> NDArray[np.bool_]:
    """Pixels whose ray meets the ground ``near_m..far_m`` ahead within ``half_width_m`` of the optical axis
    (default: :data:`GROUND_HALF_WIDTH_M`, :data:`GROUND_NEAR_M`, :data:`GROUND_FAR_M`)."""
    half_width_m = half_width_m or GROUND_HALF_WIDTH_M
    near_m, far_m = near_m or GROUND_NEAR_M, far_m or GROUND_FAR_M
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    # Pixel (u, v) in OpenCV's convention, like the tracked corners: its centre is at (u, v).
    rays = np.stack([(u - camera.cx) / camera.f, (v - camera.cy) / camera.f, np.ones_like(u)], -1)
    down = rays @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(down > 1e-6, height_m / down, np.inf)  # distance along z to the ground
        point = rays * depth[..., None]
    forward = point[..., 2]
    return (down > 1e-6) & (forward > near_m) & (forward < far_m) & (np.abs(point[..., 0]) < half_width_m)


def _detect(gray: NDArray, mask: NDArray, ground: NDArray) -> NDArray[np.float32]:
    """New corners [px] where ``mask`` is set: the whole image, then (more sensitive) the ground region."""
    import cv2

    found = [cv2.goodFeaturesToTrack(gray, MAX_CORNERS, 0.01, MIN_DISTANCE_PX, mask=mask)]
    # The road is weakly textured: a far lower quality bar there, or it gives almost no points.
    found.append(cv2.goodFeaturesToTrack(gray, MAX_CORNERS, 0.001, MIN_DISTANCE_PX,
                                         mask=(mask & ground).astype(np.uint8)))
    pts = [np.reshape(f, (-1, 2)) for f in found if f is not None]
    return np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 2), np.float32)


def _track(gray0: NDArray, gray1: NDArray, p0: NDArray) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Lucas-Kanade positions of ``p0`` in ``gray1`` [px] and which survive the round trip inside the image."""
    import cv2

    if len(p0) == 0:
        return p0.copy(), np.zeros(0, dtype=bool)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, None, winSize=(21, 21), maxLevel=4, criteria=criteria)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, p1, None, winSize=(21, 21), maxLevel=4, criteria=criteria)
    fb = np.linalg.norm(back - p0, axis=1)
    h, w = gray0.shape
    ok = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (fb < FB_MAX_PX)
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
    return np.asarray(p1, dtype=np.float32), ok


class _Observations(NamedTuple):
    """Every tracked corner in every frame: frame position, track id, pixel [px] (source, then ideal)."""

    frame: NDArray[np.int64]
    track: NDArray[np.int64]
    px: NDArray[np.float64]


def _feature_tracks(images: Iterable[tuple[int, NDArray]], boxes: _VehicleBoxes, region: NDArray[np.bool_],
                    progress: bool) -> tuple[_Observations, NDArray[np.int64]]:
    """Follow corners through all frames (see the module docstring, step 1); also the frames' indices."""
    import cv2

    obs_frame, obs_track, obs_px, indices = [], [], [], []
    pts = np.zeros((0, 2), np.float32)
    ids = np.zeros(0, np.int64)
    next_id = 0
    gray0: NDArray | None = None
    for k, (index, gray) in enumerate(tqdm(images, desc="egomotion: tracking", unit="frame", file=sys.stderr,
                                           disable=not progress, leave=False)):
        here = boxes.at(index)
        if gray0 is not None:
            p1, ok = _track(gray0, gray, pts)
            ok &= ~_inside_any(p1, here)
            pts, ids = p1[ok], ids[ok]
        mask = np.full(gray.shape, 255, np.uint8)
        for u0, v0, u1, v1 in here:
            mask[max(v0, 0):max(v1 + 1, 0), max(u0, 0):max(u1 + 1, 0)] = 0
        for u, v in pts.astype(int):
            cv2.circle(mask, (int(u), int(v)), MIN_DISTANCE_PX, 0, -1)
        new = _detect(gray, mask, region)
        pts = np.concatenate([pts, new])
        ids = np.concatenate([ids, np.arange(next_id, next_id + len(new))])
        next_id += len(new)
        obs_frame.append(np.full(len(pts), k, np.int64))
        obs_track.append(ids.copy())
        obs_px.append(pts.astype(float))
        indices.append(int(index))
        gray0 = gray
    if not obs_frame:
        return _Observations(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))), np.zeros(0, np.int64)
    found = _Observations(np.concatenate(obs_frame), np.concatenate(obs_track), np.concatenate(obs_px))
    return found, np.array(indices, dtype=np.int64)


def _fit_step_length(x0: NDArray, x1: NDArray, R: NDArray, u: NDArray, f: float, normal: NDArray,
                     height_m: float) -> float:
    """Robust length [m] of a step from ground tracks (rays ``(k, 3)``): ``x1 ~ R x0 + u (|t| / h) (n . x0)``."""
    from scipy.optimize import least_squares

    rx, nx = x0 @ R.T, x0 @ normal
    target = x1[:, :2] / x1[:, 2:3]

    def residual(a: NDArray) -> NDArray:
        p = rx + np.outer(a[0] * nx, u)
        return (f * (p[:, :2] / p[:, 2:3] - target)).ravel()

    res = least_squares(residual, [0.5 / height_m], loss="cauchy", f_scale=GROUND_LOSS_PX)
    return float(res.x[0]) * height_m


def _rays(points_px: NDArray, camera: Camera) -> NDArray[np.float64]:
    return np.concatenate([(points_px - [camera.cx, camera.cy]) / camera.f, np.ones((len(points_px), 1))], axis=1)


def _inside_any(points: NDArray, boxes: Sequence[tuple[int, int, int, int]]) -> NDArray[np.bool_]:
    out = np.zeros(len(points), dtype=bool)
    for u0, v0, u1, v1 in boxes:
        out |= (points[:, 0] >= u0) & (points[:, 0] <= u1) & (points[:, 1] >= v0) & (points[:, 1] <= v1)
    return out


def _read_gray(path: Path, camera: Camera) -> NDArray[np.uint8]:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(path, "", "cannot read this image")
    if image.shape != (camera.height, camera.width):
        raise InputError(path, "", f"image is {image.shape[1]}x{image.shape[0]}, the camera's is "
                                   f"{camera.width}x{camera.height}")
    return np.asarray(image, dtype=np.uint8)


def _in_region(region: NDArray[np.bool_], px: NDArray) -> NDArray[np.bool_]:
    h, w = region.shape
    u, v = np.rint(px[:, 0]).astype(int), np.rint(px[:, 1]).astype(int)  # pixel centres at integers
    return region[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]


def _initial_steps(obs: _Observations, index: NDArray[np.int64], camera: Camera, source: str | None,
                   region: NDArray[np.bool_], normal: NDArray, height_m: float
                   ) -> tuple[NDArray, NDArray, NDArray, NDArray, int]:
    """Per-step rotation, direction, length [m] and inlier count from consecutive frames (step 2)."""
    import cv2

    K = camera.K
    n = len(index)
    rotations, directions = np.empty((n - 1, 3, 3)), np.empty((n - 1, 3))
    lengths, inliers = np.full(n - 1, np.nan), np.zeros(n - 1, np.int64)
    for k in range(n - 1):
        a, b = np.flatnonzero(obs.frame == k), np.flatnonzero(obs.frame == k + 1)
        _, ia, ib = np.intersect1d(obs.track[a], obs.track[b], assume_unique=True, return_indices=True)
        q0, q1 = obs.px[a[ia]], obs.px[b[ib]]
        where = f"frames {index[k]}-{index[k + 1]}"
        if len(q0) < MIN_INLIERS:
            raise InputError(source, where, f"only {len(q0)} points could be tracked from one frame to the next; "
                                            "the camera's motion cannot be estimated")
        E, emask = cv2.findEssentialMat(q0, q1, K, method=cv2.RANSAC, prob=0.9999, threshold=RANSAC_PX)
        if E is None or np.shape(E) != (3, 3):
            raise InputError(source, where, "no camera motion fits the tracked points")
        good, R, t, _ = cv2.recoverPose(E, q0, q1, K, mask=emask.copy())
        if good < MIN_INLIERS:
            raise InputError(source, where, f"only {good} tracked points agree on one camera motion; "
                                            "the camera's motion cannot be estimated")
        rotations[k], directions[k], inliers[k] = R, np.ravel(t) / np.linalg.norm(t), good
        on_ground = _in_region(region, q0) & (np.ravel(emask) > 0)
        if on_ground.sum() >= MIN_GROUND_POINTS:
            lengths[k] = _fit_step_length(_rays(q0[on_ground], camera), _rays(q1[on_ground], camera),
                                          rotations[k], directions[k], camera.f, normal, height_m)
    bad = ~(lengths > 0)
    if np.all(bad):
        raise InputError(source, "frames", "the road ahead gives no scale in any step (is the camera's height "
                                           "and pitch right, and the road in view?)")
    steps = np.arange(n - 1)
    lengths[bad] = np.interp(steps[bad], steps[~bad], lengths[~bad])
    return rotations, directions, lengths, inliers, int(bad.sum())


def _longest_per_frame(obs: _Observations, good: NDArray[np.bool_], length: NDArray, per_frame: int
                       ) -> NDArray[np.bool_]:
    """The tracks that are among the ``per_frame`` longest good ones of some frame they are seen in."""
    cand = np.flatnonzero(good[obs.track])
    order = cand[np.lexsort((-length[obs.track[cand]], obs.frame[cand]))]  # by frame, longest first
    frame = obs.frame[order]
    first = np.r_[0, np.flatnonzero(np.diff(frame)) + 1]
    rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
    keep = np.zeros(len(good), dtype=bool)
    keep[obs.track[order[rank < per_frame]]] = True
    return keep


def _rotate(rvec: NDArray, v: NDArray) -> NDArray[np.float64]:
    """Rodrigues rotation of vectors ``v`` ``(k, 3)`` by rotation vectors ``rvec`` ``(k, 3)`` [rad]."""
    theta = np.linalg.norm(rvec, axis=1, keepdims=True)
    small = theta < 1e-12
    axis = np.where(small, 0.0, rvec / np.where(small, 1.0, theta))
    c, s = np.cos(theta), np.sin(theta)
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)


def _triangulate(obs: _Observations, rays: NDArray, poses: NDArray, n_tracks: int
                 ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each track's point in camera-0 coordinates [m] from its first and last observation (linear, batched)."""
    order = np.lexsort((obs.frame, obs.track))
    track = obs.track[order]
    first = order[np.r_[True, track[1:] != track[:-1]]]
    last = order[np.r_[track[1:] != track[:-1], True]]
    rows = np.zeros((n_tracks, 4, 4))
    for j, o in enumerate((first, last)):
        P = poses[obs.frame[o], :3, :]  # (m, 3, 4) normalised camera matrices
        x = rays[o]
        rows[obs.track[o], 2 * j] = x[:, 0:1] * P[:, 2] - P[:, 0]
        rows[obs.track[o], 2 * j + 1] = x[:, 1:2] * P[:, 2] - P[:, 1]
    _, _, vt = np.linalg.svd(rows)
    X = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = X[:, :3] / X[:, 3:4]
    ok = np.zeros(n_tracks, dtype=bool)
    ok[obs.track[first]] = obs.frame[first] != obs.frame[last]
    for o in (first, last):
        depth = np.einsum("mi,mi->m", poses[obs.frame[o], 2, :3], points[obs.track[o]]) + poses[obs.frame[o], 2, 3]
        ok[obs.track[o]] &= depth > 0.5
    return points, ok & np.all(np.isfinite(points), axis=1)


def _skew(w: NDArray) -> NDArray[np.float64]:
    """Cross-product matrices ``[w]_x`` of vectors ``(k, 3)``, shape ``(k, 3, 3)``."""
    z = np.zeros(len(w))
    return np.stack([np.stack([z, -w[:, 2], w[:, 1]], -1), np.stack([w[:, 2], z, -w[:, 0]], -1),
                     np.stack([-w[:, 1], w[:, 0], z], -1)], -2)


def _bundle_adjust(obs: _Observations, rays: NDArray, poses: NDArray, points: NDArray, f: float
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Refine poses (camera k from camera 0) and points (camera-0 frame) on every observation's pixel error.

    Levenberg-Marquardt with the Schur complement on the points (the textbook bundle adjustment:
    a dense solve over the poses, 3x3 blocks per point), Cauchy-robust weights of
    :data:`BA_LOSS_PX` refreshed every iteration, rotations updated as ``exp(d) R``.  Frame 0 is fixed
    and the distance of the last camera from the first holds the scale (the road sets it afterwards).
    Returns poses, points and each observation's final pixel error [px].
    """
    import cv2
    from scipy.sparse import csr_matrix

    n, m = len(poses), len(points)
    R, t, X = poses[:, :3, :3].copy(), poses[:, :3, 3].copy(), points.copy()
    k_of, j_of = obs.frame, obs.track
    span = float(np.linalg.norm(t[-1]))
    mv = k_of > 0  # observations by a camera whose pose is adjusted
    # Sparse layout of the pose-point blocks W (6 x 3 per observation): rows 6 (k - 1) + a, columns 3 j + b.
    w_rows = (6 * (k_of[mv] - 1))[:, None, None] + np.arange(6)[None, :, None] + np.zeros((1, 1, 3), int)
    w_cols = (3 * j_of[mv])[:, None, None] + np.zeros((1, 6, 1), int) + np.arange(3)[None, None, :]
    shape = (6 * (n - 1), 3 * m)

    def sparse(blocks: NDArray) -> csr_matrix:
        return csr_matrix((blocks.ravel(), (w_rows.ravel(), w_cols.ravel())), shape=shape)

    def errors(R: NDArray, t: NDArray, X: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        w = np.einsum("nij,nj->ni", R[k_of], X[j_of])
        cam = w + t[k_of]
        z = np.maximum(cam[:, 2:3], 1e-3)  # a point pushed behind the camera stays a large error, not a NaN
        return f * (cam[:, :2] / z - rays[:, :2]), cam, w

    def cost(r: NDArray, t_last: NDArray) -> float:
        s2 = np.sum(r * r, axis=1) / BA_LOSS_PX ** 2
        return float(np.sum(np.log1p(s2)) + (GAUGE_WEIGHT * (np.linalg.norm(t_last) - span)) ** 2)

    def blocks_sum(index: NDArray, values: NDArray, size: int) -> NDArray:
        flat = values.reshape(len(values), -1)
        out = np.stack([np.bincount(index, weights=flat[:, e], minlength=size) for e in range(flat.shape[1])], -1)
        return out.reshape((size,) + values.shape[1:])

    r, cam, w = errors(R, t, X)
    current = cost(r, t[-1])
    lam = 1e-3
    eye6, eye3 = np.eye(6), np.eye(3)
    diag6 = np.arange(6 * (n - 1))
    for _ in range(BA_MAX_ITERATIONS):
        weight = 1.0 / (1.0 + np.sum(r * r, axis=1) / BA_LOSS_PX ** 2)  # Cauchy IRLS
        z = np.maximum(cam[:, 2], 1e-3)
        J = np.zeros((len(z), 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = f / z
        J[:, 0, 2] = -f * cam[:, 0] / z ** 2
        J[:, 1, 2] = -f * cam[:, 1] / z ** 2
        B = J @ R[k_of]  # d r / d point, 2x3
        A = np.concatenate([-(J @ _skew(w)), J], axis=2)  # d r / d (rotation, translation), 2x6
        Aw, Bw = A * weight[:, None, None], B * weight[:, None, None]
        U = blocks_sum(k_of, Aw.transpose(0, 2, 1) @ A, n)[1:]
        g_c = blocks_sum(k_of, np.einsum("oai,oa->oi", Aw, r), n)[1:]
        V = blocks_sum(j_of, Bw.transpose(0, 2, 1) @ B, m)
        g_p = blocks_sum(j_of, np.einsum("oai,oa->oi", Bw, r), m)
        W = Aw[mv].transpose(0, 2, 1) @ B[mv]  # 6x3 per observation
        Ws = sparse(W)
        # The gauge: d |t_last| / d t_last.
        norm_last = max(float(np.linalg.norm(t[-1])), 1e-12)
        jg = np.concatenate([np.zeros(3), GAUGE_WEIGHT * t[-1] / norm_last])
        U[-1] += np.outer(jg, jg)
        g_c[-1] += jg * GAUGE_WEIGHT * (norm_last - span)
        while True:
            Ud = U + lam * np.einsum("kii->ki", U)[..., None] * eye6 + 1e-9 * eye6
            Vinv = np.linalg.inv(V + lam * np.einsum("jii->ji", V)[..., None] * eye3 + 1e-9 * eye3)
            Y = sparse(W @ Vinv[j_of[mv]])
            S = -(Y @ Ws.T).toarray()
            S.reshape(n - 1, 6, n - 1, 6)[np.arange(n - 1), :, np.arange(n - 1), :] += Ud
            Vg = np.einsum("jab,jb->ja", Vinv, g_p)
            b = -g_c.ravel() + Ws @ Vg.ravel()
            dc = np.linalg.solve(S + 1e-12 * np.eye(len(diag6)), b).reshape(n - 1, 6)
            dp = np.einsum("jab,jb->ja", Vinv, (-g_p.ravel() - Ws.T @ dc.ravel()).reshape(m, 3))
            R_new, t_new = R.copy(), t.copy()
            for k in range(1, n):
                R_new[k] = cv2.Rodrigues(dc[k - 1, :3])[0] @ R[k]
                t_new[k] = t[k] + dc[k - 1, 3:]
            X_new = X + dp
            r_new, cam_new, w_new = errors(R_new, t_new, X_new)
            trial = cost(r_new, t_new[-1])
            if trial < current or lam > 1e6:
                break
            lam *= 4
        if not trial < current:
            break
        lam = max(lam / 3, 1e-7)
        improvement = (current - trial) / max(current, 1e-12)
        R, t, X, r, cam, w, current = R_new, t_new, X_new, r_new, cam_new, w_new, trial
        if improvement < 1e-6:
            break
    return homogeneous(R, t), X, np.hypot(r[:, 0], r[:, 1])


def _travel_direction(poses: NDArray) -> NDArray[np.float64] | None:
    """The mean unit direction of travel in the camera frame (the mounting is fixed), or ``None``
    when the steps do not agree on one (a camera standing still)."""
    centres = -np.einsum("nji,nj->ni", poses[:, :3, :3], poses[:, :3, 3])
    steps = np.einsum("nij,nj->ni", poses[:-1, :3, :3], np.diff(centres, axis=0))
    length = np.linalg.norm(steps, axis=1)
    if not np.any(length > 0):
        return None
    unit = steps[length > 0] / length[length > 0, None]
    mean = np.average(unit, axis=0, weights=length[length > 0])
    return mean / np.linalg.norm(mean) if np.linalg.norm(mean) > 0.9 else None


def _ground_scale(X: NDArray, normal: NDArray | None, travel: NDArray | None, source: str | None
                  ) -> tuple[float, NDArray[np.float64], int]:
    """The camera's height over the road in the trajectory's units, the road's normal and the points used.

    ``X`` ``(k, 3)`` are road points, each in the frame of a camera that saw it; a plane through them,
    robust (Cauchy, :data:`GROUND_SIGMA` of the height: it seeks the densest plane, so curbs and the
    feet of things standing on the road do not lift it) and weighting far points down by their depth
    squared (their triangulation error), is the road.  A car drives along its road, so the normal is
    held perpendicular to the direction of ``travel`` (this fixes the pitch far better than points a
    few metres ahead can); with ``normal`` given only the distance is fitted.
    """
    if len(X) < MIN_GROUND_POINTS:
        raise InputError(source, "frames", f"only {len(X)} points tracked on the road ahead; "
                                           "the scale of the motion cannot be measured")
    prior = 1.0 / np.maximum(X[:, 2], 1e-3) ** 2
    prior /= prior.max()
    start = ground_normal(0.0, 0.0) if normal is None else np.asarray(normal, dtype=float)
    nrm, d = start, float(np.median(X @ start))
    for _ in range(50):
        # Weights first, from the current plane, so a far-off point never steers the first fit.
        r = (X @ nrm - d) / (GROUND_SIGMA * abs(d))
        w = prior / (1 + r ** 2)
        if normal is None:
            c = np.average(X, axis=0, weights=w)
            spread = (X - c) * np.sqrt(w)[:, None]
            if travel is None:
                _, _, vt = np.linalg.svd(spread, full_matrices=False)
                nrm = vt[-1]
            else:  # the plane's normal within the plane perpendicular to travel
                basis = np.linalg.svd(np.eye(3) - np.outer(travel, travel))[0][:, :2]
                _, _, vt = np.linalg.svd(spread @ basis, full_matrices=False)
                nrm = basis @ vt[-1]
            nrm = nrm * np.sign(nrm @ start)
            d = float(nrm @ c)
        else:
            d = float(np.average(X @ nrm, weights=w))
    if not d > 0 or math.degrees(math.acos(min(1.0, float(nrm @ start)))) > MAX_ROAD_TILT_DEG:
        raise InputError(source, "frames", "the tracked road points fit no plane below the camera "
                                           "(give the camera's pitch and roll)")
    return d, nrm, len(X)


def estimate_egomotion(frames: Sequence[tuple[int, Path]], camera: Camera, distortion: Distortion | None = None,
                       camera_height_m: float = 1.65, pitch: float | None = None, roll: float | None = None,
                       tracks: Tracks | None = None, progress: bool = True) -> EgoMotion:
    """Camera poses for every frame of ``frames`` (source index, image path): consecutive frames of one video.

    ``camera`` has the focal length [px] (the estimate of ``popup reconstruct``
    or a calibration) and principal point; ``distortion`` the lens;
    ``camera_height_m`` [m] the camera's height over the road; ``pitch``,
    ``roll`` [rad] (pitch positive looking down) its attitude over the road,
    estimated with everything else when both are ``None``; ``tracks`` the
    annotated vehicles, masked out of the features.  Raises
    :class:`InputError` for fewer than two frames or a step that cannot be
    estimated.
    """
    ordered = sorted((int(i), Path(p)) for i, p in frames)
    if len({i for i, _ in ordered}) != len(ordered):
        raise InputError(None, "frames", "frame indices must be distinct")
    images = ((i, _read_gray(p, camera)) for i, p in ordered)
    source = str(ordered[0][1].parent) if ordered else None
    return estimate_from_images(images, camera, distortion, camera_height_m, pitch, roll, tracks, progress, source)


def estimate_from_images(images: Iterable[tuple[int, NDArray]], camera: Camera, distortion: Distortion | None = None,
                         camera_height_m: float = 1.65, pitch: float | None = None, roll: float | None = None,
                         tracks: Tracks | None = None, progress: bool = True, source: str | None = None) -> EgoMotion:
    """:func:`estimate_egomotion` over grey images ``(H, W)`` uint8 in increasing frame order, read once each
    (a video is decoded as it goes); ``source`` names the video or folder in error messages."""
    if not (math.isfinite(camera_height_m) and camera_height_m > 0):
        raise InputError(None, "camera_height", f"expected a positive height [m], got {camera_height_m}")
    for name, angle in (("pitch", pitch), ("roll", roll)):
        if angle is not None and not (math.isfinite(angle) and abs(angle) < math.pi / 2):
            raise InputError(None, name, f"expected an angle in (-90, 90) degrees, got {math.degrees(angle):.1f}")
    fit_attitude = pitch is None and roll is None
    attitude = (pitch or 0.0, roll or 0.0)
    normal = ground_normal(*attitude)
    region = _ground_region(camera, normal, camera_height_m)
    found, index = _feature_tracks(images, _VehicleBoxes(tracks, camera), region, progress)
    n = len(index)
    if n < 2:
        raise InputError(source, "frames", f"ego-motion needs at least 2 frames, got {n}")
    if np.any(np.diff(index) <= 0):
        raise InputError(source, "frames", "frame indices must increase")
    ideal = undistort_points(found.px, camera, distortion)
    finite = np.all(np.isfinite(ideal), axis=1)
    _, track = np.unique(found.track[finite], return_inverse=True)  # dense track numbers
    obs = _Observations(found.frame[finite], track.astype(np.int64), ideal[finite])
    n_tracks = int(obs.track.max()) + 1 if len(obs.track) else 0
    rotations, directions, lengths, inliers, interpolated = _initial_steps(
        obs, index, camera, source, region, normal, camera_height_m)
    poses = np.empty((n, 4, 4))  # camera k from camera 0
    poses[0] = np.eye(4)
    for k in range(n - 1):
        poses[k + 1] = homogeneous(rotations[k], directions[k] * lengths[k]) @ poses[k]
    rays = _rays(obs.px, camera)
    points, good = _triangulate(obs, rays, poses, n_tracks)
    length = np.bincount(obs.track, minlength=n_tracks)
    good &= length >= MIN_TRACK_LENGTH
    # The longest tracks hold the steps' lengths together over the clip; each frame's own longest make
    # sure no frame of a long video is left without points.
    longest = good & (length >= np.sort(length[good])[-min(MAX_POINTS, int(good.sum()))]) if np.any(good) else good
    good &= longest | _longest_per_frame(obs, good, length, POINTS_PER_FRAME)
    keep = good[obs.track]
    used, dense = np.unique(obs.track[keep], return_inverse=True)
    sub = _Observations(obs.frame[keep], dense.astype(np.int64), obs.px[keep])
    if progress:
        print(f"egomotion: bundle adjustment of {n} poses and {len(used)} points", file=sys.stderr)
    poses, _, error = _bundle_adjust(sub, rays[keep], poses, points[used], camera.f)
    inlier = error < 3.0
    rms = float(np.sqrt(np.mean(error[inlier] ** 2))) if np.any(inlier) else math.nan
    # Every track again, short ones too (the road right ahead is crossed in two or three frames).
    points, good = _triangulate(obs, rays, poses, n_tracks)
    cam = np.einsum("nij,nj->ni", poses[obs.frame, :3, :3], points[obs.track]) + poses[obs.frame, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        error = camera.f * np.hypot(*(cam[:, :2] / cam[:, 2:3] - rays[:, :2]).T)
    worst = np.zeros(n_tracks)
    np.maximum.at(worst, obs.track, np.where(np.isfinite(error), error, np.inf))
    fits = good & (worst < ROAD_FIT_PX)
    road = _ground_region(camera, normal, camera_height_m, ROAD_HALF_WIDTH_M, ROAD_NEAR_M, ROAD_FAR_M)
    on_road = fits[obs.track] & _in_region(road, obs.px) & (cam[:, 2] > 0)
    travel = _travel_direction(poses)
    fixed = None if fit_attitude else normal
    height, normal, ground_count = _ground_scale(cam[on_road], fixed, travel, source)
    # Bootstrap over tracks (a track's observations share one triangulation): the scale's spread.
    rng = np.random.default_rng(0)
    road_tracks, member = np.unique(obs.track[on_road], return_inverse=True)
    by_track = np.argsort(member, kind="stable")
    starts = np.searchsorted(member[by_track], np.arange(len(road_tracks)))
    ends = np.searchsorted(member[by_track], np.arange(len(road_tracks)), side="right")
    heights = []
    for _ in range(SCALE_BOOTSTRAP):
        pick = rng.integers(0, len(road_tracks), len(road_tracks))
        rows = np.concatenate([by_track[starts[j]:ends[j]] for j in pick])
        heights.append(_ground_scale(cam[on_road][rows], fixed, travel, source)[0])
    scale_std = float(np.std(height / np.array(heights)))
    poses[:, :3, 3] *= camera_height_m / height
    p, r = attitude_from_normal(normal)
    world = homogeneous(world_from_camera_rotation(p, r), np.array([0.0, 0.0, camera_height_m])) @ np.linalg.inv(poses)
    step = np.linalg.norm(np.diff(world[:, :3, 3], axis=0), axis=1)
    return EgoMotion(index, world, step, inliers, ground_count, interpolated, p, r, scale_std, rms)


def ego_poses(motion: EgoMotion, path: Path, focal_px: float) -> EgoPoses:
    """The estimate as :class:`~popup.poses.EgoPoses` (``path`` names where they are written), marked as
    scaled through the focal length ``focal_px`` [px] it was estimated with."""
    return EgoPoses(motion.frames, motion.world_from_camera, Path(path), float(focal_px))


def kitti_attitude(world_from_camera: NDArray) -> tuple[float, float]:
    """Pitch and roll [rad] of a camera pose ``(4, 4)`` in a z-up world (e.g. KITTI's oxts), over level ground."""
    return attitude_from_normal(np.asarray(world_from_camera)[:3, :3].T @ np.array([0.0, 0.0, -1.0]))


class PoseError(NamedTuple):
    """Errors of an estimated trajectory against the truth, both relative to their first camera.

    ``distance_m`` is the true path length [m]; the ratios divide by it.  ``end_along_m`` and
    ``end_across_m`` split the end-point error into its components along the true displacement
    (a scale error; signed, positive = too far) and across it (a heading error).
    """

    distance_m: float
    end_error_m: float
    end_ratio: float
    end_along_m: float
    end_across_m: float
    mean_error_m: float
    mean_ratio: float
    step_median_ratio: float
    step_max_ratio: float
    end_rotation_deg: float
    max_rotation_deg: float


def compare_poses(estimated: NDArray, truth: NDArray) -> PoseError:
    """Translation [m] and rotation [deg] errors of ``estimated`` against ``truth``, ``(n, 4, 4)`` world_from_camera."""
    est = np.linalg.inv(estimated[0]) @ estimated
    ref = np.linalg.inv(truth[0]) @ truth
    error = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    true_steps = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)
    est_steps = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    distance = float(true_steps.sum())
    rel = np.einsum("nji,njk->nik", ref[:, :3, :3], est[:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    step_ratio = np.abs(est_steps - true_steps) / np.maximum(true_steps, 1e-9)
    miss = est[-1, :3, 3] - ref[-1, :3, 3]
    along_unit = ref[-1, :3, 3] / max(float(np.linalg.norm(ref[-1, :3, 3])), 1e-12)
    along = float(miss @ along_unit)
    across = float(np.linalg.norm(miss - along * along_unit))
    return PoseError(distance, float(error[-1]), float(error[-1]) / distance, along, across, float(error.mean()),
                     float(error.mean()) / distance, float(np.median(step_ratio)), float(step_ratio.max()),
                     float(angle[-1]), float(angle.max()))


# --- command line -------------------------------------------------------------------------------

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def frames_between(folder: str | Path, first: int, last: int) -> list[tuple[int, Path]]:
    """The frames of :func:`folder_frames` with indices in ``first..last`` (``--ego-poses auto``: all the
    frames between the first and the last annotated one)."""
    return [(i, p) for i, p in folder_frames(folder) if first <= i <= last]


def folder_frames(folder: str | Path) -> list[tuple[int, Path]]:
    """The images of a frames folder with their source indices: the number in each name when every
    name is a number (KITTI's ``000042.png``), else the position in name order."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if all(p.stem.isdigit() for p in files):
        return sorted((int(p.stem), p) for p in files)
    return list(enumerate(files))


def frames_folder(ann: Annotations) -> Path:
    """The folder the annotations' frame images are in (``--ego-poses auto`` needs them)."""
    images = [fr.image for fr in ann.video.frames if fr.image is not None]
    if not images:
        raise InputError(ann.source, "video.frames", "--ego-poses auto needs the frame images")
    return images[0].parent


def annotated_frames(ann: Annotations, first: int | None = None, last: int | None = None) -> list[tuple[int, Path]]:
    """Every frame of :func:`frames_folder`, from ``first`` to ``last`` (default: the first and the last
    annotated one): the video between the sampled frames, which ``--ego-poses auto`` tracks features
    through."""
    indices = [fr.index for fr in ann.video.frames]
    return frames_between(frames_folder(ann), min(indices) if first is None else first,
                          max(indices) if last is None else last)


def annotated_egomotion(ann: Annotations, tracks: Tracks, camera_height_m: float,
                        progress: bool = True) -> EgoMotion:
    """``--ego-poses auto``: the camera's motion over the tracks' span of :func:`annotated_frames`, with
    the tracks' focal length, the annotations' lens and known attitude, the tracks' vehicles masked out,
    its metric scale from the road ``camera_height_m`` [m] below the camera."""
    span = np.concatenate([t.frames for t in tracks.tracks])
    frames = annotated_frames(ann, int(span.min()), int(span.max()))
    cam = tracks.camera
    return estimate_egomotion(frames, Camera(cam.f, cam.cx, cam.cy, cam.width, cam.height), ann.camera.distortion,
                              camera_height_m, ann.camera.pitch, ann.camera.roll, tracks, progress)


def video_images(video: Path, camera: Camera) -> Iterable[tuple[int, NDArray]]:
    """Grey frames of a video as they are decoded, numbered from 0 (for :func:`estimate_from_images`);
    an undecodable video or a frame of another size than ``camera``'s is an :class:`InputError`."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    try:
        ok, image = cap.read() if cap.isOpened() else (False, None)
        if not ok or image is None:
            raise InputError(video, "", "OpenCV cannot decode this video")
        n = 0
        while ok and image is not None:
            if image.shape[:2] != (camera.height, camera.width):
                raise InputError(video, f"frame {n}", f"frame is {image.shape[1]}x{image.shape[0]}, the camera's "
                                                      f"is {camera.width}x{camera.height}")
            yield n, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            ok, image = cap.read()
            n += 1
    finally:
        cap.release()


def egomotion_cli(source: str | Path, tracks_path: str | Path | None, out_csv: str | Path, *,
                  camera_file: str | Path | None = None, camera_height_m: float = 1.65,
                  pitch_deg: float | None = None, roll_deg: float | None = None, progress: bool = True) -> EgoMotion:
    """``popup egomotion VIDEO_OR_FRAMES --tracks tracks.json --out ego.csv``: estimate and write the pose CSV.

    The intrinsics come from ``camera_file`` (a ``popup.camera/1`` file, with
    its lens) or else from the tracks' camera (``popup reconstruct``'s focal
    length estimate); the tracks' vehicles are masked out of the features.
    Angles in degrees (pitch positive looking down).  Nothing is written
    unless every step was estimated.
    """
    source, out_csv = Path(source), Path(out_csv)
    if not source.exists():
        raise InputError(source, "", "video or frames folder not found")
    if out_csv.is_dir():
        raise InputError(out_csv, "--out", "is a folder, expected the pose CSV's path")
    tracks = None
    if tracks_path is not None:
        from .tracks import load_tracks

        tracks = load_tracks(tracks_path)
    distortion = None
    if camera_file is not None:
        from .calibration import read_camera_file

        cam_file = read_camera_file(camera_file)
        camera, distortion = cam_file.camera, cam_file.distortion
    elif tracks is not None:
        camera = tracks.camera
        if not (math.isfinite(camera.f) and camera.f > 0):
            raise InputError(tracks_path, "camera.f", "the tracks have no focal length (give --camera)")
    else:
        raise InputError(None, "--camera", "give --tracks or --camera: the focal length is needed")
    pitch = None if pitch_deg is None else math.radians(pitch_deg)
    roll = None if roll_deg is None else math.radians(roll_deg)
    if source.is_dir():
        frames = folder_frames(source)
        if len(frames) < 2:
            raise InputError(source, "", f"ego-motion needs at least 2 frames, the folder has {len(frames)}")
        images: Iterable[tuple[int, NDArray]] = ((i, _read_gray(p, camera)) for i, p in frames)
    else:
        images = video_images(source, camera)
    motion = estimate_from_images(images, camera, distortion, camera_height_m, pitch, roll, tracks, progress,
                                  str(source))
    if tracks is not None:
        wanted = np.unique(np.concatenate([t.frames for t in tracks.tracks] or [np.zeros(0, np.int64)]))
        missing = np.setdiff1d(wanted, motion.frames)
        if len(missing):
            raise InputError(source, "frames", f"the tracks need frame {int(missing[0])}, which is not in the "
                                               f"video's frames {int(motion.frames[0])}..{int(motion.frames[-1])}")
    write_pose_csv(ego_poses(motion, out_csv, camera.f), out_csv)
    return motion


def summary(motion: EgoMotion) -> str:
    """One line for the terminal: what was estimated and how far to trust its scale."""
    return (f"{len(motion.frames)} camera poses, frames {int(motion.frames[0])}..{int(motion.frames[-1])}: "
            f"{motion.step_m.sum():.2f} m travelled, pitch {math.degrees(motion.pitch):.2f} deg, "
            f"roll {math.degrees(motion.roll):.2f} deg over the road; scale from {motion.ground_points} "
            f"road observations, +-{100 * motion.scale_std:.1f}% statistical (measured on KITTI: within 2.1%, "
            f"and every error of the camera height adds in full); reprojection RMS {motion.rms_px:.2f} px")

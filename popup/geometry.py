"""Frames, units and angle signs for all of Popup, written once.

Everything else in ``popup/`` works in the frames defined here; exporters
convert *from* these at their edges.

Image
    Pixels, origin at the top-left corner of the top-left pixel, x right,
    y down.  A point ``(u, v)`` lies inside an image of size ``(W, H)`` when
    ``0 <= u <= W`` and ``0 <= v <= H``.

Camera frame
    The KITTI rectified colour camera (``image_02``): x right, y down,
    z forward, metres.  Intrinsics ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``
    (square pixels, no skew, no distortion); ``f`` in pixels may be unknown and
    estimated.  A KITTI ``P2`` matrix is ``K [I | t]`` with ``t`` the offset of
    camera 2 from the rectified reference camera 0: KITTI labels are in camera
    0 coordinates, so :func:`popup.kitti.read_kitti_calib` returns ``t`` and states in this
    frame are ``location + t``.

Vehicle state
    ``(x, y, z)`` is the *bottom centre* of the 3D box in the camera frame
    (KITTI ``location``), ``yaw`` is the rotation about the camera y axis
    (KITTI ``rotation_y``, radians): the heading is ``(cos yaw, 0, -sin yaw)``,
    so ``yaw = 0`` points along camera +x and ``yaw = -pi/2`` straight away
    from the camera.  The box has ``length`` along the heading, ``width``
    and ``height``, metres.  Corners are ordered exactly as the KITTI devkit
    builds them (see :func:`cuboid_corners`).

Ground frame and ground attitude
    Vehicles stand upright on one ground plane shared by every target of a
    video.  The *ground frame* has the camera's centre as origin, y along the
    ground's downward normal, z the optical axis projected onto the ground and
    x = y cross z (to the right, along the ground); for a level camera it is the
    camera frame itself.  The camera's attitude over the ground is
    ``(pitch, roll)`` [rad], exactly as :func:`world_from_camera_rotation`
    defines them (pitch positive looking down, roll turning the image
    clockwise), and :func:`camera_from_ground_rotation` maps ground-frame
    vectors to camera-frame ones.  The camera's ``height`` [m] above the ground
    is the ground-frame y of every bottom centre.
    Tracks stay in the camera frame: ``(x, y, z)`` is the box's bottom centre
    in camera coordinates, and ``yaw`` is the heading about the ground normal,
    measured in the ground frame exactly as KITTI's ``rotation_y`` is in the
    camera frame (heading ``(cos yaw, 0, -sin yaw)`` in ground coordinates,
    ``yaw = 0`` along the ground x axis).  For a level camera this is KITTI's
    ``rotation_y``; with roll = 0 the ground x axis is the camera's x axis
    projected onto the ground (with roll, it is the ground direction square
    to the optical axis's projection).  :func:`ground_cuboid_corners` builds
    such boxes.

World frame (scenes and exporters)
    Right-handed, z up, metres; origin on the ground under the camera at the
    first frame; +x the camera's forward direction projected on the ground,
    +y to the left; yaw counter-clockwise from +x, radians.
    :func:`world_from_camera` is the one place this is defined.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

ENTRIES = ("length", "width", "height")
"""Dimension-line entry names, in the order used for arrays everywhere."""

MOVING, PARKED = "moving", "parked"
MOTIONS = (MOVING, PARKED)
"""A vehicle's motion models (:mod:`popup.estimators.pf`): ``moving`` drives it by white acceleration
noise; ``parked`` (only with the camera's motion known) holds it nearly still in the world."""

# Corner indices of the four parallel cuboid edges of each entry (KITTI
# devkit corner order: 0-3 bottom face, 4-7 top face; 0, 1, 5, 4 the front).
EDGES = np.array(
    [
        [[0, 3], [1, 2], [4, 7], [5, 6]],  # length: along the heading
        [[0, 1], [3, 2], [4, 5], [7, 6]],  # width
        [[4, 0], [5, 1], [6, 2], [7, 3]],  # height: top to bottom
    ],
    dtype=np.intp,
)
FRONT_FACE = np.array([0, 1, 5, 4], dtype=np.intp)

# The two faces each edge of EDGES bounds.  Faces: 0 front (+length), 1 back,
# 2 the +z side, 3 the -z side (object frame), 4 bottom, 5 top.
EDGE_FACES = np.array(
    [
        [[2, 4], [3, 4], [2, 5], [3, 5]],
        [[0, 4], [1, 4], [0, 5], [1, 5]],
        [[0, 2], [0, 3], [1, 3], [1, 2]],
    ],
    dtype=np.intp,
)


class Camera(NamedTuple):
    """Pinhole camera: focal length ``f`` [px], principal point [px], size [px]."""

    f: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> NDArray[np.float64]:
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])


class Dimensions(NamedTuple):
    """Vehicle box size [m]."""

    length: float
    width: float
    height: float


def cuboid_corners(
    x: NDArray | float,
    y: NDArray | float,
    z: NDArray | float,
    yaw: NDArray | float,
    dims: Dimensions,
) -> NDArray[np.float64]:
    """The 8 box corners in the camera frame [m], shape ``(..., 8, 3)``.

    ``x, y, z`` is the bottom centre and ``yaw`` the KITTI ``rotation_y``;
    the arguments broadcast against each other.
    """
    length, width, height = dims
    xc = 0.5 * length * np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=float)
    yc = -height * np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=float)
    zc = 0.5 * width * np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=float)
    x, y, z, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, z, yaw)))
    c = np.cos(yaw)[..., None]
    s = np.sin(yaw)[..., None]
    out = np.empty(x.shape + (8, 3))
    out[..., 0] = c * xc + s * zc + x[..., None]
    out[..., 1] = yc + y[..., None]
    out[..., 2] = -s * xc + c * zc + z[..., None]
    return out


def project_points(
    points: NDArray, f: NDArray | float, cx: float, cy: float
) -> NDArray[np.float64]:
    """Pinhole projection of camera-frame points ``(..., 3)`` to pixels ``(..., 2)``.

    ``f`` broadcasts against ``points[..., 0]``.  Points at or behind the
    camera (z <= 0) project to NaN.
    """
    points = np.asarray(points, dtype=float)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(z > 0, np.asarray(f, dtype=float) / z, np.nan)
    return np.stack([points[..., 0] * inv + cx, points[..., 1] * inv + cy], axis=-1)


def project_cuboid(
    x: NDArray | float,
    y: NDArray | float,
    z: NDArray | float,
    yaw: NDArray | float,
    dims: Dimensions,
    f: NDArray | float,
    cx: float,
    cy: float,
) -> NDArray[np.float64]:
    """The 8 projected corners [px] of boxes, shape ``(..., 8, 2)``."""
    corners = cuboid_corners(x, y, z, yaw, dims)
    return project_points(corners, np.asarray(f, dtype=float)[..., None], cx, cy)


def visible_faces(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, dims: Dimensions
) -> NDArray[np.bool_]:
    """Which of the 6 box faces (see :data:`EDGE_FACES`) face the camera, shape ``(..., 6)``.

    A face is visible when the camera centre lies on the outer side of its
    plane; for a convex box an edge is visible when one of its faces is.
    """
    length, width, height = dims
    c, s = np.cos(yaw), np.sin(yaw)
    yc = y - 0.5 * height  # box centre
    along = x * c - z * s  # centre . heading (cos, 0, -sin)
    side = x * s + z * c  # centre . object z axis (sin, 0, cos)
    half = 0.5 * np.array([length, length, width, width, height, height])
    dot = np.stack([along, -along, side, -side, yc, -yc], axis=-1)
    return dot + half < 0


def camera_from_ground_rotation(pitch: float = 0.0, roll: float = 0.0) -> NDArray[np.float64]:
    """Rotation taking ground-frame vectors to the camera frame, shape ``(3, 3)`` (see the module docstring).

    ``pitch`` and ``roll`` [rad] are those of :func:`world_from_camera_rotation`; ``(0, 0)`` is the identity.
    """
    return world_from_camera_rotation(pitch, roll).T @ world_from_camera_rotation()


def ground_cuboid_corners(
    x: NDArray | float,
    y: NDArray | float,
    z: NDArray | float,
    yaw: NDArray | float,
    dims: Dimensions,
    ground: NDArray | None = None,
) -> NDArray[np.float64]:
    """The 8 corners [m] in the camera frame of boxes standing upright on the ground, shape ``(..., 8, 3)``.

    ``x, y, z`` is the bottom centre in the camera frame, ``yaw`` the heading about the ground normal
    (module docstring) and ``ground`` the :func:`camera_from_ground_rotation` (None: a level camera,
    exactly :func:`cuboid_corners`).  Corner order as :func:`cuboid_corners`.
    """
    if ground is None:
        return cuboid_corners(x, y, z, yaw, dims)
    r = np.asarray(ground, dtype=float)
    bottom = np.stack(np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, z))), axis=-1) @ r
    level = cuboid_corners(bottom[..., 0], bottom[..., 1], bottom[..., 2], yaw, dims)  # in the ground frame
    return level @ r.T


def project_ground_cuboid(
    x: NDArray | float, y: NDArray | float, z: NDArray | float, yaw: NDArray | float, dims: Dimensions,
    f: NDArray | float, cx: float, cy: float, ground: NDArray | None = None,
) -> NDArray[np.float64]:
    """The 8 projected corners [px] of boxes upright on the ground (:func:`ground_cuboid_corners`), ``(..., 8, 2)``."""
    if ground is None:
        return project_cuboid(x, y, z, yaw, dims, f, cx, cy)
    corners = ground_cuboid_corners(x, y, z, yaw, dims, ground)
    return project_points(corners, np.asarray(f, dtype=float)[..., None], cx, cy)


def ground_visible_faces(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, dims: Dimensions, ground: NDArray | None = None
) -> NDArray[np.bool_]:
    """:func:`visible_faces` of boxes upright on the ground: the same test in the ground frame, ``(..., 6)``."""
    if ground is None:
        return visible_faces(x, y, z, yaw, dims)
    b = np.stack(np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, z))), axis=-1) @ np.asarray(ground)
    return visible_faces(b[..., 0], b[..., 1], b[..., 2], np.asarray(yaw, dtype=float), dims)


def ground_from_camera_points(points: NDArray, ground: NDArray | None = None) -> NDArray[np.float64]:
    """Camera-frame points ``(..., 3)`` [m] in the ground frame (their y is the depth below the camera)."""
    points = np.asarray(points, dtype=float)
    return points if ground is None else points @ np.asarray(ground)


def entry_edges(corners_px: NDArray, entry: int) -> NDArray[np.float64]:
    """The four parallel projected edges of one entry, shape ``(..., 4, 2, 2)``.

    ``corners_px`` has shape ``(..., 8, 2)``; ``entry`` indexes :data:`ENTRIES`.
    """
    return corners_px[..., EDGES[entry], :]


# --- world frame ------------------------------------------------------------

def world_from_camera_rotation(pitch: float = 0.0, roll: float = 0.0) -> NDArray[np.float64]:
    """Rotation taking camera-frame vectors to the world frame, shape ``(3, 3)``.

    With ``pitch = roll = 0`` the camera looks along world +x with its y axis
    pointing down: camera (x, y, z) -> world (z, -x, -y).  ``pitch`` [rad]
    tilts the optical axis down (positive = looking down), ``roll`` [rad]
    turns the image clockwise about the optical axis.
    """
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    # Pitch about camera x (down is positive), roll about camera z.
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])
    r_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return base @ r_pitch @ r_roll


def yaw_world_from_camera(
    yaw_cam: NDArray | float, rotation: NDArray | None = None
) -> NDArray | float:
    """World yaw [rad] of a box whose camera-frame yaw is KITTI ``rotation_y``.

    ``rotation`` is the world-from-camera rotation, or a stack of them (default: level camera,
    for which world yaw ``= -yaw_cam - pi/2``).  Wrapped to ``(-pi, pi]``.
    """
    r = world_from_camera_rotation() if rotation is None else np.asarray(rotation)
    h = np.einsum("...ij,...j->...i", r, heading_vector_camera(yaw_cam))  # r may be a stack (n, 3, 3)
    return wrap_angle(np.arctan2(h[..., 1], h[..., 0]))


def yaw_camera_from_world(yaw_world: NDArray | float, rotation: NDArray | None = None) -> NDArray | float:
    """The camera-frame yaw whose heading points along world yaw [rad]: the exact inverse of
    :func:`yaw_world_from_camera` for any camera attitude (the KITTI heading lies in the camera's x-z
    plane, so under a pitched camera it is the one direction of that plane above the world heading)."""
    r = world_from_camera_rotation() if rotation is None else np.asarray(rotation)
    w = np.asarray(yaw_world, dtype=float)
    cw, sw = np.cos(w), np.sin(w)
    # World xy of R (cos a, 0, -sin a) is parallel to (cos w, sin w) when a = atan2(num, den).
    num = r[1, 0] * cw - r[0, 0] * sw
    den = r[1, 2] * cw - r[0, 2] * sw
    a = np.arctan2(num, den)
    h = heading_vector_camera(a) @ r.T
    a = np.where(h[..., 0] * cw + h[..., 1] * sw < 0, a + np.pi, a)
    return wrap_angle(a)


def heading_vector_camera(yaw: NDArray | float) -> NDArray[np.float64]:
    """Unit heading of a box in the camera frame, shape ``(..., 3)``."""
    yaw = np.asarray(yaw, dtype=float)
    return np.stack([np.cos(yaw), np.zeros_like(yaw), -np.sin(yaw)], axis=-1)


def wrap_angle(a: NDArray | float) -> NDArray | float:
    """Wrap angles [rad] to ``(-pi, pi]``."""
    a = np.asarray(a, dtype=float)
    out = np.pi - np.mod(np.pi - a, 2 * np.pi)
    return out if out.ndim else float(out)


def orientation_error(yaw_true: NDArray | float, yaw_est: NDArray | float) -> NDArray | float:
    """Orientation error modulo pi [rad], in ``[0, pi/2]`` (front and back are alike)."""
    d = np.mod(np.asarray(yaw_true, dtype=float) - np.asarray(yaw_est, dtype=float), np.pi)
    out = np.minimum(d, np.pi - d)
    return out if out.ndim else float(out)


def paper_angular_diff(yaw_true: NDArray | float, yaw_est: NDArray | float) -> NDArray | float:
    """The paper's AngularDiff, ``|(theta_g - theta_e) mod pi/2|`` [rad], for comparison only."""
    out = np.abs(np.mod(np.asarray(yaw_true, dtype=float) - np.asarray(yaw_est, dtype=float), np.pi / 2))
    return out if out.ndim else float(out)


# --- rigid transforms ---------------------------------------------------------

def rotation_zyx(roll: NDArray, pitch: NDArray, yaw: NDArray) -> NDArray[np.float64]:
    """Rotations ``Rz(yaw) Ry(pitch) Rx(roll)``, shape ``(n, 3, 3)``."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def homogeneous(rotation: NDArray, translation: NDArray) -> NDArray[np.float64]:
    """4x4 transforms ``(..., 4, 4)`` from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def box_corners_world(pose: NDArray, dims: Dimensions) -> NDArray[np.float64]:
    """World box corners ``(..., 8, 3)`` of poses ``(..., 4)``, in the KITTI devkit's corner order.

    Corners 0-3 are the bottom face, 4-7 the top; 0, 1, 5, 4 the front
    (0 front-left, 1 front-right seen from behind the vehicle).
    """
    pose = np.asarray(pose, dtype=float)
    length, width, height = dims
    along = 0.5 * length * np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=float)
    left = 0.5 * width * np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=float)
    up = height * np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=float)
    c, s = np.cos(pose[..., 3])[..., None], np.sin(pose[..., 3])[..., None]
    return np.stack([pose[..., :1] + c * along - s * left,
                     pose[..., 1:2] + s * along + c * left,
                     pose[..., 2:3] + up + 0 * c], axis=-1)

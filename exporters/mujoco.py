"""MuJoCo export: an MJCF model plus the trajectories that drive it.

Files written into ``out``:

``scene.xml``
    The model: a ground plane, the road as thin boxes along its centreline,
    one *mocap* body per actor and one for the source camera.  An actor body's
    origin is Popup's reference point, the bottom centre of the box, with the
    body x axis along the heading and z up; it carries a box geom of the
    actor's size (``<id>/box``, the one used for contacts; group 3, hidden,
    when the car mesh is shown) and, with ``shape="car"`` (default), the car
    mesh ``car.stl`` scaled to the box (``<id>/car``, visual only).  Every pair
    of actors has a ``<contact><pair>`` (mocap bodies never collide otherwise).
    The camera ``source`` sits in body ``camera_rig`` whose frame is Popup's
    camera frame (x right, y down, z forward); the camera element is turned by
    pi about x, because MuJoCo cameras look down their -z with +y up.  Its
    intrinsics are ``focalpixel="f f"`` and ``principalpixel`` = (W/2 - cx,
    H/2 - cy) [px] (MuJoCo's sign: the image content moves against the
    value), with Popup's pixel convention (origin at the top-left corner of
    the top-left pixel); ``offwidth``/``offheight`` are the image size.
    The timestep is 1 / scene rate.
``trajectories.npz``
    ``times`` (n,) [s], ``frames`` (n,) source-video frame index,
    ``bodies`` (b,) mocap body names in mocap-id order, ``present`` (b, n),
    ``mocap_pos`` (b, n, 3) [m] and ``mocap_quat`` (b, n, 4) (w, x, y, z):
    the values to put in ``data.mocap_pos`` / ``data.mocap_quat`` at step k.
    World frame = Popup's world frame (z up, metres, yaw CCW from +x), so
    ``pos`` is the actor pose's (x, y, z) and ``quat`` = (cos yaw/2, 0, 0,
    sin yaw/2).  An actor absent at step k is parked 100 m below the ground,
    50 m apart from the others, where nothing sees or touches it; its geoms
    are also made transparent in :func:`render_frames`, and
    :func:`first_contacts` counts no contact of an absent actor.

:func:`replay` steps the model through the trajectories and reports each
pair's first contact; :func:`render_frames` renders source-video frames
through the exported camera.  Rendering is offscreen: ``MUJOCO_GL`` is set to
``egl`` (or ``osmesa`` when no EGL library is installed) unless already set,
before MuJoCo is first imported.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import xml.sax.saxutils
from itertools import combinations
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from popup.export import Exporter
from popup.geometry import Camera
from popup.scene import ActorPoses, CameraTrack, Collision, Road, Scene

from .car_mesh import actor_colour, unit_car

MODEL = "scene.xml"
TRAJECTORIES = "trajectories.npz"
MESH = "car.stl"
CAMERA = "source"
CAMERA_RIG = "camera_rig"
PIXEL_PITCH = 5e-6  # [m] nominal sensor pixel size; MuJoCo needs a sensor size, its value changes no pixel
# Popup camera frame (x right, y down, z forward) -> MuJoCo camera frame (x right, y up, looks down -z).
_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


def export(scene: Scene, out: Path, *, shape: str = "car", extra_roads: tuple[Road, ...] = (), **opts) -> Path:
    """Write ``scene.xml``, ``car.stl`` and ``trajectories.npz`` into ``out``; returns the model path.

    ``shape`` is ``"car"`` (extruded car mesh, box kept for contacts) or ``"box"``; ``extra_roads`` are
    drawn 1 mm below the scene's road (no z-fighting where they cross), e.g. a junction's other road.
    """
    if shape not in ("car", "box"):
        raise ValueError(f"shape must be 'car' or 'box', not {shape!r}")
    out = Path(out)
    if shape == "car":
        unit_car().export(out / MESH)
    (out / MODEL).write_text(_mjcf(scene, shape, extra_roads))
    bodies = [CAMERA_RIG] + [a.id for a in scene.actors]
    pos, quat, present = mocap_trajectories(scene)
    np.savez(out / TRAJECTORIES, times=scene.times, frames=scene.frames, bodies=np.array(bodies),
             present=present, mocap_pos=pos, mocap_quat=quat)
    return out / MODEL


def _yaw_quat(yaw: NDArray) -> NDArray:
    """Quaternions (w, x, y, z) of rotations by ``yaw`` [rad] about +z, shape (..., 4)."""
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], axis=-1)


def mocap_trajectories(scene: Scene) -> tuple[NDArray, NDArray, NDArray]:
    """Mocap ``pos`` (b, n, 3), ``quat`` (b, n, 4) and ``present`` (b, n), camera rig first."""
    from scipy.spatial.transform import Rotation

    n = len(scene.times)
    cam_quat = Rotation.from_matrix(scene.camera.rotation).as_quat(scalar_first=True)
    pos, quat, present = [scene.camera.position], [cam_quat], [np.ones(n, bool)]
    for i, actor in enumerate(scene.actors):
        parked = np.array([50.0 * i, 0.0, -100.0])
        pos.append(np.where(actor.present[:, None], actor.pose[:, :3], parked))
        quat.append(_yaw_quat(np.where(actor.present, actor.pose[:, 3], 0.0)))
        present.append(actor.present)
    return np.array(pos), np.array(quat), np.array(present)


def _name(text: str) -> str:
    """An actor id as an XML attribute value (ids come from user files)."""
    return xml.sax.saxutils.escape(text, {'"': "&quot;"})


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _road_geoms(road: Road, prefix: str = "road", dz: float = 0.0) -> list[str]:
    """Thin dark boxes covering the road's lanes, one per centreline segment, ``dz`` [m] below the usual."""
    p0, p1 = road.centerline[:-1], road.centerline[1:]
    d = p1 - p0
    length = np.linalg.norm(d, axis=1)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    shift = 0.5 * (road.lanes_left - road.lanes_right) * road.lane_width
    centre = 0.5 * (p0 + p1) + shift * left
    half_width = 0.5 * (road.lanes_left + road.lanes_right) * road.lane_width
    return [
        f'<geom name="{prefix}/{j}" type="box" size="{_fmt([length[j] / 2, half_width, 0.005])}" '
        f'pos="{_fmt([*centre[j], -0.003 + dz])}" quat="{_fmt(_yaw_quat(yaw[j]))}" material="road"/>'
        for j in range(len(length)) if length[j] > 0
    ]


def _camera_xml(camera: Camera) -> str:
    principal = (camera.width / 2 - camera.cx, camera.height / 2 - camera.cy)
    sensor = (camera.width * PIXEL_PITCH, camera.height * PIXEL_PITCH)
    return (f'<camera name="{CAMERA}" quat="0 1 0 0" resolution="{camera.width} {camera.height}" '
            f'focalpixel="{_fmt([camera.f, camera.f])}" principalpixel="{_fmt(principal)}" '
            f'sensorsize="{_fmt(sensor)}"/>')


def _mjcf(scene: Scene, shape: str, extra_roads: tuple[Road, ...] = ()) -> str:
    """The MJCF text, with every body at its step-0 pose."""
    pos, quat, _ = mocap_trajectories(scene)
    cam = scene.camera.camera
    meshes, bodies = [], []
    for i, actor in enumerate(scene.actors):
        length, width, height = actor.dimensions
        rgb = actor_colour(actor.kind, i)
        box_group = 3 if shape == "car" else 0
        geoms = [f'<geom name="{_name(actor.id)}/box" type="box" size="{_fmt([length / 2, width / 2, height / 2])}" '
                 f'pos="0 0 {height / 2:.9g}" group="{box_group}" rgba="{_fmt(rgb)} 1"/>']
        if shape == "car":
            meshes.append(f'<mesh name="{_name(actor.id)}/car" file="{MESH}" scale="{_fmt(actor.dimensions)}" '
                          f'inertia="shell"/>')
            geoms.append(f'<geom name="{_name(actor.id)}/car" type="mesh" mesh="{_name(actor.id)}/car" contype="0" '
                         f'conaffinity="0" group="1" rgba="{_fmt(rgb)} 1"/>')
        bodies.append(f'<body name="{_name(actor.id)}" mocap="true" pos="{_fmt(pos[i + 1, 0])}" '
                      f'quat="{_fmt(quat[i + 1, 0])}">\n      ' + "\n      ".join(geoms) + "\n    </body>")
    pairs = [f'<pair geom1="{_name(a.id)}/box" geom2="{_name(b.id)}/box"/>' for a, b in combinations(scene.actors, 2)]
    nl = "\n    "
    return f"""<mujoco model="popup scene">
  <compiler angle="radian" meshdir="."/>
  <option timestep="{1.0 / scene.rate:.9g}"/>
  <visual>
    <global offwidth="{cam.width}" offheight="{cam.height}"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512" rgb1="0.45 0.5 0.45" rgb2="0.4 0.45 0.4"/>
    <material name="ground" texture="grid" texrepeat="1 1" texuniform="true"/>
    <material name="road" rgba="0.25 0.25 0.27 1"/>
    {nl.join(meshes)}
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 100" dir="0.3 0.2 -1" castshadow="false"/>
    <geom name="ground" type="plane" size="0 0 1" material="ground" contype="0" conaffinity="0"/>
    {nl.join([g for r in extra_roads for g in _road_geoms(r, "crossing", -0.001)] + _road_geoms(scene.road))}
    <body name="{CAMERA_RIG}" mocap="true" pos="{_fmt(pos[0, 0])}" quat="{_fmt(quat[0, 0])}">
      {_camera_xml(cam)}
    </body>
    {nl.join(bodies)}
  </worldbody>
  <contact>
    {nl.join(pairs)}
  </contact>
</mujoco>
"""


def import_mujoco():
    """Import MuJoCo with an offscreen GL backend (EGL, else OSMesa) unless ``MUJOCO_GL`` says otherwise."""
    if "mujoco" not in sys.modules and "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    import mujoco

    return mujoco


def _load(out: Path):
    """The compiled model, fresh data and the trajectories of an export folder."""
    mujoco = import_mujoco()
    out = Path(out)
    model = mujoco.MjModel.from_xml_path(str(out / MODEL))
    with np.load(out / TRAJECTORIES, allow_pickle=False) as npz:
        traj = {key: npz[key] for key in npz.files}
    order = [model.body(str(name)).mocapid[0] for name in traj["bodies"]]
    if sorted(order) != list(range(model.nmocap)):
        raise ValueError(f"{out / TRAJECTORIES}: bodies do not match the model's mocap bodies")
    return model, mujoco.MjData(model), traj, np.array(order)


def _set_step(data, traj: dict, order: NDArray, k: int) -> None:
    """Put step k of the trajectories into the mocap bodies."""
    data.mocap_pos[order] = traj["mocap_pos"][:, k]
    data.mocap_quat[order] = traj["mocap_quat"][:, k]


def read_back(out: Path) -> dict[str, ActorPoses]:
    """Actor poses after ``mj_forward`` at every step they are present, in Popup's world frame."""
    mujoco = import_mujoco()
    model, data, traj, order = _load(out)
    names = [str(b) for b in traj["bodies"][1:]]
    ids = [model.body(name).id for name in names]
    n = len(traj["times"])
    pose = np.empty((len(names), n, 4))
    for k in range(n):
        _set_step(data, traj, order, k)
        mujoco.mj_forward(model, data)
        pose[:, k, :3] = data.xpos[ids]
        xmat = data.xmat[ids].reshape(-1, 3, 3)
        pose[:, k, 3] = np.arctan2(xmat[:, 1, 0], xmat[:, 0, 0])
    present = traj["present"][1:]
    return {name: ActorPoses(traj["times"][present[j]], pose[j, present[j]]) for j, name in enumerate(names)}


def camera_read_back(out: Path) -> CameraTrack:
    """The source camera as exported: intrinsics from the model, pose per step after ``mj_forward``."""
    mujoco = import_mujoco()
    model, data, traj, order = _load(out)
    cam = model.camera(CAMERA).id
    width, height = (int(v) for v in model.cam_resolution[cam])
    px_per_m = model.cam_resolution[cam] / model.cam_sensorsize[cam]
    fx, _, ppx, ppy = model.cam_intrinsic[cam]
    camera = Camera(float(fx * px_per_m[0]), float(width / 2 - ppx * px_per_m[0]),
                    float(height / 2 - ppy * px_per_m[1]), width, height)
    n = len(traj["times"])
    position, rotation = np.empty((n, 3)), np.empty((n, 3, 3))
    for k in range(n):
        _set_step(data, traj, order, k)
        mujoco.mj_forward(model, data)
        position[k] = data.cam_xpos[cam]
        rotation[k] = data.cam_xmat[cam].reshape(3, 3) @ _CV_TO_MJ
    return CameraTrack(camera, position, rotation)


def first_contacts(out: Path) -> tuple[Collision, ...]:
    """Step the model through the trajectories; the first contact of each actor pair, sorted by time.

    A contact is a MuJoCo contact between the two box geoms (penetration,
    ``dist < 0``); its position is the mean contact point's world xy [m].
    The time is the scene time of the step whose poses produced it.
    """
    mujoco = import_mujoco()
    model, data, traj, order = _load(out)
    actor_of_geom = {model.geom(f"{name}/box").id: str(name) for name in traj["bodies"][1:]}
    present = {str(name): traj["present"][j + 1] for j, name in enumerate(traj["bodies"][1:])}
    found: dict[tuple[str, str], Collision] = {}
    for k, t in enumerate(traj["times"]):
        _set_step(data, traj, order, k)
        mujoco.mj_step(model, data)
        points: dict[tuple[str, str], list] = {}
        for c in data.contact[: data.ncon]:
            pair = tuple(sorted((actor_of_geom[c.geom1], actor_of_geom[c.geom2])))
            if c.dist < 0 and pair not in found and present[pair[0]][k] and present[pair[1]][k]:
                points.setdefault(pair, []).append(c.pos[:2].copy())
        for pair, xy in points.items():
            found[pair] = Collision(float(t), pair, np.mean(xy, axis=0))
    return tuple(sorted(found.values(), key=lambda c: c.time))


def replay(out: Path, *, render: bool = False, **opts) -> list[str]:
    """Step the exported model, report first contacts; with ``render`` also write ``render/<frame>.png``."""
    lines = [f"first contact {a} / {b} at t = {c.time:.2f} s, xy = ({c.position[0]:.2f}, {c.position[1]:.2f}) m"
             for c in first_contacts(out) for a, b in [c.actors]] or ["no contacts between actors"]
    if render:
        import time

        import cv2

        with np.load(Path(out) / TRAJECTORIES, allow_pickle=False) as npz:
            frames = npz["frames"]
        folder = Path(out) / "render"
        folder.mkdir(exist_ok=True)
        start = time.perf_counter()
        images = render_frames(out, frames)
        for frame, image in images.items():
            cv2.imwrite(str(folder / f"{frame:06d}.png"), image[:, :, ::-1])
        ms = 1000 * (time.perf_counter() - start) / max(len(images), 1)
        lines.append(f"rendered {len(images)} frames to {folder} ({ms:.0f} ms/frame)")
    return lines


def _interpolated(traj: dict, frames: NDArray) -> tuple[NDArray, NDArray]:
    """Mocap pos (b, m, 3) and quat (b, m, 4) at source-video frame indices ``frames`` (m,).

    Linear in position, normalised linear in quaternion, between the two scene
    steps around each frame; frames outside the scene raise ``ValueError``.
    """
    steps = np.interp(frames, traj["frames"], np.arange(len(traj["frames"])), left=np.nan, right=np.nan)
    if np.isnan(steps).any():
        raise ValueError(f"frames {np.asarray(frames)[np.isnan(steps)]} are outside the scene's "
                         f"{traj['frames'][0]:g}..{traj['frames'][-1]:g}")
    n = len(traj["frames"])
    k0 = np.clip(np.floor(steps).astype(int), 0, max(n - 2, 0))
    k1 = np.minimum(k0 + 1, n - 1)
    w = (steps - k0)[None, :, None]
    pos = (1 - w) * traj["mocap_pos"][:, k0] + w * traj["mocap_pos"][:, k1]
    q0, q1 = traj["mocap_quat"][:, k0], traj["mocap_quat"][:, k1]
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    quat = (1 - w) * q0 + w * q1
    return pos, quat / np.linalg.norm(quat, axis=-1, keepdims=True)


def _shown(traj: dict, frames: NDArray) -> NDArray[np.bool_]:
    """Which bodies ``(b, m)`` to draw at source-video frames: present at both scene steps around the frame."""
    steps = np.interp(frames, traj["frames"], np.arange(len(traj["frames"])))
    k0 = np.floor(steps + 1e-9).astype(int)
    k1 = np.minimum(np.ceil(steps - 1e-9).astype(int), len(traj["frames"]) - 1)
    return traj["present"][:, k0] & traj["present"][:, k1]


def render_frames(out: Path, frame_indices) -> dict[int, NDArray[np.uint8]]:
    """Render source-video frames through the exported camera: ``{frame index: (H, W, 3) RGB uint8}``.

    ``frame_indices`` are source-video frame indices (``Scene.frames``); a
    frame between two scene steps is rendered at poses interpolated between
    them.  Row 0 is the top of the image and pixel (i, j) covers
    [j, j+1] x [i, i+1] in Popup's pixel coordinates, so the image overlays the
    source frame directly.  Shadows and reflections are off: about 40 ms per
    1242x375 frame on two CPU cores, plus about 0.5 s to create the GL context.
    """
    mujoco = import_mujoco()
    model, data, traj, order = _load(out)
    frames = np.asarray(frame_indices, dtype=float).ravel()
    pos, quat = _interpolated(traj, frames)
    shown = _shown(traj, frames)
    geoms = [[g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(str(name)).id]
             for name in traj["bodies"]]
    alpha = model.geom_rgba[:, 3].copy()
    width, height = (int(v) for v in model.cam_resolution[model.camera(CAMERA).id])
    images = {}
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        for j, frame in enumerate(frames):
            for b, ids in enumerate(geoms):
                model.geom_rgba[ids, 3] = alpha[ids] if shown[b, j] else 0.0
            data.mocap_pos[order] = pos[:, j]
            data.mocap_quat[order] = quat[:, j]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=CAMERA)
            images[int(round(frame))] = renderer.render().copy()
    return images


def collisions(out: Path) -> dict[str, tuple[Collision, ...]]:
    """MuJoCo's first contact of each actor pair (:func:`first_contacts`)."""
    return {"mujoco": first_contacts(out)}


EXPORTER = Exporter("mujoco", "mujoco", ("mujoco", "PIL", "trimesh", "shapely"), export, read_back, replay=replay,
                    render_frames=render_frames, collisions=collisions, camera_read_back=camera_read_back,
                    options=("shape", "extra_roads"), title="MuJoCo")

"""The ``scenes/synthetic-crash`` sample scene: a two-car collision at a junction seen by a traffic camera.

:func:`make_synthetic_crash` is the entry point; regenerate the scene with::

    popup sample-scene synthetic-crash --out scenes/synthetic-crash --force

The ground truth is a world-frame kinematic model (the world frame of
:mod:`popup.geometry`: origin on the ground under the camera, +x its forward
direction, z up):

- a fixed camera :data:`CAMERA_HEIGHT` above the ground, pitched down by
  :data:`CAMERA_PITCH`, with the
  pinhole :data:`CAMERA` (a 1280x720 traffic camera, 65 degrees wide);
- two perpendicular roads crossing at :data:`JUNCTION`, 45 degrees to the
  camera's view; each car keeps to the right-hand lane of its road;
- both cars drive at constant speeds (``car-2`` runs the red light) until
  ``car-2`` hits ``car-1``'s left side at :data:`COLLISION_TIME` (first
  contact of the boxes, by construction and checked on a 1 ms grid);
- after the contact the cars' velocities blend linearly over
  :data:`CRUSH_TIME` into their common (momentum-conserving, perfectly
  plastic) velocity, so their boxes interpenetrate by the crush depth; then
  they slide together at :data:`SLIDE_DECELERATION` to rest.  Headings stay
  constant (no spin).

The frames are that truth scene rendered through the camera by the MuJoCo
exporter (its model with the crossing road's surface added) at the frames
sampled at 2 fps; the crowd simulator (:func:`popup.study.crowd.simulate_crowd`,
:meth:`~popup.study.crowd.CrowdModel.paper`, seed 0) annotates them; both cars are
targets, fully visible (no occlusion labels), with no other vehicle to
mistake them for.

The truth (``truth.json``) is Popup's track state (bottom centre in the camera
frame, yaw about the ground normal, :mod:`popup.geometry`) with the camera's
true ground.

The camera is a mast-arm traffic camera, :data:`CAMERA_HEIGHT` up and pitched
down by :data:`CAMERA_PITCH`.  The crowd draws its lines on the rendered,
ground-upright boxes; the annotations say nothing of the camera's pitch,
roll or height, which ``popup reconstruct`` estimates.  The annotations give the
focal length (as known for a calibrated traffic camera): left free, the
search runs over 515-1031 px, the paper's 500-1000 px scaled to the 1280-px
frames (:func:`popup.estimators.observations.focal_bounds`).  Both cars keep their speed
up to the impact and the clip ends soon after it because the pf's
constant-velocity smoother spreads a hard deceleration over the whole track
(with a late-braking car and a 1 s slide, even error-free lines came out
about 10% too close early in the clip).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from ..annotations import CameraSpec, save_annotations
from ..errors import InputError
from ..export import exporters_with
from ..files import output_folder, write_text
from ..geometry import (
    Camera,
    Dimensions,
    camera_from_ground_rotation,
    project_ground_cuboid,
    world_from_camera_rotation,
    yaw_camera_from_world,
)
from ..scene import CAR, Actor, CameraTrack, Road, Scene, save_scene
from ..scene_builder.collisions import scene_collisions
from ..study.crowd import CrowdModel, simulate_crowd
from ..tracks import GIVEN, OK, CameraGround, Track, Tracks, save_tracks

NAME = "synthetic-crash"
CAMERA = Camera(f=1000.0, cx=640.0, cy=360.0, width=1280, height=720)
"""The traffic camera's pinhole [px]: 1280x720, focal length 1000 px (65 degrees horizontal field of view)."""
CAMERA_HEIGHT = 6.5
"""Height of the camera above the road [m] (a camera on a signal mast arm)."""
CAMERA_PITCH = float(np.radians(15.0))
"""How far the camera looks down [rad] (positive down, as popup.geometry.world_from_camera_rotation)."""
FPS = 10.0
"""Video frame rate [Hz]."""
SAMPLE_STEP = 5
"""Every 5th frame is sampled for annotation: 2 fps, as in the paper's study."""
LAST_FRAME = 40
"""The clip is frames 0..40 (4.0 s); frames 0, 5, ..., 40 are annotated (9 frames)."""
JUNCTION = np.array([22.0, 0.0])
"""Where the two roads' centrelines cross [m, world]."""
LANE_WIDTH = 3.5
"""[m]"""
ROAD_REACH = 70.0
"""Half length of each road [m]."""
COLLISION_TIME = 3.45
"""First contact of the two cars [s from frame 0]."""
CRUSH_TIME = 0.12
"""Duration of the impact [s]: the cars' velocities blend into their common velocity."""
SLIDE_DECELERATION = 7.0
"""Deceleration of the locked pair after the impact [m/s^2] (tyres sliding on dry asphalt)."""
HIT_OFFSET = 0.9
"""How far ahead of car-1's centre the centre of car-2's front hits car-1's left side [m]."""
STEP = 1e-3
"""Integration step of the kinematic model [s]."""
SKY = (150, 185, 220)
"""RGB painted where the render shows nothing (MuJoCo's black background above the horizon)."""


class CarPlan(NamedTuple):
    """One car of the crash: heading [rad, world], speed before the impact [m/s], mass [kg] and its
    bottom centre at the first contact [m]."""

    id: str
    dimensions: Dimensions
    heading: float
    speed: float
    mass: float
    contact_xy: NDArray[np.float64]


class Motion(NamedTuple):
    """World-frame bottom-centre positions ``(n, 2)`` [m] and velocities ``(n, 2)`` [m/s] at ``times`` (n,)."""

    times: NDArray[np.float64]
    xy: NDArray[np.float64]
    velocity: NDArray[np.float64]


def _unit(angle: float) -> NDArray[np.float64]:
    return np.array([math.cos(angle), math.sin(angle)])


def crash_plan() -> tuple[CarPlan, CarPlan]:
    """The two cars, placed so that car-2's front face meets car-1's left side at :data:`COLLISION_TIME`.

    Car-1 comes from the far left towards the camera's right (heading -135
    degrees), car-2 from the far right (heading 135 degrees); each keeps half
    a lane to the right of its road's centreline.
    """
    dims1, dims2 = Dimensions(4.6, 1.8, 1.45), Dimensions(4.4, 1.8, 1.55)
    h1, h2 = math.radians(-135.0), math.radians(135.0)
    u1, u2 = _unit(h1), _unit(h2)
    left1 = _unit(h1 + math.pi / 2)  # car-1's left side faces car-2's approach: left1 == -u2
    # car-1 on its lane: J + w/2 u2 + s1 u1; car-2: J - w/2 u1 + s2 u2 (right-hand traffic).
    # At contact: c2 - c1 = (W1/2 + L2/2) left1 + HIT_OFFSET u1.
    s1 = -LANE_WIDTH / 2 - HIT_OFFSET
    s2 = LANE_WIDTH / 2 - (dims1.width / 2 + dims2.length / 2)
    c1 = JUNCTION + LANE_WIDTH / 2 * u2 + s1 * u1
    c2 = JUNCTION - LANE_WIDTH / 2 * u1 + s2 * u2
    assert np.allclose(c2 - c1, (dims1.width / 2 + dims2.length / 2) * left1 + HIT_OFFSET * u1)
    return CarPlan("car-1", dims1, h1, 8.5, 1400.0, c1), CarPlan("car-2", dims2, h2, 10.0, 1550.0, c2)


def crash_motion(plans: tuple[CarPlan, ...], end: float) -> list[Motion]:
    """Both cars' motion on a :data:`STEP` grid from 0 to ``end`` [s] (velocities piecewise linear in time)."""
    t = np.arange(int(round(end / STEP)) + 1, dtype=np.float64) * STEP
    k_c = int(round(COLLISION_TIME / STEP))
    impact = [p.speed * _unit(p.heading) for p in plans]
    common = sum(p.mass * v for p, v in zip(plans, impact)) / sum(p.mass for p in plans)
    after = (t - COLLISION_TIME)[:, None]
    blend = np.clip(after / CRUSH_TIME, 0.0, 1.0)
    slide = np.clip(1.0 - SLIDE_DECELERATION * np.clip(after - CRUSH_TIME, 0.0, None) / np.linalg.norm(common),
                    0.0, 1.0)
    out = []
    for p, v0 in zip(plans, impact):
        vel = np.where(after <= 0, v0, np.where(after <= CRUSH_TIME, v0 + (common - v0) * blend, common * slide))
        # Trapezoid integration (exact for piecewise-linear velocity), anchored at the contact position.
        travelled = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * STEP, axis=0)])
        out.append(Motion(t, p.contact_xy + travelled - travelled[k_c], vel))
    return out


def _actor(plan: CarPlan, motion: Motion, k: NDArray) -> Actor:
    """A truth actor at grid indices ``k``; the truth has no uncertainty (std NaN)."""
    n = len(k)
    pose = np.column_stack([motion.xy[k], np.zeros(n), np.full(n, plan.heading)])
    speed = motion.velocity[k] @ _unit(plan.heading)
    return Actor(plan.id, CAR, plan.dimensions, np.ones(n, bool), pose, speed, np.zeros(n), np.full((n, 3), np.nan))


def first_contact(plans: tuple[CarPlan, ...], motions: list[Motion]) -> float:
    """First footprint overlap of the two cars on the :data:`STEP` grid [s]."""
    k = np.arange(len(motions[0].times))
    found = scene_collisions([_actor(p, m, k) for p, m in zip(plans, motions)], motions[0].times)
    return found[0].time if found else math.nan


def roads() -> tuple[Road, Road]:
    """The two crossing roads (one lane each way), centrelines through :data:`JUNCTION` along car-1's and
    car-2's headings."""
    return tuple(Road(JUNCTION + np.outer([-ROAD_REACH, ROAD_REACH], _unit(p.heading)), LANE_WIDTH, 1, 1, None)
                 for p in crash_plan())  # type: ignore[return-value]


def camera_pose() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The camera's centre ``(3,)`` [m] and world_from_camera rotation ``(3, 3)`` (pitched down, no roll)."""
    return np.array([0.0, 0.0, CAMERA_HEIGHT]), world_from_camera_rotation(CAMERA_PITCH, 0.0)


def truth_scene() -> Scene:
    """The ground truth as a ``popup.scene/1`` scene at the video's frames (10 Hz); road: car-1's."""
    plans = crash_plan()
    motions = crash_motion(plans, LAST_FRAME / FPS)
    frames = np.arange(LAST_FRAME + 1)
    times = frames / FPS
    k = np.rint(times / STEP).astype(int)
    actors = tuple(_actor(p, m, k) for p, m in zip(plans, motions))
    centre, rotation = camera_pose()
    n = len(times)
    camera = CameraTrack(CAMERA, np.tile(centre, (n, 1)), np.tile(rotation, (n, 1, 1)))
    source = {"video": NAME, "method": "synthetic-ground-truth", "generator": "popup.samples.synthetic_crash",
              "fps": FPS,
              "camera": "static", "camera_height": CAMERA_HEIGHT, "pitch": CAMERA_PITCH, "roll": 0.0,
              "first_contact": round(first_contact(plans, motions), 6)}
    return Scene(FPS, times, frames.astype(float), camera, actors, roads()[0], scene_collisions(actors, times), source)


def truth_tracks(scene: Scene, frames: NDArray | None = None) -> Tracks:
    """The scene's actors as ``popup.truth/1`` tracks at ``frames`` (default: every frame): bottom centres
    in the camera frame, yaw about the ground normal (:mod:`popup.geometry`), the camera's true ground."""
    centre, rotation = scene.camera.position[0], scene.camera.rotation[0]
    ground = camera_from_ground_rotation(CAMERA_PITCH, 0.0)
    k = np.arange(len(scene.times)) if frames is None else np.searchsorted(scene.frames, frames)
    tracks = []
    for a in scene.actors:
        states = np.empty((len(k), 5))
        states[:, :3] = (a.pose[k, :3] - centre) @ rotation  # R^T (p - c), row-wise
        states[:, 3] = yaw_camera_from_world(a.pose[k, 3], rotation @ ground)  # world from ground
        states[:, 4] = CAMERA.f
        tracks.append(Track(a.id, a.dimensions, scene.frames[k].astype(np.int64), scene.times[k], states,
                            np.full_like(states, np.nan), (OK,) * len(k), np.zeros(len(k), dtype=np.int64)))
    return Tracks("synthetic-ground-truth", {"generator": "popup.samples.synthetic_crash"}, CAMERA, tuple(tracks),
                  format="popup.truth/1",
                  ground=CameraGround(CAMERA_PITCH, 0.0, 0.0, 0.0, CAMERA_HEIGHT, 0.0, GIVEN, False))


def render_video(scene: Scene, frames: NDArray, work: Path) -> dict[int, NDArray[np.uint8]]:
    """RGB images ``(H, W, 3)`` of ``frames`` rendered by the first exporter that renders frames (MuJoCo),
    with the crossing road added and the empty background painted :data:`SKY`."""
    found = exporters_with("render_frames")
    if not found:
        raise InputError(None, "render_frames", "no installed exporter renders frames: pip install 'popup[mujoco]'")
    renderer = found[0]
    assert renderer.render_frames is not None
    renderer.export(scene, work, extra_roads=(roads()[1],))
    images = renderer.render_frames(work, frames)
    for rgb in images.values():
        rgb[~rgb.any(axis=-1)] = SKY
    return images


def _check_in_view(truth: Tracks) -> None:
    """Every box corner inside the image at every frame (the scene is designed so; a guard for edits)."""
    for tr in truth.tracks:
        x, y, z, yaw = tr.states[:, :4].T
        px = project_ground_cuboid(x, y, z, yaw, tr.dimensions, CAMERA.f, CAMERA.cx, CAMERA.cy,
                                   camera_from_ground_rotation(CAMERA_PITCH, 0.0))
        inside = (px[..., 0] >= 0) & (px[..., 0] <= CAMERA.width) & (px[..., 1] >= 0) & (px[..., 1] <= CAMERA.height)
        if not inside.all():
            raise AssertionError(f"{tr.target} leaves the image at frames {tr.frames[~inside.all(axis=1)]}")


def readme(scene: Scene, truth: Tracks) -> str:
    """The scene folder's README.md."""
    plans = crash_plan()
    c = scene.collisions[0]
    dist = {tr.target: np.linalg.norm(tr.states[:, :3], axis=1) for tr in truth.tracks}
    sampled = ", ".join(str(f) for f in range(0, LAST_FRAME + 1, SAMPLE_STEP))
    cars = "\n".join(
        f"| `{p.id}` | {p.dimensions.length:g} x {p.dimensions.width:g} x {p.dimensions.height:g} | {p.mass:g} | "
        f"{math.degrees(p.heading):.0f} | {p.speed:g} ({p.speed * 3.6:.0f} km/h) | "
        f"{dist[p.id][0]:.0f} → {dist[p.id][-1]:.0f} |" for p in plans)
    return f"""# Sample scene: a synthetic two-car crash at a junction (static traffic camera)

Synthetic data with a known ground truth, made by `popup/samples/synthetic_crash.py` (seeded, reproducible):

```
popup sample-scene {NAME} --out scenes/{NAME} --force
```

**True collision time: {COLLISION_TIME:.2f} s** after frame 0 (first contact of the two boxes, at world
({c.position[0]:.1f}, {c.position[1]:.1f}) m); the 10 Hz truth scene `scene.json` first shows an overlap at its
step t = {c.time:.2f} s.

| file | what it is |
|---|---|
| `frames/000000.png` … `{LAST_FRAME:06d}.png` | the {LAST_FRAME // SAMPLE_STEP + 1} annotated frames ({sampled}: every {SAMPLE_STEP}th frame of a {FPS:g} fps video, i.e. 2 fps as in the paper): the truth scene rendered offscreen through the traffic camera by the MuJoCo exporter (`exporters/mujoco.py`, car meshes; the crossing road's surface added to its model, the empty background above the horizon painted sky blue) |
| `truth.json` | ground truth (`popup.truth/1`: bottom centre in the camera frame, yaw about the ground normal, the camera's true pitch and height in its `camera` block) of `car-1` and `car-2` at every video frame 0-{LAST_FRAME} |
| `annotations.json` | simulated crowd annotations (`popup.annotations/1`) of the sampled frames: `popup.study.crowd.simulate_crowd`, `CrowdModel.paper()`, seed 0; 10 workers, each on every other frame, 5 sets per frame and car; both cars count as fully visible and there is no other vehicle to mistake them for. The focal length is given (`camera.f`), as it is known for a calibrated traffic camera, and the camera is said to be static (`camera.moving: false`); its pitch, roll and height are not given |
| `scene.json` | the ground truth as a world-frame scene (`popup.scene/1`, 10 Hz, road: `car-1`'s), with its collision analysis |

## The camera

A fixed traffic camera on a mast arm {CAMERA_HEIGHT:g} m above the road, pitched down {np.degrees(CAMERA_PITCH):.0f}° (no roll), {CAMERA.width}x{CAMERA.height} px,
focal length {CAMERA.f:g} px, principal point at the image centre.  It looks along world +x; the two perpendicular
two-lane roads ({LANE_WIDTH:g} m lanes, right-hand traffic) cross {JUNCTION[0]:g} m ahead, both at 45° to the view.
Reconstruct it (pitch, roll and height over the ground estimated from the lines) and build the scene (at the known height):

```
popup reconstruct scenes/{NAME}/annotations.json --out out/{NAME}
popup scene out/{NAME}/tracks.json --camera-height {CAMERA_HEIGHT:g} --out out/{NAME}/scene.json
```

The crowd's lines are drawn on the rendered boxes, upright on the road; the annotations do not give the pitch.
The focal length is given, as it is known for a calibrated traffic camera (left free, it is searched over
515-1031 px: the paper's 500-1000 px scaled to these 1280-px frames).  Both cars keep their speed up to the impact, and the
clip ends {(LAST_FRAME / FPS - COLLISION_TIME):.2f} s after it, because the pf's constant-velocity smoother
spreads a hard deceleration over the whole track.

## The crash

| car | length x width x height [m] | mass [kg] | heading [deg, world] | speed [m/s] | distance from the camera, first → last frame [m] |
|---|---|---|---|---|---|
{cars}

`car-1` crosses from the far left, `car-2` from the far right (running the red light); both keep their speed
until `car-2`'s front hits `car-1`'s left side {HIT_OFFSET:g} m ahead of its centre.  During the {CRUSH_TIME:g} s
impact both velocities blend linearly into the common, momentum-conserving velocity (a perfectly plastic impact;
the boxes interpenetrate by the crush depth); then the locked pair slides at {SLIDE_DECELERATION:g} m/s² to rest.
Headings stay constant (no spin).  The generator checks the first contact on a 1 ms grid.

## Licence

Generated data, no third-party content; same licence as the code.
"""


def make_synthetic_crash(out: str | Path, force: bool = False, seed: int = 0) -> Path:
    """Write the scene folder ``out`` (see the module docstring); returns the annotations path."""
    out = Path(out)
    scene = truth_scene()
    if abs(scene.source["first_contact"] - COLLISION_TIME) > 2 * STEP:
        raise AssertionError(f"first contact at {scene.source['first_contact']} s, designed {COLLISION_TIME} s")
    truth = truth_tracks(scene)
    sampled = np.arange(0, LAST_FRAME + 1, SAMPLE_STEP)
    crowd_truth = truth_tracks(scene, sampled)
    _check_in_view(crowd_truth)
    with output_folder(out, force=force) as tmp:
        with tempfile.TemporaryDirectory() as work:
            images = render_video(scene, sampled, Path(work))
        (tmp / "frames").mkdir()
        paths = {}
        for frame, rgb in images.items():
            paths[frame] = tmp / "frames" / f"{frame:06d}.png"
            cv2.imwrite(str(paths[frame]), rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        ann = simulate_crowd(crowd_truth, (CAMERA.width, CAMERA.height), model=CrowdModel.paper(), seed=seed,
                             frame_images=paths, fps=FPS, video_id=NAME, attitude=(CAMERA_PITCH, 0.0))
        ann = ann._replace(camera=CameraSpec(CAMERA.f, CAMERA.cx, CAMERA.cy, moving=False))
        save_annotations(ann, tmp / "annotations.json")
        save_tracks(truth, tmp / "truth.json")
        save_scene(scene, tmp / "scene.json")
        write_text(tmp / "README.md", readme(scene, truth))
    return out / "annotations.json"

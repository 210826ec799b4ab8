"""Scenes for the MuJoCo, USD and highway-env exporter tests.

``kitti_scene`` is a real scene: the scene builder run on the shipped
``scenes/kitti-0001`` ground truth with the sequence's ego poses (moving
camera, ego actor).

``crossing_scene`` is two cars meeting at a junction 30 m in front of an
elevated traffic camera: car ``a`` drives along +x, car ``b`` appears at step 5
and drives along +y while weaving (so its yaw changes).  The first contact is
computed here with an oriented-box overlap test on the footprints (shapely),
independently of any exporter.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import shapely.geometry

from popup.geometry import Camera, Dimensions
from popup.scene import Actor, CameraTrack, Collision, Road, Scene

SAMPLE = Path(__file__).resolve().parents[1] / "scenes" / "kitti-0001"
KITTI_CAMERA = Camera(f=721.5377, cx=609.5593, cy=172.854, width=1242, height=375)


def footprint(pose: np.ndarray, dims: Dimensions) -> shapely.geometry.Polygon:
    """Ground footprint of a box at world pose (x, y, z, yaw) as a polygon [m]."""
    x, y, _, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    local = 0.5 * np.array([[dims.length, dims.width], [-dims.length, dims.width],
                            [-dims.length, -dims.width], [dims.length, -dims.width]])
    return shapely.geometry.Polygon(local @ np.array([[c, s], [-s, c]]) + [x, y])


def first_contacts(times: np.ndarray, actors: tuple[Actor, ...]) -> tuple[Collision, ...]:
    """First step at which each pair of actors' footprints overlap (area > 1 cm^2)."""
    out = []
    for i, a in enumerate(actors):
        for b in actors[i + 1:]:
            for k in np.flatnonzero(a.present & b.present):
                overlap = footprint(a.pose[k], a.dimensions).intersection(footprint(b.pose[k], b.dimensions))
                if overlap.area > 1e-4:
                    out.append(Collision(float(times[k]), (a.id, b.id), np.array(overlap.centroid.coords[0])))
                    break
    return tuple(sorted(out, key=lambda c: c.time))


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-from-camera rotation (3, 3) of a level-horizon camera at ``position`` looking at ``target``."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.column_stack([right, np.cross(forward, right), forward])


def _actor(actor_id: str, kind: str, dims: Dimensions, present: np.ndarray, xy: np.ndarray,
           yaw: np.ndarray, rate: float) -> Actor:
    n = len(yaw)
    pose = np.column_stack([xy, np.zeros(n), yaw])
    pose[~present] = np.nan
    speed = np.linalg.norm(np.gradient(xy, axis=0), axis=1) * rate
    yaw_rate = np.gradient(np.unwrap(yaw)) * rate
    std = np.tile([0.2, 0.1, 0.05], (n, 1))
    std[~present] = np.nan
    return Actor(actor_id, kind, dims, present, pose, speed, yaw_rate, std)


def crossing_scene(moving_camera: bool = False, rate: float = 10.0, n: int = 41) -> Scene:
    """Two cars crossing in front of a camera 6 m up, looking at the junction 30 m ahead.

    With ``moving_camera`` the camera drives forward along +x at 1 m/s while
    its aim point slides sideways at 0.5 m/s, as a turning dash cam would.
    """
    times = np.arange(n) / rate
    a_xy = np.column_stack([14.0 + 8.0 * times, np.full(n, 0.3)])
    a = _actor("car-1", "car", Dimensions(4.5, 1.8, 1.5), np.ones(n, bool), a_xy, np.zeros(n), rate)
    b_yaw = np.pi / 2 + 0.15 * np.sin(1.5 * times)
    b_xy = np.column_stack([30.0 + 0.4 * np.sin(1.5 * times), -16.0 + 8.0 * times])
    b = _actor("car-2", "car", Dimensions(4.0, 1.7, 1.45), times >= 0.5, b_xy, b_yaw, rate)

    speed = 1.0 if moving_camera else 0.0
    position = np.column_stack([speed * times, np.zeros(n), np.full(n, 6.0)])
    target = np.column_stack([np.full(n, 30.0), 0.5 * speed * times, np.zeros(n)])
    rotation = np.array([look_at(p, q) for p, q in zip(position, target)])
    camera = CameraTrack(KITTI_CAMERA, position, rotation)

    road = Road(np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.5]]), 3.5, 1, 1, None)
    actors = (a, b)
    return Scene(rate, times, times * rate, camera, actors, road, first_contacts(times, actors),
                 {"method": "test", "video": "crossing"})


@functools.cache
def kitti_scene() -> Scene:
    """The scene builder's world-frame scene of KITTI tracking 0001 (ground-truth tracks, oxts ego poses)."""
    from popup.scene_builder import build_scene
    from popup.scene_builder.placement import read_ego_poses
    from popup.tracks import load_tracks

    tracks = load_tracks(SAMPLE / "truth.json", family="popup.truth")
    return build_scene(tracks, ego_poses=read_ego_poses(SAMPLE / "oxts.txt", SAMPLE / "calib.txt"))


def assert_poses_match(scene: Scene, back: dict, position_m: float, yaw_deg: float) -> None:
    """Every actor read back at its present times, within ``position_m`` and ``yaw_deg`` of the scene."""
    assert set(back) == {a.id for a in scene.actors}
    for actor in scene.actors:
        got = back[actor.id]
        np.testing.assert_allclose(got.times, scene.times[actor.present], atol=1e-9)
        want = actor.pose[actor.present]
        assert np.abs(got.pose[:, :3] - want[:, :3]).max() < position_m, actor.id
        dyaw = np.angle(np.exp(1j * (got.pose[:, 3] - want[:, 3])))
        assert np.degrees(np.abs(dyaw)).max() < yaw_deg, actor.id


def with_presence(actor: Actor, present: np.ndarray) -> Actor:
    """``actor`` present only where ``present`` (and where it was): rows elsewhere become NaN."""
    present = actor.present & present
    nan = np.nan
    return actor._replace(present=present, pose=np.where(present[:, None], actor.pose, nan),
                          speed=np.where(present, actor.speed, nan), yaw_rate=np.where(present, actor.yaw_rate, nan),
                          std=np.where(present[:, None], actor.std, nan))


def partial_scene() -> Scene:
    """:func:`crossing_scene` with car-2 appearing at 0.5 s and car-1's track ending at 2.0 s (before the
    cars meet at 2.0-2.5 s): a vehicle present only part of the time, at the start and at the end."""
    scene = crossing_scene()
    car1 = with_presence(scene.actor("car-1"), scene.times <= 2.0 + 1e-9)
    actors = (car1, scene.actor("car-2"))
    return scene._replace(actors=actors, collisions=first_contacts(scene.times, actors))


def slow_scene(rate: float = 10.0, n: int = 61) -> Scene:
    """A car creeping up at 0.4-0.8 m/s (4-8 cm a step), standing 2 s, and a parked car with 2 cm of jitter,
    with heights estimated 0.1-0.4 m off the flat road (as a reconstruction's are)."""
    rng = np.random.default_rng(0)
    times = np.arange(n) / rate
    speed = np.where(times < 2.0, 0.8, np.where(times < 4.0, 0.0, 0.4))
    x = 10.0 + np.concatenate([[0.0], np.cumsum(speed[:-1] / rate)])
    creep = _actor("car-slow", "car", Dimensions(4.4, 1.8, 1.5), np.ones(n, bool),
                   np.column_stack([x, np.full(n, 1.75)]), np.zeros(n), rate)
    parked_xy = np.column_stack([22.0 + 0.02 * rng.standard_normal(n), -1.75 + 0.02 * rng.standard_normal(n)])
    parked = _actor("car-parked", "car", Dimensions(4.0, 1.7, 1.45), np.ones(n, bool), parked_xy,
                    0.01 * rng.standard_normal(n), rate)
    actors = []
    for a, dz in ((creep, 0.1), (parked, -0.4)):
        pose = a.pose.copy()
        pose[:, 2] = dz + 0.05 * rng.standard_normal(n)
        actors.append(a._replace(pose=pose))
    base = crossing_scene(rate=rate, n=n)
    return base._replace(actors=tuple(actors), collisions=first_contacts(times, tuple(actors)))

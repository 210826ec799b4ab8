"""A vehicle present only part of the time enters the simulation when it appears and leaves when its track
ends, in SUMO (TraCI and the fcd-replay device), MuJoCo, USD and highway-env (issue 12)."""

from __future__ import annotations

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, partial_scene

SCENE = partial_scene()
"""car-1 present 0-2.0 s (the scene runs to 4.0 s), car-2 from 0.5 s."""


def test_the_scene_has_a_vehicle_that_leaves_and_one_that_enters():
    one, two = SCENE.actor("car-1"), SCENE.actor("car-2")
    assert one.present[0] and not one.present[-1] and two.present[-1] and not two.present[0]


@pytest.mark.parametrize("mode", ["traci", "fcd-replay"])
def test_sumo_adds_and_removes_vehicles(mode, tmp_path):
    sumo = pytest.importorskip("popup_exporters.sumo")
    sumo.export(SCENE, tmp_path)
    sumo.replay(tmp_path, mode)
    back = sumo.read_fcd(tmp_path / f"replay-{mode}" / "fcd.xml", sumo._marker(tmp_path))
    # The device inserts a vehicle on its lane's centre, along the lane: car-2, weaving 0.3 m and 9 degrees
    # off it, is there for its first step.
    exact = mode == "traci"
    assert_poses_match(SCENE, back, position_m=0.05 if exact else 0.35, yaw_deg=0.5 if exact else 9.0)


def test_sumo_replay_file_keeps_the_scene_fcd(tmp_path):
    """Only the device's copy carries the leaving speed; the scene's FCD keeps the scene's speeds."""
    import xml.etree.ElementTree as ET

    sumo = pytest.importorskip("popup_exporters.sumo")
    sumo.export(SCENE, tmp_path)
    speed = {f: [float(v.get("speed")) for v in ET.parse(tmp_path / f).getroot().iter("vehicle")
                 if v.get("id") == "car-1"] for f in ("trajectories.fcd.xml", "replay.fcd.xml")}
    assert speed["trajectories.fcd.xml"][:-1] == speed["replay.fcd.xml"][:-1]
    assert speed["trajectories.fcd.xml"][-1] == pytest.approx(8.0, abs=0.01)
    assert speed["replay.fcd.xml"][-1] > 1000.0


def _overlapping_scene():
    """car-2 parked across car-1's path after car-1's track has ended, then in its way while present."""
    scene = SCENE
    one, two = scene.actor("car-1"), scene.actor("car-2")
    k_gone = np.flatnonzero(~one.present & two.present)
    # Put car-2 where car-1 ended (but car-1 is gone): no contact may be counted.
    pose = two.pose.copy()
    pose[k_gone] = one.pose[np.flatnonzero(one.present)[-1]]
    return scene._replace(actors=(one, two._replace(pose=pose)), collisions=())


def test_mujoco_counts_no_contact_with_an_absent_actor(tmp_path):
    mujoco = pytest.importorskip("popup_exporters.mujoco")
    scene = _overlapping_scene()
    mujoco.export(scene, tmp_path, shape="box")
    assert_poses_match(scene, mujoco.read_back(tmp_path), 0.01, 0.1)
    # In the trajectories an absent actor is parked 100 m down; with it drawn at its last pose, it would touch.
    with np.load(tmp_path / mujoco.TRAJECTORIES) as npz:
        traj = {k: npz[k] for k in npz.files}
    assert np.all(traj["mocap_pos"][1, ~traj["present"][1], 2] == -100.0)
    contacts = mujoco.first_contacts(tmp_path)
    assert all(c.time < 2.0 + 1e-9 for c in contacts), contacts


def test_mujoco_render_hides_an_absent_actor(tmp_path):
    mujoco = pytest.importorskip("popup_exporters.mujoco")
    scene = SCENE
    mujoco.export(scene, tmp_path, shape="box")
    shown = mujoco._shown({"frames": scene.frames, "present": np.array([np.ones(len(scene.times), bool)]
                                                                          + [a.present for a in scene.actors])},
                          np.array([0.0, 4.5, 5.0, 20.0, 20.5, 30.0]))
    np.testing.assert_array_equal(shown[1], [True, True, True, True, False, False])
    np.testing.assert_array_equal(shown[2], [False, False, True, True, True, True])


def test_usd_is_invisible_while_absent(tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from popup_exporters import usd

    main = usd.export(SCENE, tmp_path)
    stage = Usd.Stage.Open(str(main))
    for a in SCENE.actors:
        prim = next(p for p in stage.Traverse() if p.GetCustomDataByKey("trackId") == a.id)
        vis = UsdGeom.Imageable(prim).GetVisibilityAttr()
        got = [vis.Get(c) for c in usd._time_codes(SCENE)]
        assert got == [UsdGeom.Tokens.inherited if p else UsdGeom.Tokens.invisible for p in a.present], a.id


def test_highway_env_adds_and_removes_vehicles(tmp_path):
    highway = pytest.importorskip("popup_exporters.highway")
    import gymnasium

    main = highway.export(SCENE, tmp_path)
    assert_poses_match(SCENE, highway.read_back(tmp_path), 0.01, 0.1)
    highway.register_env()
    env = gymnasium.make("popup-replay-v0", config={"replay_file": str(main)}).unwrapped
    env.reset(seed=0)
    on_road = []
    for k in range(len(SCENE.times)):
        if k:
            env.step(np.zeros(2, dtype=np.float32))
        on_road.append([v in env.road.vehicles for v in env.replayed])
    env.close()
    np.testing.assert_array_equal(np.array(on_road).T, [a.present for a in SCENE.actors])

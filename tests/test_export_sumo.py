"""SUMO export, checked by running SUMO itself on it (libsumo and the sumo binary)."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from scene_cases import HEIGHT, PITCH, first_contact_time, tracks_from_world

from popup.errors import InputError
from popup.export import export_scene, replay_export
from popup.scene import Road, save_scene
from popup.scene_builder import build_scene

pytest.importorskip("libsumo")
from popup_exporters import sumo  # noqa: E402

KEY_TIMES = np.arange(0.0, 4.01, 0.5)


@pytest.fixture(scope="module")
def scene():
    return build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)


@pytest.fixture(scope="module")
def export(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo")
    main = sumo.export(scene, out)
    return out, main


def test_files_and_conventions(scene, export):
    out, main = export
    assert main.name == "scene.sumocfg"
    vtypes = {v.get("id"): v for v in ET.parse(out / "vtypes.add.xml").getroot()}
    for a in scene.actors:
        v = vtypes[f"vt_{a.id}"]
        assert [float(v.get(k)) for k in ("length", "width", "height")] == pytest.approx(list(a.dimensions))
    assert sumo.sumo_angle(np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])) == pytest.approx([90, 0, 270, 180])
    # car-b drives east: SUMO's position is its front bumper, L/2 ahead of the bottom centre.
    first = ET.parse(out / "trajectories.fcd.xml").getroot().find("timestep/vehicle[@id='car-b']")
    b = scene.actor("car-b")
    assert float(first.get("x")) == pytest.approx(b.pose[0, 0] + b.dimensions.length / 2, abs=1e-4)
    assert float(first.get("angle")) == pytest.approx(90.0)


def test_traci_replay_matches_the_scene_within_5_cm(scene, export):
    out, _ = export
    lines = sumo.replay(out, "traci")
    back = sumo.read_fcd(out / "replay-traci" / "fcd.xml", sumo._marker(out))
    for a in scene.actors:
        p = back[a.id]
        assert len(p.times) == a.present.sum()  # no vehicle vanishes
        np.testing.assert_allclose(p.times, scene.times[a.present], atol=1e-9)
        err = np.linalg.norm(p.pose[:, :2] - a.pose[a.present, :2], axis=1)
        assert err.max() < 0.05
        assert np.degrees(np.abs(p.pose[:, 3] - a.pose[a.present, 3])).max() < 0.1
    # The crossing is off SUMO's lanes' collision check; the box check on SUMO's own poses finds it.
    overlap = [ln for ln in lines if ln.startswith("box overlap")]
    assert overlap and "car-a / car-b" in overlap[0]
    t = float(overlap[0].split("t=")[1].split()[0])
    assert abs(t - scene.collisions[0].time) < 1e-6 and abs(t - first_contact_time()) <= 0.1 + 1e-9


def test_read_back_round_trip_within_1_cm(scene, export):
    back = sumo.read_back(export[0])
    for a in scene.actors:
        err = np.abs(back[a.id].pose[:, :2] - a.pose[a.present, :2])
        assert err.max() < 0.01


def test_fcd_replay_device_and_sumo_collision_on_a_lane(tmp_path):
    # Rear-end crash on one lane: car-b (faster) runs into car-a from behind; both follow the lane.
    base = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    a, b = base.actor("car-a"), base.actor("car-b")
    t = base.times
    a = a._replace(pose=np.column_stack([12 + 5 * t, np.full_like(t, -1.75), 0 * t, 0 * t]), speed=5 + 0 * t)
    scene = base._replace(actors=(a, b), road=Road(np.array([[-40.0, 0.0], [80.0, 0.0]]), 3.5, 1, 1),
                          collisions=())
    sumo.export(scene, tmp_path)
    lines = sumo.replay(tmp_path, "fcd-replay")
    back = sumo.read_fcd(tmp_path / "replay-fcd-replay" / "fcd.xml", sumo._marker(tmp_path))
    for actor in scene.actors:
        p = back[actor.id]
        assert len(p.times) >= actor.present.sum() - 2
        # The device follows the lane; a vehicle whose insertion is delayed replays the path one step late.
        k = np.rint((p.times - scene.times[0]) * scene.rate).astype(int)
        err = min(np.abs(p.pose[:, :2] - actor.pose[k - lag, :2])[k - lag >= 0].max() for lag in (0, 1))
        assert err < 0.05
    crash = [ln for ln in lines if ln.startswith("SUMO collision")]
    gap = (12 - (-1.0)) - (a.dimensions.length + b.dimensions.length) / 2  # rear of a minus front of b at t=0
    # (the late insertion delays it)
    assert crash and abs(float(crash[0].split("t=")[1].split()[0]) - gap / 5.0) <= 0.3 + 1e-9


def test_user_opendrive_road(scene, tmp_path):
    pytest.importorskip("scenariogeneration")
    from scenariogeneration import xodr

    odr = xodr.OpenDrive("road")
    road = xodr.create_road(xodr.Line(200), id=0, left_lanes=1, right_lanes=2, lane_width=3.5)
    odr.add_road(road)
    odr.adjust_roads_and_lanes()
    path = tmp_path / "road.xodr"
    odr.write_xml(str(path))
    from popup.scene_builder.roads import road_from_file

    user = road_from_file(path)
    assert (user.lanes_left, user.lanes_right, user.lane_width) == (1, 2, 3.5)
    out = tmp_path / "export"
    out.mkdir()
    sumo.export(scene._replace(road=user), out)
    back = sumo.read_back(out)
    for a in scene.actors:
        assert np.abs(back[a.id].pose[:, :2] - a.pose[a.present, :2]).max() < 0.01


def test_export_and_replay_commands(scene, tmp_path):
    path = save_scene(scene, tmp_path / "scene.json")
    out = tmp_path / "export"
    run = subprocess.run([sys.executable, "-m", "popup.cli", "export", str(path), "--to", "sumo,kitti", "--out",
                          str(out)], capture_output=True, text=True, cwd=Path(__file__).parent.parent)
    assert run.returncode == 0, run.stderr
    assert (out / "scene.json").exists() and (out / "sumo" / "scene.sumocfg").exists()
    lines = replay_export(out / "sumo")
    assert any("box overlap" in ln for ln in lines)
    again = subprocess.run([sys.executable, "-m", "popup.cli", "export", str(path), "--to", "sumo", "--out",
                            str(out)], capture_output=True, text=True, cwd=Path(__file__).parent.parent)
    assert again.returncode == 2 and "exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1


def test_unknown_exporter_writes_nothing(scene, tmp_path):
    path = save_scene(scene, tmp_path / "scene.json")
    with pytest.raises(InputError, match="unknown exporter 'esmini'"):
        export_scene(path, tmp_path / "out", ["sumo", "esmini"])
    assert not (tmp_path / "out").exists()


def test_failed_export_leaves_nothing(scene, tmp_path):
    bad = scene._replace(road=Road(scene.road.centerline, 3.5, 1, 1, str(tmp_path / "missing.net.xml")))
    path = save_scene(bad, tmp_path / "scene.json")
    with pytest.raises(InputError, match="road file not found"):
        export_scene(path, tmp_path / "out", ["sumo"])
    assert not (tmp_path / "out").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]

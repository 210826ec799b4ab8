"""The scene builder and the popup.scene/1 format, on scenes with a known answer."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scene_cases import HEIGHT, PITCH, first_contact_time, tracks_from_world, truth

from popup.errors import InputError
from popup.kitti import read_kitti_calib, read_labels, read_oxts, truth_tracks
from popup.poses import read_pose_csv
from popup.scene import load_scene, parse_scene, save_scene, scene_to_json
from popup.scene_builder import build_scene
from popup.scene_builder.placement import read_ego_poses
from popup.tracks import save_tracks

KITTI = Path(__file__).parent / "data" / "kitti_0001"
KEY_TIMES = np.arange(0.0, 4.01, 0.5)  # 2 Hz annotated frames


@pytest.fixture(scope="module")
def static_scene():
    return build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0, rate=10.0)


def test_static_camera_puts_the_tracks_back_in_the_world(static_scene):
    s = static_scene
    assert s.rate == 10.0 and len(s.times) == 41
    np.testing.assert_allclose(s.times, np.arange(41) / 10, atol=1e-12)
    np.testing.assert_allclose(s.frames, np.arange(41), atol=1e-9)
    expected = truth(s.times)
    for a in s.actors:
        assert a.present.all()
        np.testing.assert_allclose(a.pose, expected[a.id][1], atol=1e-6)  # straight lines: PCHIP is exact
    np.testing.assert_allclose(s.actor("car-a").speed, 8.0, atol=1e-6)
    np.testing.assert_allclose(s.actor("car-b").yaw_rate, 0.0, atol=1e-9)
    np.testing.assert_allclose(s.camera.position, np.tile([0, 0, HEIGHT], (41, 1)))


def test_world_uncertainty_is_the_rotated_camera_covariance(static_scene):
    # Camera std (x 0.1, y 0.05, z 0.4): world x is mostly camera depth z, world y is camera -x.
    a = static_scene.actor("car-b")
    c, s = math.cos(PITCH), math.sin(PITCH)
    np.testing.assert_allclose(a.std[:, 0], math.hypot(0.4 * c, 0.05 * s), rtol=1e-6)
    np.testing.assert_allclose(a.std[:, 1], 0.1, rtol=1e-6)
    np.testing.assert_allclose(a.std[:, 2], 0.05, rtol=1e-6)


def test_collision_time_and_place(static_scene):
    (c,) = static_scene.collisions
    assert c.actors == ("car-a", "car-b")
    assert abs(c.time - first_contact_time()) <= 0.1 + 1e-9  # within one step of the true first contact
    assert 28.5 < c.position[0] < 31.5 and -2.7 < c.position[1] < -0.8


def test_the_front_follows_the_direction_of_travel():
    s = build_scene(tracks_from_world(KEY_TIMES, flip=(1, 4, 5)), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    np.testing.assert_allclose(s.actor("car-a").pose[:, 3], math.pi / 2, atol=1e-9)
    np.testing.assert_allclose(s.actor("car-b").pose[:, 3], 0.0, atol=1e-9)
    assert (s.actor("car-b").speed > 9.9).all()


def test_estimated_attitude_recovers_pitch_and_positions():
    s = build_scene(tracks_from_world(KEY_TIMES, pitch=PITCH, roll=0.03), camera_height=HEIGHT)
    assert s.source["attitude"] == "estimated"
    assert abs(s.source["pitch"] - PITCH) < math.radians(0.2)
    assert abs(s.source["roll"] - 0.03) < math.radians(0.2)
    for a in s.actors:
        err = np.linalg.norm(a.pose[:, :3] - truth(s.times)[a.id][1][:, :3], axis=1)
        assert err.max() < 0.05


def test_generated_road_covers_every_path(static_scene):
    road = static_scene.road
    assert road.source is None and road.lane_width == 3.5
    d = road.centerline[1] - road.centerline[0]
    d /= np.linalg.norm(d)
    normal = np.array([-d[1], d[0]])
    for a in static_scene.actors:
        from popup.scene_builder.collisions import footprints

        lateral = (footprints(a) - road.centerline[0]) @ normal
        along = (footprints(a) - road.centerline[0]) @ d
        assert lateral.max() <= road.lanes_left * road.lane_width
        assert -lateral.min() <= road.lanes_right * road.lane_width
        assert along.min() >= 0 and along.max() <= np.linalg.norm(road.centerline[1] - road.centerline[0])


def test_save_and_load_round_trip(static_scene, tmp_path):
    path = save_scene(static_scene, tmp_path / "scene.json")
    back = load_scene(path)
    assert json.loads(path.read_text())["format"] == "popup.scene/1"
    for a, b in zip(static_scene.actors, back.actors):
        assert a.id == b.id and a.dimensions == b.dimensions
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
        np.testing.assert_allclose(b.std, a.std, atol=1e-6)
    np.testing.assert_allclose(back.camera.rotation, static_scene.camera.rotation, atol=1e-9)
    assert back.collisions[0].time == static_scene.collisions[0].time


def test_moving_camera_from_kitti_oxts():
    labels = read_labels(KITTI / "label_02" / "0001.txt")
    calib = read_kitti_calib(KITTI / "calib" / "0001.txt")
    cars = sorted({int(i) for i, k in zip(labels.track_id, labels.kind) if k == "Car"})
    tracks = truth_tracks(labels, calib, cars, list(range(31)))
    s = build_scene(tracks, ego_poses=read_ego_poses(KITTI / "oxts" / "0001.txt"))
    ego = s.actor("ego")
    oxts = read_oxts(KITTI / "oxts" / "0001.txt")
    assert ego.present.all() and ego.kind == "ego"
    # oxts column 8 is the forward speed [m/s]; GPS positions at the nominal 10 Hz give about 4 % more.
    assert np.mean(ego.speed) == pytest.approx(np.mean(oxts[:, 8]), rel=0.05)
    np.testing.assert_allclose(ego.pose[0], [-0.3, 0.0, 0.0, 0.0], atol=1e-6)
    travelled = np.linalg.norm(s.camera.position[-1] - s.camera.position[0])
    assert travelled > 30.0
    # Parked cars stay put in the world while the camera drives past them.
    parked = [a for a in s.actors if a.kind == "car" and a.present.sum() >= 10]
    assert len(parked) >= 8
    for a in parked:
        spread = np.ptp(a.pose[a.present, :2], axis=0)
        assert spread.max() < 1.0, (a.id, spread)
        assert abs(np.nanmean(a.pose[a.present, 2])) < 0.35  # bottom faces on the ground
    # The camera's height was not given: the scene says it assumed KITTI's, and the CLI prints it.
    assert s.source["camera_height"] == 1.65 and s.source["camera_height_from"] == "assumed"
    assert any("1.65 m is assumed" in w for w in s.source["warnings"])
    given = build_scene(tracks, ego_poses=read_ego_poses(KITTI / "oxts" / "0001.txt"), camera_height=1.3)
    assert given.source["camera_height_from"] == "given" and "warnings" not in given.source
    np.testing.assert_allclose(given.actor("ego").pose[:, :2], ego.pose[:, :2], atol=1e-9)


def test_pose_csv_matches_the_static_case(tmp_path):
    csv = tmp_path / "poses.csv"
    rows = ["frame,x,y,z,roll,pitch,yaw"] + [
        f"{k},{5 + k * math.cos(0.1)},{2 + k * math.sin(0.1)},{HEIGHT},0,{PITCH},0.1" for k in range(41)]
    csv.write_text("\n".join(rows) + "\n")
    poses = read_pose_csv(csv)
    s = build_scene(tracks_from_world(KEY_TIMES), ego_poses=poses, camera_height=HEIGHT)
    # Each frame's camera is at the same place relative to the cars as the static one, so the cars move
    # with the camera: car-b's speed gains the camera's 10 m/s.
    np.testing.assert_allclose(s.actor("ego").speed, 10.0, atol=1e-6)
    np.testing.assert_allclose(s.actor("car-b").speed, 20.0, atol=1e-6)
    np.testing.assert_allclose(s.camera.position[0], [0, 0, HEIGHT], atol=1e-9)


@pytest.mark.parametrize("kwargs, match", [
    ({"camera_height": 0.0}, "camera-height.*> 0"),
    ({"camera_height": -1.0}, "camera-height.*> 0"),
    ({}, "static camera needs its height"),
    ({"camera_height": 2.0, "rate": 0.0}, "rate.*positive"),
])
def test_bad_camera_arguments(kwargs, match):
    with pytest.raises(InputError, match=match):
        build_scene(tracks_from_world(KEY_TIMES), **kwargs)


def test_no_usable_states():
    tracks = tracks_from_world(KEY_TIMES)
    dead = tracks._replace(tracks=tuple(t._replace(status=("underdetermined",) * len(t.frames),
                                                   states=np.full_like(t.states, np.nan)) for t in tracks.tracks))
    with pytest.raises(InputError, match="no usable states"):
        build_scene(dead, camera_height=HEIGHT)


def test_poses_that_do_not_cover_the_frames(tmp_path):
    csv = tmp_path / "poses.csv"
    csv.write_text("frame,x,y,z,roll,pitch,yaw\n" + "".join(f"{k},{k},0,1.6,0,0,0\n" for k in range(20)))
    with pytest.raises(InputError, match=r"poses cover frames 0\.\.19, the tracks need frame 2\d"):
        build_scene(tracks_from_world(KEY_TIMES), ego_poses=read_pose_csv(csv))


def test_bad_pose_csv(tmp_path):
    csv = tmp_path / "poses.csv"
    csv.write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(InputError, match="header"):
        read_pose_csv(csv)
    csv.write_text("frame,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,nan\n")
    with pytest.raises(InputError, match="line 2"):
        read_pose_csv(csv)
    for value in ("-3", "many", "nan"):
        csv.write_text(f"# scale_focal_px: {value}\nframe,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,0\n")
        with pytest.raises(InputError, match=r"scale_focal_px: expected a focal length > 0 \[px\]"):
            read_pose_csv(csv)
    csv.write_text("# from a rig\nframe,x,y\n")
    with pytest.raises(InputError, match="line 2: expected the header"):
        read_pose_csv(csv)


def test_a_pose_csv_keeps_the_focal_length_its_scale_came_through(tmp_path):
    """``# scale_focal_px``: written by popup egomotion, read back; other comments are skipped, and a
    file without it has a scale of its own (GPS/IMU)."""
    from popup.geometry import homogeneous, world_from_camera_rotation
    from popup.poses import EgoPoses, write_pose_csv

    level = homogeneous(np.repeat(world_from_camera_rotation()[None], 3, 0),
                        np.outer([0.0, 1.0, 2.0], [10.0, 0.5, 1.6]))
    poses = EgoPoses(np.arange(3), level, tmp_path / "p.csv", 705.25)
    text = write_pose_csv(poses, tmp_path / "p.csv").read_text()
    assert text.startswith("# scale_focal_px: 705.25\nframe,x,y,z,roll,pitch,yaw\n")
    back = read_pose_csv(tmp_path / "p.csv")
    assert back.scale_focal_px == 705.25 and list(back.frames) == [0, 1, 2]
    np.testing.assert_allclose(back.world_from_camera, poses.world_from_camera, atol=1e-12)
    (tmp_path / "q.csv").write_text("# made by hand\n" + text.split("\n", 1)[1])
    assert read_pose_csv(tmp_path / "q.csv").scale_focal_px is None


def test_parse_rejects_bad_documents(static_scene):
    doc = scene_to_json(static_scene)
    with pytest.raises(InputError, match="unsupported version"):
        parse_scene({**doc, "format": "popup.scene/2"})
    bad = json.loads(json.dumps(doc))
    bad["actors"][0]["x"] = bad["actors"][0]["x"][:-1]
    with pytest.raises(InputError, match=r"actors\[0\]\.x: expected 41 values"):
        parse_scene(bad)
    bad = json.loads(json.dumps(doc))
    bad["actors"][0]["x"][3] = None
    with pytest.raises(InputError, match="where the actor is present"):
        parse_scene(bad)
    bad = json.loads(json.dumps(doc))
    bad["camera"]["rotation"][0] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(InputError, match=r"camera\.rotation\[0\]"):
        parse_scene(bad)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "popup.cli", *args], capture_output=True, text=True,
                          cwd=Path(__file__).parent.parent)


def test_cli_scene_and_its_errors(tmp_path):
    tracks = tmp_path / "tracks.json"
    save_tracks(tracks_from_world(KEY_TIMES), tracks)
    out = tmp_path / "scene.json"
    run = _cli("scene", str(tracks), "--camera-height", "6", "--pitch", "14.3239", "--roll", "0", "--out", str(out))
    assert run.returncode == 0, run.stderr
    built = load_scene(out)
    assert built.collisions and built.source["pitch"] == pytest.approx(PITCH, abs=1e-6)  # --pitch is in degrees
    for args, match in [(["--camera-height", "0"], "camera-height"),
                        (["--camera-height", "-2"], "camera-height"),
                        (["--ego-poses", str(tmp_path / "none.csv")], "file not found")]:
        bad_out = tmp_path / "bad.json"
        run = _cli("scene", str(tracks), *args, "--out", str(bad_out))
        assert run.returncode == 2 and match in run.stderr and len(run.stderr.strip().splitlines()) == 1
        assert not bad_out.exists()


def test_a_moving_camera_taken_for_a_static_one_is_named(tmp_path, capsys):
    """Issue 10: KITTI 0001's parked cars seen by its moving camera, placed as if the camera stood still."""
    from popup.cli import main
    from popup.kitti import read_kitti_calib, read_labels
    from popup.tracks import save_tracks

    calib = read_kitti_calib(KITTI / "calib" / "0001.txt")
    tracks = truth_tracks(read_labels(KITTI / "label_02" / "0001.txt"), calib, [4, 5, 6], list(range(0, 31, 5)))
    save_tracks(tracks._replace(format="popup.tracks/1"), tmp_path / "tracks.json")
    assert main(["scene", str(tmp_path / "tracks.json"), "--camera-height", "1.65", "--out",
                 str(tmp_path / "scene.json")]) == 0
    err = capsys.readouterr().err
    assert "drift together" in err and "--ego-poses" in err and len(err.strip().splitlines()) == 1
    # With its poses the same cars stand still, and nothing is said.
    assert main(["scene", str(tmp_path / "tracks.json"), "--ego-poses", str(KITTI / "oxts" / "0001.txt"),
                 "--calib", str(KITTI / "calib" / "0001.txt"), "--out", str(tmp_path / "scene2.json")]) == 0
    assert "drift" not in capsys.readouterr().err


def test_vehicles_stand_on_the_generated_road_whatever_height_was_estimated():
    """Issue 12: the noisy estimate's height (pf: -0.43..+0.13 m on KITTI) never lifts or sinks a car."""
    from popup.scene_builder import build_scene

    tracks = tracks_from_world(np.arange(0.0, 5.01, 0.5))
    noisy = tracks._replace(tracks=tuple(t._replace(states=t.states + [[0.0, 0.4 * (-1) ** i, 0.0, 0.0, 0.0]])
                                         for i, t in enumerate(tracks.tracks)))
    scene = build_scene(noisy, camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    for a in scene.actors:
        assert np.allclose(a.pose[a.present, 2], 0.0), a.id

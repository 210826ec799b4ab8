"""A moving camera with known poses (popup reconstruct --ego-poses): the filter's world, the parked model,
f from the parked cars' parallax, and what the tracks file keeps of it.

The scene: a camera driving at 10 m/s along its optical axis, turning left at 2 deg/s, past a car parked
38 m ahead on the right and one 45 m ahead on the left, and a car 20 m ahead driving away at 14 m/s in
the next lane; 7 frames at 2 fps, a simulated crowd of the paper's noise.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from popup.cli import main
from popup.errors import InputError
from popup.estimators.moving_camera import camera_motion, frame_poses, heading_rotation
from popup.estimators.pf import PFConfig, from_frame, in_frame
from popup.estimators.posterior import joint_samples
from popup.estimators.reconstruct import reconstruct
from popup.geometry import MOVING, PARKED, Camera, Dimensions, homogeneous, world_from_camera_rotation
from popup.poses import EgoPoses, write_pose_csv
from popup.scene import load_scene
from popup.study.crowd import CrowdModel, simulate_crowd
from popup.tracks import OK, Track, Tracks, load_tracks, save_tracks

CAMERA = Camera(f=720.0, cx=620.0, cy=180.0, width=1242, height=375)
TIMES = np.arange(0.0, 3.01, 0.5)
SPEED, TURN = 10.0, math.radians(2.0)  # the camera's [m/s] and [rad/s], turning left
PARKED_AT = np.array([-3.5, 1.6, 38.0])  # camera 0's frame [m]
PARKED_LEFT = np.array([5.0, 1.6, 45.0])
FAST = PFConfig(particles=6000, search_particles=4000, ground_particles=1500, fine_particles=1500)


def _camera_poses() -> np.ndarray:
    """Camera-to-camera-0 transforms ``(K, 4, 4)``: forward along z, turning left (camera x towards +z)."""
    heading = -TURN * TIMES  # a left turn brings the optical axis towards -x: a negative yaw-sense turn
    rot = heading_rotation(heading)
    # Integrate the path: each step along the current optical axis.
    forward = rot[:, :, 2]
    step = np.diff(TIMES, prepend=0.0)[:, None] * SPEED * forward
    return homogeneous(rot, np.cumsum(step, axis=0))


def _z_up(poses: np.ndarray) -> np.ndarray:
    """Camera-to-camera-0 transforms as world-from-camera poses in a z-up world (:mod:`popup.poses`), the
    first camera level, looking along world +x."""
    return homogeneous(world_from_camera_rotation(), np.zeros(3)) @ poses


def _truth(poses: np.ndarray) -> Tracks:
    """Both cars in each frame's camera frame (a level camera: ground frame = camera frame)."""
    n = len(TIMES)
    ahead = np.column_stack([np.full(n, 3.5), np.full(n, 1.6), 20.0 + 14.0 * TIMES])  # driving away along +z
    world = {"parked": (Dimensions(4.2, 1.8, 1.5), np.tile(PARKED_AT, (n, 1)), np.full(n, 1.6)),
             "parked-left": (Dimensions(4.0, 1.7, 1.45), np.tile(PARKED_LEFT, (n, 1)), np.full(n, -1.5)),
             "moving": (Dimensions(4.5, 1.8, 1.5), ahead, np.full(n, -math.pi / 2))}
    tracks = []
    for name, (dims, p_world, yaw_world) in world.items():
        inv = np.linalg.inv(poses)
        p_cam = np.einsum("kij,kj->ki", inv[:, :3, :3], p_world) + inv[:, :3, 3]
        heading = np.arctan2(poses[:, 0, 2], poses[:, 0, 0])
        states = np.column_stack([p_cam, yaw_world - heading, np.full(len(TIMES), CAMERA.f)])
        tracks.append(Track(name, dims, np.arange(len(TIMES), dtype=np.int64) * 5, TIMES, states,
                            np.zeros_like(states), (OK,) * len(TIMES), np.zeros(len(TIMES), dtype=np.int64)))
    return Tracks("truth", {}, CAMERA, tuple(tracks), format="popup.truth/1")


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    poses = _camera_poses()
    truth = _truth(poses)
    ann = simulate_crowd(truth, (CAMERA.width, CAMERA.height), model=replace(CrowdModel.paper(), workers=8), seed=3)
    ego = EgoPoses(truth.tracks[0].frames, _z_up(poses), Path("drive.csv"))
    with_ego = reconstruct(ann, "pf", progress=False, options=FAST, ego_poses=ego).tracks
    without = reconstruct(ann, "pf", progress=False, options=FAST).tracks
    return truth, ann, ego, with_ego, without


def test_a_frame_pose_moves_points_and_yaw_as_the_camera_poses_do():
    poses = _camera_poses()
    motion = camera_motion(poses, np.eye(3))
    np.testing.assert_allclose(motion.heading, -TURN * TIMES, atol=1e-12)
    rng = np.random.default_rng(0)
    p = np.vstack([rng.normal(0, 20, (3, 50)), rng.normal(0, 5, (3, 50)), rng.uniform(0, np.pi, 50)])
    for k, pose in enumerate(frame_poses(motion)):
        q = in_frame(p, pose)
        inv = np.linalg.inv(poses[k])
        np.testing.assert_allclose(q[:3], inv[:3, :3] @ p[:3] + inv[:3, 3:], atol=1e-9)
        # A box's heading (cos yaw, 0, -sin yaw) turns with the camera.
        heading = np.stack([np.cos(p[6]), np.zeros(50), -np.sin(p[6])])
        turned = inv[:3, :3] @ heading
        np.testing.assert_allclose(np.mod(np.arctan2(-turned[2], turned[0]), np.pi), q[6], atol=1e-9)
        np.testing.assert_allclose(from_frame(q, pose), p, atol=1e-9)


def test_a_pitched_mount_moves_in_its_ground_frame():
    """A camera pitched 10 deg down driving straight: its ground frame moves along the ground, not along
    the optical axis."""
    from popup.geometry import camera_from_ground_rotation

    g = camera_from_ground_rotation(math.radians(10.0), 0.0)
    forward = g @ np.array([0.0, 0.0, 1.0])  # the ground's forward in camera coordinates
    poses = homogeneous(np.repeat(np.eye(3)[None], 3, 0), np.outer([0.0, 5.0, 10.0], forward))
    motion = camera_motion(poses, g)
    np.testing.assert_allclose(motion.position, [[0, 0, 0], [0, 0, 5], [0, 0, 10]], atol=1e-12)
    np.testing.assert_allclose(motion.heading, 0.0, atol=1e-12)
    # A point 10 m ahead on the ground is under the camera of the last frame, not 10 m up its tilted axis.
    np.testing.assert_allclose(frame_poses(motion)[2].to_frame(np.array([[0.0], [0.0], [10.0]])).ravel(), 0.0,
                               atol=1e-12)


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_the_parked_car_is_found_parked_and_the_moving_one_moving(drive):
    _, _, _, tracks, _ = drive
    models = {t.target: t.posterior.motion for t in tracks.tracks}
    assert models == {"parked": PARKED, "parked-left": PARKED, "moving": MOVING}
    odds = {t.target: t.posterior.parked_log_odds for t in tracks.tracks}
    assert odds["parked"] > FAST.parked_prior_nats and odds["moving"] < -50.0


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_known_motion_pins_the_parked_cars_depth_and_f(drive):
    truth, _, _, tracks, without = drive

    def errors(tr):
        est, true = tr.by_target(), truth.by_target()
        return np.concatenate([np.linalg.norm(est[name].states[:, :3] - true[name].states[:, :3], axis=1)
                               for name in ("parked", "parked-left")])

    # Measured (crowd seeds 3 / 4): the parked cars' median 0.35 / 0.43 m with the poses, 0.73 / 1.75 m
    # without; the right one's depth std at 38 m 1.5 m against 5.0 / 5.2; f 724.7 +- 55.1 / 724.9 +- 55.9 px
    # against 722.8 +- 82.5 / 667.0 +- 81.6.
    assert np.median(errors(tracks)) < 0.7 * np.median(errors(without))
    t_true, t_ego, t_cam = (x.by_target()["parked"] for x in (truth, tracks, without))
    assert abs(t_ego.states[0, 2] - t_true.states[0, 2]) < 2.0 * t_ego.std[0, 2]
    assert t_ego.std[0, 2] < 0.5 * t_cam.std[0, 2]
    post = tracks.posterior
    assert abs(post.f - CAMERA.f) < 2.0 * post.f_std and post.f_std < 0.9 * without.posterior.f_std
    # Two cars 38 and 45 m away pin f only in part: their depths follow f part of the way.
    assert 0.1 < t_ego.posterior.depth_elasticity < 0.9


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_the_moving_car_keeps_its_heading_from_its_world_motion(drive):
    truth, _, _, tracks, _ = drive
    est, true = tracks.by_target()["moving"], truth.by_target()["moving"]
    d = np.abs(np.angle(np.exp(1j * (est.states[:, 3] - true.states[:, 3]))))
    assert np.degrees(np.median(d)) < 10.0


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_the_motion_round_trips_through_the_tracks_file(drive, tmp_path):
    _, _, _, tracks, _ = drive
    save_tracks(tracks, tmp_path / "tracks.json")
    again = load_tracks(tmp_path / "tracks.json")
    np.testing.assert_array_equal(again.posterior.camera_motion.heading, tracks.posterior.camera_motion.heading)
    np.testing.assert_array_equal(again.posterior.camera_motion.position, tracks.posterior.camera_motion.position)
    assert [t.posterior.motion for t in again.tracks] == [t.posterior.motion for t in tracks.tracks]
    doc = json.loads((tmp_path / "tracks.json").read_text())
    doc["tracks"][0]["posterior"]["motion"] = "flying"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"tracks\[0\]\.posterior\.motion.*parked"):
        load_tracks(tmp_path / "bad.json")
    doc = json.loads((tmp_path / "tracks.json").read_text())
    doc["posterior"]["camera_motion"]["heading"] = doc["posterior"]["camera_motion"]["heading"][:3]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"camera_motion\.heading.*one per frame"):
        load_tracks(tmp_path / "bad.json")


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_samples_of_a_parked_car_centre_on_its_track(drive):
    _, _, _, tracks, _ = drive
    s = joint_samples(tracks, 400, seed=0)
    tr = tracks.by_target()["parked"]
    x = s.states["parked"][:, :, :3]
    # The samples' mean is the track (smoothed, turned into each frame) to 4 standard errors, and their
    # spread its std to 15% (400 draws: a std's standard error is 3.5%).
    np.testing.assert_array_less(np.abs(x.mean(axis=0) - tr.states[:, :3]), 4 * tr.std[:, :3] / np.sqrt(400) + 1e-6)
    np.testing.assert_allclose(x.std(axis=0), tr.std[:, :3], rtol=0.15)


@pytest.mark.slow  # the drive reconstructed twice (15 s)
def test_reconstruct_cli_takes_the_poses_and_refuses_ones_that_miss_a_frame(drive, tmp_path, capsys):
    from popup.annotations import save_annotations

    _, ann, ego, _, _ = drive
    save_annotations(ann, tmp_path / "ann.json")
    write_pose_csv(ego._replace(frames=ego.frames[:-1], world_from_camera=ego.world_from_camera[:-1]),
                   tmp_path / "short.csv")
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--ego-poses", str(tmp_path / "short.csv"),
                 "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "short.csv" in err[0] and "need frame 30" in err[0]
    assert not (tmp_path / "out").exists()
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--method", "baseline", "--ego-poses",
                 str(tmp_path / "short.csv"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "--ego-poses" in capsys.readouterr().err and not (tmp_path / "out").exists()
    # Good poses: kept beside the tracks, and popup scene places the camera with them unasked.
    write_pose_csv(ego, tmp_path / "drive.csv")
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--ego-poses", str(tmp_path / "drive.csv"),
                 "--particles", "3000", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert "; parked (parked +" in capsys.readouterr().out
    kept = tmp_path / "out" / "ego-poses.csv"
    assert load_tracks(tmp_path / "out" / "tracks.json").params["ego_poses"] == "ego-poses.csv" and kept.exists()
    for name, extra in (("auto.json", []), ("given.json", ["--ego-poses", str(tmp_path / "drive.csv")])):
        assert main(["scene", str(tmp_path / "out" / "tracks.json"), "--out", str(tmp_path / name), *extra]) == 0
    a, b = (load_scene(tmp_path / n) for n in ("auto.json", "given.json"))
    np.testing.assert_allclose(a.actor("ego").pose, b.actor("ego").pose, atol=1e-6)
    np.testing.assert_allclose(a.actor("parked").pose, b.actor("parked").pose, atol=1e-6)
    kept.unlink()  # the tracks moved without their poses: one line, nothing written
    capsys.readouterr()
    assert main(["scene", str(tmp_path / "out" / "tracks.json"), "--out", str(tmp_path / "lost.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "params.ego_poses" in err[0] and "ego-poses.csv" in err[0]
    assert not (tmp_path / "lost.json").exists()


@pytest.mark.slow  # the drive reconstructed three times (20 s)
def test_a_motion_the_user_gives_overrules_the_lines_and_says_so(drive, tmp_path, capsys):
    """``--parked moving --moving parked-left``: both cars take the model they were given, the tracks file
    says it was given and keeps the lines' verdict, and the summary prints both."""
    from popup.annotations import save_annotations

    truth, ann, ego, tracks, _ = drive
    save_annotations(ann, tmp_path / "ann.json")
    write_pose_csv(ego, tmp_path / "drive.csv")
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--ego-poses", str(tmp_path / "drive.csv"),
                 "--particles", "6000", "--parked", "moving", "--moving", "parked-left",
                 "--out", str(tmp_path / "out"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "moving: 7 of 7 frames from their lines; parked (given; the lines: parked -" in out
    assert "parked-left: 7 of 7 frames from their lines; moving (given; the lines: parked " in out
    given = load_tracks(tmp_path / "out" / "tracks.json").by_target()
    lines = tracks.by_target()
    assert {k: (t.posterior.motion, t.posterior.motion_given) for k, t in given.items()} == {
        "parked": (PARKED, False), "parked-left": (MOVING, True), "moving": (PARKED, True)}
    # The odds are still the lines' own verdict, as printed (measured: -220 and -2.2 nats at f 963 px;
    # without the user's word -4e6 and +23 at 728 px: the car wrongly given parked joined the parallax
    # search for f, and at that f a parked car's lines no longer tell parked from moving).
    assert given["moving"].posterior.parked_log_odds < -50.0
    odds = given["parked-left"].posterior.parked_log_odds
    assert f"moving (given; the lines: parked {odds:+.1f} nats against moving)" in out
    # A car that drives away at 14 m/s, forced still in the world, is placed far from where it is.
    err = np.linalg.norm(given["moving"].states[:, :3] - truth.by_target()["moving"].states[:, :3], axis=1)
    ok = np.linalg.norm(lines["moving"].states[:, :3] - truth.by_target()["moving"].states[:, :3], axis=1)
    assert np.median(err) > 3.0 * np.median(ok)


def test_an_unknown_or_contradicted_motion_is_a_one_line_error(tmp_path, capsys):
    """``--moving`` / ``--parked`` naming a target the annotations lack, or both for one target; a target
    motion in the file that is not one: exit 2, one line naming the flag or the field, nothing written."""
    import json as _json

    from popup.annotations import load_annotations, save_annotations, with_motions

    truth = _truth(_camera_poses())
    ann = simulate_crowd(truth, (CAMERA.width, CAMERA.height), model=replace(CrowdModel.paper(), workers=2),
                         seed=3)
    save_annotations(with_motions(ann, ["moving"]), tmp_path / "ann.json")
    doc = _json.loads((tmp_path / "ann.json").read_text())
    assert [t.get("motion") for t in doc["targets"]] == [None, None, "moving"]
    assert [t.motion for t in load_annotations(tmp_path / "ann.json").targets] == [None, None, MOVING]
    for flags, where in ((["--moving", "bus"], "--moving"), (["--parked", "moving,truck"], "--parked"),
                         (["--moving", "parked", "--parked", "parked"], "--parked")):
        assert main(["reconstruct", str(tmp_path / "ann.json"), *flags, "--out", str(tmp_path / "out"),
                     "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and where in err[0] and not (tmp_path / "out").exists(), err
    doc["targets"][0]["motion"] = "flying"
    (tmp_path / "bad.json").write_text(_json.dumps(doc))
    assert main(["reconstruct", str(tmp_path / "bad.json"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0] and "targets[0].motion" in err[0] and "parked" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # a parked car reconstructed twice (5 s)
def test_a_camera_that_stands_still_leaves_f_to_the_camera_frame_search():
    """No drive, no parallax: f stays the camera-frame search's (a parallax search on a still camera
    only adds its noise; KITTI 0002's camera waits at a light and its f went from 696 to 601 px)."""
    still = homogeneous(np.repeat(np.eye(3)[None], len(TIMES), 0), np.zeros((len(TIMES), 3)))
    parked = _truth(still)
    parked = parked._replace(tracks=parked.tracks[:2])  # the two parked cars
    ann = simulate_crowd(parked, (CAMERA.width, CAMERA.height), model=replace(CrowdModel.paper(), workers=8), seed=3)
    ego = EgoPoses(parked.tracks[0].frames, _z_up(still), Path("still.csv"))
    with_ego = reconstruct(ann, "pf", progress=False, options=FAST, ego_poses=ego).tracks
    without = reconstruct(ann, "pf", progress=False, options=FAST).tracks
    assert [t.posterior.motion for t in with_ego.tracks] == [PARKED, PARKED]
    # Measured without the gate (parallax_travel 0): 705.9 against 705.3 px.
    assert with_ego.posterior.f == without.posterior.f and with_ego.posterior.f_std == without.posterior.f_std
    assert with_ego.tracks[0].posterior.depth_elasticity == 1.0


@pytest.mark.slow  # the drive reconstructed four times (25 s)
def test_poses_scaled_by_f_leave_f_to_the_camera_frame_search(drive):
    """Poses whose metric scale was set with the estimated f (``--ego-poses auto``): the parked cars'
    parallax only echoes that f, so f and its std stay the camera-frame search's and the parked depths
    follow f (elasticity 1), where true poses pin both (the drive: 724.7 +- 55.1 px, elasticity < 1)."""
    _, ann, ego, tracks, without = drive
    echoed = reconstruct(ann, "pf", progress=False, options=FAST, ego_poses=ego, poses_scaled_by_f=True).tracks
    assert echoed.posterior.f == without.posterior.f and echoed.posterior.f_std == without.posterior.f_std
    # Poses that say so themselves (a pose CSV of popup egomotion: ``# scale_focal_px``) count the same.
    marked = reconstruct(ann, "pf", progress=False, options=FAST, ego_poses=ego._replace(scale_focal_px=720.0)).tracks
    assert marked.posterior.f == without.posterior.f and marked.posterior.f_std == without.posterior.f_std
    assert tracks.posterior.f_std < 0.8 * without.posterior.f_std
    assert {t.target: t.posterior.motion for t in echoed.tracks} == {
        "parked": PARKED, "parked-left": PARKED, "moving": MOVING}
    assert all(t.posterior.depth_elasticity == 1.0 for t in echoed.tracks)
    assert tracks.by_target()["parked"].posterior.depth_elasticity < 1.0


@pytest.mark.slow  # one reconstruction of a real clip (10 s)
def test_a_car_driving_ahead_on_kitti_0018_is_not_passed_off_as_parked():
    """KITTI 0018's study target drives ahead of the ego at about 5 m/s, 42 to 19 m away.  With plainly
    roughened parked filters its parked filter drifted after it and won by +13 nats, placing it 7.25 m off.
    Now the parked filter is shrunk (``PFConfig.parked_shrinkage``) and the moving car drives along its
    heading (``PFConfig.world_lateral_speed``): parked loses by 9 nats (measured, 10,000 particles, the
    study's crowd and seed; filter seeds 1 and 2: by 9 and 20), and the moving model places it 2.18 m off
    (2.13, 2.18)."""
    from conftest import KITTI

    from popup.kitti import read_oxts_poses
    from popup.study.clips import check_sequence, load_clip, simulate_clip
    from popup.study.evaluate import _clip_seed

    clip = load_clip(KITTI, "0018")
    _, paths = check_sequence(KITTI, "0018")
    ann = simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, "0018")).annotations
    tracks = reconstruct(ann, "pf", particles=10_000, seed=0, progress=False,
                         ego_poses=read_oxts_poses(paths.oxts, paths.calib)).tracks
    est, true = tracks.tracks[0], clip.truth.tracks[0]
    assert est.posterior.motion == MOVING
    assert est.posterior.parked_log_odds < PFConfig().parked_prior_nats - 3.0
    assert np.median(np.linalg.norm(est.states[:, :3] - true.states[:, :3], axis=1)) < 3.5  # [m]


def test_in_a_moving_cameras_world_a_car_drives_along_its_length():
    """``PFConfig.in_world``: the velocity's prior and its acceleration noise are ``speed_prior`` /
    ``accel_sigma`` along each particle's heading and the lateral ones across it, and the velocity turns
    with the yaw's random walk, so a turning car keeps driving along its length."""
    from popup.estimators.pf import VX, VZ, YAW, Cloud, _draw_velocities, predict

    cfg = PFConfig().in_world()
    rng = np.random.default_rng(6)
    n = 40_000
    p = np.zeros((7, n))
    p[YAW] = rng.uniform(0, np.pi, n)
    heading = np.stack([np.cos(p[YAW]), -np.sin(p[YAW])])  # popup.geometry: (cos yaw, 0, -sin yaw)
    across = np.stack([np.sin(p[YAW]), np.cos(p[YAW])])
    _draw_velocities(p, cfg, rng)
    v = p[[VX, VZ]]
    assert abs(np.std((v * heading).sum(0)) / cfg.speed_prior - 1.0) < 0.02
    assert abs(np.std((v * across).sum(0)) / cfg.world_lateral_speed - 1.0) < 0.02
    # 10 m/s along the heading; one 0.5 s step: the speed along the new heading keeps its 10 m/s, and
    # the velocity's spread is accel_sigma * dt along it and world_lateral_accel * dt across.
    p[[VX, VZ]] = 10.0 * heading
    out = predict(Cloud(p.copy(), np.full(n, 720.0), np.zeros(n)), 0.5, cfg, None, rng).p
    new_heading = np.stack([np.cos(out[YAW]), -np.sin(out[YAW])])
    new_across = np.stack([np.sin(out[YAW]), np.cos(out[YAW])])
    # (the yaw is axial: a heading wrapped past 0 or pi points backwards, and the speed along it is negative)
    along_v, across_v = np.abs((out[[VX, VZ]] * new_heading).sum(0)), (out[[VX, VZ]] * new_across).sum(0)
    assert abs(along_v.mean() - 10.0) < 0.02 and abs(across_v.mean()) < 0.01  # [m/s]
    assert abs(np.std(along_v) / (0.5 * cfg.accel_sigma) - 1.0) < 0.02
    assert abs(np.std(across_v) / (0.5 * cfg.world_lateral_accel) - 1.0) < 0.02
    turned = np.angle(np.exp(2j * (out[YAW] - p[YAW]))) / 2
    assert abs(np.std(turned) / (cfg.yaw_sigma * np.sqrt(0.5)) - 1.0) < 0.02  # the yaw walked as before
    # The camera frame's model is unchanged: isotropic.
    q = np.zeros((7, n))
    _draw_velocities(q, PFConfig(), np.random.default_rng(7))
    assert abs(np.std(q[VX]) / np.std(q[VZ]) - 1.0) < 0.02


@pytest.mark.parametrize("name, value", [("world_lateral_speed", 0.0), ("world_lateral_speed", -1.0),
                                         ("world_lateral_accel", 0.0)])
def test_a_lateral_spread_is_a_positive_number(name, value):
    with pytest.raises(InputError, match=name):
        PFConfig(**{name: value}).validate()
    PFConfig(world_lateral_speed=None).validate()  # None: the camera frame's isotropic velocity

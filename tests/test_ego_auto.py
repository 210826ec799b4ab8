"""``popup scene --ego-poses auto`` on kitti-0001 (issue 10): a dash-cam without GPS, against its oxts poses."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from popup.cli import main
from popup.poses import read_pose_csv
from popup.scene import load_scene
from popup.scene_builder import build_scene
from popup.scene_builder.placement import read_ego_poses
from popup.tracks import load_tracks

SAMPLE = Path(__file__).resolve().parents[1] / "scenes" / "kitti-0001"
pytestmark = pytest.mark.slow  # visual odometry over 31 real frames, ~30 s


def _world_errors(scene, truth) -> np.ndarray:
    out = []
    for a in scene.actors:
        if a.kind == "car":
            b = truth.actor(a.id)
            k = a.present & b.present
            out.append(np.linalg.norm(a.pose[k, :2] - b.pose[k, :2], axis=1))
    return np.concatenate(out)


def test_auto_ego_poses_place_the_cars_as_well_as_the_oxts_poses(tmp_path, capsys):
    # A calibrated dash-cam: its intrinsics known (KITTI's), no GPS.
    assert main(["reconstruct", str(SAMPLE / "annotations.json"), "--f", "721.5377", "--cx", "609.5593",
                 "--cy", "172.854", "--out", str(tmp_path / "rec"), "--quiet"]) == 0
    tracks = tmp_path / "rec" / "tracks.json"
    capsys.readouterr()
    assert main(["scene", str(tracks), "--ego-poses", "auto", "--out", str(tmp_path / "auto.json")]) == 0
    # Camera-frame tracks placed with poses: the scene says where the world's filter is.
    assert capsys.readouterr().err.count("give the camera's poses to popup reconstruct --ego-poses too") == 1
    assert main(["scene", str(tracks), "--ego-poses", str(SAMPLE / "oxts.txt"), "--calib", str(SAMPLE / "calib.txt"),
                 "--out", str(tmp_path / "oxts.json")]) == 0
    poses = read_ego_poses(SAMPLE / "oxts.txt", SAMPLE / "calib.txt")
    truth = build_scene(load_tracks(SAMPLE / "truth.json", family="popup.truth"), ego_poses=poses)
    auto, oxts = load_scene(tmp_path / "auto.json"), load_scene(tmp_path / "oxts.json")
    e_auto, e_oxts = np.median(_world_errors(auto, truth)), np.median(_world_errors(oxts, truth))
    assert e_auto <= 1.5 * e_oxts, (e_auto, e_oxts)  # the line (measured: 1.00 m against 0.83 m, 1.20x)
    ego, ego_true = auto.actor("ego").pose, truth.actor("ego").pose
    travelled = np.linalg.norm(np.diff(ego_true[:, :2], axis=0), axis=1).sum()
    assert np.linalg.norm(ego[-1, :2] - ego_true[-1, :2]) < 0.03 * travelled  # measured 2.6% of 32.6 m
    # The estimated poses are written beside the scene, in the pose CSV the scene names.
    csv = tmp_path / "auto-ego.csv"
    assert csv.is_file() and auto.source["ego_poses"] == str(csv)
    # ... marked as scaled through the tracks' f, so popup reconstruct --ego-poses FILE knows it.
    assert csv.read_text().splitlines()[:2] == ["# scale_focal_px: 721.5377", "frame,x,y,z,roll,pitch,yaw"]
    assert read_pose_csv(csv).scale_focal_px == 721.5377


def test_auto_needs_the_frames_the_annotations_point_at(tmp_path, capsys):
    ann = json.loads((SAMPLE / "annotations.json").read_text())
    for fr in ann["video"]["frames"]:
        fr.pop("image")
    (tmp_path / "annotations.json").write_text(json.dumps(ann))
    shutil.copyfile(SAMPLE / "truth.json", tmp_path / "truth.json")
    assert main(["reconstruct", str(tmp_path / "annotations.json"), "--method", "baseline",
                 "--out", str(tmp_path / "rec"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["scene", str(tmp_path / "rec" / "tracks.json"), "--ego-poses", "auto",
                 "--out", str(tmp_path / "scene.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "needs the frame images" in err
    assert not (tmp_path / "scene.json").exists()


def test_reconstruct_filters_in_the_world_of_the_auto_poses(tmp_path, capsys):
    """``popup reconstruct --ego-poses auto`` on a calibrated dash-cam: the camera's motion from the frames,
    then the world's filter with its parked model, and the poses kept beside the tracks for ``popup
    scene``.  The parked pair that the camera frame's filter sets touching (contact probability 0.63
    through ``popup scene --ego-poses auto``) stays apart, and the cars land nearer their places."""
    assert main(["reconstruct", str(SAMPLE / "annotations.json"), "--ego-poses", "auto", "--particles", "6000",
                 "--f", "721.5377", "--cx", "609.5593", "--cy", "172.854", "--out", str(tmp_path / "rec"),
                 "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert "egomotion: 31 camera poses, frames 0..30" in out
    assert "1.65 m is assumed" in err and len(err.strip().splitlines()) == 1
    tracks = load_tracks(tmp_path / "rec" / "tracks.json")
    assert tracks.params["ego_poses"] == "ego-poses.csv" and (tmp_path / "rec" / "ego-poses.csv").is_file()
    assert tracks.posterior is not None and tracks.posterior.camera_motion is not None
    assert {t.target: t.posterior.motion for t in tracks.tracks} == {f"kitti-{i}": "parked" for i in (4, 5, 6)}
    assert main(["scene", str(tmp_path / "rec" / "tracks.json"), "--out", str(tmp_path / "scene.json")]) == 0
    assert "popup reconstruct --ego-poses too" not in capsys.readouterr().err
    scene = load_scene(tmp_path / "scene.json")
    assert scene.source["ego_poses"].endswith("ego-poses.csv")
    # Measured (bench_egomotion.py --scenes, 10000 particles): the largest contact probability 0.02, the
    # cars' median world error 0.77 m, against 1.36 m for the camera frame's filter placed with the same
    # kind of poses (the first test) and 0.23 m for the world's filter with the oxts poses.
    assert all(c.probability is not None and c.probability < 0.2 for c in scene.collisions), scene.collisions
    truth = build_scene(load_tracks(SAMPLE / "truth.json", family="popup.truth"),
                        ego_poses=read_ego_poses(SAMPLE / "oxts.txt", SAMPLE / "calib.txt"))
    error = np.median(_world_errors(scene, truth))
    assert error < 1.0, error


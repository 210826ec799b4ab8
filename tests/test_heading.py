"""Which end is the front (issue 11): the workers' answers fix it; world motion fixes it; else it is flagged."""

import json
from pathlib import Path

import numpy as np
import pytest

from popup.annotations import load_annotations
from popup.estimators.heading import apply_front_answers, continuous_yaw
from popup.estimators.reconstruct import reconstruct
from popup.scene_builder import build_scene
from popup.scene_builder.placement import read_ego_poses
from popup.tracks import load_tracks

SAMPLE = Path(__file__).resolve().parents[1] / "scenes" / "kitti-0001"


@pytest.fixture(scope="module")
def kitti_0001():
    poses = read_ego_poses(SAMPLE / "oxts.txt", SAMPLE / "calib.txt")
    truth = build_scene(load_tracks(SAMPLE / "truth.json", family="popup.truth"), ego_poses=poses)
    return load_annotations(SAMPLE / "annotations.json"), poses, truth


def _heading_errors_deg(scene, truth) -> dict[str, np.ndarray]:
    out = {}
    for a in scene.actors:
        if a.kind == "car":
            b = truth.actor(a.id)
            k = a.present & b.present
            out[a.id] = np.degrees(np.abs(np.angle(np.exp(1j * (a.pose[k, 3] - b.pose[k, 3])))))
    return out


@pytest.mark.slow
def test_parked_cars_face_the_right_way_with_the_workers_front_answers(kitti_0001):
    ann, poses, truth = kitti_0001
    assert all(np.nanmedian(np.abs(truth.actor(a).speed)) < 0.5 for a in ("kitti-4", "kitti-5", "kitti-6"))  # parked
    rec = reconstruct(ann, "pf", progress=False)
    assert all(t.heading == "front answers" for t in rec.tracks.tracks)
    scene = build_scene(rec.tracks, ego_poses=poses)
    for actor, err in _heading_errors_deg(scene, truth).items():
        assert scene.actor(actor).heading == "front answers"
        assert err.max() < 90.0 and np.median(err) < 10.0, (actor, err)


@pytest.mark.slow
def test_without_answers_a_parked_car_keeps_its_ambiguity_visible(kitti_0001):
    ann, poses, truth = kitti_0001
    unanswered = ann._replace(submissions=tuple(
        s._replace(lines=tuple(ln._replace(front_end=None) for ln in s.lines)) for s in ann.submissions))
    rec = reconstruct(unanswered, "pf", progress=False)
    assert all(t.heading is None for t in rec.tracks.tracks)
    scene = build_scene(rec.tracks, ego_poses=poses)
    for a in scene.actors:
        if a.kind == "car":  # none of them moves in the world: no claim about its front, and a yaw std that says so
            assert a.heading == "ambiguous" and np.nanmin(a.std[:, 2]) >= np.pi / 2 - 1e-9


def test_a_moving_car_takes_its_front_from_its_travel(clip_0000):
    from conftest import perfect_annotations

    ann = perfect_annotations(clip_0000, workers=2, f_known=True)
    rec = reconstruct(ann, "baseline", progress=False)
    # KITTI 0000's target drives; a level camera 1.65 m up, static for this check, sees it travel.
    scene = build_scene(rec.tracks, camera_height=1.65, pitch=0.0, roll=0.0)
    truth = build_scene(clip_0000.truth, camera_height=1.65, pitch=0.0, roll=0.0)
    car = scene.actors[0]
    assert car.heading == "motion"
    err = _heading_errors_deg(scene, truth)[car.id]
    assert err.max() < 20.0, err


@pytest.mark.slow
def test_kitti_0001_end_to_end_a_car_that_leaves_is_gone_and_no_label_is_nan(kitti_0001, tmp_path):
    """Issue 11 on the sample's real frames: kitti-4 'leaves' after frame 20 (its later sets are withdrawn)."""
    from popup.export import export_scene
    from popup.scene import save_scene

    ann, poses, _ = kitti_0001
    gone = ann._replace(submissions=tuple(s for s in ann.submissions if not (s.target == "kitti-4" and s.frame > 20)))
    rec = reconstruct(gone, "pf", progress=False)
    status = dict(zip(rec.tracks.by_target()["kitti-4"].frames.tolist(), rec.tracks.by_target()["kitti-4"].status))
    assert status[25] == status[30] == "unobserved" and status[20] == "ok"
    scene = build_scene(rec.tracks, ego_poses=poses)
    car = scene.actor("kitti-4")
    assert not car.present[scene.frames > 20 + 1e-6].any() and car.present[scene.frames <= 20].all()
    save_scene(scene, tmp_path / "scene.json")
    export_scene(tmp_path / "scene.json", tmp_path / "export", ["kitti"])
    labels = (tmp_path / "export" / "kitti" / "label_02").glob("*.txt")
    text = "\n".join(p.read_text() for p in labels)
    assert text and "nan" not in text.lower()
    rows = [ln.split() for ln in text.splitlines() if ln.strip()]
    meta = json.loads((tmp_path / "export" / "kitti" / "popup_kitti.json").read_text())
    label_id = next(k for k, v in meta["tracks"].items() if v == "kitti-4")
    frames_labelled = {int(r[0]) for r in rows if r[1] == label_id}
    assert frames_labelled and max(frames_labelled) <= 20  # labelled while present, never after it left


def test_front_answers_turn_the_whole_track_not_single_frames():
    """One end-on frame that the answers get wrong does not turn the car round for half a second; a state
    that came out turned by pi (from motion) is first made continuous with its neighbours."""
    states = np.zeros((5, 5))
    states[:, 3] = np.radians([84.5, 86.1, 91.2 + 180.0, 93.8, 90.9])
    votes = np.array([-3, 3, -6, 3, 4])  # frame 2 is turned round, so its 6 answers count for the track
    out = apply_front_answers(states, votes)
    np.testing.assert_allclose(np.degrees(out[:, 3]), [84.5, 86.1, 91.2, 93.8, 90.9], atol=1e-9)
    # The same answers against the track: every frame turns.
    out = apply_front_answers(states, -votes)
    np.testing.assert_allclose(np.degrees(out[:, 3]), [264.5, 266.1, 271.2, 273.8, 270.9], atol=1e-9)
    # No answers: nothing is decided here (a turned state stays as the motion left it).
    np.testing.assert_array_equal(apply_front_answers(states, np.zeros(5, int)), states)


def test_continuous_yaw_keeps_a_turn_and_skips_missing_states():
    yaw = np.radians([10.0, np.nan, 60.0 + 180.0, 110.0, 160.0, 210.0 - 180.0])
    np.testing.assert_allclose(np.degrees(continuous_yaw(yaw)), [10.0, np.nan, 60.0, 110.0, 160.0, 210.0])

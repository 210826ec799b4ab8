"""popup reconstruct estimates the ground all targets stand on (issue 10), and the scene uses it.

The synthetic crash is seen by a traffic camera 6.5 m up and pitched down 15 degrees; its crowd drew
on the rendered, ground-upright cars, and its annotations say only that the camera is static.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from popup.annotations import load_annotations
from popup.cli import main
from popup.errors import InputError
from popup.estimators.pf import PFConfig
from popup.estimators.reconstruct import reconstruct
from popup.samples import synthetic_crash as synthetic
from popup.scene_builder.builder import build_scene
from popup.tracks import load_tracks, parse_tracks, save_tracks, tracks_to_json

pytestmark = pytest.mark.slow  # the synthetic crash reconstructed with its ground search (make test runs it)

ROOT = Path(__file__).resolve().parents[1]
CRASH = ROOT / "scenes" / "synthetic-crash"
QUICK = PFConfig(particles=6000, search_particles=4000)


@pytest.fixture(scope="module")
def crash(tmp_path_factory):
    tracks = reconstruct(load_annotations(CRASH / "annotations.json"), "pf", progress=False, options=QUICK).tracks
    path = tmp_path_factory.mktemp("ground") / "tracks.json"
    save_tracks(tracks, path)
    return path


def _median_position_error(tracks, truth) -> float:
    by_id = truth.by_target()
    errors = []
    for t in tracks.tracks:
        g = by_id[t.target]
        for i, frame in enumerate(t.frames):
            if t.has_pose[i]:
                errors.append(np.linalg.norm(t.states[i, :3] - g.states[list(g.frames).index(frame), :3]))
    return float(np.median(errors))


def test_the_pole_cameras_ground_is_estimated_and_written(crash):
    tracks = load_tracks(crash)
    g = tracks.ground
    assert g is not None and g.attitude == "estimated" and g.moving is False
    assert abs(math.degrees(g.pitch - synthetic.CAMERA_PITCH)) < 2.5  # 13.3 deg measured
    assert abs(math.degrees(g.roll)) < 1.5
    assert abs(g.height - synthetic.CAMERA_HEIGHT) < 1.5  # 5.5 m measured (the pitch's error, 30 m away)
    assert all(s > 0 for s in (g.pitch_std, g.roll_std, g.height_std))
    block = json.loads(crash.read_text())["camera"]
    assert {"pitch", "pitch_std", "roll", "roll_std", "height", "height_std", "attitude", "moving"} <= set(block)
    # Boxes upright on the estimated ground: within a metre of the truth (0.90 m measured; 0.65-0.90 m over
    # seeds 0-2 with the yaw's random walk at 0.15 or 0.3 rad/sqrt(s)); the same filter forced to a level
    # camera, boxes upright in the camera frame, is further off (1.0-2.0 m over seeds 0-2).
    truth = load_tracks(CRASH / "truth.json", "popup.truth")
    assert _median_position_error(tracks, truth) < 0.95


def test_a_known_attitude_and_height_are_kept(tmp_path):
    ann = load_annotations(CRASH / "annotations.json")
    ann = ann._replace(camera=ann.camera._replace(pitch=synthetic.CAMERA_PITCH, roll=0.0,
                                                  height=synthetic.CAMERA_HEIGHT))
    g = reconstruct(ann, "pf", progress=False, options=QUICK._replace(particles=2000)).tracks.ground
    assert g is not None and g.attitude == "given"
    assert (g.pitch, g.roll, g.height) == (synthetic.CAMERA_PITCH, 0.0, synthetic.CAMERA_HEIGHT)
    assert (g.pitch_std, g.roll_std, g.height_std) == (0.0, 0.0, 0.0)


def test_without_the_shared_ground_the_tracks_claim_none():
    ann = load_annotations(CRASH / "annotations.json")
    tracks = reconstruct(ann, "pf", progress=False,
                         options=QUICK._replace(particles=2000, shared_ground=False)).tracks
    assert tracks.ground is None and "attitude" not in tracks_to_json(tracks)["camera"]
    assert reconstruct(ann, "baseline", progress=False).tracks.ground is None


def test_the_scene_stands_on_the_tracks_ground(crash):
    tracks = load_tracks(crash)
    g = tracks.ground
    scene = build_scene(tracks, camera_height=synthetic.CAMERA_HEIGHT)
    assert scene.source["attitude"] == "tracks (estimated)"
    assert (scene.source["pitch"], scene.source["roll"]) == (g.pitch, g.roll)
    # The annotations say the camera is static: without --camera-height it stands at the estimated height.
    own = build_scene(tracks)
    assert own.source["camera_height"] == g.height and own.source["camera_height_from"] == "tracks"
    assert own.camera.position[0, 2] == pytest.approx(g.height)
    # Cars drive on the ground: the world heading of car-1 is the truth scene's within 5 degrees.
    truth = synthetic.truth_scene()
    want = next(a for a in truth.actors if a.id == "car-1").pose[0, 3]
    got = next(a for a in own.actors if a.id == "car-1")
    first = np.flatnonzero(got.present)[0]
    assert abs(math.degrees(np.angle(np.exp(1j * (got.pose[first, 3] - want))))) < 5.0


def test_a_camera_not_said_static_needs_its_height(crash, tmp_path, capsys):
    tracks = load_tracks(crash)
    unsaid = tracks._replace(ground=tracks.ground._replace(moving=None))
    with pytest.raises(InputError, match=r"--camera-height.*the tracks estimate \d+\.\d\d"):
        build_scene(unsaid)
    path = tmp_path / "tracks.json"
    save_tracks(unsaid, path)
    assert main(["scene", str(path), "--out", str(tmp_path / "scene.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--camera-height" in err
    assert not (tmp_path / "scene.json").exists()


@pytest.mark.parametrize("field, value, message", [
    ("attitude", "tilted", "expected one of given, estimated, level"),
    ("pitch", 2.0, r"\(-pi/2, pi/2\)"),
    ("roll", -1.6, r"\(-pi/2, pi/2\)"),
    ("height", -1.0, "> 0 m"),
    ("height_std", -0.1, "non-negative"),
    ("moving", "yes", "true, false or null"),
])
def test_a_bad_ground_in_a_tracks_file_is_one_line(crash, tmp_path, field, value, message):
    doc = json.loads(crash.read_text())
    doc["camera"][field] = value
    with pytest.raises(InputError, match=message) as info:
        parse_tracks(doc, tmp_path / "tracks.json")
    assert f"camera.{field}" in str(info.value)

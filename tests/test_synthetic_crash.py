"""The shipped synthetic-crash scene: its generator, its truth and frames, and the collision found again.

The end-to-end check of issue 4: reconstructing the shipped crowd annotations
(pf), building the scene from the static camera's height and exporting it
must report the collision within 0.5 s of its true time in SUMO (the replay's
box overlap in the poses SUMO wrote), MuJoCo (first contact of the box geoms)
and the scene's own analysis.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from popup.annotations import load_annotations
from popup.estimators.reconstruct import reconstruct
from popup.export import export_scene, replay_export
from popup.geometry import project_points
from popup.samples import synthetic_crash as synthetic
from popup.scene import load_scene, save_scene
from popup.scene_builder import build_scene
from popup.tracks import load_tracks

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "synthetic-crash"
TOLERANCE = 0.5
"""How far from the true collision time a reported collision may be [s] (issue 4)."""


@pytest.fixture(scope="module")
def truth():
    return load_tracks(SCENE / "truth.json", family="popup.truth")


@pytest.fixture(scope="module")
def reconstructed(tmp_path_factory, truth):
    """pf tracks of the shipped annotations, their scene (camera height only) and its SUMO/MuJoCo export."""
    out = tmp_path_factory.mktemp("crash")
    rec = reconstruct(load_annotations(SCENE / "annotations.json"), "pf", progress=False)
    scene = build_scene(rec.tracks, camera_height=synthetic.CAMERA_HEIGHT)
    save_scene(scene, out / "scene.json")
    export_scene(out / "scene.json", out / "export", ["sumo", "mujoco"])
    return rec.tracks, load_scene(out / "scene.json"), out / "export"


@pytest.mark.slow
def test_generator_reproduces_the_shipped_scene(tmp_path):
    synthetic.make_synthetic_crash(tmp_path / "crash")
    for name in ("annotations.json", "truth.json", "scene.json", "README.md"):
        assert (tmp_path / "crash" / name).read_text() == (SCENE / name).read_text(), name
    shipped = sorted(p.name for p in (SCENE / "frames").glob("*.png"))
    assert shipped == sorted(p.name for p in (tmp_path / "crash" / "frames").glob("*.png"))
    assert len(shipped) <= 15
    for name in shipped:  # the offscreen renderer may differ by a grey level between GL drivers
        a, b = (cv2.imread(str(d / "frames" / name)).astype(int) for d in (SCENE, tmp_path / "crash"))
        assert np.abs(a - b).mean() < 1.0, name
    assert sum(p.stat().st_size for p in SCENE.rglob("*") if p.is_file()) < 2_000_000


def test_truth_scene_has_the_designed_collision():
    scene = load_scene(SCENE / "scene.json")
    assert scene.source["first_contact"] == pytest.approx(synthetic.COLLISION_TIME, abs=2 * synthetic.STEP)
    assert len(scene.collisions) == 1
    first = scene.collisions[0]
    assert first.actors == ("car-1", "car-2")
    assert synthetic.COLLISION_TIME <= first.time < synthetic.COLLISION_TIME + 1 / scene.rate


def test_camera_frame_truth_is_the_world_truth(truth):
    """The scene builder turns the camera-frame truth back into the world truth (within 1 cm, 1 mrad)."""
    shipped = load_scene(SCENE / "scene.json")
    rebuilt = build_scene(truth, camera_height=synthetic.CAMERA_HEIGHT, pitch=synthetic.CAMERA_PITCH, roll=0.0)
    np.testing.assert_allclose(rebuilt.times, shipped.times)
    for actor in shipped.actors:
        got = rebuilt.actor(actor.id)
        np.testing.assert_allclose(got.pose[:, :3], actor.pose[:, :3], atol=0.01)
        np.testing.assert_allclose(got.pose[:, 3], actor.pose[:, 3], atol=1e-3)


def test_frames_show_the_truth(truth):
    """Each car's projected box centre is on a pixel of its colour (car-1 red, car-2 blue) before the crash."""
    ann = load_annotations(SCENE / "annotations.json")
    cam = truth.camera
    for frame in ann.video.frames:
        img = cv2.imread(str(frame.image))[:, :, ::-1].astype(int)
        assert img.shape == (cam.height, cam.width, 3)
        if frame.time >= synthetic.COLLISION_TIME - 0.5:  # the cars overlap in the image around the crash
            continue
        for track, channel in zip(truth.tracks, (0, 2)):
            k = int(np.flatnonzero(track.frames == frame.index)[0])
            centre = track.states[k, :3] - [0.0, track.dimensions.height / 2, 0.0]
            u, v = project_points(centre, cam.f, cam.cx, cam.cy).astype(int)
            rgb = img[v, u]
            assert rgb[channel] > 2 * max(np.delete(rgb, channel)), (track.target, frame.index, rgb)


@pytest.mark.slow
def test_reconstruction_is_accurate(reconstructed, truth):
    tracks, _, _ = reconstructed
    by_target = truth.by_target()
    errors = []
    for track in tracks.tracks:
        t = by_target[track.target]
        k = np.searchsorted(t.frames, track.frames)
        assert track.ok.all()
        errors.append(np.linalg.norm(track.states[:, :3] - t.states[k, :3], axis=1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 2.0
    assert errors.max() < 4.0


@pytest.mark.slow
def test_collision_found_by_the_scene_sumo_and_mujoco(reconstructed):
    from popup_exporters import mujoco, sumo

    _, scene, export = reconstructed
    assert scene.collisions, "the scene's own analysis found no collision"
    assert scene.collisions[0].time == pytest.approx(synthetic.COLLISION_TIME, abs=TOLERANCE)

    replay_export(export / "sumo")
    meta = json.loads((export / "sumo" / sumo.MARKER).read_text())
    overlaps = sumo.box_collisions(sumo.read_fcd(export / "sumo" / "replay-traci" / "fcd.xml", meta), meta)
    assert overlaps, "no overlap in the poses SUMO replayed"
    assert overlaps[0].time == pytest.approx(synthetic.COLLISION_TIME, abs=TOLERANCE)

    contacts = mujoco.first_contacts(export / "mujoco")
    assert contacts, "MuJoCo reported no contact"
    assert contacts[0].actors == ("car-1", "car-2")
    assert contacts[0].time == pytest.approx(synthetic.COLLISION_TIME, abs=TOLERANCE)

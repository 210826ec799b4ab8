"""The render-back check: real exports, real read-backs (SUMO runs, USD stages, MuJoCo, highway-env).

Broken conventions are made either by running an exporter with one of its
conversions swapped for a wrong one (monkeypatched for the export only; the
read-back is the exporter's real one) or by editing the files an exporter
wrote.  Scenes: the scene builder's KITTI 0001 scene (ground truth, oxts ego
poses) and the crossing scene of ``exporter_scenes`` (a weaving car, so yaw
matters).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from exporter_scenes import SAMPLE, crossing_scene, kitti_scene

from popup.cli import main
from popup.errors import InputError
from popup.export import MARKER, export_scene, exporter_names
from popup.files import write_json
from popup.scene import save_scene
from popup.scene_builder import build_scene
from popup.tracks import load_tracks, save_tracks
from popup.verify import verify_cli, verify_export

ALL = exporter_names()
PLAYER_FILTERED = ("openscenario", "carla")


def _export(tmp: Path, scene, names: list[str]) -> Path:
    save_scene(scene, tmp / "scene.json")
    export_scene(tmp / "scene.json", tmp / "export", names)
    return tmp / "export"


def _checks(verification) -> dict:
    return {c.name: c for c in verification.checks}


@pytest.fixture(scope="module")
def kitti_export(tmp_path_factory) -> Path:
    return _export(tmp_path_factory.mktemp("kitti"), kitti_scene(), ALL)


def test_clean_kitti_export_verifies_under_one_pixel(kitti_export, tmp_path):
    assert set(ALL) >= {"sumo", "mujoco", "usd", "openscenario", "highway", "kitti"}
    v, scene, _ = verify_export(kitti_export, progress=False)
    assert v.ok
    assert v.frames == tuple(range(31))
    checks = _checks(v)
    assert set(checks) == set(ALL)
    for name, c in checks.items():
        assert c.error is None and not c.missing, name
        assert len(c.rows) == 3 * 31, name  # the three parked cars in all 31 frames; the ego is never in view
        # OpenSCENARIO players (esmini's defaults, which the read-back models) drop vertices within 0.1 m of
        # the last one they kept, so a parked car's sub-decimetre jitter is smoothed away: under 2 px there.
        limit = 2.0 if name in PLAYER_FILTERED else 1.0
        assert c.worst.max_px < limit, (name, c.worst)
    # The scene stands every box on its flat road, as SUMO (planar) does: no height gap to report.
    assert all(np.allclose(a.pose[a.present, 2], 0.0) for a in scene.actors if a.kind == "car")
    assert checks["sumo"].height_gap_m is None

    ok, lines = verify_cli(kitti_export, tmp_path / "verify", annotations=SAMPLE / "annotations.json")
    assert ok and lines[-3] == "verify: all exports agree with the scene"
    renders = sorted((tmp_path / "verify" / "mujoco").glob("*.png"))
    assert len(renders) == 31
    blend = cv2.imread(str(renders[30]))
    source = cv2.imread(str(SAMPLE / "frames" / "000030.png"))
    assert blend.shape == source.shape == (375, 1242, 3)
    # Below the text and away from the boxes the picture is half render, half video.
    from popup_exporters.mujoco import render_frames

    render = render_frames(kitti_export / "mujoco", [30])[30][:, :, ::-1].astype(float)
    patch = np.s_[300:370, 900:1200]
    np.testing.assert_allclose(blend[patch], 0.5 * render[patch] + 0.5 * source[patch], atol=1.5)
    rows = (tmp_path / "verify" / "discrepancy.csv").read_text().splitlines()
    assert len(rows) == 1 + len(ALL) * 93
    per_frame = (tmp_path / "verify" / "per_frame.csv").read_text().splitlines()
    assert per_frame[0] == "frame," + ",".join(sorted(ALL)) and len(per_frame) == 32
    assert (tmp_path / "verify" / "birdseye.png").stat().st_size > 10_000


CRASH = SAMPLE.parent / "synthetic-crash"


@pytest.mark.skipif(not (CRASH / "scene.json").exists(), reason="scenes/synthetic-crash is not in this checkout")
def test_clean_synthetic_crash_export_verifies_under_one_pixel(tmp_path):
    export_scene(CRASH / "scene.json", tmp_path / "export", ALL)
    v, scene, _ = verify_export(tmp_path / "export", progress=False)
    assert v.ok
    n = int(scene.frames[-1]) + 1
    assert v.frames == tuple(range(n))
    for c in v.checks:
        assert c.error is None and not c.missing, c.name
        assert len(c.rows) == 2 * n, c.name  # both cars in view in every frame
        assert c.worst.max_px < 1.0, (c.name, c.worst)


def test_scene_is_checked_against_its_tracks(tmp_path):
    """A level static camera: boxes standing on its ground reproject onto the tracks' to well under a pixel;
    boxes the tracks put off the ground are stood on the road by the scene, and the check reports by how much."""
    truth = load_tracks(SAMPLE / "truth.json", family="popup.truth")
    on_ground = truth._replace(format="popup.tracks/1", tracks=tuple(
        t._replace(states=np.column_stack([t.states[:, :1], np.full(len(t.states), 1.65), t.states[:, 2:]]))
        for t in truth.tracks))
    for name, tracks, worst in (("ground", on_ground, (0.0, 0.01)), ("off", truth._replace(format="popup.tracks/1"),
                                                                      (1.0, np.inf))):
        folder = tmp_path / name
        folder.mkdir()
        save_tracks(tracks, folder / "tracks.json")
        scene = build_scene(load_tracks(folder / "tracks.json"), camera_height=1.65, pitch=0.0, roll=0.0,
                            tracks_path=folder / "tracks.json")
        v, _, _ = verify_export(_export(folder, scene, ["kitti"]), progress=False)
        assert v.ok  # the scene-against-tracks check is reported, never failed
        assert len(v.scene_check.rows) == 3 * 31
        assert worst[0] <= v.scene_check.worst.max_px < worst[1], name


def test_sumo_with_the_yaw_sign_flipped_is_caught(tmp_path, monkeypatch):
    import popup_exporters.sumo as sumo

    monkeypatch.setattr(sumo, "sumo_angle", lambda yaw: np.mod(90.0 + np.degrees(yaw), 360.0))
    export = _export(tmp_path, crossing_scene(), ["sumo", "usd"])
    monkeypatch.undo()
    v, _, _ = verify_export(export, progress=False)
    assert not v.ok
    checks = _checks(v)
    assert not checks["usd"].failures(v.threshold_px)
    car1 = [r.max_px for r in checks["sumo"].rows if r.actor == "car-1"]
    car2 = [r.max_px for r in checks["sumo"].rows if r.actor == "car-2"]
    assert max(car1) < 0.1  # heading along +x: yaw 0 is its own mirror image
    assert min(car2) > 20.0  # heading along +y: turned end for end
    failures = checks["sumo"].failures(v.threshold_px)
    assert failures and all(f.startswith("FAIL sumo: car-2 frame ") for f in failures)
    assert main(["verify", str(export), "--out", str(tmp_path / "v")]) == 1


def test_sumo_with_the_front_bumper_forgotten_is_caught(tmp_path, monkeypatch):
    import popup_exporters.sumo as sumo

    monkeypatch.setattr(sumo, "_front", lambda actor: actor.pose[:, :2].copy())
    export = _export(tmp_path, crossing_scene(), ["sumo"])
    monkeypatch.undo()
    v, _, _ = verify_export(export, progress=False)
    sumo_check = _checks(v)["sumo"]
    assert not v.ok
    assert {r.actor for r in sumo_check.rows if r.max_px > 10.0} == {"car-1", "car-2"}
    assert any(line.startswith("FAIL sumo: car-1 frame") for line in v.summary())


def test_usd_camera_aperture_offset_with_the_wrong_sign_is_caught(tmp_path):
    from pxr import Usd, UsdGeom

    scene = crossing_scene()
    export = _export(tmp_path, scene, ["usd", "mujoco"])
    stage = Usd.Stage.Open(str(export / "usd" / "scene.usda"))
    offset = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).GetHorizontalApertureOffsetAttr()
    offset.Set(-offset.Get())
    stage.GetRootLayer().Save()
    v, _, _ = verify_export(export, progress=False)
    checks = _checks(v)
    assert not checks["mujoco"].failures(v.threshold_px)
    # Every corner moves sideways by twice the principal point's offset from the centre.
    shift = 2 * (scene.camera.camera.width / 2 - scene.camera.camera.cx)
    np.testing.assert_allclose([r.max_px for r in checks["usd"].rows], shift, atol=0.05)
    np.testing.assert_allclose([r.mean_px for r in checks["usd"].rows], shift, atol=0.05)
    assert checks["usd"].failures(v.threshold_px)[0].startswith("FAIL usd: car-1 frame 0 ")


def test_mujoco_trajectories_with_the_yaw_sign_flipped_are_caught(tmp_path):
    export = _export(tmp_path, crossing_scene(), ["mujoco"])
    path = export / "mujoco" / "trajectories.npz"
    with np.load(path) as npz:
        traj = {k: npz[k] for k in npz.files}
    assert list(traj["bodies"][1:]) == ["car-1", "car-2"]  # body 0 is the camera rig
    traj["mocap_quat"][1:, :, 3] *= -1.0  # (w, 0, 0, sin(yaw/2)) -> the mirror yaw
    np.savez(path, **traj)
    v, _, _ = verify_export(export, progress=False)
    failing = {line.split(":")[1].split()[0] for line in _checks(v)["mujoco"].failures(v.threshold_px)}
    assert failing == {"car-2"}


def test_an_unreadable_export_fails_its_check_and_the_others_still_run(tmp_path):
    export = _export(tmp_path, crossing_scene(), ["openscenario", "highway"])
    (export / "openscenario" / "scene.xosc").write_text("<OpenSCENARIO>")
    v, _, _ = verify_export(export, progress=False)
    checks = _checks(v)
    assert checks["openscenario"].error is not None
    assert checks["openscenario"].failures(v.threshold_px)[0].startswith("FAIL openscenario: read-back failed")
    assert not checks["highway"].failures(v.threshold_px)
    assert not v.ok


def test_bad_input_is_one_clear_error(tmp_path, kitti_export):
    with pytest.raises(InputError, match="export folder not found"):
        verify_export(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    save_scene(crossing_scene(), tmp_path / "empty" / "scene.json")
    with pytest.raises(InputError, match="no exporter folders"):
        verify_export(tmp_path / "empty")
    (tmp_path / "empty" / "x").mkdir()
    write_json(tmp_path / "empty" / "x" / MARKER, {"exporter": "esmini"})
    with pytest.raises(InputError, match=r"popup_export.json: exporter: .*'esmini'"):
        verify_export(tmp_path / "empty")
    with pytest.raises(InputError, match="--threshold"):
        verify_export(kitti_export, threshold_px=0.0)
    (tmp_path / "taken").mkdir()
    assert main(["verify", str(kitti_export), "--out", str(tmp_path / "taken")]) == 2
    assert list((tmp_path / "taken").iterdir()) == []
    assert main(["verify", str(tmp_path / "nowhere"), "--out", str(tmp_path / "v")]) == 2
    assert not (tmp_path / "v").exists()


def test_a_vehicle_a_player_keeps_after_its_track_ends_fails_verify():
    """Issue 12: a read-back with a car where the scene has it absent (esmini's 'keeps driving') is a failure."""
    from exporter_scenes import partial_scene

    from popup.scene import ActorPoses
    from popup.verify import ExporterCheck, absent_in_scene

    scene = partial_scene()
    late = next(a for a in scene.actors if not a.present.all())
    poses = {a.id: ActorPoses(scene.times[a.present], a.pose[a.present]) for a in scene.actors}
    assert absent_in_scene(scene, poses) == ()
    kept = dict(poses, **{late.id: ActorPoses(scene.times, np.nan_to_num(late.pose))})  # never leaves, never enters
    extra = absent_in_scene(scene, kept)
    assert {a for a, _ in extra} == {late.id} and len(extra) == int((~late.present).sum())
    fails = ExporterCheck("player", (), (), None, 0.0, None, extra).failures(2.0)
    assert len(fails) == 1 and late.id in fails[0] and "absent" in fails[0]


def test_the_render_is_warped_onto_frames_seen_through_a_lens():
    """verify's blend under a lens: a point the pinhole render draws at p lands where the lens images p."""
    from popup.annotations import load_annotations
    from popup.geometry import Camera
    from popup.lens import Distortion, distort_points
    from popup.verify import _lens_warp

    cam = Camera(1000.0, 640.0, 360.0, 1280, 720)
    lens = Distortion("opencv", (-0.3, 0.08, 0.001, -0.0005, 0.0))
    ann = load_annotations(Path(__file__).resolve().parents[1] / "scenes" / "synthetic-crash" / "annotations.json")
    ann = ann._replace(camera=ann.camera._replace(distortion=lens))
    map_x, map_y = _lens_warp(cam, ann)
    for u, v in ((100, 80), (1180, 650), (640, 360), (900, 200)):
        render = np.zeros((cam.height, cam.width), np.float32)
        cv2.circle(render, (u, v), 3, 1.0, -1)
        warped = cv2.remap(render, map_x, map_y, cv2.INTER_LINEAR)
        ys, xs = np.nonzero(warped > 0.5)
        got = np.array([xs.mean(), ys.mean()]) + 0.5  # Popup's pixel centres are at +0.5
        want = distort_points(np.array([u + 0.5, v + 0.5]), cam, lens)
        assert np.linalg.norm(got - want) < 1.0, (u, v, got, want)

"""The three estimators recover real KITTI boxes from zero-noise lines; missing entries; seeds; output files.

Tolerances: with exact lines and a known focal length every method's optimum is
the true box, so the baseline (a local optimiser) must land within 3 cm and
0.2 deg.  The particle filters are limited by their clouds and by the width of
their likelihoods: pf assumes 8-px endpoint noise on a car ~100 px long, so
its posterior spans a few per cent of the 13-19 m depth; we ask for the median
within 0.6 m and every frame within 12% of its depth (measured over seeds 0-3
with these particle counts: medians 0.1-0.3 m with f known, 0.2-1.0 m with f
estimated; worst frame 8% of depth).
"""

import json

import numpy as np
import pytest
from conftest import perfect_annotations, position_errors

from popup.annotations import load_annotations, save_annotations
from popup.cli import main
from popup.estimators.paper_pf import PaperPFConfig, window_frames
from popup.estimators.pf import PFConfig
from popup.estimators.reconstruct import Reconstruction, reconstruct
from popup.filtering import FilterReport
from popup.geometry import Camera, orientation_error
from popup.tracks import ESTIMATED, GIVEN, CameraGround, Tracks, TracksPosterior

FAST_PF = PFConfig(particles=4000, search_particles=3000, ground_particles=1000, fine_particles=1000)


def _drop_entry(ann, frame_pos, entry):
    frame = ann.video.frames[frame_pos].index
    return ann._replace(submissions=tuple(
        s._replace(lines=tuple(ln for ln in s.lines if ln.entry != entry)) if s.frame == frame else s
        for s in ann.submissions))


def test_baseline_recovers_kitti_boxes_to_centimetres(clip_0000):
    ann = perfect_annotations(clip_0000, workers=2, f_known=True)  # one set per frame: every line on its edge
    tracks = reconstruct(ann, "baseline", progress=False).tracks
    est, truth = tracks.tracks[0], clip_0000.truth.tracks[0]
    assert all(s == "ok" for s in est.status)
    assert np.max(position_errors(est, truth)) < 0.03
    assert np.degrees(np.max(orientation_error(truth.states[:, 3], est.states[:, 3]))) < 0.2


def test_baseline_estimates_the_focal_length_from_exact_lines(clip_0000):
    ann = perfect_annotations(clip_0000, workers=2)
    tracks = reconstruct(ann, "baseline", progress=False).tracks
    err = position_errors(tracks.tracks[0], clip_0000.truth.tracks[0])
    assert tracks.camera.f == pytest.approx(721.54, rel=0.02)
    assert np.median(err) < 0.1


def test_pf_with_a_known_focal_length(clip_0000):
    ann = perfect_annotations(clip_0000, workers=10, f_known=True)
    est = reconstruct(ann, "pf", progress=False, options=FAST_PF).tracks.tracks[0]
    truth = clip_0000.truth.tracks[0]
    err = position_errors(est, truth)
    assert np.median(err) < 0.6 and np.all(err < 0.12 * truth.states[:, 2])
    assert np.degrees(np.median(orientation_error(truth.states[:, 3], est.states[:, 3]))) < 3.0
    assert np.all(est.std[:, :3] > 0)


def test_pf_with_an_unknown_focal_length_stays_within_a_few_percent_of_depth(clip_0000):
    ann = perfect_annotations(clip_0000, workers=10)
    # The ground search's filters at their full size: f moves with the attitude's evidence.
    options = FAST_PF._replace(ground_particles=5000, fine_particles=5000)
    tracks = reconstruct(ann, "pf", progress=False, options=options).tracks
    truth = clip_0000.truth.tracks[0]
    err = position_errors(tracks.tracks[0], truth)
    # One car 13-19 m away barely pins f even with exact lines (773 px for 721.5, std 144 px); a box of known
    # size is then as much deeper as f is longer, and no further right or down.
    assert np.all(err < 0.12 * truth.states[:, 2])
    assert tracks.camera.f == pytest.approx(721.54, rel=0.1)
    assert abs(tracks.camera.f - 721.54) < 2 * tracks.posterior.f_std
    depth_ratio = np.median(tracks.tracks[0].states[:, 2] / truth.states[:, 2])
    assert depth_ratio == pytest.approx(tracks.camera.f / 721.54, abs=0.02)  # measured 1.079 against 1.072
    assert np.median(np.abs(tracks.tracks[0].states[:, 0] - truth.states[:, 0])) < 0.2  # x does not follow f


def test_missing_entries_leave_the_baseline_underdetermined_but_not_the_filters(clip_0000):
    ann = perfect_annotations(clip_0000, workers=2, f_known=True)
    ann = _drop_entry(_drop_entry(ann, 3, 2), 6, 1)  # no height in frame 3, no width in frame 6
    truth = clip_0000.truth.tracks[0]
    base = reconstruct(ann, "baseline", progress=False).tracks.tracks[0]
    assert base.status[3] == base.status[6] == "underdetermined" and np.isnan(base.states[3]).all()
    assert sum(s == "ok" for s in base.status) == len(base.status) - 2
    w1 = reconstruct(ann, "paper-pf", window=1, particles=3000, progress=False).tracks.tracks[0]
    assert w1.status[3] == "underdetermined"
    pf = reconstruct(ann, "pf", progress=False, options=FAST_PF).tracks.tracks[0]
    w3 = reconstruct(ann, "paper-pf", window=3, progress=False).tracks.tracks[0]
    # One set per frame (three lines) is weak evidence: ask for 12% of the depth (pf) and 20% (paper-pf).
    for est, tol in ((pf, 0.12), (w3, 0.2)):
        assert est.status[3] == est.status[6] == "ok"
        err = position_errors(est, truth) / truth.states[:, 2]
        assert err[3] < tol and err[6] < tol, (est, err)


def test_windows_are_centred_and_end_on_their_frame():
    assert window_frames(4, 10, 3) == [3, 5, 4]
    assert window_frames(0, 10, 3) == [2, 1, 0]
    assert window_frames(9, 10, 5) == [5, 6, 7, 8, 9]
    assert window_frames(5, 10, 10)[-1] == 5 and len(window_frames(5, 10, 10)) == 10
    assert window_frames(2, 10, 1) == [2]


def test_seeds_make_results_reproducible(clip_0000):
    ann = perfect_annotations(clip_0000, workers=10)
    cfg = PaperPFConfig(particles=2000, window=3)
    a = reconstruct(ann, "paper-pf", seed=1, progress=False, options=cfg).tracks
    b = reconstruct(ann, "paper-pf", seed=1, progress=False, options=cfg).tracks
    c = reconstruct(ann, "paper-pf", seed=2, progress=False, options=cfg).tracks
    np.testing.assert_array_equal(a.tracks[0].states, b.tracks[0].states)
    assert not np.array_equal(a.tracks[0].states, c.tracks[0].states)
    p1 = reconstruct(ann, "pf", seed=4, progress=False, options=FAST_PF).tracks
    p2 = reconstruct(ann, "pf", seed=4, progress=False, options=FAST_PF).tracks
    np.testing.assert_array_equal(p1.tracks[0].states, p2.tracks[0].states)


def test_several_targets_share_one_camera(clip_0000):
    ann = perfect_annotations(clip_0000, workers=10)
    twin = ann.targets[0]._replace(id="twin")
    subs = ann.submissions + tuple(s._replace(target="twin") for s in ann.submissions)
    both = ann._replace(targets=ann.targets + (twin,), submissions=subs)
    tracks = reconstruct(both, "pf", progress=False, options=FAST_PF).tracks
    assert [t.target for t in tracks.tracks] == [ann.targets[0].id, "twin"]
    for t in tracks.tracks:
        np.testing.assert_allclose(t.states[:, 4], tracks.camera.f)


def test_cli_writes_tracks_and_filtering_in_the_published_format(tmp_path, clip_0000, capsys):
    ann = perfect_annotations(clip_0000, workers=10)
    path = tmp_path / "annotations.json"
    save_annotations(ann, path)
    assert load_annotations(path).video == ann.video
    out = tmp_path / "out"
    code = main(["reconstruct", str(path), "--method", "paper-pf", "--window", "3", "--particles", "2000",
                 "--seed", "0", "--out", str(out), "--quiet"])
    assert code == 0
    doc = json.loads((out / "tracks.json").read_text())
    assert doc["format"] == "popup.tracks/1" and doc["method"] == "paper-pf"
    assert doc["params"]["particles"] == 2000 and doc["params"]["window"] == 3 and doc["params"]["seed"] == 0
    assert set(doc["camera"]) == {"f", "cx", "cy", "image_size"}
    state = doc["tracks"][0]["states"][0]
    assert set(state) == {"frame", "time", "status", "x", "y", "z", "yaw", "f", "std", "lines_used"}
    assert set(state["std"]) == {"x", "y", "z", "yaw", "f"}
    assert len(doc["tracks"][0]["states"]) == len(ann.video.frames)
    filtering = json.loads((out / "filtering.json").read_text())
    assert filtering["counts"]["sets"] == len(ann.submissions)
    assert "wrote" in capsys.readouterr().out


def test_a_target_that_leaves_is_unobserved_after_it_left_and_absent_from_the_scene(clip_0000):
    """Issue 11: no lines -> no 'ok'; outside the observed span no pose at all; the scene drops the car there."""
    from popup.scene_builder import build_scene

    ann = perfect_annotations(clip_0000, workers=2, f_known=True)
    frames = [fr.index for fr in ann.video.frames]
    gone, hidden = set(frames[-3:]), frames[4]  # left the picture for the last three frames; hidden in the fifth
    ann = ann._replace(submissions=tuple(s for s in ann.submissions if s.frame not in gone | {hidden}))
    for method in ("pf", "baseline"):
        result = reconstruct(ann, method, particles=3000 if method == "pf" else None, progress=False)
        track = result.tracks.tracks[0]
        status = dict(zip(track.frames.tolist(), track.status))
        assert all(status[f] == "unobserved" for f in gone), (method, status)
        assert all(np.isnan(track.states[i]).all() for i, f in enumerate(track.frames) if f in gone)
        assert status[hidden] == ("predicted" if method == "pf" else "underdetermined"), method
        assert all(status[f] == "ok" for f in frames[:4] + frames[5:-3])
        assert all(track.lines_used[i] > 0 for i, s in enumerate(track.status) if s == "ok")
    scene = build_scene(result.tracks, camera_height=1.65, pitch=0.0, roll=0.0)
    last_seen = ann.video.frames[-4].time
    car = scene.actors[0]
    assert not car.present[scene.times > last_seen + 1e-6].any() and car.present[scene.times <= last_seen].all()


def test_lines_through_a_known_lens_are_undistorted_before_estimation(clip_0000):
    """Issue 10: perfect lines drawn on the distorted image reconstruct as well as on the pinhole image."""
    from popup.geometry import Camera
    from popup.lens import Distortion, distort_points

    ann = perfect_annotations(clip_0000, workers=2, f_known=True)
    cam = Camera(ann.camera.f, ann.camera.cx, ann.camera.cy, *ann.video.image_size)
    lens = Distortion("opencv", (-0.28, 0.09, 0.0005, -0.0004, 0.0))
    subs = tuple(s._replace(lines=tuple(ln._replace(points=distort_points(ln.points, cam, lens)) for ln in s.lines))
                 for s in ann.submissions)
    moved = max(np.abs(a.points - b.points).max() for s, d in zip(ann.submissions, subs)
                for a, b in zip(s.lines, d.lines))
    assert moved > 5.0  # the lens moves the lines by several pixels: ignoring it would cost accuracy
    plain = reconstruct(ann, "baseline", progress=False).tracks.tracks[0]
    bent = ann._replace(submissions=subs, camera=ann.camera._replace(distortion=lens))
    fixed = reconstruct(bent, "baseline", progress=False).tracks.tracks[0]
    ignored = reconstruct(bent._replace(camera=bent.camera._replace(distortion=None)), "baseline",
                          progress=False).tracks.tracks[0]
    truth = clip_0000.truth.tracks[0]
    assert np.nanmax(position_errors(fixed, truth)) < 0.05 and np.nanmax(position_errors(plain, truth)) < 0.05
    assert np.nanmedian(position_errors(ignored, truth)) > 2 * np.nanmedian(position_errors(fixed, truth))


def test_reconstruct_takes_the_camera_from_a_file_and_flags(tmp_path, clip_0000, capsys):
    ann = perfect_annotations(clip_0000, workers=2)
    f = tmp_path / "ann.json"
    save_annotations(ann, f)
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"format": "popup.camera/1", "f": 721.5377, "fx": 721.5377, "fy": 721.5377,
                               "cx": 609.5593, "cy": 172.854, "image_size": [1242, 375], "distortion": None,
                               "rms_px": 0.2, "images_used": 20}))
    out = tmp_path / "out"
    assert main(["reconstruct", str(f), "--method", "baseline", "--camera", str(cam), "--cx", "600",
                 "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "tracks.json").read_text())
    assert doc["camera"]["f"] == pytest.approx(721.5377) and doc["camera"]["cx"] == 600.0
    assert doc["camera"]["cy"] == pytest.approx(172.854)
    capsys.readouterr()
    assert main(["reconstruct", str(f), "--f", "-3", "--out", str(tmp_path / "o2"), "--quiet"]) == 2
    assert "--f" in capsys.readouterr().err
    cam.write_text(json.dumps({"format": "popup.tracks/1"}))
    assert main(["reconstruct", str(f), "--camera", str(cam), "--out", str(tmp_path / "o3"), "--quiet"]) == 2
    assert "not a camera file" in capsys.readouterr().err


@pytest.mark.parametrize(("f_std", "hint"), [(130.6, True), (20.0, False)])
def test_the_summary_says_when_the_lines_barely_pin_the_focal_length(f_std, hint):
    # kitti-0001's crowd pins f to 700.8 +- 130.6 px, against 144 px knowing nothing: the user is told.
    camera = Camera(700.8, 621.0, 187.5, 1242, 375)
    tracks = Tracks("pf", {}, camera, (), posterior=TracksPosterior(700.8, f_std, {}))
    report = FilterReport(0, 0, 0, 0, 0, (), ())
    lines = Reconstruction(tracks, report).summary()
    assert f"focal length: 700.8 +- {f_std:.1f} px" in lines
    assert any("barely pin it" in line and "--f or --camera" in line for line in lines) == hint


@pytest.mark.parametrize(("attitude", "f_std", "hint"), [(ESTIMATED, 96.0, True), (GIVEN, 96.0, False),
                                                         (ESTIMATED, 0.0, False)])
def test_the_summary_says_when_f_and_the_pitch_trade_along_the_horizon(attitude, f_std, hint):
    # A pole's lines, f unknown: f and the pitch were searched together, and only their horizon is pinned.
    camera = Camera(640.0, 621.0, 500.0, 1242, 1000)
    ground = CameraGround(np.radians(35.0), np.radians(4.1), 0.0, np.radians(1.0), 6.2, 0.3, attitude)
    tracks = Tracks("pf", {}, camera, (), posterior=TracksPosterior(640.0, f_std, {}), ground=ground)
    lines = Reconstruction(tracks, FilterReport(0, 0, 0, 0, 0, (), ())).summary()
    said = [line for line in lines if "hardly tell them apart" in line]
    assert bool(said) == hint
    if hint:
        assert "(here 448 px above the principal point's)" in said[0] and "--f or --camera" in said[0]

"""The crowd simulator: protocol, zero-noise exactness, no truth leaks, seeded noise."""

from __future__ import annotations

import json

import numpy as np
import pytest

from popup.annotations import annotations_to_json, parse_annotations
from popup.geometry import EDGES, Camera, Dimensions, project_cuboid
from popup.study.crowd import CrowdModel, simulate_crowd
from popup.tracks import OK, Track, Tracks

CAMERA = Camera(f=721.5377, cx=609.5593, cy=172.854, width=1242, height=375)
SIZE = (1242, 375)
DIMS = Dimensions(4.2, 1.7, 1.5)


def _truth(n_frames: int = 10, z0: float = 25.0) -> Tracks:
    frames = np.arange(n_frames) * 5
    states = np.column_stack([np.full(n_frames, 2.0), np.full(n_frames, 1.7), z0 + 0.8 * np.arange(n_frames),
                              np.full(n_frames, -1.2), np.full(n_frames, CAMERA.f)])
    track = Track("car-1", DIMS, frames, frames / 10.0, states, np.full_like(states, np.nan),
                  (OK,) * n_frames, np.zeros(n_frames, dtype=np.int64))
    return Tracks("truth", {}, CAMERA, (track,), format="popup.truth/1")


def _roundtrip(ann):
    return parse_annotations(json.loads(json.dumps(annotations_to_json(ann))))


def test_protocol_ten_workers_every_other_frame_five_sets_per_frame():
    ann = simulate_crowd(_truth(), SIZE, model=CrowdModel.paper(), seed=1)
    per_frame = {fr.index: {s.worker for s in ann.submissions if s.frame == fr.index} for fr in ann.video.frames}
    assert all(len(w) == 5 for w in per_frame.values())
    per_worker = {}
    for s in ann.submissions:
        per_worker.setdefault(s.worker, set()).add(s.frame)
    assert len(per_worker) == 10 and all(len(f) == 5 for f in per_worker.values())
    assert [fr.time for fr in ann.video.frames] == pytest.approx(np.arange(10) * 0.5)


def test_perfect_lines_lie_exactly_on_projected_edges_and_no_truth_leaks():
    truth = _truth()
    ann = _roundtrip(simulate_crowd(truth, SIZE, model=CrowdModel.perfect(), seed=0))
    assert ann.camera.f is None
    doc = json.dumps(annotations_to_json(ann))
    assert "yaw" not in doc and "721.5" not in doc and '"z"' not in doc
    track = truth.tracks[0]
    for s in ann.submissions:
        i = int(np.flatnonzero(track.frames == s.frame)[0])
        corners = project_cuboid(*track.states[i, :4], DIMS, CAMERA.f, CAMERA.cx, CAMERA.cy)
        assert not s.skips
        assert sorted(ln.entry for ln in s.lines) == [0, 1, 2]
        for ln in s.lines:
            edges = corners[EDGES[ln.entry]]  # (4, 2, 2)
            d = np.abs(edges - ln.points).max(axis=(1, 2))
            assert d.min() < 1e-3  # rounded to 1e-3 px in the file
        box = np.concatenate([corners.min(0), corners.max(0)])
        np.testing.assert_allclose(s.crop, box, atol=1e-3)


def test_perfect_drops_edges_outside_the_image():
    truth = _truth()
    # frame 0 runs off the left edge
    shifted = truth.tracks[0]._replace(states=truth.tracks[0].states + [[-23.5, 0, 0, 0, 0]])
    ann = simulate_crowd(truth._replace(tracks=(shifted,)), SIZE, model=CrowdModel.perfect(), seed=0)
    ann = _roundtrip(ann)  # the loader accepts it: no point outside the image
    assert all(np.all(ln.points >= 0) for s in ann.submissions for ln in s.lines)
    first = [s for s in ann.submissions if s.frame == 0]
    assert all(s.crop[0] == 0.0 for s in first)
    assert all(len(s.lines) + len(s.skips) >= 3 for s in ann.submissions)
    # Every line lies on an edge whose two ends are inside the image (so exactly on it), and each
    # entry is either drawn or, when no edge of it is inside, reported as "I cannot draw".
    track = shifted
    for sub in ann.submissions:
        i = int(np.flatnonzero(track.frames == sub.frame)[0])
        corners = project_cuboid(*track.states[i, :4], DIMS, CAMERA.f, CAMERA.cx, CAMERA.cy)
        for ln in sub.lines:
            edges = corners[EDGES[ln.entry]]
            inside = np.all((edges >= 0) & (edges <= SIZE), axis=(1, 2))
            assert np.abs(edges[inside] - ln.points).max(axis=(1, 2)).min() < 1e-3
        assert {ln.entry for ln in sub.lines} | {sk.entry for sk in sub.skips} == {0, 1, 2}
    assert any(sub.skips for sub in first)  # the truncated frame loses an entry


def test_realistic_model_is_seeded_and_noisy():
    truth = _truth()
    a = annotations_to_json(simulate_crowd(truth, SIZE, model=CrowdModel.paper(), seed=3))
    b = annotations_to_json(simulate_crowd(truth, SIZE, model=CrowdModel.paper(), seed=3))
    c = annotations_to_json(simulate_crowd(truth, SIZE, model=CrowdModel.paper(), seed=4))
    assert a == b and a != c
    ann = _roundtrip(simulate_crowd(truth, SIZE, model=CrowdModel.paper(), seed=3))
    track = truth.tracks[0]
    err = []
    for s in ann.submissions:
        i = int(np.flatnonzero(track.frames == s.frame)[0])
        corners = project_cuboid(*track.states[i, :4], DIMS, CAMERA.f, CAMERA.cx, CAMERA.cy)
        for ln in s.lines:
            err.append(np.abs(corners[EDGES[ln.entry]] - ln.points).max(axis=(1, 2)).min())
    err = np.array(err)
    assert 0.5 < np.median(err) < 10.0  # noisy, but on the right vehicle
    assert np.max(err) > 20.0  # heavy tail / gross mistakes exist


def test_forced_self_filter_fraction():
    truth = _truth()
    ann = simulate_crowd(truth, SIZE, model=CrowdModel(self_filter=0.3), seed=0)
    skipped = sum(len(s.skips) for s in ann.submissions)
    assert skipped == pytest.approx(0.3 * 3 * len(ann.submissions), abs=1)


def test_sample_scene_command_needs_kitti_for_kitti_0001(tmp_path, capsys):
    from popup.cli import main

    assert main(["sample-scene", "kitti-0001", "--out", str(tmp_path / "k")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--kitti" in err[0] and not (tmp_path / "k").exists()


def test_through_a_lens_the_crowd_draws_on_the_distorted_image():
    """Zero-noise lines through a lens are the pinhole lines distorted: undistorting them gives the
    pinhole crowd's lines back (to the file's 1e-3 px), and the annotations say the lens with the true f."""
    from popup.annotations import undistorted
    from popup.lens import max_displacement_px
    from popup.study.clips import BARREL_LENS

    truth = _truth()
    track = truth.tracks[0]
    states = track.states.copy()
    states[:, 0] = -8.0  # a car parked at the left edge of the image, 25-32 m ahead, where the lens bends most
    truth = truth._replace(tracks=(track._replace(states=states),))
    plain = simulate_crowd(truth, SIZE, model=CrowdModel.perfect(), seed=3)
    seen = simulate_crowd(truth, SIZE, model=CrowdModel.perfect(), seed=3, lens=BARREL_LENS)
    assert seen.camera.distortion == BARREL_LENS and seen.camera.f == CAMERA.f
    assert max_displacement_px(CAMERA, BARREL_LENS) > 200
    a = np.array([ln.points for s in plain.submissions for ln in s.lines])
    b = np.array([ln.points for s in seen.submissions for ln in s.lines])
    back = np.array([ln.points for s in undistorted(_roundtrip(seen)).submissions for ln in s.lines])
    assert a.shape == b.shape and np.abs(a - b).max() > 5.0
    np.testing.assert_allclose(back, a, atol=1e-3)

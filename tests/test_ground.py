"""pf's shared ground: the camera's pitch and roll over the road, estimated from every target's lines."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from popup.errors import InputError
from popup.estimators.engine import kernels
from popup.estimators.observations import frame_lines
from popup.estimators.pf import (
    PFConfig,
    estimate_video,
    filter_runs,
    ground_search,
    height_std_over_attitude,
    robust_log_evidence,
)
from popup.filtering import filter_outliers
from popup.geometry import Camera, Dimensions, camera_from_ground_rotation, orientation_error
from popup.study.crowd import CrowdModel, simulate_crowd
from popup.tracks import OK, Track, Tracks

DIMS = Dimensions(4.2, 1.7, 1.5)
CAM = Camera(721.5377, 621.0, 500.0, 1242, 1000)
FAST = PFConfig(particles=3000, search_particles=3000, ground_particles=3000, fine_particles=3000, focal_draws=500)


def _cars(pitch: float, height: float) -> Tracks:
    """Two cars on the road under a camera ``height`` [m] up and pitched ``pitch`` [rad], 2 fps."""
    rot = camera_from_ground_rotation(pitch, 0.0)
    t = np.arange(8) / 2.0
    tracks = []
    for name, start, speed, depth, yaw in (("a", -6.0, 4.0, 14.0, 0.05), ("b", 5.0, -3.0, 22.0, np.pi - 0.1)):
        ground = np.stack([start + speed * t, np.full(len(t), height), depth + 0.3 * t], axis=1)
        states = np.column_stack([ground @ rot.T, np.full(len(t), yaw), np.full(len(t), CAM.f)])
        tracks.append(Track(name, DIMS, np.arange(len(t), dtype=np.int64) * 5, t, states,
                            np.full_like(states, np.nan), (OK,) * len(t), np.zeros(len(t), dtype=np.int64)))
    return Tracks("synthetic", {}, CAM, tuple(tracks), format="popup.truth/1")


def _observations(truth: Tracks, pitch: float, seed: int):
    ann = simulate_crowd(truth, (CAM.width, CAM.height), model=CrowdModel.paper(), seed=seed,
                         attitude=(pitch, 0.0), fps=10.0)
    clean, _ = filter_outliers(ann)
    return [(frame_lines(clean, t.id), t.dimensions) for t in clean.targets]


def _errors(video, truth: Tracks) -> tuple[float, float]:
    pos = np.concatenate([np.linalg.norm(e.states[:, :3] - t.states[:, :3], axis=1)
                          for e, t in zip(video.targets, truth.tracks)])
    ori = np.concatenate([orientation_error(t.states[:, 3], e.states[:, 3])
                          for e, t in zip(video.targets, truth.tracks)])
    return float(np.median(pos)), float(np.degrees(np.median(ori)))


@pytest.mark.slow
@pytest.mark.parametrize("pitch_deg", [0.0, 25.0])
def test_the_ground_is_found_and_keeps_boxes_upright(pitch_deg):
    pitch = np.radians(pitch_deg)
    truth = _cars(pitch, 6.0 if pitch_deg else 1.65)
    obs = _observations(truth, pitch, seed=4)
    k = kernels()
    done: list[int] = []
    video = estimate_video(obs, CAM.f, CAM.cx, CAM.cy, FAST, 0, k, progress=done.append)
    cam = video.camera.ground
    assert cam is not None and cam.attitude == ("level" if pitch_deg == 0 else "estimated"), cam
    # The progress bar reaches its total exactly: every attitude's filters (with level's and the attitude
    # found's fresh ones), each target, and their height tie.
    assert sum(done) == filter_runs(FAST, len(obs), len(obs), CAM.f) == 2 * (
        len(FAST.pitch_grid_deg) + 2 + len(FAST.roll_grid_deg) + 2 * FAST.level_confirmations) + 2 + 2
    # Measured (level / 25 deg): pitch 1.1 / 2.5 deg off, roll 0.7 / 2.6 deg, height 0.4 / 0.9 m off (two
    # cars, 8 frames of the paper's crowd: the pitch's log-likelihood is flat to a few nats over +-2 deg; a
    # perfect crowd's peaks at the truth); position 0.31 / 0.39 m, orientation 3.0 / 5.0 deg; at 25 deg
    # without the shared ground 0.54 m and 17.8 deg.
    assert abs(np.degrees(cam.pitch) - pitch_deg) < 3.5 and abs(np.degrees(cam.roll)) < 3.0, cam
    if pitch_deg:
        # The pitch's std is the parabola's with the search's own error (PFConfig.pitch_search_std_deg) added.
        assert np.radians(FAST.pitch_search_std_deg) <= cam.pitch_std < np.radians(5.0), np.degrees(cam.pitch_std)
        assert np.radians(FAST.roll_search_std_deg) <= cam.roll_std < np.radians(3.0), np.degrees(cam.roll_std)
    else:
        # Kept level: the tilt left is the road's (PFConfig.level_tilt_std_deg), and the height counts it.
        assert cam.pitch_std == cam.roll_std == pytest.approx(np.radians(FAST.level_tilt_std_deg))
        assert np.radians(FAST.level_tilt_std_deg) * 10.0 < cam.height_std < 1.0, cam.height_std
        assert abs(cam.height - 1.65) < 2.0 * cam.height_std
    assert cam.height == pytest.approx(6.0 if pitch_deg else 1.65, abs=1.2)
    if pitch_deg:
        # The pole's height counts its pitch's 4-deg std: about the cars' 15-25 m times 0.07 rad.
        assert np.radians(FAST.pitch_search_std_deg) * 10.0 < cam.height_std < 3.0, cam.height_std
        assert abs(cam.height - 6.0) < 2.0 * cam.height_std
    pos, ori = _errors(video, truth)
    assert pos < 0.6 and ori < 6.0, (pos, ori)
    if pitch_deg:
        # Without the shared ground every box leans by the pitch and the filter bends positions for it.
        level = estimate_video(obs, CAM.f, CAM.cx, CAM.cy, FAST._replace(shared_ground=False), 0, k)
        assert level.search is None and level.camera.ground is None and level.camera.attitude == (0.0, 0.0)
        pos_level, ori_level = _errors(level, truth)
        assert pos_level > 1.5 * pos or ori_level > 2 * ori, (pos, ori, pos_level, ori_level)


def test_a_known_attitude_and_height_are_used_not_searched():
    pitch = np.radians(25.0)
    truth = _cars(pitch, 6.0)
    obs = _observations(truth, pitch, seed=5)
    done: list[int] = []
    video = estimate_video(obs, CAM.f, CAM.cx, CAM.cy, FAST, 0, kernels(), pitch=pitch, roll=0.0, height=6.0,
                           progress=done.append)
    assert video.search is None
    assert done == [1, 1] and filter_runs(FAST, 2, 2, CAM.f, pitch, 0.0, 6.0) == 2  # no search, no tie
    cam = video.camera.ground
    assert cam is not None and cam.attitude == "given"
    assert (cam.pitch, cam.pitch_std, cam.roll, cam.height) == (pitch, 0.0, 0.0, 6.0)
    pos, ori = _errors(video, truth)
    assert pos < 0.5 and ori < 5.0, (pos, ori)
    for e in video.targets:
        assert np.all(np.abs(e.ground_y - 6.0) < 0.3)


def test_one_lost_frame_cannot_decide_the_attitude():
    # Two attitudes, seven frames: the first wins six frames by 10 nats, but in the seventh its filter lost
    # the target (-3000); capped at 50 nats below the other, that frame cannot outvote the six.
    terms = np.array([[-10.0] * 6 + [-3000.0], [-20.0] * 7])
    scores = robust_log_evidence(terms, cap=50.0)
    np.testing.assert_allclose(scores, [-60.0 - 70.0, -140.0])
    assert np.argmax(scores) == 0 and np.argmax(terms.sum(axis=1)) == 1


def test_the_level_cameras_fresh_filters_are_counted_only_where_level_is_judged():
    # Two targets, two fresh sets of filters for level and the attitude found: 8 more single-target runs.
    without = FAST._replace(level_confirmations=0)
    assert filter_runs(FAST, 2, 2, CAM.f) - filter_runs(without, 2, 2, CAM.f) == 2 * 2 * FAST.level_confirmations
    # A known roll (or pitch) leaves no level hypothesis to judge.
    assert filter_runs(FAST, 2, 2, CAM.f, roll=0.0) == filter_runs(without, 2, 2, CAM.f, roll=0.0)
    assert filter_runs(FAST, 2, 2, CAM.f, pitch=0.2) == filter_runs(without, 2, 2, CAM.f, pitch=0.2)


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_level_confirmations_must_be_a_count(value):
    with pytest.raises(InputError, match="level_confirmations"):
        PFConfig(level_confirmations=value).validate()


def test_the_reported_height_counts_the_attitudes_std():
    # Bottom centres on a ground 6 m below a 25-deg pole, 15-45 m ahead along it: a ground tilted by d
    # [rad] puts each d * its distance higher or lower, so the height's median moves by 30 m * d.
    pitch, roll = np.radians(25.0), 0.0
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-5, 5, 60), np.full(60, 6.0), np.linspace(15, 45, 60)])
    cam = ground @ camera_from_ground_rotation(pitch, roll).T
    cars = [SimpleNamespace(states=np.column_stack([part, np.zeros((20, 2))]), ok=np.ones(20, bool))
            for part in np.split(cam, 3)]
    four, one = np.radians(4.0), np.radians(1.0)
    std = height_std_over_attitude(cars, pitch, four, roll, one, 0.3)
    # The roll tilts them by their lateral offset, centred on 0, so the median hardly moves with it.
    assert std == pytest.approx(np.hypot(0.3, 30 * four), rel=0.03)  # 2.1 m
    # Nothing to add where the attitude is exact.
    assert height_std_over_attitude(cars, pitch, 0.0, roll, 0.0, 0.3) == pytest.approx(0.3)


@pytest.mark.parametrize("name", ["pitch_search_std_deg", "roll_search_std_deg", "level_tilt_std_deg"])
@pytest.mark.parametrize("value", [-1.0, 90.0])
def test_the_searchs_own_errors_are_angles(name, value):
    with pytest.raises(InputError, match=name):
        PFConfig(**{name: value}).validate()


@pytest.mark.slow
def test_a_level_camera_is_not_tilted_by_the_best_of_noisy_scores():
    # The level cars under the paper's crowd (seed 3), f unknown: the best of the search's 15 noisy scores
    # beats level by more than level_prior_nats and tilts the camera 2.5 deg; fresh filters keep it level.
    obs = _observations(_cars(0.0, 1.65), 0.0, seed=3)
    on_own_scores = ground_search(obs, CAM.cx, CAM.cy, FAST._replace(level_confirmations=0), 0, kernels())
    assert not on_own_scores.level and abs(np.degrees(on_own_scores.pitch)) > 1.0, on_own_scores.pitch
    judged = ground_search(obs, CAM.cx, CAM.cy, FAST, 0, kernels())
    assert judged.level and judged.pitch == judged.roll == 0.0

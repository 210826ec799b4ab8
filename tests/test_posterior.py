"""Joint posterior samples (popup.estimators.posterior) against the RTS smoother's exact answer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from popup.errors import InputError
from popup.estimators.pf import PFConfig, focal_std_over_pitch, transition
from popup.estimators.posterior import camera_draws, joint_samples, sample_trajectories, smoothed
from popup.geometry import Camera, Dimensions
from popup.tracks import (
    ESTIMATED,
    GIVEN,
    LEVEL,
    CameraGround,
    FilterSummary,
    Track,
    Tracks,
    TracksPosterior,
    parse_tracks,
    tracks_to_json,
)

CONFIG = PFConfig()
N = 2000


def kalman_summary(K: int = 12, seed: int = 3) -> FilterSummary:
    """A linear-Gaussian case: the CV model observed in position (0.5 m noise) by an exact Kalman
    filter; its filtered means and covariances are what the particle filter's summaries stand for."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(np.r_[0.0, rng.uniform(0.3, 0.7, K - 1)])
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    R = 0.25 * np.eye(3)
    m, P = np.array([2.0, 1.6, 30.0, 1.0, 0.0, -5.0]), np.diag([4.0, 0.5, 25.0, 9.0, 0.5, 25.0])
    truth = m.copy()
    means, covs = [], []
    for k in range(K):
        if k:
            F, Q = transition(times[k] - times[k - 1], CONFIG)
            truth = F @ truth + rng.multivariate_normal(np.zeros(6), Q)
            m, P = F @ m, F @ P @ F.T + Q
        if k != 5:  # one frame without lines: a pure prediction
            S = H @ P @ H.T + R
            G = P @ H.T @ np.linalg.inv(S)
            m = m + G @ (truth[:3] + rng.multivariate_normal(np.zeros(3), R) - H @ m)
            P = (np.eye(6) - G @ H) @ P
        means.append(m)
        covs.append(0.5 * (P + P.T))
    yaw = np.mod(0.3 + 0.05 * np.arange(K) + 0.1 * rng.standard_normal(K), np.pi)
    return FilterSummary(times, np.array(means), np.array(covs), yaw, np.full(K, 0.02))


def test_samples_have_the_smoothers_mean_and_covariance():
    s = kalman_summary()
    m, P, yaw_s, yv_s = smoothed(s, CONFIG)
    x, yaw = sample_trajectories(s, CONFIG, N, np.random.default_rng(0))
    sd = np.sqrt(np.diagonal(P, axis1=1, axis2=2))
    # Means within 3 standard errors (sd / sqrt(N)) of the exact smoothed mean, every state and frame.
    assert np.all(np.abs(x.mean(axis=0) - m) < 3 * sd / np.sqrt(N) + 1e-9)
    # Variances: a sample variance of N Gaussian draws has a relative std of sqrt(2 / (N - 1)) = 3.2 %;
    # 4 of those (13 %) bounds all 72 of them with room.  Correlations: their std is (1 - rho^2) / sqrt(N)
    # <= 2.2 %, so 0.09 is 4 of those.
    assert np.all(np.abs(x.var(axis=0) / sd**2 - 1) < 4 * np.sqrt(2 / (N - 1)))
    for k in range(len(s.times)):
        rho = np.corrcoef(x[:, k].T)
        exact = P[k] / np.outer(sd[k], sd[k])
        assert np.abs(rho - exact).max() < 0.09
    # Joint, not just marginal: the lag-one cross-covariance is the smoother's P_{k+1} J_k^T (as correlations,
    # same tolerance).
    d = (x - x.mean(axis=0)) / x.std(axis=0, ddof=1)
    for k in range(len(s.times) - 1):
        F, Q = transition(s.times[k + 1] - s.times[k], CONFIG)
        J = s.cov[k] @ F.T @ np.linalg.inv(F @ s.cov[k] @ F.T + Q)
        exact = P[k + 1] @ J.T / np.outer(sd[k + 1], sd[k])
        assert np.abs(d[:, k + 1].T @ d[:, k] / (N - 1) - exact).max() < 0.09
    # Yaw: the smoothed axial mean and variance of its random walk.
    ysd = np.sqrt(yv_s)
    assert np.all(np.abs(yaw.mean(axis=0) - yaw_s) < 3 * ysd / np.sqrt(N))
    assert np.all(np.abs(yaw.var(axis=0) / yv_s - 1) < 4 * np.sqrt(2 / (N - 1)))


def _tracks(f_std: float) -> Tracks:
    s = kalman_summary()
    m, P, yaw, _ = smoothed(s, CONFIG)
    K = len(s.times)
    states = np.column_stack([m[:, :3], yaw, np.full(K, 800.0)])
    std = np.column_stack([np.sqrt(np.diagonal(P, axis1=1, axis2=2))[:, :3], np.full(K, 0.1), np.full(K, f_std)])
    status = ("unobserved",) + ("ok",) * (K - 1)
    tracks = []
    for name in ("car-1", "car-2"):
        tracks.append(Track(name, Dimensions(4.0, 1.8, 1.5), np.arange(K), s.times, states.copy(), std,
                            status, np.full(K, 3), None, s))
    return Tracks("pf", {}, Camera(800.0, 600.0, 180.0, 1242, 375), tuple(tracks),
                  posterior=TracksPosterior(800.0, f_std, {"motion": "cv", "accel_sigma": 2.0}))


def test_seeded_and_sharing_the_camera():
    tracks = _tracks(f_std=40.0)
    a, b, c = joint_samples(tracks, 50, 7), joint_samples(tracks, 50, 7), joint_samples(tracks, 50, 8)
    np.testing.assert_array_equal(a.states["car-1"], b.states["car-1"])
    assert np.abs(a.states["car-1"][:, 1:] - c.states["car-1"][:, 1:]).min() > 0  # every number differs
    # One focal length per sample, the same for every vehicle; positions scale with it.
    np.testing.assert_array_equal(a.states["car-1"][:, 1:, 4], a.states["car-2"][:, 1:, 4])
    assert 20 < a.f.std() < 60
    # The two cars share their filter summaries here, but not their draws (each its own random numbers) ...
    assert np.abs(a.states["car-1"][:, 1:, 0] - a.states["car-2"][:, 1:, 0]).max() > 0.1
    # ... yet their depths move together with the shared f: correlated across the sample index.
    z1, z2 = a.states["car-1"][:, 1, 2], a.states["car-2"][:, 1, 2]  # ~29 m deep: f's 5% is 1.4 m
    assert np.corrcoef(z1, z2)[0, 1] > 0.5
    # No pose, no sample.
    assert np.isnan(a.states["car-1"][:, 0]).all()


def test_a_searched_attitude_is_drawn_with_each_samples_camera():
    pitch, pitch_std = np.radians(30.0), np.radians(3.0)
    f_std = focal_std_over_pitch(800.0, 30.0, pitch, pitch_std, (500.0, 1000.0))  # 101 px: 97 of them the trade's
    ground = CameraGround(pitch, pitch_std, 0.0, np.radians(1.0), 6.0, 0.2, ESTIMATED)
    tracks = _tracks(f_std)._replace(ground=ground)
    n = 4000
    f, p, r = camera_draws(tracks, n, 3)
    assert p is not None and r is not None
    # The reported marginals: means within 3 standard errors, stds within 4 of theirs (sqrt(1 / 2n) relative).
    for draws, mean, std in ((f, 800.0, f_std), (p, pitch, pitch_std), (r, 0.0, np.radians(1.0))):
        assert abs(draws.mean() - mean) < 3 * std / np.sqrt(n)
        assert abs(draws.std() / std - 1) < 4 * np.sqrt(0.5 / n)
    # Drawn apart (the study's poles do not follow the horizon's trade, see camera_draws): their sample
    # correlations are within 4 of their standard error, 1 / sqrt(n).
    assert abs(np.corrcoef(f, p)[0, 1]) < 4 / np.sqrt(n) and abs(np.corrcoef(f, r)[0, 1]) < 4 / np.sqrt(n)
    # Every vehicle of sample k sees through that camera.
    js = joint_samples(tracks, 50, 3)
    np.testing.assert_array_equal(js.f, f[:50])
    np.testing.assert_array_equal(js.pitch, p[:50])
    np.testing.assert_array_equal(js.states["car-2"][:, 1:, 4], np.repeat(f[:50, None], 11, axis=1))


def test_a_level_or_given_ground_draws_no_attitude():
    for attitude in (LEVEL, GIVEN):
        tracks = _tracks(40.0)._replace(ground=CameraGround(0.0, 0.0, 0.0, 0.0, 1.65, 0.1, attitude))
        f, p, r = camera_draws(tracks, 100, 5)
        assert p is None and r is None
        # f alone, with the random numbers it had without a ground.
        np.testing.assert_array_equal(f, camera_draws(_tracks(40.0), 100, 5)[0])


def test_posterior_round_trips_through_tracks_json():
    tracks = _tracks(f_std=5.0)
    doc = json.loads(json.dumps(tracks_to_json(tracks)))
    back = parse_tracks(doc)
    assert back.posterior is not None and back.posterior.f_std == 5.0
    np.testing.assert_array_equal(back.tracks[0].posterior.cov, tracks.tracks[0].posterior.cov)
    # The states are rounded to 1e-6 in the file, the summaries kept whole.
    np.testing.assert_allclose(joint_samples(back, 5, 1).states["car-2"], joint_samples(tracks, 5, 1).states["car-2"],
                               atol=1e-5)


def test_a_bad_posterior_is_a_one_line_error():
    doc = tracks_to_json(_tracks(f_std=5.0))
    doc["tracks"][1]["posterior"]["cov"] = doc["tracks"][1]["posterior"]["cov"][:-1]
    with pytest.raises(InputError, match=r"tracks\[1\]\.posterior\.cov.*shape"):
        parse_tracks(doc)
    doc = tracks_to_json(_tracks(f_std=5.0))
    doc["tracks"][0]["posterior"]["yaw_var"][2] = -1.0
    with pytest.raises(InputError, match="non-negative"):
        parse_tracks(doc)

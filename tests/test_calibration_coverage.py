"""The pf posterior's spread against the truth (issue 13): the correlated-lines likelihood and the focal
length's std, and the study's coverage table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from popup.errors import InputError
from popup.estimators.engine import kernels
from popup.estimators.observations import frame_lines
from popup.estimators.pf import PFConfig, estimate_target, focal_prior_std, focal_std_over_pitch, line_weight
from popup.estimators.reconstruct import reconstruct
from popup.study.clips import VIEWPOINTS, load_clip, seen_from, simulate_clip
from popup.study.crowd import CrowdModel
from popup.study.evaluate import KNOWN_GROUND, _clip_seed, run_condition
from popup.study.stats import Run, coverage

KITTI = Path(__file__).parent / "data" / "kitti"


def test_line_weight_is_the_design_effect_of_equicorrelated_lines():
    assert line_weight(1, 0.5) == 1.0 and line_weight(0, 0.5) == 1.0  # one line is one line
    assert line_weight(15, 0.0) == 1.0  # independent lines: the likelihood of before
    assert line_weight(15, 1.0) == pytest.approx(1 / 15)  # identical lines: worth one
    # 15 lines at rho 0.15 count as 15 / 3.1 = 4.8 independent ones.
    assert 15 * line_weight(15, 0.15) == pytest.approx(15 / 3.1)


@pytest.mark.parametrize("field", ["line_correlation", "frame_correlation"])
@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_correlations_outside_0_1_are_one_line_errors(field, value):
    with pytest.raises(InputError, match=field):
        PFConfig(**{field: value}).validate()


def test_coverage_counts_the_states_within_1_2_3_std():
    ratios = np.array([[0.5, 0.5, 0.1], [1.5, 2.5, np.nan], [2.5, 3.5, 0.2], [np.nan, np.nan, np.nan]])
    empty = np.full(4, np.nan)
    runs = [Run("0011", "pf", None, np.arange(4), empty, empty, empty, empty, 10.0, 1.0, None, ratios, 1.5),
            Run("0012", "pf", None, np.arange(4), empty, empty, empty, empty, 10.0, 1.0, None, ratios, np.inf),
            Run("0000", "pf", None, np.arange(4), empty, empty, empty, empty, 10.0, 1.0, None, ratios, 0.1)]
    cov = coverage(runs, "pf", ("0011", "0012"), None)
    assert cov["x"] == {"n": 6, "within_1": pytest.approx(1 / 3), "within_2": pytest.approx(2 / 3), "within_3": 1.0}
    assert cov["z"]["n"] == 6 and cov["z"]["within_3"] == pytest.approx(2 / 3)
    assert cov["yaw"]["n"] == 4 and cov["yaw"]["within_1"] == 1.0
    # f: one value per clip; a std of 0 that misses the truth (ratio inf) counts as outside.
    assert cov["f"] == {"n": 2, "within_1": 0.0, "within_2": 0.5, "within_3": 0.5}
    assert coverage(runs, "baseline", ("0011",), None) == {}


@pytest.mark.slow
def test_pf_std_covers_the_truth_on_two_kitti_clips():
    """Measured at 20 000 particles (0000 tuning, 0012 held-out; bench/bench_calibration.py on all clips):
    with independent lines and the old focal search, z was within 2 std in 12 of 20 states and f within
    3 std in neither clip (std 0.6 and 1.5 px against errors of 38 and 62 px)."""
    runs = []
    for seq in ("0000", "0012"):
        clip = load_clip(KITTI, seq)
        sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, clip.sequence))
        assert clip.truth is not None
        run, _ = run_condition(seq, KNOWN_GROUND, None, sim.annotations, clip.truth, 20_000, 0, (0.0, 0.0))
        runs.append(run)
    cov = coverage(runs, KNOWN_GROUND, ("0000", "0012"), None)
    for k in ("x", "z"):
        assert cov[k]["n"] == 20
        assert 0.5 <= cov[k]["within_1"] and cov[k]["within_2"] >= 0.8, (k, cov[k])
    assert cov["f"]["within_3"] == 1.0, cov["f"]
    # Both targets turn (up to 25 and 28 deg/s in the camera frame); with the yaw's random walk at 0.15
    # rad/sqrt(s) the smoothed yaw lagged the turn with a std too small for it: 20 / 75% within 1 / 2 std
    # (70 / 90% measured at 0.3).
    assert cov["yaw"]["within_1"] >= 0.5 and cov["yaw"]["within_2"] >= 0.85, cov["yaw"]
    # With the focal search's depth-only scaling the lines, not the prior's centre, set f: 0000's single
    # car 13-19 m away then gets f some 100 px off with a std to match (the ratio above), and its depth
    # follows (median 2.2 m; 0.66 m when the old search sat at the prior's 707 px, near KITTI's 721.5).
    assert np.nanmedian(runs[0].position) < 3.2 and np.nanmedian(runs[1].position) < 4.5  # 0000: 20% of 16 m
    assert all(r.f_error < 180.0 for r in runs)  # measured 102 and 17 px, each within 1.1 of its std


def test_f_uncertainty_widens_the_depth_alone():
    """A box of known size at a fixed place in the image is as deep as f is long and no further right or
    down, so f's std adds ``z f_std / f`` to the depth's std and nothing to x's or y's (same seed, same pass)."""
    clip = load_clip(KITTI, "0000")
    sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, clip.sequence))
    ann = sim.annotations
    obs, dims = frame_lines(ann, ann.targets[0].id), ann.targets[0].dimensions
    cfg = PFConfig(particles=1000)
    runs = [estimate_target(obs, dims, 720.0, ann.camera.cx, ann.camera.cy, cfg, np.random.default_rng(3),
                            kernels("auto"), f_std) for f_std in (0.0, 36.0)]
    exact, unsure = runs
    np.testing.assert_allclose(unsure.states, exact.states, rtol=1e-12)
    np.testing.assert_allclose(unsure.std[:, [0, 1, 3]], exact.std[:, [0, 1, 3]], rtol=1e-12)
    np.testing.assert_allclose(unsure.std[:, 2], np.hypot(exact.std[:, 2], 0.05 * exact.states[:, 2]), rtol=1e-9)
    assert np.all(unsure.std[:, 4] == 36.0)


def test_a_searched_pitch_widens_f_along_the_pitch_f_trade():
    """f tan(pitch) is what a car's lines pin, so d log f / d pitch = -2 / sin(2 pitch): 4 deg of pitch std at
    30 deg moves f by 16%, at 15 deg by 28% (more than f's prior allows)."""
    bounds = (500.0, 1000.0)
    four = np.radians(4.0)
    assert focal_std_over_pitch(720.0, 50.0, np.radians(30.0), four, bounds) == pytest.approx(
        np.hypot(50.0, 720.0 * 2 / np.sin(np.radians(60.0)) * four))
    assert focal_std_over_pitch(720.0, 50.0, np.radians(15.0), four, bounds) == pytest.approx(focal_prior_std(bounds))
    # A given or level pitch adds nothing.
    assert focal_std_over_pitch(720.0, 50.0, np.radians(30.0), 0.0, bounds) == 50.0
    assert focal_std_over_pitch(720.0, 50.0, 0.0, four, bounds) == 50.0


@pytest.mark.slow
def test_a_pole_cameras_pitch_and_f_std_cover_their_errors():
    """KITTI's vehicles re-seen by a camera 6 m up, pitched 30 deg, f and attitude unknown (10 000 particles).
    Measured before the search's own pitch error was counted: pitch 30.0 +- 0.4 and 38.0 +- 0.5 deg (0012:
    16 std off), f 573 +- 62 px (0000: 148 px off, 2.4 std); now 30.0 / 38.0 +- 4.0 deg, f 573 +- 110 and
    586 +- 111 px."""
    pole = next(v for v in VIEWPOINTS if v.name == "pole-30deg")
    for seq in ("0000", "0012"):
        clip = seen_from(load_clip(KITTI, seq), pole)
        sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, clip.sequence))
        assert clip.truth is not None and clip.attitude is not None
        tracks = reconstruct(sim.annotations, "pf", particles=10_000, seed=0, progress=False).tracks
        g, post = tracks.ground, tracks.posterior
        assert g is not None and g.attitude == "estimated" and post is not None
        assert abs(g.pitch - clip.attitude[0]) < 3 * g.pitch_std, (seq, np.degrees([g.pitch, g.pitch_std]))
        assert abs(tracks.camera.f - clip.truth.camera.f) < 2 * post.f_std, (seq, tracks.camera.f, post.f_std)

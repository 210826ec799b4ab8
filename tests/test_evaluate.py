"""The KITTI study harness: target selection, a tiny --quick evaluation, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from popup.cli import main
from popup.errors import InputError
from popup.study.clips import VIEWPOINTS, load_clip, seen_from, simulate_clip, simulate_kitti_sequence
from popup.study.crowd import CrowdModel
from popup.study.evaluate import evaluate, parse_conditions, parse_viewpoints
from popup.study.stats import compare, distance_matched_median, iqr_keep
from popup.tracks import load_tracks

KITTI = Path(__file__).parent / "data" / "kitti"


def test_target_selection_is_the_documented_rule():
    clip = load_clip(KITTI, "0000")
    assert clip.choice.track_id == 0 and clip.choice.frames == tuple(range(0, 50, 5))
    assert "Van" in clip.choice.reason
    # The parked cars are excluded as not moving; short tracks as not labelled in 10 frames.
    reasons = dict(clip.choice.excluded)
    assert any(r.startswith("not moving") for r in reasons.values())
    assert any(r.startswith("not labelled") for r in reasons.values())
    truth = clip.truth.tracks[0]
    assert truth.ok.all() and len(truth.frames) == 10


def test_simulate_kitti_sequence_writes_annotations_and_truth(tmp_path):
    out = tmp_path / "0012" / "annotations.json"
    written = simulate_kitti_sequence(KITTI, "0012", out, seed=2, self_filter=0.3)
    assert written == [out, out.parent / "truth.json"]
    doc = json.loads(out.read_text())
    assert doc["camera"]["f"] is None and len(doc["submissions"]) == 50
    entries = [ln for s in doc["submissions"] for ln in s["lines"]]
    skipped = {(s["worker"], s["frame"], ln["entry"]) for s in doc["submissions"] for ln in s["lines"]
               if ln.get("skipped")}
    assert len(skipped) == pytest.approx(0.3 * 150, abs=1)
    assert len(entries) > 100
    drawn = {(s["worker"], s["frame"], ln["entry"]) for s in doc["submissions"] for ln in s["lines"]
             if not ln.get("skipped")}
    assert not drawn & skipped and len(drawn) + len(skipped) == 150  # every entry: lines or "I cannot draw"
    truth = load_tracks(out.parent / "truth.json", family="popup.truth")
    assert truth.camera.f == pytest.approx(721.5377)


def test_iqr_drop_and_rank_sum():
    v = np.array([1.0, 1.1, 0.9, 1.2, 1.0, 50.0, np.nan])
    assert iqr_keep(v).tolist() == [True, True, True, True, True, False, False]
    r = compare(np.full(30, 1.0) + np.linspace(0, 0.1, 30), np.full(30, 2.0) + np.linspace(0, 0.1, 30), drop=True)
    assert r["p"] < 1e-6 and r["mean_reduction_pct"] == pytest.approx(100 * (1 - 1.05 / 2.05), abs=0.1)


def test_a_farther_camera_is_compared_with_its_reference_at_its_own_distances():
    rng = np.random.default_rng(4)
    # One error law for both, 3 cm per metre of distance: the viewpoint only sees the vehicles farther away.
    ref_d, d = rng.uniform(5.0, 60.0, 400), rng.uniform(20.0, 90.0, 300)
    ref_e, e = 0.03 * ref_d * rng.lognormal(0, 0.3, 400), 0.03 * d * rng.lognormal(0, 0.3, 300)
    assert np.median(e) / np.median(ref_e) > 1.4
    matched = distance_matched_median(d, ref_e, ref_d)
    assert np.median(e) / matched == pytest.approx(1.0, abs=0.1)
    # NaN states are left out; a distance with no reference state near it cannot be matched.
    assert distance_matched_median(np.r_[d, np.nan], np.r_[ref_e, np.nan], np.r_[ref_d, 30.0]) == matched
    assert np.isnan(distance_matched_median(d, ref_e[ref_d < 30], ref_d[ref_d < 30]))


@pytest.mark.slow
def test_quick_evaluation_writes_report_results_and_figures(tmp_path):
    out = tmp_path / "report"
    path = evaluate(KITTI, out, sequences=["0000", "0012"], conditions=["paper-pf:w1", "pf"], quick=True,
                    particles=500, seed=0, viewpoints=["level", "pole-30deg"])
    assert path == out / "REPORT.md"
    results = json.loads((out / "results.json").read_text())
    runs = results["runs"]
    assert {r["condition"] for r in runs} == {"paper-pf:w1", "pf", "pf:no-shared-ground", "pf@pole-30deg",
                                              "pf:no-shared-ground@pole-30deg"}
    views = results["viewpoints"]
    assert set(views) == {"level", "pole-30deg"} and set(views["pole-30deg"]) == {"pf", "pf:no-shared-ground"}
    # The ground search finds the pole camera's pitch: at 500 particles within 4.6 deg (median of the two
    # clips); the 5-degree coarse grid and the filters' evidence noise set that (18 clips at 10,000: 0-8 deg).
    assert views["pole-30deg"]["pf"]["pitch_error_median_rad"] < np.radians(6.0)
    assert views["pole-30deg"]["pf:no-shared-ground"]["pitch_error_median_rad"] == pytest.approx(np.radians(30.0))
    assert "position_ratio_to_reference_at_distance" in views["pole-30deg"]["pf"]
    assert {r["self_filter"] for r in runs} == {None, 0.5}
    for r in runs:
        assert len(r["position_error_m"]) == 10
        finite = [e for e in r["position_error_m"] if e is not None]
        assert r["coverage"] == pytest.approx(len(finite) / 10)
        assert all(0 <= e < 150 for e in finite)
        assert all(0 <= e <= np.pi / 2 + 1e-9 for e in r["orientation_error_rad"] if e is not None)
    pf_cov = [r["coverage"] for r in runs if r["condition"] == "pf"]
    assert min(pf_cov) == 1.0
    # Even at 500 particles pf is far ahead of the paper's single-frame filter (measured: 0.8 / 4.4 m
    # against 8.2 / 14.8 m median on 0000 / 0012; 0012's target is 39 m away and its f came out 660 px,
    # 2.2 m at 755 px without the shared ground).
    for seq in ("0000", "0012"):
        median = {r["condition"]: np.nanmedian(np.array(r["position_error_m"], dtype=float))
                  for r in runs if r["sequence"] == seq and r["self_filter"] is None}
        assert median["pf"] < 5.0 and median["pf"] < 0.5 * median["paper-pf:w1"], (seq, median)
        # f as the lines support it (one car: std up to the prior's 144 px), its error within 3 of its std.
        assert all(r["error_in_std"]["f"] < 3.0 for r in runs
                   if r["sequence"] == seq and r["condition"] == "pf" and r["self_filter"] is None)
    # Front and back told apart, reported beside the mod-pi error (issue 11): every estimated frame has a
    # full-circle heading error, and the study's moving targets mostly face their travel.
    for r in runs:
        assert [h is None for h in r["heading_error_rad"]] == [e is None for e in r["orientation_error_rad"]]
        assert all(o - 1e-9 <= h <= np.pi + 1e-9 for h, o in zip(r["heading_error_rad"], r["orientation_error_rad"])
                   if h is not None)
    share = results["summary"]["all"]["conditions"]["pf"]["heading_correct"]
    assert 0.5 <= share <= 1.0, share
    report = path.read_text()
    assert "heading within 90 deg" in report
    assert "popup evaluate --kitti" in report.splitlines()[5]
    assert "| 0000 | KITTI id 0 |" in report and "held-out (0011-0020)" in report
    for png in ("errors_by_condition.png", "height_line_error.png", "error_vs_distance.png",
                "missing_annotations.png"):
        assert (out / png).stat().st_size > 5000


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    base = ["evaluate", "--kitti", str(KITTI), "--out", str(tmp_path / "r")]
    assert main(["evaluate", "--kitti", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "no such KITTI tracking folder" in capsys.readouterr().err
    assert main(base + ["--sequences", "0005"]) == 2
    assert "label_02/0005.txt" in capsys.readouterr().err
    assert main(base + ["--sequences", "00x5"]) == 2
    assert "--sequences" in capsys.readouterr().err
    assert main(base + ["--conditions", "baseline,magic"]) == 2
    assert "unknown condition 'magic'" in capsys.readouterr().err
    assert main(["simulate-crowd", "--kitti", str(KITTI), "--sequence", "0099", "--out", str(tmp_path / "a.json")]) == 2
    assert "0099" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    with pytest.raises(InputError, match="--self-filter"):
        simulate_kitti_sequence(KITTI, "0000", tmp_path / "a.json", self_filter=1.5)


def test_a_pole_camera_sees_the_same_vehicles_from_above():
    clip = load_clip(KITTI, "0000")
    pole = seen_from(clip, VIEWPOINTS[2])
    assert pole.attitude == pytest.approx((np.radians(30.0), 0.0)) and pole.camera.height == 1000
    level, high = clip.truth.tracks[0].states, pole.truth.tracks[0].states
    # Same distances from the camera's centre once raised 4.35 m, same yaw about the ground normal.
    raised = level[:, :3] - [0.0, -(6.0 - 1.65), 0.0]
    np.testing.assert_allclose(np.linalg.norm(high[:, :3], axis=1), np.linalg.norm(raised, axis=1), rtol=1e-12)
    np.testing.assert_array_equal(high[:, 3], level[:, 3])
    assert seen_from(clip, VIEWPOINTS[0]) is clip
    # A calibrated pole: the same view, the crowd's annotations give the true focal length and no attitude.
    views = {v.name: v for v in VIEWPOINTS}
    calibrated = seen_from(clip, views["pole-30deg-calibrated"])
    np.testing.assert_array_equal(calibrated.truth.tracks[0].states, high)
    ann = simulate_clip(calibrated, CrowdModel.paper(), 0).annotations
    assert ann.camera.f == clip.camera.f and ann.camera.pitch is None
    assert simulate_clip(pole, CrowdModel.paper(), 0).annotations.camera.f is None
    with pytest.raises(InputError, match="--viewpoints"):
        parse_viewpoints(["level", "drone"])


def test_a_static_pole_sees_the_vehicles_drive_past_in_the_world():
    """Issue 10: a traffic camera stands still; the study's static poles take the ego's motion out."""
    clip = load_clip(KITTI, "0000")
    views = {v.name: v for v in VIEWPOINTS}
    level = seen_from(clip, views["level"]._replace(name="still", height=1.65, static=True))
    cam, still = clip.truth.tracks[0], level.truth.tracks[0]
    # The full 3-D poses, independently of the planar motion the viewpoint uses: within 5 cm on KITTI's road.
    first = np.linalg.inv(clip.poses[cam.frames[0]])
    for state, frame, moved in zip(cam.states, cam.frames, still.states):
        world = first @ clip.poses[frame] @ np.append(state[:3], 1.0)
        assert np.hypot(*(world[[0, 2]] - moved[[0, 2]])) < 0.05
    # Its world travel, as the target selection measured it (20.4 m), not the 7.1 m it moved in the ego's view.
    assert np.linalg.norm(still.states[-1, [0, 2]] - still.states[0, [0, 2]]) == pytest.approx(20.4, abs=0.1)
    # Heading in the world: the direction of travel (KITTI's rotation_y: x turns towards -z).
    step = still.states[-1, [0, 2]] - still.states[-3, [0, 2]]
    yaw = still.states[-2, 3]
    assert np.degrees(np.arccos(np.dot([np.cos(yaw), -np.sin(yaw)], step / np.linalg.norm(step)))) < 10.0
    pole = seen_from(clip, views["static-pole-30deg"])
    assert pole.attitude == pytest.approx((np.radians(30.0), 0.0))
    raised = still.states[:, :3] - [0.0, -(6.0 - 1.65), 0.0]
    np.testing.assert_allclose(np.linalg.norm(pole.truth.tracks[0].states[:, :3], axis=1),
                               np.linalg.norm(raised, axis=1), rtol=1e-12)


def test_parse_conditions_defaults():
    assert "pf:no-robust" in parse_conditions(None, quick=False)
    assert parse_conditions(["pf", "pf", "baseline"], quick=False) == ("pf", "baseline")


def test_calibration_across_focal_lengths_pools_the_prior_spread_viewpoints():
    from popup.study.clips import PRIOR_SPREAD
    from popup.study.evaluate import calibration_across_f, viewpoint_name
    from popup.study.stats import Run

    def run(seq, view, ratio_x, f_ratio):
        k = len(ratio_x)
        std = np.column_stack([ratio_x, np.full(k, 0.5), np.full(k, 0.5)])
        return Run(seq, viewpoint_name("pf", view), None, np.arange(k), np.ones(k), np.ones(k), np.ones(k),
                   np.ones(k), 1.0, 0.1, std_ratio=std, f_std_ratio=f_ratio)

    # KITTI's f near the prior's centre: errors well inside 1 std; the other lenses: outside 1, inside 2.
    runs = [run("0011", "level", [0.5, 0.5], 0.3), run("0011", "wide-560px", [1.5, 1.5], 1.5),
            run("0011", "tele-930px", [1.5, 2.5], 2.5), run("0011", "pole-30deg", [9.0, 9.0], 9.0)]
    across = calibration_across_f(runs, ["level", "pole-30deg", *PRIOR_SPREAD[1:]], ("pf",), {"held-out": ("0011",)})
    cal = across["held-out"]["pf"]
    assert cal["x"]["n"] == 6 and cal["x"]["within_1"] == pytest.approx(2 / 6)  # the pole is not pooled
    assert cal["x"]["within_2"] == pytest.approx(5 / 6) and cal["f"]["within_2"] == pytest.approx(2 / 3)
    assert calibration_across_f(runs, ["level", "wide-560px"], ("pf",), {"held-out": ("0011",)}) == {}


def test_calibration_on_poles_reports_each_pitched_viewpoint():
    from popup.study.clips import LEVEL, Viewpoint
    from popup.study.evaluate import calibration_on_poles, calibration_on_poles_markdown, viewpoint_name
    from popup.study.stats import Run

    def run(view, ratio_x):
        k = len(ratio_x)
        std = np.column_stack([ratio_x, np.full(k, 0.5), np.full(k, 0.5)])
        return Run("0011", viewpoint_name("pf", view), None, np.arange(k), np.ones(k), np.ones(k), np.ones(k),
                   np.ones(k), 1.0, 0.1, std_ratio=std, f_std_ratio=1.5)

    pole = Viewpoint("pole-30deg", 6.0, float(np.radians(30.0)))
    runs = [run("level", [0.5, 0.5]), run("pole-30deg", [0.5, 2.5])]
    cal = calibration_on_poles(runs, (LEVEL, pole), {"held-out": ("0011",)})
    assert list(cal["held-out"]) == ["pf@pole-30deg"]  # the level camera is not a pole
    assert cal["held-out"]["pf@pole-30deg"]["x"] == {"n": 2, "within_1": 0.5, "within_2": 0.5, "within_3": 1.0}
    table = "\n".join(calibration_on_poles_markdown(cal))
    assert "| held-out | pf@pole-30deg | (2) 50 / 50 / 100 |" in table
    assert calibration_on_poles(runs, (LEVEL,), {"held-out": ("0011",)}) == {}

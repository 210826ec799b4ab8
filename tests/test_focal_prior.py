"""Issue 10: the focal length's prior follows the frames' width, so a 1080p camera is not searched over a
1242-px KITTI frame's 500-1000 px."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import KITTI

from popup.annotations import save_annotations
from popup.cli import main
from popup.estimators.observations import focal_bounds
from popup.estimators.pf import PFConfig, focal_prior_std
from popup.estimators.reconstruct import reconstruct
from popup.study.clips import FOCAL_VIEWPOINTS, load_clip, seen_from, simulate_clip
from popup.study.crowd import CrowdModel
from popup.study.evaluate import _clip_seed

HD = next(v for v in FOCAL_VIEWPOINTS if v.name == "1080p")


def test_the_prior_is_the_papers_on_kittis_width_and_one_field_of_view_at_any_width():
    assert focal_bounds(1242) == (500.0, 1000.0)  # exactly: KITTI's results do not move
    for width in (640, 1280, 1920, 3840):
        lo, hi = focal_bounds(width)
        fov = [math.degrees(2 * math.atan(width / 2 / f)) for f in (hi, lo)]
        assert fov == pytest.approx([63.7, 102.3], abs=0.05)
    assert focal_prior_std(focal_bounds(1920)) == pytest.approx(focal_prior_std() * 1920 / 1242, rel=1e-9)


@pytest.fixture(scope="module")
def hd_clip():
    """KITTI 0012's target re-seen by a 1920 x 1080 camera with KITTI's field of view (f 1115 px)."""
    clip = seen_from(load_clip(KITTI, "0012"), HD)
    return clip, simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, clip.sequence)).annotations


def _run(ann, options=None):
    return reconstruct(ann, "pf", particles=3000, seed=0, progress=False, options=options)


def test_a_1080p_camera_finds_its_focal_length_above_the_papers_bound(hd_clip):
    clip, ann = hd_clip
    f_true = clip.truth.camera.f
    result = _run(ann)
    tracks = result.tracks
    assert tracks.params["f_bounds"] == pytest.approx(focal_bounds(1920))
    f, f_std = tracks.camera.f, tracks.posterior.f_std
    # Measured: 1016 +- 201 px, 3.4 m median error; with the paper's fixed 500-1000 px: 677 px and 14.3 m.
    assert abs(f - f_true) < 0.12 * f_true and abs(f - f_true) < 2 * f_std
    est, truth = tracks.tracks[0], clip.truth.tracks[0]
    error = np.median(np.linalg.norm(est.states[est.ok, :3] - truth.states[est.ok, :3], axis=1))
    fixed = _run(ann, PFConfig(f_bounds=(500.0, 1000.0))).tracks
    old = fixed.tracks[0]
    old_error = np.median(np.linalg.norm(old.states[old.ok, :3] - truth.states[old.ok, :3], axis=1))
    assert fixed.camera.f <= 1000.0 and error < 0.5 * old_error
    # The warning that the lines barely pin f names the range it searched.
    lines = [ln for ln in result.summary() if "barely pin" in ln]
    assert lines and "773-1546 px, a 64-102 deg field of view" in lines[0] and "--f-range" in lines[0]


@pytest.mark.parametrize("bounds", [(500.0, float("inf")), (900.0,), ("a", "b"), (1000.0, 500.0), 800.0])
def test_bad_f_bounds_in_a_config_name_the_field(bounds):
    from popup.errors import InputError

    with pytest.raises(InputError, match="f_bounds"):
        PFConfig(f_bounds=bounds).validate()


@pytest.mark.parametrize("value, match", [("1000,500", "0 < LO < HI"), ("abc", "two focal lengths"),
                                          ("0,900", "0 < LO < HI"), ("500,inf", "0 < LO < HI")])
def test_bad_f_range_is_one_line_and_writes_nothing(hd_clip, tmp_path, capsys, value, match):
    save_annotations(hd_clip[1], tmp_path / "ann.json")
    out = tmp_path / "out"
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--f-range", value, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--f-range" in err[0] and match in err[0] and not out.exists()


def test_f_range_is_for_pf_and_is_what_it_searches(hd_clip, tmp_path, capsys):
    save_annotations(hd_clip[1], tmp_path / "ann.json")
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--f-range", "900,1300", "--method", "baseline",
                 "--out", str(tmp_path / "b"), "--quiet"]) == 2
    assert "only --method pf" in capsys.readouterr().err and not (tmp_path / "b").exists()
    assert main(["reconstruct", str(tmp_path / "ann.json"), "--f-range", "900,1300", "--particles", "1000",
                 "--out", str(tmp_path / "pf"), "--quiet"]) == 0

    doc = json.loads((tmp_path / "pf" / "tracks.json").read_text())
    assert doc["params"]["f_bounds"] == [900.0, 1300.0] and 900.0 <= doc["camera"]["f"] <= 1300.0

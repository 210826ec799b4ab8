"""popup.annotations/1: the reader's rules, each with its one-line error, and the CLI's exit code."""

import copy
import json
import math
import re

import numpy as np
import pytest
from conftest import perfect_annotations

from popup.annotations import Skip, annotations_to_json, load_annotations, parse_annotations, save_annotations
from popup.cli import main
from popup.errors import InputError


def valid_doc() -> dict:
    return {
        "format": "popup.annotations/1",
        "video": {"id": "v", "fps": 10.0, "image_size": [1242, 375],
                  "frames": [{"index": 0, "time": 0.0}, {"index": 5, "time": 0.5}]},
        "camera": {"f": None, "cx": 609.56, "cy": 172.85},
        "targets": [{"id": "car-1", "dimensions": {"length": 3.9, "width": 1.6, "height": 1.5}}],
        "submissions": [
            {"worker": "w01", "frame": 0, "target": "car-1", "crop": [310, 160, 480, 240],
             "lines": [
                 {"entry": "length", "points": [[320, 230], [470, 221]], "closer_end": 0, "seconds": 11.2},
                 {"entry": "height", "points": [[322, 231], [321, 180]], "closer_end": None, "seconds": 6.0},
                 {"entry": "width", "skipped": True, "reason": "occluded"}]},
        ],
    }


def test_the_design_example_reads_and_round_trips(tmp_path):
    ann = parse_annotations(valid_doc())
    assert ann.camera.f is None and ann.targets[0].dimensions.length == 3.9
    sub = ann.submissions[0]
    assert [ln.entry for ln in sub.lines] == [0, 2] and sub.skips[0].reason == "occluded"
    np.testing.assert_allclose(sub.lines[0].points, [[320, 230], [470, 221]])
    path = tmp_path / "a.json"
    save_annotations(ann, path)
    again = load_annotations(path)
    assert annotations_to_json(again) == annotations_to_json(ann)


def test_the_optional_camera_and_worker_fields_read_and_round_trip(tmp_path):
    doc = valid_doc()
    doc["camera"].update(pitch=0.26, roll=-0.01, height=6.5, moving=False,
                         distortion={"model": "fisheye", "coefficients": [0.05, -0.01, 0.0, 0.001]})
    doc["submissions"][0]["lines"][0]["front_end"] = 1
    doc["submissions"].append({"worker": "w02", "frame": 5, "target": "car-1", "visible": False, "lines": []})
    ann = parse_annotations(doc)
    cam = ann.camera
    assert (cam.pitch, cam.roll, cam.height, cam.moving) == (0.26, -0.01, 6.5, False)
    assert cam.distortion.model == "fisheye" and list(cam.distortion.coefficients) == [0.05, -0.01, 0.0, 0.001]
    assert ann.submissions[0].lines[0].front_end == 1 and not ann.submissions[1].visible
    path = tmp_path / "a.json"
    save_annotations(ann, path)
    assert annotations_to_json(load_annotations(path)) == annotations_to_json(ann)
    # A file without the new fields writes none of them (it means what it meant).
    plain = annotations_to_json(parse_annotations(valid_doc()))
    assert plain["camera"] == valid_doc()["camera"] and "front_end" not in plain["submissions"][0]["lines"][0]


def test_cx_cy_default_to_the_image_centre():
    doc = valid_doc()
    del doc["camera"]["cx"], doc["camera"]["cy"]
    cam = parse_annotations(doc).camera
    assert (cam.cx, cam.cy) == (621.0, 187.5)


def _set(doc, path, value):
    *head, last = path
    node = doc
    for key in head:
        node = node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value


_DELETE = object()
BAD = [
    (("format",), "popup.annotations/2", "format", "unsupported version"),
    (("format",), "popup.tracks/1", "format", "expected 'popup.annotations/1'"),
    (("video",), _DELETE, "video", "missing field"),
    (("video", "image_size"), [1242], "video.image_size", r"\[width, height\]"),
    (("targets", 0, "dimensions", "height"), 0.0, r"targets\[0\].dimensions.height", "positive"),
    (("targets", 0, "dimensions", "length"), -3.9, r"targets\[0\].dimensions.length", "positive"),
    (("submissions", 0, "lines", 0, "points"), [[320, 230], [math.nan, 221]],
     r"submissions\[0\].lines\[0\].points\[1\]\[0\]", "finite"),
    (("submissions", 0, "lines", 0, "points"), [[320, 230], [math.inf, 221]],
     r"submissions\[0\].lines\[0\].points\[1\]\[0\]", "finite"),
    (("submissions", 0, "lines", 0, "points"), [[320, 230], [320, 230]], r"lines\[0\].points", "zero-length"),
    (("submissions", 0, "lines", 0, "points"), [[320, 230], [1300, 221]], r"lines\[0\].points", "outside"),
    (("submissions", 0, "crop"), [310, 160, 480, 400], r"submissions\[0\].crop", "outside"),
    (("submissions", 0, "crop"), [480, 160, 310, 240], r"submissions\[0\].crop", "x0 < x1"),
    (("submissions", 0, "lines", 0, "entry"), "depth", r"lines\[0\].entry", "unknown entry 'depth'"),
    (("submissions", 0, "frame"), 7, r"submissions\[0\].frame", "unknown frame 7"),
    (("submissions", 0, "target"), "car-9", r"submissions\[0\].target", "unknown target 'car-9'"),
    (("submissions", 0, "lines", 0, "closer_end"), 2, "closer_end", "0, 1 or null"),
    (("video", "fps"), "ten", "video.fps", "expected a number"),
    # The optional camera pose and lens (issue 10) and the worker's front answer and "not visible" (issue 11).
    (("camera", "pitch"), math.radians(95), "camera.pitch", r"\(-90, 90\) degrees"),
    (("camera", "roll"), -math.pi / 2, "camera.roll", r"\(-90, 90\) degrees"),
    (("camera", "height"), -6.5, "camera.height", "positive"),
    (("camera", "moving"), "yes", "camera.moving", "true, false or null"),
    (("camera", "distortion"), {"model": "opencv", "coefficients": [0.1, 0.0]}, "camera.distortion.coefficients",
     "5 coefficients"),
    (("camera", "distortion"), {"model": "kannala", "coefficients": [0, 0, 0, 0]}, "camera.distortion.model",
     "unknown distortion model"),
    (("submissions", 0, "lines", 0, "front_end"), 3, "front_end", "0, 1 or null"),
    (("submissions", 0, "lines", 1, "front_end"), 0, r"lines\[1\].front_end", "only a length line"),
    (("submissions", 0, "visible"), False, r"submissions\[0\]", "not visible has no crop"),
    (("submissions", 0, "visible"), "no", r"submissions\[0\].visible", "true or false"),
]


@pytest.mark.parametrize("path, value, where, message", BAD, ids=[b[2] + ":" + b[3] for b in BAD])
def test_bad_documents_name_the_json_path(tmp_path, path, value, where, message):
    doc = copy.deepcopy(valid_doc())
    _set(doc, path, value)
    f = tmp_path / "ann.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message) as err:
        load_annotations(f)
    text = str(err.value)
    assert text.startswith(str(f)) and "\n" not in text
    assert re.search(where, text)


def test_duplicate_submission_is_an_error():
    doc = valid_doc()
    doc["submissions"].append(copy.deepcopy(doc["submissions"][0]))
    with pytest.raises(InputError, match=r"submissions\[1\]: duplicate submission by worker 'w01'"):
        parse_annotations(doc)


@pytest.mark.parametrize("text, message", [("", "empty"), ("{", "not valid JSON"), ("[]", "expected a JSON object")])
def test_empty_or_malformed_files(tmp_path, text, message):
    f = tmp_path / "ann.json"
    f.write_text(text)
    with pytest.raises(InputError, match=message):
        load_annotations(f)


def test_cli_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    doc = valid_doc()
    doc["submissions"][0]["lines"][0]["points"][1][0] = 5000
    f = tmp_path / "ann.json"
    f.write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert main(["reconstruct", str(f), "--method", "baseline", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and "submissions[0].lines[0].points" in err[0]
    assert not (out / "tracks.json").exists()
    assert main(["reconstruct", str(tmp_path / "missing.json"), "--out", str(out), "--quiet"]) == 2


def test_a_frame_where_everyone_skipped_is_underdetermined_not_dropped(tmp_path, clip_0000):
    ann = perfect_annotations(clip_0000, workers=2)
    frame = ann.video.frames[4].index
    every_entry = tuple(Skip(e, "occluded") for e in range(3))
    subs = tuple(s._replace(lines=(), skips=every_entry) if s.frame == frame else s for s in ann.submissions)
    ann = ann._replace(submissions=subs, camera=ann.camera._replace(f=clip_0000.truth.camera.f))
    f = tmp_path / "ann.json"
    save_annotations(ann, f)
    out = tmp_path / "out"
    assert main(["reconstruct", str(f), "--method", "baseline", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "tracks.json").read_text())
    states = doc["tracks"][0]["states"]
    assert len(states) == len(ann.video.frames)
    assert states[4]["status"] == "underdetermined" and states[4]["x"] is None and states[4]["lines_used"] == 0
    assert all(s["status"] == "ok" for i, s in enumerate(states) if i != 4)
    # The filters estimate that frame from its neighbours.
    assert main(["reconstruct", str(f), "--method", "pf", "--particles", "3000", "--out", str(out), "--quiet",
                 "--force"]) == 0
    states = json.loads((out / "tracks.json").read_text())["tracks"][0]["states"]
    assert states[4]["status"] == "predicted" and states[4]["lines_used"] == 0
    assert states[4]["std"]["z"] > 0
    truth = clip_0000.truth.tracks[0].states[4, :3]
    assert np.linalg.norm([states[4][k] - v for k, v in zip("xyz", truth)]) < 0.12 * truth[2]


def test_an_input_error_survives_a_worker_process():
    import pickle

    err = pickle.loads(pickle.dumps(InputError("a.json", "camera.f", "expected a positive number")))
    assert isinstance(err, InputError) and str(err) == "a.json: camera.f: expected a positive number"

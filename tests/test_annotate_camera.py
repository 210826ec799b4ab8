"""``popup job create --camera``: the camera file's intrinsics, lens and attitude go into the job and its export.

Round trip on SQLite and PostgreSQL: a camera file written by ``popup calibrate``'s writer, a job made with
it, a stored submission, ``popup job export``, and ``popup.annotations.load_annotations`` reads back the
same f, cx, cy and distortion (to 1e-9) and the lines in source pixels as they were drawn.  A bad camera
file is a one-line error naming the file and the field, exit 2, and no job, database or frames are left.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import fresh_postgres_database

from popup.annotate.db import Database
from popup.annotations import load_annotations, undistorted
from popup.calibration import CameraCalibration, write_camera_file
from popup.cli import main
from popup.geometry import Camera
from popup.lens import Distortion

FRAMES = Path(__file__).parent / "data" / "annotate" / "kitti" / "image_02" / "0001"
SIZE = (1242, 375)
OPENCV = Distortion("opencv", (-0.2812, 0.0731, 0.00094, -0.00061, -0.0103))
FISHEYE = Distortion("fisheye", (0.0412, -0.0127, 0.0031, -0.00045))
LINES = [{"entry": "length", "points": [[720.0, 265.0], [760.0, 240.0]], "closer_end": 0, "seconds": 3.5},
         {"entry": "width", "points": [[730.0, 268.0], [850.0, 268.0]], "closer_end": None, "seconds": 2.0},
         {"entry": "height", "skipped": True, "reason": "occluded", "seconds": 1.0}]


def camera_file(path: Path, lens: Distortion = OPENCV, size: tuple[int, int] = SIZE, **extra) -> Path:
    """A camera file as ``popup calibrate`` writes it (plus ``extra`` fields)."""
    cal = CameraCalibration(Camera(721.5377, 609.5593, 172.854, *size), lens, 722.1, 720.9, 0.214, 180, 64, 40,
                            (9, 6), 0.025, "checkerboard.mp4")
    write_camera_file(cal, path)
    if extra:
        doc = json.loads(path.read_text())
        path.write_text(json.dumps({**doc, **extra}))
    return path


def create(db, tmp: Path, *args: str) -> int:
    return main(["job", "create", "--db", str(db), "--frames", str(FRAMES), "--target", "car-1=toyota-corolla-2019",
                 "--workers", "1", "--id", "j", "--store", str(tmp / "store"), *args])


@pytest.fixture(params=["sqlite", "postgresql"])
def db_target(request, tmp_path):
    return tmp_path / "popup.db" if request.param == "sqlite" else fresh_postgres_database()


@pytest.mark.parametrize("lens,extra", [
    (OPENCV, {"pitch": 0.2617993877991494, "roll": -0.0174532925, "height": 6.25, "moving": False}),
    (FISHEYE, {}),
])
def test_camera_file_round_trip(db_target, tmp_path, capsys, lens, extra):
    cam = camera_file(tmp_path / "camera.json", lens, **extra)
    assert create(db_target, tmp_path, "--camera", str(cam)) == 0
    out = capsys.readouterr().out
    assert f"camera: f 721.5 px, cx 609.6 cy 172.9, lens {lens.model} k1=" in out
    db = Database(db_target)
    (w,) = db.workers("j")
    frame = db.frames("j")[0]["id"]
    assert db.add_submission("s1", w["token"], frame, "car-1", {"crop": [700, 170, 870, 280], "lines": LINES})
    dest = tmp_path / "out" / "ann.json"
    assert main(["job", "export", "--db", str(db_target), "j", "--out", str(dest)]) == 0
    ann = load_annotations(dest)
    c = ann.camera
    assert abs(c.f - 721.5377) < 1e-9 and abs(c.cx - 609.5593) < 1e-9 and abs(c.cy - 172.854) < 1e-9
    assert c.distortion is not None and c.distortion.model == lens.model
    np.testing.assert_allclose(c.distortion.coefficients, lens.coefficients, rtol=0, atol=1e-9)
    for key in ("pitch", "roll", "height", "moving"):
        assert getattr(c, key) == extra.get(key)
    # the lines stay in source pixels, as drawn on the distorted frames; reconstruct undistorts them
    (s,) = ann.submissions
    np.testing.assert_allclose(s.lines[0].points, LINES[0]["points"], atol=1e-9)
    ideal = undistorted(ann).submissions[0].lines[0].points
    assert np.abs(ideal - s.lines[0].points).max() > 1.0
    capsys.readouterr()
    assert main(["job", "status", "--db", str(db_target), "j", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["camera"]["distortion"] == lens.to_json() and st["camera_line"].startswith("camera: f 721.5 px")


def test_options_override_the_file_and_no_camera_says_so(db_target, tmp_path, capsys):
    cam = camera_file(tmp_path / "camera.json")
    assert create(db_target, tmp_path, "--camera", str(cam), "--focal", "700", "--cy", "180.5") == 0
    dest = tmp_path / "ann.json"
    assert main(["job", "export", "--db", str(db_target), "j", "--out", str(dest)]) == 0
    c = load_annotations(dest).camera
    assert (c.f, c.cx, c.cy) == (700.0, 609.5593, 180.5) and c.distortion == OPENCV
    assert main(["job", "create", "--db", str(db_target), "--frames", str(FRAMES), "--target", "car-1=car",
                 "--workers", "1", "--id", "plain", "--store", str(tmp_path / "store")]) == 0
    out = capsys.readouterr().out
    assert "camera: unknown, f estimated from the lines, principal point at the image centre (621, 187.5)" in out
    assert main(["job", "export", "--db", str(db_target), "plain", "--out", str(dest)]) == 0
    doc = json.loads(dest.read_text())
    assert doc["camera"] == {"f": None, "cx": 621.0, "cy": 187.5}  # as before the camera file existed


def _bad_files(tmp: Path) -> list[tuple[Path, str, str]]:
    """(camera file, the field the error names, words of the message)."""
    good = json.loads(camera_file(tmp / "good.json").read_text())

    def write(name: str, doc) -> Path:
        p = tmp / name
        p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
        return p

    lens = good["distortion"]
    return [
        (tmp / "missing.json", "", "file not found"),
        (write("text.json", "f=721"), "", "JSON"),
        (write("tracks.json", {**good, "format": "popup.tracks/1"}), "format", "not a camera file"),
        (write("f.json", {**good, "f": -5}), "f", "positive"),
        (write("k.json", {**good, "distortion": {**lens, "coefficients": lens["coefficients"][:4]}}),
         "distortion.coefficients", "takes 5 coefficients"),
        (write("model.json", {**good, "distortion": {**lens, "model": "division"}}), "distortion.model",
         "unknown distortion model"),
        (write("pitch.json", {**good, "pitch": math.radians(95)}), "pitch", "(-90, 90) degrees"),
        (write("height.json", {**good, "height": -2.0}), "height", "positive number of metres"),
        (write("moving.json", {**good, "moving": "yes"}), "moving", "true, false or null"),
        (camera_file(tmp / "size.json", size=(1280, 720)), "image_size", "calibrated at 1280x720 px, the frames are "
                                                                         "1242x375"),
    ]


def test_bad_camera_file_is_one_line_and_makes_nothing(tmp_path, capsys):
    for path, field, words in _bad_files(tmp_path):
        db, store = tmp_path / f"{path.stem}.db", tmp_path / "store"
        assert main(["job", "create", "--db", str(db), "--frames", str(FRAMES), "--target", "car-1=car",
                     "--camera", str(path), "--id", "x", "--store", str(store)]) == 2, path
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert (f"{path}: {field}: " if field else f"{path}: ") in err, err
        assert words in err, (path, err)
        assert not db.exists() and not Path(str(db) + "-wal").exists() and not (store / "x").exists(), path


def test_bad_camera_file_leaves_an_existing_database_without_the_job(db_target, tmp_path, capsys):
    assert create(db_target, tmp_path) == 0
    bad = camera_file(tmp_path / "pitch.json", pitch=2.0)
    assert main(["job", "create", "--db", str(db_target), "--frames", str(FRAMES), "--target", "car-1=car",
                 "--camera", str(bad), "--id", "second", "--store", str(tmp_path / "store")]) == 2
    assert "pitch.json: pitch: expected an angle in (-90, 90) degrees" in capsys.readouterr().err
    db = Database(db_target)
    assert [j["id"] for j in db.jobs()] == ["j"] and not (tmp_path / "store" / "second").exists()


def test_video_job_with_a_camera_file(tmp_path):
    """``popup job create --video crash.mp4 --camera camera.json``: the lens reaches the export of a video job."""
    import cv2

    video = tmp_path / "crash.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    for i in range(10):
        writer.write(np.full((240, 320, 3), 20 * i, np.uint8))
    writer.release()
    cam = camera_file(tmp_path / "camera.json", FISHEYE, size=(320, 240), moving=True)
    db = tmp_path / "v.db"
    assert main(["job", "create", "--db", str(db), "--video", str(video), "--camera", str(cam), "--target",
                 "car-1=car", "--workers", "1", "--id", "v"]) == 0
    assert main(["job", "export", "--db", str(db), "v", "--out", str(tmp_path / "ann.json")]) == 0
    c = load_annotations(tmp_path / "ann.json").camera
    assert c.distortion == FISHEYE and c.moving is True and abs(c.f - 721.5377) < 1e-9

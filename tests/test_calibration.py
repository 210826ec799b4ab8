"""Checkerboard calibration on views rendered through a known lens, and the camera file's rules.

The views are rendered here, exactly: every pixel's 3x3 sub-samples are
undistorted through the true lens (:func:`popup.lens.undistort_points`), their
rays cut the board's plane and the checker pattern is read there.  Pixel
centres are at integer coordinates (OpenCV's convention, like KITTI's
calibration files).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from popup.calibration import (
    CameraCalibration,
    calibrate,
    calibrate_cli,
    camera_file_document,
    parse_board,
    read_camera_file,
    write_camera_file,
)
from popup.errors import InputError
from popup.geometry import Camera
from popup.lens import Distortion, distort_points, image_grid, max_displacement_px, undistort_points

BOARD = (9, 6)
SQUARE_M = 0.025
TRUE_CAMERA = Camera(520.0, 322.4, 236.7, 640, 480)
TRUE_LENS = Distortion("opencv", (-0.26, 0.075, 0.0008, -0.0005, -0.008))  # a wide dash-cam: ~80 px at corners
FISHEYE_CAMERA = Camera(360.0, 318.2, 241.9, 640, 480)
FISHEYE_LENS = Distortion("fisheye", (-0.012, -0.004, 0.002, -0.0006))
N_VIEWS = 14


def _rotation(ax: float, ay: float, az: float) -> np.ndarray:
    """``Rz(az) Ry(ay) Rx(ax)`` [rad]."""
    return (cv2.Rodrigues(np.array([0.0, 0.0, az]))[0] @ cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
            @ cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0])


def _board_poses(camera: Camera, lens: Distortion, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` board poses (camera_from_board R, t): centres on a 3x3 grid over the image, then anywhere,
    tilted up to 35 degrees, each with the whole board and its margin inside the image."""
    rng = np.random.default_rng(seed)
    cols, rows = BOARD
    centre = np.array([(cols - 1) * SQUARE_M / 2, (rows - 1) * SQUARE_M / 2, 0.0])
    outline = np.array([[-2, -2, 0], [cols + 1, -2, 0], [cols + 1, rows + 1, 0], [-2, rows + 1, 0]]) * SQUARE_M
    size = np.array([camera.width, camera.height])
    targets = [np.array([a, b]) for a in (0.2, 0.5, 0.8) for b in (0.22, 0.5, 0.78)]
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    while len(poses) < n:
        aim = targets[len(poses)] if len(poses) < len(targets) else rng.uniform(0.2, 0.8, 2)
        aim = aim + rng.normal(0, 0.02, 2)
        R = _rotation(*np.radians(rng.uniform([-35, -35, -20], [35, 35, 20])))
        ideal = undistort_points(aim * size, camera, lens)
        distance = rng.uniform(0.4, 0.6) * camera.f / 520.0  # the board about as large in every camera
        position = distance * np.array([*((ideal - [camera.cx, camera.cy]) / camera.f), 1.0])
        t = position - R @ centre
        cam = outline @ R.T + t
        if np.any(cam[:, 2] < 0.1):
            continue
        src = distort_points(cam[:, :2] / cam[:, 2:] * camera.f + [camera.cx, camera.cy], camera, lens)
        if np.all(np.isfinite(src)) and np.all((src > 4) & (src < size - 4)):
            poses.append((R, t))
    return poses


@functools.cache
def _pixel_rays(camera: Camera, lens: Distortion) -> np.ndarray:
    """The rays (normalised, z = 1) of 2x2 sub-samples of every pixel through the lens, ``(H * W * 4, 3)``."""
    sub = np.array([-0.25, 0.25])
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    su, sv = np.broadcast_arrays(u[..., None, None] + sub[None, None, None, :], v[..., None, None] + sub[:, None])
    ideal = undistort_points(np.stack([su.ravel(), sv.ravel()], axis=-1), camera, lens)
    return np.concatenate([(ideal - [camera.cx, camera.cy]) / camera.f, np.ones((len(ideal), 1))], axis=1)


def render_views(camera: Camera, lens: Distortion, n: int = N_VIEWS, seed: int = 0) -> list[np.ndarray]:
    """Grey 8-bit views of the board through ``lens``, 2x2 supersampled, with a little seeded noise."""
    rng = np.random.default_rng(seed + 1)
    rays = _pixel_rays(camera, lens)
    cols, rows = BOARD
    views = []
    for R, t in _board_poses(camera, lens, n, seed):
        origin = -R.T @ t  # camera centre in board coordinates
        d = rays @ R  # = (R^T ray) per row
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -origin[2] / d[:, 2]
            xy = origin[:2] + lam[:, None] * d[:, :2]
        a = np.floor(xy[:, 0] / SQUARE_M) + 1
        b = np.floor(xy[:, 1] / SQUARE_M) + 1
        inside = (a >= 0) & (a <= cols) & (b >= 0) & (b <= rows) & (lam > 0)
        margin = (a >= -1) & (a <= cols + 1) & (b >= -1) & (b <= rows + 1) & (lam > 0)
        value = np.where(margin, 235.0, 110.0)  # white margin round the board, a grey wall beyond
        value = np.where(inside & ((a + b) % 2 == 0), 25.0, value)
        value = np.where(np.isfinite(value), value, 110.0)
        image = value.reshape(camera.height, camera.width, 4).mean(axis=2)
        image += rng.normal(0, 1.5, image.shape)
        views.append(np.clip(image, 0, 255).round().astype(np.uint8))
    return views


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    return render_views(TRUE_CAMERA, TRUE_LENS)


@pytest.fixture(scope="module")
def png_folder(views, tmp_path_factory):
    folder = tmp_path_factory.mktemp("board-png")
    for k, image in enumerate(views):
        assert cv2.imwrite(str(folder / f"view{k:02d}.png"), image)
    return folder


@pytest.fixture(scope="module")
def mp4_video(views, tmp_path_factory):
    path = tmp_path_factory.mktemp("board-mp4") / "checkerboard.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (TRUE_CAMERA.width, TRUE_CAMERA.height))
    assert writer.isOpened()
    for image in views:
        for _ in range(2):  # each view held for two frames, as a hand-held board would be
            writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def lens_error_px(cal: CameraCalibration, camera: Camera, lens: Distortion, inset: float = 0.0) -> float:
    """Largest angle, in the true camera's pixels, between the estimated and the true ray of a source pixel.

    Over the image less ``inset`` (a fraction of each side) on every border; each model's rays are
    normalised by its own intrinsics, so this measures the whole camera model, f and lens together.
    """
    grid = image_grid(camera, 8.0)
    lo, hi = inset * np.array([camera.width, camera.height]), (1 - inset) * np.array([camera.width, camera.height])
    grid = grid[np.all((grid >= lo) & (grid <= hi), axis=1)]
    true = (undistort_points(grid, camera, lens) - [camera.cx, camera.cy]) / camera.f
    est_cam = cal.camera
    est = (undistort_points(grid, est_cam, cal.distortion) - [est_cam.cx, est_cam.cy]) / est_cam.f
    return float(np.nanmax(np.hypot(*((est - true) * camera.f).T)))


def _check(cal: CameraCalibration, camera: Camera, lens: Distortion, tol_f: float, tol_c: float,
           tol_covered: float, tol_image: float | None):
    """f, cx, cy [px] within their tolerances; the model's ray error [px] within ``tol_covered`` where
    the views put board corners (the central 80% of each axis) and ``tol_image`` out to the image's corners."""
    assert abs(cal.camera.f - camera.f) < tol_f
    assert abs(cal.camera.cx - camera.cx) < tol_c
    assert abs(cal.camera.cy - camera.cy) < tol_c
    assert lens_error_px(cal, camera, lens, inset=0.1) < tol_covered
    if tol_image is not None:
        assert lens_error_px(cal, camera, lens) < tol_image
    assert (cal.camera.width, cal.camera.height) == (camera.width, camera.height)


def test_lens_is_strong():
    assert max_displacement_px(TRUE_CAMERA, TRUE_LENS) > 60
    assert max_displacement_px(FISHEYE_CAMERA, FISHEYE_LENS) > 150


def test_calibrate_png_folder(png_folder):
    cal = calibrate(png_folder, BOARD, SQUARE_M)
    assert (cal.images_read, cal.images_found, cal.images_used) == (N_VIEWS, N_VIEWS, N_VIEWS)
    # Rendered views (2x2 sub-samples, 1.5 grey levels of noise): corners to about a tenth of a pixel.
    assert cal.rms_px < 0.2
    _check(cal, TRUE_CAMERA, TRUE_LENS, tol_f=1.5, tol_c=1.5, tol_covered=1.0, tol_image=3.0)
    assert abs(cal.fx - TRUE_CAMERA.f) < 1.5 and abs(cal.fy - TRUE_CAMERA.f) < 1.5


def test_calibrate_mp4(mp4_video):
    cal = calibrate(mp4_video, BOARD, SQUARE_M)
    assert cal.images_read == 2 * N_VIEWS and cal.images_found == 2 * N_VIEWS
    # mp4v's compression moves the corners a little (measured 0.12 px RMS, 0.11 from the PNGs).
    assert cal.rms_px < 0.3
    _check(cal, TRUE_CAMERA, TRUE_LENS, tol_f=3.0, tol_c=3.0, tol_covered=2.0, tol_image=5.0)


@pytest.mark.slow
def test_calibrate_fisheye(tmp_path):
    for k, image in enumerate(render_views(FISHEYE_CAMERA, FISHEYE_LENS, n=20, seed=4)):
        cv2.imwrite(str(tmp_path / f"{k:02d}.png"), image)
    cal = calibrate(tmp_path, BOARD, SQUARE_M, model="fisheye")
    assert cal.distortion.model == "fisheye" and cal.rms_px < 0.2 and cal.images_found >= 18
    # Four fisheye coefficients are loosely held by boards that never reach the image's corners (out
    # there, 60 degrees off-axis, the fits of seeds 3-5 differ from the truth by 10-33 px), so only
    # the region the views cover is checked: 0.3-2.0 px over seeds 3-5, 2.5 allowed.
    _check(cal, FISHEYE_CAMERA, FISHEYE_LENS, tol_f=1.5, tol_c=1.5, tol_covered=2.5, tol_image=None)


def test_cli_writes_a_camera_file_the_reader_accepts(png_folder, tmp_path):
    out = tmp_path / "camera.json"
    cal = calibrate_cli(png_folder, "9x6", 0.025, out, progress=False)
    doc = json.loads(out.read_text())
    assert doc["format"] == "popup.camera/1" and doc["images_used"] == N_VIEWS
    assert doc["distortion"]["model"] == "opencv" and len(doc["distortion"]["coefficients"]) == 5
    assert doc["f"] == pytest.approx(cal.camera.f) and doc["rms_px"] == pytest.approx(cal.rms_px)
    back = read_camera_file(out)
    assert back.camera == cal.camera and back.distortion == cal.distortion


def test_hand_written_camera_file(tmp_path):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"format": "popup.camera/1", "f": 700, "cx": 640, "cy": 360, "image_size": [1280, 720]}))
    back = read_camera_file(path)
    assert back.camera == Camera(700.0, 640.0, 360.0, 1280, 720) and back.distortion is None


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("text, message", [("9by6", "COLSxROWS"), ("9x", "COLSxROWS"), ("1x6", "at least 2x2"),
                                           ("-9x6", "COLSxROWS"), ("", "COLSxROWS")])
def test_bad_board(text, message):
    with pytest.raises(InputError, match=message) as info:
        parse_board(text)
    assert info.value.path == "--board"


@pytest.mark.parametrize("square", [0.0, -0.025, float("nan"), float("inf")])
def test_bad_square(png_folder, square, tmp_path):
    with pytest.raises(InputError, match="positive square size") as info:
        calibrate_cli(png_folder, "9x6", square, tmp_path / "c.json", progress=False)
    assert info.value.path == "--square"
    assert not (tmp_path / "c.json").exists()


def test_unknown_model(png_folder, tmp_path):
    with pytest.raises(InputError, match="unknown lens model 'kannala'"):
        calibrate_cli(png_folder, "9x6", 0.025, tmp_path / "c.json", model="kannala", progress=False)


def test_missing_source(tmp_path):
    with pytest.raises(InputError, match="not found"):
        calibrate_cli(tmp_path / "nothing.mp4", "9x6", 0.025, tmp_path / "c.json", progress=False)


def test_undecodable_video(tmp_path):
    video = tmp_path / "broken.mp4"
    video.write_bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="OpenCV cannot decode this video") as info:
        calibrate_cli(video, "9x6", 0.025, tmp_path / "c.json", progress=False)
    assert "\n" not in str(info.value) and str(video) in str(info.value)
    assert not (tmp_path / "c.json").exists()


def test_board_never_found(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(folder / f"{k}.png"), rng.integers(0, 256, (120, 160), dtype=np.uint8))
    with pytest.raises(InputError) as info:
        calibrate_cli(folder, "9x6", 0.025, tmp_path / "c.json", progress=False)
    assert str(info.value).endswith("--board: read 3 images, board 9x6 found in 0")
    assert not (tmp_path / "c.json").exists()


def test_wrong_board_size_is_never_found(views, tmp_path):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"{k}.png"), views[k])
    with pytest.raises(InputError, match="read 3 images, board 7x5 found in 0"):
        calibrate_cli(tmp_path, "7x5", 0.025, tmp_path / "c.json", progress=False)
    assert not (tmp_path / "c.json").exists()


def test_too_few_views(views, tmp_path):
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"{k}.png"), views[k])
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 128, np.uint8))
    with pytest.raises(InputError, match="read 3 images, board 9x6 found in 2 \\(calibration needs at least 4\\)"):
        calibrate(tmp_path, BOARD, SQUARE_M)


def test_empty_folder_and_mixed_sizes(views, tmp_path):
    with pytest.raises(InputError, match="no images in this folder"):
        calibrate(tmp_path, BOARD, SQUARE_M)
    cv2.imwrite(str(tmp_path / "a.png"), views[0])
    cv2.imwrite(str(tmp_path / "b.png"), views[1][:240, :320])
    with pytest.raises(InputError, match="image is 320x240, the first was 640x480"):
        calibrate(tmp_path, BOARD, SQUARE_M)


def test_out_is_a_folder(png_folder, tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        calibrate_cli(png_folder, "9x6", 0.025, tmp_path, progress=False)


GOOD = {"format": "popup.camera/1", "f": 700.0, "cx": 640.0, "cy": 360.0, "image_size": [1280, 720],
        "distortion": {"model": "opencv", "coefficients": [-0.1, 0.01, 0.0, 0.0, 0.0]}, "rms_px": 0.2}


@pytest.mark.parametrize("change, field, message", [
    ({"format": "popup.tracks/1"}, "format", "not a camera file"),
    ({"format": None}, "format", "not a camera file"),
    ({"format": "popup.camera/2"}, "format", "unsupported camera file version"),
    ({"f": -700.0}, "f", "positive"),
    ({"f": None}, "f", "finite number"),
    ({"f": "700"}, "f", "finite number"),
    ({"cx": True}, "cx", "finite number"),
    ({"cy": None}, "cy", "finite number"),
    ({"image_size": [1280]}, "image_size", "two positive integers"),
    ({"image_size": [1280.5, 720]}, "image_size", "two positive integers"),
    ({"image_size": [0, 720]}, "image_size", "two positive integers"),
    ({"distortion": {"model": "opencv", "coefficients": [0.1, 0.0, 0.0, 0.0]}}, "distortion.coefficients",
     "takes 5 coefficients"),
    ({"distortion": {"model": "division", "coefficients": [0.1]}}, "distortion.model", "unknown distortion model"),
    ({"rms_px": -1.0}, "rms_px", ">= 0"),
    ({"fx": 0}, "fx", "positive"),
])
def test_bad_camera_file(tmp_path, change, field, message):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({**GOOD, **change}))
    with pytest.raises(InputError, match=message) as info:
        read_camera_file(path)
    assert info.value.path == field and info.value.file == str(path)
    assert "\n" not in str(info.value)


def test_camera_file_that_is_not_json_or_not_an_object(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text("[1, 2, 3]")
    with pytest.raises(InputError, match="not a camera file"):
        read_camera_file(path)
    path.write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        read_camera_file(path)
    with pytest.raises(InputError, match="file not found"):
        read_camera_file(tmp_path / "none.json")


def test_document_round_trips_without_extra_fields(tmp_path):
    cal = CameraCalibration(Camera(701.5, 640.25, 359.75, 1280, 720), Distortion("fisheye", (0.1, 0.0, -0.01, 0.002)),
                            700.0, 703.0, 0.3, 50, 20, 20, (9, 6), 0.025, "x.mp4")
    write_camera_file(cal, tmp_path / "c.json")
    assert read_camera_file(tmp_path / "c.json") == (cal.camera, cal.distortion, None, None, None, None)
    assert "mean of fx and fy" in camera_file_document(cal)["note"]


def test_a_camera_file_may_say_the_pose_and_reconstruct_takes_it(tmp_path):
    """A calibrated pole camera whose mounting is surveyed: pitch, roll [rad], height [m] and moving in the
    camera file reach the annotations that popup reconstruct --camera estimates with."""
    from popup.annotations import load_annotations, with_camera

    doc = {"format": "popup.camera/1", "f": 1000.0, "cx": 640.0, "cy": 360.0, "image_size": [1280, 720],
           "pitch": 0.26, "roll": -0.01, "height": 6.5, "moving": False}
    (tmp_path / "c.json").write_text(json.dumps(doc))
    cam = read_camera_file(tmp_path / "c.json")
    assert (cam.pitch, cam.roll, cam.height, cam.moving) == (0.26, -0.01, 6.5, False)
    ann = load_annotations(Path(__file__).resolve().parents[1] / "scenes" / "synthetic-crash" / "annotations.json")
    got = with_camera(ann, cam.camera.f, pitch=cam.pitch, roll=cam.roll, height=cam.height, moving=cam.moving).camera
    assert (got.pitch, got.roll, got.height, got.moving) == (0.26, -0.01, 6.5, False)
    for key, value, message in (("pitch", 1.6, r"\(-90, 90\) degrees"), ("height", -2.0, "positive number of metres"),
                                ("moving", "no", "true, false or null")):
        (tmp_path / "bad.json").write_text(json.dumps({**doc, key: value}))
        with pytest.raises(InputError, match=message) as info:
            read_camera_file(tmp_path / "bad.json")
        assert info.value.path == key


def test_long_video_is_searched_at_even_spacing(mp4_video, monkeypatch):
    """A long video is searched at most MAX_FRAMES_SEARCHED times, evenly spaced (here 28 frames, 10 searched)."""
    import popup.calibration as calibration

    monkeypatch.setattr(calibration, "MAX_FRAMES_SEARCHED", 10)
    cal = calibrate(mp4_video, BOARD, SQUARE_M)
    assert cal.images_read == 10 and cal.images_found == 10  # frames 0, 3, ..., 27
    _check(cal, TRUE_CAMERA, TRUE_LENS, tol_f=3.0, tol_c=3.0, tol_covered=2.0, tol_image=5.0)


def test_unreadable_image_in_folder(views, tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), views[0])
    (tmp_path / "b.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot read this image") as info:
        calibrate(tmp_path, BOARD, SQUARE_M)
    assert info.value.file == str(tmp_path / "b.png")

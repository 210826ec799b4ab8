"""Lens distortion: round trips over the whole image, agreement with OpenCV, and every bad-input rule."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from popup.errors import InputError
from popup.geometry import Camera
from popup.lens import Distortion, distort_points, image_grid, max_displacement_px, parse_distortion, undistort_points

# A 71-degree dash-cam with strong barrel distortion (about 210 px at the corners) and a
# 150-degree-diagonal fisheye; both in the range real calibrations of such lenses give.
DASHCAM = Camera(900.0, 645.3, 352.1, 1280, 720)
WIDE = Distortion("opencv", (-0.28, 0.08, 0.0012, -0.0007, -0.01))
FISHEYE_CAM = Camera(600.0, 641.0, 358.5, 1280, 720)
FISHEYE = Distortion("fisheye", (-0.0145, -0.0098, 0.0084, -0.0028))
CASES = [(DASHCAM, WIDE), (FISHEYE_CAM, FISHEYE)]


@pytest.mark.parametrize("camera, lens", CASES)
def test_round_trip_over_the_image(camera, lens):
    source = image_grid(camera, 4.0)
    ideal = undistort_points(source, camera, lens)
    assert np.all(np.isfinite(ideal)), "every source pixel of these lenses has a pinhole point"
    back = distort_points(ideal, camera, lens)
    assert np.max(np.hypot(*(back - source).T)) < 0.01
    # ...and the other way: the ideal points of the image's source pixels, distorted then undistorted.
    again = undistort_points(distort_points(ideal, camera, lens), camera, lens)
    assert np.max(np.hypot(*(again - ideal).T)) < 0.01


@pytest.mark.parametrize("camera, lens", CASES)
def test_lens_is_strong(camera, lens):
    """The round trip is tested on lenses that move corner pixels by a lot, not on near-pinholes."""
    assert max_displacement_px(camera, lens) > 150


@pytest.mark.parametrize("camera, lens", CASES)
def test_agrees_with_opencv_projection(camera, lens):
    rng = np.random.default_rng(0)
    ideal = undistort_points(image_grid(camera, 16.0), camera, lens)
    rays = np.concatenate([(ideal - [camera.cx, camera.cy]) / camera.f, np.ones((len(ideal), 1))], axis=1)
    points = (rays * rng.uniform(1, 50, (len(rays), 1)))[:, None, :]  # any depth along each ray
    K = np.array([[camera.f, 0, camera.cx], [0, camera.f, camera.cy], [0, 0, 1.0]])
    if lens.model == "opencv":
        cv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, lens.cv_coefficients)
    else:
        cv, _ = cv2.fisheye.projectPoints(points, np.zeros(3), np.zeros(3), K, lens.cv_coefficients)
    ours = distort_points(ideal, camera, lens)
    assert np.max(np.hypot(*(cv[:, 0] - ours).T)) < 1e-6


def test_opencv_undistort_agrees_with_opencv_iterated():
    source = image_grid(DASHCAM, 32.0)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-12)
    cv = cv2.undistortPoints(source[:, None], DASHCAM.K, WIDE.cv_coefficients, P=DASHCAM.K, criteria=criteria)[:, 0]
    ours = undistort_points(source, DASHCAM, WIDE)
    assert np.max(np.hypot(*(cv - ours).T)) < 0.01


def test_no_distortion_is_the_identity():
    p = np.array([[3.0, 4.0], [100.5, 20.25]])
    assert np.array_equal(undistort_points(p, DASHCAM, None), p)
    assert np.array_equal(distort_points(p, DASHCAM, None), p)
    zero = Distortion("opencv", (0.0,) * 5)
    np.testing.assert_allclose(undistort_points(p, DASHCAM, zero), p, atol=1e-9)


def test_past_the_fold_is_nan():
    """A source pixel outside what the barrel lens can image has no pinhole point."""
    strong = Distortion("opencv", (-0.5, 0.0, 0.0, 0.0, 0.0))  # r (1 - 0.5 r^2) peaks at 0.544
    far = np.array([[DASHCAM.cx + 0.6 * DASHCAM.f, DASHCAM.cy]])
    assert np.all(np.isnan(undistort_points(far, DASHCAM, strong)))
    near = np.array([[DASHCAM.cx + 0.3 * DASHCAM.f, DASHCAM.cy]])
    assert np.all(np.isfinite(undistort_points(near, DASHCAM, strong)))


def test_parse_round_trip():
    for lens in (WIDE, FISHEYE):
        assert parse_distortion(lens.to_json(), "c.json", "camera.distortion") == lens
    assert parse_distortion({"model": "fisheye", "coefficients": [0, 0, 0, 1]}, None, "d").coefficients == (0, 0, 0, 1)


@pytest.mark.parametrize("obj, where, message", [
    ([0.1, 0.2], "camera.distortion", "expected an object"),
    ({"model": "kannala", "coefficients": [0, 0, 0, 0]}, "camera.distortion.model", "unknown distortion model 'kan"),
    ({"coefficients": [0, 0, 0, 0, 0]}, "camera.distortion.model", "unknown distortion model None"),
    ({"model": "opencv", "coefficients": [0, 0, 0, 0]}, "camera.distortion.coefficients", "takes 5 coefficients"),
    ({"model": "fisheye", "coefficients": [0, 0, 0, 0, 0]}, "camera.distortion.coefficients", "takes 4 coefficients"),
    ({"model": "opencv", "coefficients": "0 0 0 0 0"}, "camera.distortion.coefficients", "found str"),
    ({"model": "opencv"}, "camera.distortion.coefficients", "found NoneType"),
    ({"model": "opencv", "coefficients": [0, 0, "x", 0, 0]}, "camera.distortion.coefficients[2]", "p1"),
    ({"model": "opencv", "coefficients": [0, 0, 0, True, 0]}, "camera.distortion.coefficients[3]", "p2"),
    ({"model": "fisheye", "coefficients": [0, float("nan"), 0, 0]}, "camera.distortion.coefficients[1]", "finite"),
    ({"model": "fisheye", "coefficients": [0, 0, float("inf"), 0]}, "camera.distortion.coefficients[2]", "finite"),
    ({"model": "fisheye", "coefficients": [0, 0, 0, 0], "k5": 1}, "camera.distortion.k5", "unknown field"),
])
def test_bad_distortion(obj, where, message):
    with pytest.raises(InputError, match=message) as info:
        parse_distortion(obj, "job.json", "camera.distortion")
    assert info.value.path == where
    assert info.value.file == "job.json"
    assert "\n" not in str(info.value)

"""Camera calibration from a checkerboard, and the camera file the other commands read.

:func:`calibrate` finds a checkerboard (OpenCV's ``findChessboardCorners``,
refined with ``cornerSubPix``) in a video or a folder of images and fits
the intrinsics and the lens (``cv2.calibrateCamera``, or
``cv2.fisheye.calibrate``); :func:`write_camera_file` and
:func:`read_camera_file` are the ``popup.camera/1`` format:

```json
{"format": "popup.camera/1",
 "f": 912.4, "cx": 640.7, "cy": 358.1, "image_size": [1280, 720],
 "distortion": {"model": "opencv", "coefficients": [-0.28, 0.08, 0.001, -0.0007, -0.01]},
 "fx": 913.0, "fy": 911.9, "rms_px": 0.21,
 "images_read": 180, "images_found": 64, "images_used": 40,
 "board": "9x6", "square_m": 0.025, "source": "checkerboard.mp4",
 "note": "..."}
```

Popup's camera has square pixels (:class:`popup.geometry.Camera`).  For the
``opencv`` model the stored ``f``, ``cx``, ``cy`` and ``distortion`` come from
a fit with ``fx = fy`` (``CALIB_FIX_ASPECT_RATIO``), so the coefficients are
the ones that go with that ``f``; ``fx`` and ``fy`` of a second, free fit are
kept for reference (real sensors differ by well under 1%).  OpenCV's fisheye
fit cannot fix the aspect ratio: there ``f`` is the mean of its ``fx`` and
``fy``.  ``rms_px`` is the RMS reprojection error of the stored model over
the corners of the views used.  Only ``format``, ``f``, ``cx``, ``cy`` and
``image_size`` are required of a hand-written file.

``board`` counts *inner* corners (OpenCV's ``patternSize``): a 9x6 board has
10x7 squares.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .annotations import camera_pose
from .errors import InputError
from .files import read_json, write_json
from .geometry import Camera
from .jsondoc import JsonDoc
from .lens import MODELS, Distortion, parse_distortion

FORMAT = "popup.camera/1"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MIN_VIEWS = 4
"""Fewest views with the board found for a calibration."""
MAX_VIEWS = 40
"""At most this many views, spread over the source, enter the fit (its cost grows with them)."""
MAX_FRAMES_SEARCHED = 300
"""At most this many video frames, evenly spaced, are searched for the board."""


class CameraFile(NamedTuple):
    """What a camera file gives the other commands: the pinhole [px] and the lens (``None``: none), and
    when the file says them, the camera's pose over the ground as ``popup.annotations/1`` has it:
    ``pitch``, ``roll`` [rad, pitch positive looking down], ``height`` [m] and ``moving``."""

    camera: Camera
    distortion: Distortion | None
    pitch: float | None = None
    roll: float | None = None
    height: float | None = None
    moving: bool | None = None


class CameraCalibration(NamedTuple):
    """A calibration's result.

    ``camera`` and ``distortion`` are the model Popup uses (square pixels);
    ``fx``, ``fy`` [px] the free-aspect focal lengths; ``rms_px`` [px] the RMS
    reprojection error; ``images_read`` images (or video frames) searched,
    ``images_found`` with the board, ``images_used`` in the fit.
    """

    camera: Camera
    distortion: Distortion
    fx: float
    fy: float
    rms_px: float
    images_read: int
    images_found: int
    images_used: int
    board: tuple[int, int]
    square_m: float
    source: str


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` to ``(9, 6)``: inner corners along the board's two sides, each at least 2."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not match:
        raise InputError(None, "--board", f"expected inner corners as COLSxROWS, like 9x6, got {text!r}")
    cols, rows = int(match.group(1)), int(match.group(2))
    if cols < 2 or rows < 2:
        raise InputError(None, "--board", f"a board needs at least 2x2 inner corners, got {cols}x{rows}")
    return cols, rows


def _images(source: Path) -> Iterator[tuple[str, NDArray[Any] | None]]:
    """Grey images of a folder (name order) or a video (evenly spaced frames); ``None`` for an unreadable file."""
    import cv2

    if source.is_dir():
        for path in sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            yield path.name, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        return
    cap = cv2.VideoCapture(str(source))
    try:
        ok, image = cap.read() if cap.isOpened() else (False, None)
        if not ok or image is None:
            raise InputError(source, "", "OpenCV cannot decode this video")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        step = max(1, math.ceil(count / MAX_FRAMES_SEARCHED)) if count > 0 else 1
        n = 0
        while ok and image is not None:
            if n % step == 0:
                yield f"frame {n}", cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            ok, image = cap.read()
            n += 1
    finally:
        cap.release()


def _find_board(gray: NDArray[Any], board: tuple[int, int]) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners ``(cols * rows, 2)`` [px, OpenCV's pixel centres], or ``None``."""
    import cv2

    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not found:
        return None
    # Half the smallest corner spacing bounds the refinement window, so it never reaches the next corner.
    spacing = np.linalg.norm(np.diff(np.reshape(corners, (board[1], board[0], 2)), axis=1), axis=-1).min()
    half = int(np.clip(spacing / 2 - 1, 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-3)
    refined = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return np.asarray(refined, dtype=np.float32).reshape(-1, 2)


def _board_views(source: Path, board: tuple[int, int], progress: bool
                 ) -> tuple[list[NDArray[np.float32]], int, tuple[int, int]]:
    """The corners of every view with the board found, the count of images read and their size [px]."""
    found: list[NDArray[np.float32]] = []
    size: tuple[int, int] | None = None
    read = 0
    for name, gray in _images(source):
        where = source / name if source.is_dir() else source
        if gray is None:
            raise InputError(where, "", "cannot read this image")
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif size != (gray.shape[1], gray.shape[0]):
            raise InputError(where, "", f"image is {gray.shape[1]}x{gray.shape[0]}, the first was {size[0]}x{size[1]}")
        read += 1
        corners = _find_board(gray, board)
        if corners is not None:
            found.append(corners)
        if progress:
            print(f"\rcalibrate: {read} images, board found in {len(found)}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    if read == 0 or size is None:
        raise InputError(source, "", "no images in this folder" if source.is_dir() else "no frames in this video")
    if len(found) < MIN_VIEWS:
        raise InputError(source, "--board", f"read {read} images, board {board[0]}x{board[1]} found in {len(found)}"
                         + (f" (calibration needs at least {MIN_VIEWS})" if found else ""))
    return found, read, size


def _fit(objects: list[NDArray], used: list[NDArray], size: tuple[int, int], model: str, source: Path
         ) -> tuple[float, NDArray[np.float64], float, float, float, tuple[float, ...]]:
    """OpenCV's fit: RMS [px], K, f, fx, fy [px] and the lens coefficients (see the module docstring)."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if model == "opencv":
        _, free, _, _, _ = cv2.calibrateCamera(objects, used, size, np.eye(3), np.zeros(5), criteria=criteria)
        rms, square, dist, _, _ = cv2.calibrateCamera(objects, used, size, np.eye(3), np.zeros(5),
                                                      flags=cv2.CALIB_FIX_ASPECT_RATIO, criteria=criteria)
        K_free, K = np.asarray(free, dtype=float), np.asarray(square, dtype=float)
        return (float(rms), K, float(K[0, 0]), float(K_free[0, 0]), float(K_free[1, 1]),
                tuple(float(c) for c in np.ravel(dist)[:5]))
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    try:
        rms, fish, dist, _, _ = cv2.fisheye.calibrate([g.astype(np.float64).reshape(1, -1, 3) for g in objects],
                                                      [u.astype(np.float64).reshape(1, -1, 2) for u in used], size,
                                                      np.zeros((3, 3)), np.zeros(4), flags=flags, criteria=criteria)
    except cv2.error as exc:
        raise InputError(source, "", f"the fisheye fit failed: {str(exc).strip().splitlines()[-1]}") from None
    K = np.asarray(fish, dtype=float)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    return float(rms), K, 0.5 * (fx + fy), fx, fy, tuple(float(c) for c in np.ravel(dist)[:4])


def calibrate(source: str | Path, board: tuple[int, int] = (9, 6), square_m: float = 0.025,
              model: str = "opencv", progress: bool = False) -> CameraCalibration:
    """Calibrate a camera from checkerboard views in a video file or a folder of images.

    ``board`` is the count of inner corners, ``square_m`` the side of a
    square [m] (it sets the scale of the views' poses, not the intrinsics);
    ``model`` the lens model of :mod:`popup.lens`.  ``cx``, ``cy`` come in
    OpenCV's pixel convention (the top-left pixel's centre is ``(0, 0)``),
    like KITTI's calibration files.
    """
    source = Path(source)
    if not source.exists():
        raise InputError(source, "", "file or folder not found")
    if model not in MODELS:
        raise InputError(None, "--model", f"unknown lens model {model!r}, expected one of {', '.join(MODELS)}")
    if not (math.isfinite(square_m) and square_m > 0):
        raise InputError(None, "--square", f"expected a positive square size [m], got {square_m}")
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    found, read, size = _board_views(source, board, progress)
    pick = np.unique(np.linspace(0, len(found) - 1, min(MAX_VIEWS, len(found))).round().astype(int))
    used = [found[i] for i in pick]
    rms, K, f, fx, fy, coefficients = _fit([grid] * len(used), used, size, model, source)
    if not (math.isfinite(rms) and f > 0 and all(math.isfinite(c) for c in coefficients)):
        raise InputError(source, "", "the calibration did not converge (use more, and more varied, views)")
    camera = Camera(f, float(K[0, 2]), float(K[1, 2]), size[0], size[1])
    return CameraCalibration(camera, Distortion(model, coefficients), fx, fy, rms, read,  # type: ignore[arg-type]
                             len(found), len(used), (cols, rows), float(square_m), str(source))


def camera_file_document(cal: CameraCalibration) -> dict[str, Any]:
    """The ``popup.camera/1`` JSON document of a calibration."""
    cam = cal.camera
    note = ("f, cx, cy and distortion: a fit with fx = fy (Popup's square pixels); fx, fy: a free fit, for reference"
            if cal.distortion.model == "opencv" else
            "f is the mean of fx and fy (OpenCV's fisheye fit has no fixed aspect ratio)")
    return {"format": FORMAT, "f": cam.f, "cx": cam.cx, "cy": cam.cy, "image_size": [cam.width, cam.height],
            "distortion": cal.distortion.to_json(), "fx": cal.fx, "fy": cal.fy, "rms_px": cal.rms_px,
            "images_read": cal.images_read, "images_found": cal.images_found, "images_used": cal.images_used,
            "board": f"{cal.board[0]}x{cal.board[1]}", "square_m": cal.square_m, "source": cal.source, "note": note}


def write_camera_file(cal: CameraCalibration, path: str | Path) -> Path:
    """Write the camera file atomically."""
    write_json(path, camera_file_document(cal))
    return Path(path)


def _number(doc: dict[str, Any], key: str, path: Path, positive: bool = False, required: bool = True) -> float | None:
    value = doc.get(key)
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(path, key, f"expected a finite number, found {value!r}")
    if positive and value <= 0:
        raise InputError(path, key, f"expected a positive number, found {value!r}")
    return float(value)


def read_camera_file(path: str | Path) -> CameraFile:
    """Read and validate a ``popup.camera/1`` file; :class:`InputError` naming the field."""
    path = Path(path)
    doc = read_json(path)
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if not isinstance(fmt, str) or not fmt.startswith("popup.camera/"):
        raise InputError(path, "format", f"not a camera file (format {fmt!r}, expected '{FORMAT}')")
    if fmt != FORMAT:
        raise InputError(path, "format", f"unsupported camera file version {fmt!r}, this Popup reads '{FORMAT}'")
    f = _number(doc, "f", path, positive=True)
    cx, cy = _number(doc, "cx", path), _number(doc, "cy", path)
    size = doc.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        raise InputError(path, "image_size", f"expected [width, height], two positive integers [px], found {size!r}")
    for key in ("fx", "fy"):
        _number(doc, key, path, positive=True, required=False)
    rms = _number(doc, "rms_px", path, required=False)
    if rms is not None and rms < 0:
        raise InputError(path, "rms_px", f"expected a number >= 0, found {rms}")
    raw = doc.get("distortion")
    distortion = None if raw is None else parse_distortion(raw, path, "distortion")
    assert f is not None and cx is not None and cy is not None
    return CameraFile(Camera(f, cx, cy, size[0], size[1]), distortion, *camera_pose(JsonDoc(path, doc)))


def calibrate_cli(source: str | Path, board: str, square: float, out: str | Path, model: str = "opencv",
                  progress: bool = True) -> CameraCalibration:
    """``popup calibrate SOURCE --board 9x6 --square 0.025 --out camera.json``: validate, calibrate, write."""
    cols_rows = parse_board(board)
    out = Path(out)
    if out.is_dir():
        raise InputError(out, "--out", "is a folder, expected the camera file's path")
    cal = calibrate(source, cols_rows, square, model, progress=progress)
    write_camera_file(cal, out)
    return cal


def summary(cal: CameraCalibration) -> str:
    """One line for the terminal: what was found and how well the model fits."""
    cam = cal.camera
    return (f"board {cal.board[0]}x{cal.board[1]} found in {cal.images_found} of {cal.images_read} images "
            f"({cal.images_used} used); f={cam.f:.2f} px (fx={cal.fx:.2f}, fy={cal.fy:.2f}), "
            f"cx={cam.cx:.2f}, cy={cam.cy:.2f}, {cal.distortion.model} "
            f"{[round(c, 5) for c in cal.distortion.coefficients]}, RMS reprojection error {cal.rms_px:.3f} px")

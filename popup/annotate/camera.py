"""A job's camera: what ``popup job create --camera`` reads, what the job stores, and its one-line summary.

The camera file is ``popup.camera/1`` (:func:`popup.calibration.read_camera_file`: ``f``, ``cx``, ``cy``
[px], ``image_size`` and the lens ``distortion``, OpenCV's conventions in source pixels).  A job also
takes the optional fields of ``popup.annotations/1``'s camera block when the file has them, with that
format's units: ``pitch`` and ``roll`` [rad, pitch positive looking down, each within (-90, 90) degrees],
``height`` above the ground [m] and ``moving`` (true, false or null).  ``--focal``, ``--cx`` and ``--cy``
override the file's intrinsics.  Worker pages show the recorded (distorted) frames unchanged: people draw
what they see, and ``popup reconstruct`` undistorts the lines.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..annotations import CameraSpec
from ..calibration import read_camera_file
from ..errors import InputError
from ..lens import MODELS

ATTITUDE_FIELDS = ("pitch", "roll", "height", "moving")
"""Optional fields a camera file may add for a job, as in ``popup.annotations/1``'s camera block."""


def read_job_camera(path: str | Path) -> tuple[CameraSpec, tuple[int, int]]:
    """The camera a file gives a job, and the image size [px] it was calibrated at; InputError naming the field."""
    cam = read_camera_file(Path(path))
    c = cam.camera
    spec = CameraSpec(c.f, c.cx, c.cy, cam.pitch, cam.roll, cam.height, cam.moving, cam.distortion)
    return spec, (c.width, c.height)


def check_size(path: str | Path, calibrated: tuple[int, int], frames: tuple[int, int]) -> None:
    """Refuse a camera calibrated at another image size than the job's frames (its pixels would not match)."""
    if tuple(calibrated) != tuple(frames):
        raise InputError(path, "image_size", f"the camera was calibrated at {calibrated[0]}x{calibrated[1]} px, the "
                                             f"frames are {frames[0]}x{frames[1]}: calibrate at the video's size")


def columns(cam: CameraSpec | None = None, f: float | None = None, cx: float | None = None,
            cy: float | None = None) -> dict[str, Any]:
    """The job table's camera columns: a file's camera (or None), with ``f``, ``cx``, ``cy`` [px] overriding it.

    None where unknown: ``f`` is then estimated from the lines, ``cx``, ``cy`` are the image centre.
    """
    return {"f": f if f is not None else cam.f if cam else None,
            "cx": cx if cx is not None else cam.cx if cam else None,
            "cy": cy if cy is not None else cam.cy if cam else None,
            "distortion": cam.distortion.to_json() if cam and cam.distortion else None,
            **{f"camera_{k}": getattr(cam, k) if cam else None for k in ATTITUDE_FIELDS}}


def block(job: dict[str, Any]) -> dict[str, Any]:
    """The job's ``popup.annotations/1`` camera block: f, cx, cy (None: estimated / image centre), known extras."""
    out: dict[str, Any] = {"f": job["f"], "cx": job["cx"], "cy": job["cy"]}
    for key in ATTITUDE_FIELDS:
        if job.get(f"camera_{key}") is not None:
            out[key] = job[f"camera_{key}"]
    if job.get("distortion") is not None:
        out["distortion"] = job["distortion"]
    return out


def _lens(d: dict[str, Any]) -> str:
    return f"lens {d['model']} " + " ".join(f"{n}={c:.4g}" for n, c in zip(MODELS[d["model"]], d["coefficients"]))


def summary(job: dict[str, Any]) -> str:
    """One line for the requester: what is known of the camera, and what will be estimated or assumed."""
    cam = block(job)
    w, h = job["width"], job["height"]
    if cam["f"] is None and cam["cx"] is None and cam["cy"] is None and len(cam) == 3:
        return f"camera: unknown, f estimated from the lines, principal point at the image centre ({w / 2:g}, " \
               f"{h / 2:g})"
    parts = [f"f {cam['f']:.1f} px" if cam["f"] is not None else "f estimated from the lines"]
    cx = f"{cam['cx']:.1f}" if cam["cx"] is not None else f"{w / 2:g} (image centre)"
    cy = f"{cam['cy']:.1f}" if cam["cy"] is not None else f"{h / 2:g} (image centre)"
    parts.append(f"cx {cx} cy {cy}")
    parts.append(_lens(cam["distortion"]) if "distortion" in cam else "no lens distortion given")
    if "pitch" in cam:
        parts.append(f"pitch {math.degrees(cam['pitch']):.1f} deg")
    if "roll" in cam:
        parts.append(f"roll {math.degrees(cam['roll']):.1f} deg")
    if "height" in cam:
        parts.append(f"height {cam['height']:.2f} m")
    if "moving" in cam:
        parts.append("moving" if cam["moving"] else "static")
    return "camera: " + ", ".join(parts)


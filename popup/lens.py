"""Lens distortion: source pixels of a real lens to ideal pinhole pixels and back.

Two models, with OpenCV's conventions and coefficients, acting on the
normalised coordinates ``(x, y) = ((u - cx) / f, (v - cy) / f)`` of the
camera's own intrinsics (:class:`popup.geometry.Camera`, square pixels):

``opencv`` ``[k1, k2, p1, p2, k3]`` (``cv2.projectPoints``)
    ``r2 = x^2 + y^2``, ``x' = x (1 + k1 r2 + k2 r2^2 + k3 r2^3) + 2 p1 x y + p2 (r2 + 2 x^2)``,
    ``y' = y (1 + k1 r2 + k2 r2^2 + k3 r2^3) + p1 (r2 + 2 y^2) + 2 p2 x y``.
``fisheye`` ``[k1, k2, k3, k4]`` (``cv2.fisheye.projectPoints``)
    ``theta = atan(r)``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
    ``(x', y') = (theta_d / r) (x, y)``.

*Source* pixels are where the lens put a point in the recorded image
(``u = f x' + cx``); *ideal* pixels are where a pinhole with the same ``K``
would have put it.  Lines people draw live in source pixels; the estimators
work in ideal pixels.  :func:`undistort_points` goes source to ideal,
:func:`distort_points` ideal to source (for overlays and ``popup verify``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .geometry import Camera

MODELS: dict[str, tuple[str, ...]] = {
    "opencv": ("k1", "k2", "p1", "p2", "k3"),
    "fisheye": ("k1", "k2", "k3", "k4"),
}
"""Known distortion models and the names of their coefficients, in file order."""

UNDISTORT_TOLERANCE = 1e-9
"""Newton iterations stop when the normalised residual is below this (about 1e-6 px at f = 1000 px)."""


@dataclass(frozen=True)
class Distortion:
    """A lens: ``model`` (a key of :data:`MODELS`) and its OpenCV ``coefficients`` (dimensionless)."""

    model: Literal["opencv", "fisheye"]
    coefficients: tuple[float, ...]

    def to_json(self) -> dict[str, Any]:
        """The ``camera.distortion`` JSON object."""
        return {"model": self.model, "coefficients": [float(c) for c in self.coefficients]}

    @property
    def cv_coefficients(self) -> NDArray[np.float64]:
        """The coefficients as OpenCV's ``distCoeffs`` array."""
        return np.array(self.coefficients, dtype=float)


def parse_distortion(obj: Any, file: str | Path | None, json_path: str) -> Distortion:
    """Validate a ``{"model": ..., "coefficients": [...]}`` object; :class:`InputError` naming ``json_path``."""
    if not isinstance(obj, dict):
        raise InputError(file, json_path, 'expected an object {"model": ..., "coefficients": [...]}')
    model = obj.get("model")
    if model not in MODELS:
        known = ", ".join(f"'{m}'" for m in MODELS)
        raise InputError(file, f"{json_path}.model", f"unknown distortion model {model!r}, expected one of {known}")
    names = MODELS[model]
    coefficients = obj.get("coefficients")
    if not isinstance(coefficients, list) or len(coefficients) != len(names):
        found = f"{len(coefficients)} values" if isinstance(coefficients, list) else type(coefficients).__name__
        raise InputError(file, f"{json_path}.coefficients",
                         f"the {model} model takes {len(names)} coefficients [{', '.join(names)}], found {found}")
    for i, c in enumerate(coefficients):
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
            raise InputError(file, f"{json_path}.coefficients[{i}]",
                             f"expected a finite number ({names[i]}), found {c!r}")
    extra = sorted(set(obj) - {"model", "coefficients"})
    if extra:
        raise InputError(file, f"{json_path}.{extra[0]}", "unknown field (expected only model and coefficients)")
    return Distortion(model, tuple(float(c) for c in coefficients))


def _normalised(points_px: NDArray, camera: Camera) -> NDArray[np.float64]:
    p = np.asarray(points_px, dtype=float)
    if p.shape[-1:] != (2,):
        raise ValueError(f"points must have shape (..., 2), got {p.shape}")
    return (p - np.array([camera.cx, camera.cy])) / camera.f


def _pixels(xy: NDArray, camera: Camera) -> NDArray[np.float64]:
    return xy * camera.f + np.array([camera.cx, camera.cy])


def _distort_normalised(xy: NDArray, d: Distortion) -> NDArray[np.float64]:
    """Ideal normalised coordinates ``(..., 2)`` to distorted ones (NaN where undefined)."""
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    if d.model == "opencv":
        k1, k2, p1, p2, k3 = d.coefficients
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)
    k1, k2, k3, k4 = d.coefficients
    r = np.sqrt(r2)
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(r > 1e-12, theta_d / r, 1.0)
    return xy * scale[..., None]


def _undistort_opencv(xyd: NDArray, d: Distortion) -> NDArray[np.float64]:
    """Newton's method on the 2-D opencv model; NaN where it does not converge.

    Each iteration works only on the points not yet converged.
    """
    k1, k2, p1, p2, k3 = d.coefficients
    flat = xyd.reshape(-1, 2)
    out = flat.copy()
    active = np.arange(len(flat))
    xy, target = out.copy(), flat
    for _ in range(50):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - target[:, 0]
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - target[:, 1]
        a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        e = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * b  # the Jacobian is symmetric
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (e * fx - b * fy) / det
            dy = (a * fy - b * fx) / det
        # Damp steps so a strongly barrel-shaped lens cannot jump past its fold.
        step = np.hypot(dx, dy)
        limit = 0.5 * (1 + np.hypot(x, y))
        s = np.where(step > limit, limit / np.where(step > 0, step, 1), 1.0)
        xy = xy - np.stack([dx * s, dy * s], axis=-1)
        out[active] = xy
        going = (np.hypot(fx, fy) >= UNDISTORT_TOLERANCE) & np.isfinite(det)
        if not np.any(going):
            break
        active, xy, target = active[going], xy[going], target[going]
    ideal = out.reshape(xyd.shape)
    residual = np.hypot(*np.moveaxis(_distort_normalised(ideal, d) - xyd, -1, 0))
    # Beyond the fold of a barrel lens the model is not invertible: no pinhole point exists there.
    r2 = ideal[..., 0] ** 2 + ideal[..., 1] ** 2
    fold = 1 + r2 * (3 * k1 + r2 * (5 * k2 + 7 * k3 * r2)) <= 0  # d(r radial)/dr <= 0
    bad = ~(residual < 1e-6) | fold
    return np.where(bad[..., None], np.nan, ideal)


def _undistort_fisheye(xyd: NDArray, d: Distortion) -> NDArray[np.float64]:
    """Solve ``theta_d(theta)`` by Newton's method, then ``r = tan(theta)``; NaN past 90 degrees or the fold."""
    k1, k2, k3, k4 = d.coefficients
    rd = np.hypot(xyd[..., 0], xyd[..., 1])
    theta = np.minimum(rd, 1.5)
    for _ in range(50):
        t2 = theta * theta
        g = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
        dg = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + 9 * k4 * t2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.clip(theta - g / dg, 0.0, np.pi / 2)
        if np.all(np.abs(g) < UNDISTORT_TOLERANCE):
            break
    t2 = theta * theta
    g = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
    dg = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + 9 * k4 * t2)))
    bad = ~(np.abs(g) < 1e-9) | (dg <= 0) | (theta >= np.pi / 2 - 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(rd > 1e-12, np.tan(theta) / rd, 1.0)
    return np.where(bad[..., None], np.nan, xyd * scale[..., None])


def undistort_points(points_px: NDArray, camera: Camera, distortion: Distortion | None) -> NDArray[np.float64]:
    """Source pixels ``(..., 2)`` to ideal pinhole pixels of the same ``K`` [px].

    ``distortion=None`` returns the points unchanged.  A source pixel with no
    pinhole counterpart (past the fold of a barrel lens, or beyond 90 degrees
    off-axis for a fisheye) comes back NaN.
    """
    if distortion is None:
        return np.asarray(points_px, dtype=float).copy()
    xyd = _normalised(points_px, camera)
    xy = _undistort_opencv(xyd, distortion) if distortion.model == "opencv" else _undistort_fisheye(xyd, distortion)
    return _pixels(xy, camera)


def distort_points(ideal_px: NDArray, camera: Camera, distortion: Distortion | None) -> NDArray[np.float64]:
    """Ideal pinhole pixels ``(..., 2)`` to the source pixels the lens images them at [px]."""
    if distortion is None:
        return np.asarray(ideal_px, dtype=float).copy()
    return _pixels(_distort_normalised(_normalised(ideal_px, camera), distortion), camera)


def max_displacement_px(camera: Camera, distortion: Distortion | None, step_px: float = 8.0) -> float:
    """The largest distance [px] between a source pixel and its ideal pixel over the image (a lens' strength)."""
    if distortion is None:
        return 0.0
    grid = image_grid(camera, step_px)
    moved = np.hypot(*np.moveaxis(undistort_points(grid, camera, distortion) - grid, -1, 0))
    return float(np.nanmax(moved))


def image_grid(camera: Camera, step_px: float = 8.0) -> NDArray[np.float64]:
    """Pixel positions covering the whole image at ``step_px``, borders included, shape ``(n, 2)``."""
    u = np.linspace(0.0, camera.width, max(2, math.ceil(camera.width / step_px) + 1))
    v = np.linspace(0.0, camera.height, max(2, math.ceil(camera.height / step_px) + 1))
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=-1)

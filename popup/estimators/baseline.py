"""The paper's baseline: a per-frame L-BFGS-B reprojection fit.

For each frame the lines of each entry are averaged (endpoints matched to the
first line's direction first), and the box state ``(x, y, z, yaw, f)`` is
found that minimises the summed squared distance [px^2] between the averaged
lines' endpoints and the corners of their best-matching projected edges,
within the paper's bounds (:data:`BOUNDS`).  Candidate starts are a grid of
yaws and focal lengths with depth from the height line (``z = f H / h``) plus
seeded random states; L-BFGS-B (scipy) is restarted from the ``restarts``
candidates of lowest cost, and the best fit wins.  A frame in
which any whole entry is missing is ``underdetermined``: three averaged lines
are the least that fix the five unknowns.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from ..geometry import EDGES, Dimensions, project_cuboid
from .likelihood import BEHIND_CAMERA_PX
from .observations import BOUNDS, FrameLines, check_config


class BaselineConfig(NamedTuple):
    yaw_starts: int = 12
    """Yaws tried as starts, evenly spaced in [0, pi)."""
    f_starts: tuple[float, ...] = (550.0, 700.0, 900.0)
    """Focal lengths tried as starts [px] when f is unknown."""
    random_starts: int = 64
    restarts: int = 5
    """Candidate starts (best by cost) from which L-BFGS-B runs."""

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first field out of its range."""
        check_config(self, {"yaw_starts": 1, "random_starts": 0, "restarts": 1}, positive=())


class BaselineFit(NamedTuple):
    state: NDArray[np.float64]  # (5,) x, y, z, yaw, f; NaN if underdetermined
    ok: bool


def average_lines(obs: FrameLines) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """One averaged line per present entry: ``(points (E, 2, 2), entries (E,))``."""
    out, entries = [], []
    for e in range(3):
        lines = obs.points[obs.entries == e]
        if not len(lines):
            continue
        ref = lines[0, 1] - lines[0, 0]
        flip = ((lines[:, 1] - lines[:, 0]) @ ref) < 0
        aligned = np.where(flip[:, None, None], lines[:, ::-1], lines)
        out.append(aligned.mean(axis=0))
        entries.append(e)
    return np.array(out).reshape(-1, 2, 2), np.array(entries, dtype=np.int64)


def fit_frame(obs: FrameLines, dims: Dimensions, f: float | None, cx: float, cy: float,
              config: BaselineConfig, rng: np.random.Generator) -> BaselineFit:
    """Fit one frame; ``f`` None means estimate it within the bounds."""
    if not obs.present.all():
        return BaselineFit(np.full(5, np.nan), False)
    points, entries = average_lines(obs)
    bounds = np.array(BOUNDS)
    if f is not None:
        bounds[4] = (f, f)
    lo, span = bounds[:, 0], bounds[:, 1] - bounds[:, 0]
    edge_idx = EDGES[entries]  # (E, 4, 2) corner indices of each averaged line's candidate edges
    p0 = points[:, None, 0, :]
    p1 = points[:, None, 1, :]

    def costs(u: NDArray) -> NDArray:
        # Optimised in the unit box: the five unknowns differ in scale by three orders.
        s = lo + span * u  # (B, 5)
        px = project_cuboid(s[:, 0], s[:, 1], s[:, 2], s[:, 3], dims, s[:, 4], cx, cy)
        px = np.nan_to_num(px, nan=BEHIND_CAMERA_PX)
        a, b = px[:, edge_idx[..., 0]], px[:, edge_idx[..., 1]]  # (B, E, 4, 2)
        same = ((a - p0) ** 2).sum(-1) + ((b - p1) ** 2).sum(-1)
        swap = ((a - p1) ** 2).sum(-1) + ((b - p0) ** 2).sum(-1)
        return np.minimum(same, swap).min(axis=2).sum(axis=1) / len(entries)

    step = 1e-6 * np.eye(5)

    def cost_and_gradient(u: NDArray) -> tuple[float, NDArray]:
        # Central differences, all evaluated in one vectorised call.
        c = costs(np.vstack([u, u + step, u - step]))
        return float(c[0]), (c[1:6] - c[6:]) / 2e-6

    h = points[entries == 2][0]
    h_px = max(np.hypot(*(h[1] - h[0])), 1.0)
    u, v_bottom = h[np.argmax(h[:, 1])]
    starts = []
    for f0 in ((f,) if f is not None else config.f_starts):
        z0 = np.clip(f0 * dims.height / h_px, *BOUNDS[2])
        x0 = np.clip((u - cx) * z0 / f0, *BOUNDS[0])
        y0 = np.clip((v_bottom - cy) * z0 / f0, *BOUNDS[1])
        for yaw0 in (np.arange(config.yaw_starts) + 0.5) * np.pi / config.yaw_starts:
            starts.append([x0, y0, z0, yaw0, f0])
    starts = (np.array(starts) - lo) / np.where(span > 0, span, 1.0)
    starts = np.clip(np.vstack([starts, rng.random((config.random_starts, 5))]), 1e-6, 1.0 - 1e-6)
    starts = starts[np.argsort(costs(starts))[: config.restarts]]
    unit = [(0.0, 1.0)] * 5

    best = None
    for u0 in starts:
        res = minimize(cost_and_gradient, u0, jac=True, method="L-BFGS-B", bounds=unit,
                       options={"ftol": 1e-12, "gtol": 1e-9, "maxiter": 400})
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None  # restarts >= 1 (BaselineConfig.validate)
    return BaselineFit(lo + span * best.x, True)

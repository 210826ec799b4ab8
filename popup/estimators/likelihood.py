"""How well a hypothesised box explains the drawn lines: the filters' hot path.

For each line of entry ``e`` the box has four parallel projected edges
(:data:`popup.geometry.EDGES`).  The line is matched to the edge, and the
orientation of that edge, that minimises the sum of squared endpoint
distances ``r2`` [px^2]; ``dlen`` [px] is the difference between the line's
length and that edge's.  Both likelihoods are built from these two numbers:

* :func:`paper_err`, the paper's ERR: ``N(d; 0, 22) + N(dlen; 0, 22)`` summed
  over lines, with ``d = sqrt(r2 / 2)`` the RMS endpoint distance (the paper
  says "how close its endpoints are"; we take the RMS of the two).
* :func:`robust_loglik`, ours: each line's two endpoints are Gaussian about the
  matched edge's (sigma [px]) with probability ``1 - eps`` and from a broad
  Gaussian otherwise, so one gross line cannot dominate.

:func:`line_residuals` is the numpy reference (chunked so temporaries stay in
cache); :mod:`popup.estimators.fast` holds the optional numba kernel tested against it;
:mod:`popup.estimators.engine` picks one.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry import EDGE_FACES, EDGES, Dimensions, ground_visible_faces, project_ground_cuboid

CHUNK = 4096
BEHIND_CAMERA_PX = 1e5
"""Stand-in pixel coordinate for corners at or behind the camera plane."""


def line_residuals(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, f: NDArray | float,
    dims: Dimensions, cx: float, cy: float, points: NDArray, entries: NDArray, hidden_px2: float = 0.0,
    lengths: bool = True, ground: NDArray | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """``(r2, dlen)``, each ``(N, M)``, for N hypotheses and M lines (numpy reference).

    ``x, y, z`` is each box's bottom centre in the camera frame; the boxes stand upright on the
    ground of attitude ``ground`` (:func:`popup.geometry.camera_from_ground_rotation`; None: level camera).

    ``hidden_px2`` [px^2] is added to the squared distance of edges the
    camera cannot see (people draw the edges they see), which breaks the
    depth-reversal (Necker) ambiguity of a distant box.  ``lengths=False``
    skips ``dlen`` (None), which only the paper's ERR needs.
    """
    n, m = len(x), len(entries)
    r2 = np.empty((n, m))
    dlen = np.empty((n, m)) if lengths else None
    f = np.broadcast_to(np.asarray(f, dtype=float), (n,))
    line_len = np.hypot(*(points[:, 1] - points[:, 0]).T)
    by_entry = [(e, np.flatnonzero(entries == e)) for e in range(3)]
    for lo in range(0, n, CHUNK):
        hi = min(lo + CHUNK, n)
        px = project_ground_cuboid(x[lo:hi], y[lo:hi], z[lo:hi], yaw[lo:hi], dims, f[lo:hi], cx, cy, ground)
        px = np.nan_to_num(px, nan=BEHIND_CAMERA_PX)
        if hidden_px2:
            faces = ground_visible_faces(x[lo:hi], y[lo:hi], z[lo:hi], yaw[lo:hi], dims, ground)
            hidden = hidden_px2 * ~(faces[:, EDGE_FACES].any(-1))  # (C, 3, 4)
        for e, cols in by_entry:
            if not len(cols):
                continue
            edges = px[:, EDGES[e]]  # (C, 4, 2, 2)
            # x and y apart: numpy reduces a trailing axis of length 2 slowly (2.8x here).
            ax, ay = edges[:, :, None, 0, 0], edges[:, :, None, 0, 1]
            bx, by = edges[:, :, None, 1, 0], edges[:, :, None, 1, 1]
            (px_, py_), (qx, qy) = points[cols, 0].T, points[cols, 1].T
            same = ((ax - px_) ** 2 + (ay - py_) ** 2) + ((bx - qx) ** 2 + (by - qy) ** 2)  # (C, 4, Me)
            swap = ((ax - qx) ** 2 + (ay - qy) ** 2) + ((bx - px_) ** 2 + (by - py_) ** 2)
            both = np.minimum(same, swap)
            if hidden_px2:
                both += hidden[:, e, :, None]  # type: ignore[index]  # an array whenever hidden_px2 is set
            if not lengths:
                r2[lo:hi, cols] = both.min(axis=1)
                continue
            best = np.argmin(both, axis=1)  # (C, Me)
            r2[lo:hi, cols] = np.take_along_axis(both, best[:, None, :], axis=1)[:, 0, :]
            d = edges[:, :, 1, :] - edges[:, :, 0, :]
            edge_len = np.sqrt((d**2).sum(-1))  # (C, 4)
            dlen[lo:hi, cols] = np.abs(  # type: ignore[index]  # allocated whenever lengths are asked for
                np.take_along_axis(edge_len, best, axis=1) - line_len[cols])
    return r2, dlen


def paper_err(r2: NDArray, dlen: NDArray, sigma: float = 22.0) -> NDArray[np.float64]:
    """The paper's per-hypothesis score: sum over lines of two N(0, sigma) densities, shape ``(N,)``."""
    norm = 1.0 / (sigma * np.sqrt(2.0 * np.pi))
    d2 = 0.5 * r2
    return norm * (np.exp(-0.5 * d2 / sigma**2) + np.exp(-0.5 * dlen**2 / sigma**2)).sum(axis=1)


def robust_terms(sigma: float, eps: float, sigma_out: float) -> tuple[float, float, float, float]:
    """Constants of the robust mixture per line: ``log p = base - k_out r2 + log1p(exp(c - k_in r2))``."""
    base = np.log(eps) - 2.0 * np.log(2.0 * np.pi * sigma_out**2)
    c = np.log1p(-eps) - np.log(eps) + 2.0 * np.log(sigma_out**2 / sigma**2)
    return float(base), float(c), 0.5 / sigma**2 - 0.5 / sigma_out**2, 0.5 / sigma_out**2


def robust_loglik(r2: NDArray, sigma: float, eps: float, sigma_out: float) -> NDArray[np.float64]:
    """Sum over lines of ``log((1-eps) N2(sigma) + eps N2(sigma_out))`` of the endpoints, shape ``(N,)``.

    The broad component (``sigma_out`` [px]) takes gross lines without letting
    them dominate, yet still pulls a hypothesis that is far off back towards
    the lines, which a flat outlier floor would not.
    """
    # log(A + B) = log B + log1p(A / B); A / B = exp(c - k r2) never overflows (r2 >= 0, c ~ 10).
    base, c, k_in, k_out = robust_terms(sigma, eps, sigma_out)
    return r2.shape[1] * base - k_out * r2.sum(axis=1) + np.log1p(np.exp(c - k_in * r2)).sum(axis=1)


def robust_frame_loglik(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, f: NDArray | float, dims: Dimensions, cx: float, cy: float,
    points: NDArray, entries: NDArray, hidden_px2: float, sigma: float, eps: float, sigma_out: float,
    ground: NDArray | None = None,
) -> NDArray[np.float64]:
    """The robust log-likelihood of a frame's lines for N hypotheses, shape ``(N,)`` (numpy reference)."""
    r2, _ = line_residuals(x, y, z, yaw, f, dims, cx, cy, points, entries, hidden_px2, lengths=False,
                           ground=ground)
    return robust_loglik(r2, sigma, eps, sigma_out)

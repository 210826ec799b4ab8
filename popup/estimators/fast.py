"""Optional numba kernel for :func:`popup.likelihood.line_residuals` (the ``fast`` extra).

Same signature and results as the numpy reference (tested to rtol 1e-12):
float64, no fast-math, ties in the edge choice go to the first edge as
``np.argmin`` does.  Particles are split into blocks that run in parallel
(``prange``); each particle's 8 projected corners live in a small per-block
buffer, so nothing of size ``(N, 8, 2)`` is ever stored.  The first call
compiles the kernel (a few seconds) and caches it on disk (``cache=True``);
later processes load it from the cache.  With a ground attitude each particle's
bottom centre is turned into the ground frame, its corners built there and
turned back (:func:`popup.geometry.ground_cuboid_corners`).
"""

from __future__ import annotations

import math
import os

# Numba's OpenMP workers otherwise spin between calls and take a core from the
# numpy work around the kernel: measured 3.3 s against 1.1 s for a 10-frame pf
# clip on 2 cores.  Only takes effect if OpenMP is not loaded yet.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from ..geometry import EDGE_FACES, EDGES, Dimensions  # noqa: E402
from .likelihood import BEHIND_CAMERA_PX, robust_terms  # noqa: E402

BLOCK = 256
"""Particles per parallel work item."""


RESIDUALS, SQUARED_ONLY, ROBUST = 0, 1, 2
"""Kernel modes: r2 and dlen; r2 only; the robust log-likelihood summed per particle."""


@numba.njit(parallel=True, cache=True, fastmath=False)
def _kernel(x, y, z, yaw, f, length, width, height, cx, cy, points, entries, line_len, hidden_px2,
            mode, robust, rot, r2, dlen, loglik):
    n, m = len(x), len(entries)
    base, c_ratio, k_in, k_out = robust[0], robust[1], robust[2], robust[3]
    sx = np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0])  # KITTI devkit corner order
    sz = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0])
    top = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    half = 0.5 * np.array([length, length, width, width, height, height])
    for blk in numba.prange((n + BLOCK - 1) // BLOCK):
        u = np.empty(8)
        v = np.empty(8)
        pen = np.zeros((3, 4))  # hidden-edge penalty [px^2]
        for i in range(blk * BLOCK, min(n, (blk + 1) * BLOCK)):
            c = math.cos(yaw[i])
            s = math.sin(yaw[i])
            # The bottom centre in the ground frame, rot.T @ b (exactly b for the identity of a level camera).
            bx = rot[0, 0] * x[i] + rot[1, 0] * y[i] + rot[2, 0] * z[i]
            by = rot[0, 1] * x[i] + rot[1, 1] * y[i] + rot[2, 1] * z[i]
            bz = rot[0, 2] * x[i] + rot[1, 2] * y[i] + rot[2, 2] * z[i]
            for k in range(8):
                xc = 0.5 * length * sx[k]
                zc = 0.5 * width * sz[k]
                gx = c * xc + s * zc + bx
                gy = -height * top[k] + by
                gz = -s * xc + c * zc + bz
                # The corner back in the camera frame, rot @ g.
                xk = rot[0, 0] * gx + rot[0, 1] * gy + rot[0, 2] * gz
                yk = rot[1, 0] * gx + rot[1, 1] * gy + rot[1, 2] * gz
                zk = rot[2, 0] * gx + rot[2, 1] * gy + rot[2, 2] * gz
                if zk > 0.0:
                    inv = f[i] / zk
                    u[k] = xk * inv + cx
                    v[k] = yk * inv + cy
                else:
                    u[k] = BEHIND_CAMERA_PX
                    v[k] = BEHIND_CAMERA_PX
            if hidden_px2:
                along = bx * c - bz * s
                side = bx * s + bz * c
                yc = by - 0.5 * height
                dot = (along, -along, side, -side, yc, -yc)
                for e in range(3):
                    for g in range(4):
                        f0, f1 = EDGE_FACES[e, g, 0], EDGE_FACES[e, g, 1]
                        seen = dot[f0] + half[f0] < 0.0 or dot[f1] + half[f1] < 0.0
                        pen[e, g] = 0.0 if seen else hidden_px2
            total = 0.0
            for j in range(m):
                e = entries[j]
                px, py, qx, qy = points[j, 0, 0], points[j, 0, 1], points[j, 1, 0], points[j, 1, 1]
                best = np.inf
                arg = 0
                for g in range(4):
                    a, b = EDGES[e, g, 0], EDGES[e, g, 1]
                    same = ((u[a] - px) ** 2 + (v[a] - py) ** 2) + ((u[b] - qx) ** 2 + (v[b] - qy) ** 2)
                    swap = ((u[a] - qx) ** 2 + (v[a] - qy) ** 2) + ((u[b] - px) ** 2 + (v[b] - py) ** 2)
                    val = min(same, swap) + pen[e, g]  # + 0.0 is exact: same as the reference
                    if val < best:
                        best = val
                        arg = g
                if mode == ROBUST:
                    # As popup.likelihood.robust_loglik, term by term.
                    d = c_ratio - k_in * best
                    # Below -40 the inlier share is under 1e-17 of the term: skip exp and log1p.
                    total += base - k_out * best + (math.log1p(math.exp(d)) if d > -40.0 else 0.0)
                    continue
                r2[i, j] = best
                if mode == RESIDUALS:
                    a, b = EDGES[e, arg, 0], EDGES[e, arg, 1]
                    du, dv = u[b] - u[a], v[b] - v[a]
                    dlen[i, j] = abs(math.sqrt(du * du + dv * dv) - line_len[j])
            if mode == ROBUST:
                loglik[i] = total


def _run(x, y, z, yaw, f, dims, cx, cy, points, entries, hidden_px2, mode, robust=(0.0, 0.0, 0.0, 0.0),
         ground=None):
    x, y, z, yaw = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, y, z, yaw))
    n, m = len(x), len(entries)
    f = np.ascontiguousarray(np.broadcast_to(np.asarray(f, dtype=np.float64), (n,)))
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(m, 2, 2)
    line_len = np.hypot(*(points[:, 1] - points[:, 0]).T)
    shape = (n, m) if mode != ROBUST else (0, 0)
    r2, dlen, loglik = np.empty(shape), np.empty(shape if mode == RESIDUALS else (0, 0)), np.empty(n)
    _kernel(x, y, z, yaw, f, float(dims.length), float(dims.width), float(dims.height), float(cx), float(cy),
            points, np.ascontiguousarray(entries, dtype=np.int64), line_len, float(hidden_px2), mode,
            np.asarray(robust, dtype=np.float64),
            np.ascontiguousarray(np.eye(3) if ground is None else ground, dtype=np.float64), r2, dlen, loglik)
    return r2, dlen, loglik


def line_residuals_numba(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, f: NDArray | float,
    dims: Dimensions, cx: float, cy: float, points: NDArray, entries: NDArray, hidden_px2: float = 0.0,
    lengths: bool = True, ground: NDArray | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """``(r2 [px^2], dlen [px])``, each ``(N, M)``: :func:`popup.likelihood.line_residuals` in numba."""
    r2, dlen, _ = _run(x, y, z, yaw, f, dims, cx, cy, points, entries, hidden_px2,
                       RESIDUALS if lengths else SQUARED_ONLY, ground=ground)
    return r2, (dlen if lengths else None)


def robust_frame_loglik_numba(
    x: NDArray, y: NDArray, z: NDArray, yaw: NDArray, f: NDArray | float, dims: Dimensions, cx: float, cy: float,
    points: NDArray, entries: NDArray, hidden_px2: float, sigma: float, eps: float, sigma_out: float,
    ground: NDArray | None = None,
) -> NDArray[np.float64]:
    """:func:`popup.likelihood.robust_frame_loglik` fused into one pass, shape ``(N,)``: no ``(N, M)`` arrays."""
    base, c_ratio, k_in, k_out = robust_terms(sigma, eps, sigma_out)
    return _run(x, y, z, yaw, f, dims, cx, cy, points, entries, hidden_px2, ROBUST, (base, c_ratio, k_in, k_out),
                ground)[2]

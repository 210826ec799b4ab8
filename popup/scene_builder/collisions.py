"""The scene's own collision analysis: oriented-box overlap of the actors' ground footprints."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry import box_corners_world
from ..scene import Actor, Collision


def footprints(actor: Actor) -> NDArray[np.float64]:
    """Ground-plane box outlines ``(n, 4, 2)`` [m], counter-clockwise, one per scene time."""
    return box_corners_world(actor.pose, actor.dimensions)[:, [0, 3, 2, 1], :2]


def _overlap(a: NDArray, b: NDArray) -> NDArray[np.float64] | None:
    """Intersection polygon of two convex counter-clockwise polygons (Sutherland-Hodgman), or None."""
    poly = [tuple(p) for p in a]
    for i in range(len(b)):
        e0, e1 = b[i], b[(i + 1) % len(b)]
        ex, ey = e1 - e0
        def inside(p: NDArray, e0: NDArray = e0, ex: float = ex, ey: float = ey) -> bool:
            return bool(ex * (p[1] - e0[1]) - ey * (p[0] - e0[0]) >= 0)

        out = []
        for j in range(len(poly)):
            p, q = np.array(poly[j]), np.array(poly[(j + 1) % len(poly)])
            pin, qin = inside(p), inside(q)
            if pin:
                out.append(tuple(p))
            if pin != qin:
                d = q - p
                den = ex * d[1] - ey * d[0]
                t = (ex * (e0[1] - p[1]) - ey * (e0[0] - p[0])) / den
                out.append(tuple(p + t * d))
        poly = out
        if not poly:
            return None
    return np.array(poly) if len(poly) >= 3 else None


def _area_centroid(poly: NDArray) -> tuple[float, NDArray[np.float64]]:
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * cross.sum()
    if abs(area) < 1e-12:
        return 0.0, poly.mean(axis=0)
    return float(area), np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)


def scene_collisions(actors: tuple[Actor, ...] | list[Actor], times: NDArray) -> tuple[Collision, ...]:
    """First oriented-box overlap (ground footprints) of each actor pair, sorted by time.

    Two boxes touch when their footprints intersect with positive area at a
    scene time where both are present; the position is the centroid of the
    intersection.
    """
    found = []
    prints = [footprints(a) for a in actors]
    for i in range(len(actors)):
        for j in range(i + 1, len(actors)):
            both = np.flatnonzero(actors[i].present & actors[j].present)
            if not len(both):
                continue
            pi, pj = prints[i][both], prints[j][both]
            # Cheap pre-check on the centre distance against the sum of half diagonals.
            reach = 0.5 * (np.hypot(*actors[i].dimensions[:2]) + np.hypot(*actors[j].dimensions[:2]))
            near = np.linalg.norm(pi.mean(axis=1) - pj.mean(axis=1), axis=1) <= reach
            for m in np.flatnonzero(near):
                poly = _overlap(pi[m], pj[m])
                if poly is None:
                    continue
                area, centroid = _area_centroid(poly)
                if area > 1e-6:
                    found.append(Collision(float(times[both[m]]), (actors[i].id, actors[j].id), centroid))
                    break
    return tuple(sorted(found, key=lambda c: (c.time, c.actors)))

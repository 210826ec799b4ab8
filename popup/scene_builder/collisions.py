"""The scene's own collision analysis: oriented-box overlap of the actors' ground footprints, of the mean
trajectories (:func:`scene_collisions`) or over joint posterior samples, with probabilities
(:func:`sampled_collisions`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry import Dimensions, box_corners_world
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


def _touch(a: NDArray, b: NDArray) -> NDArray[np.float64] | None:
    """The centroid of two footprints' overlap when it has positive area, else None."""
    poly = _overlap(a, b)
    if poly is None:
        return None
    area, centroid = _area_centroid(poly)
    return centroid if area > 1e-6 else None


def _pose_print(pose: NDArray, dims: Dimensions) -> NDArray[np.float64]:
    return box_corners_world(pose[None], dims)[0, [0, 3, 2, 1], :2]


def pair_contact(a: Actor, b: Actor, times: NDArray, refine: bool = False) -> tuple[float, NDArray] | None:
    """First time [s] and place ``(2,)`` [m] the footprints of ``a`` and ``b`` overlap at a scene time where
    both are present, or None.  ``refine``: the time found between scene steps by bisection (16 halvings) on
    the poses interpolated linearly between them, and the place there."""
    both = np.flatnonzero(a.present & b.present)
    if not len(both):
        return None
    pa, pb = footprints(a)[both], footprints(b)[both]
    # Cheap pre-check on the centre distance against the sum of half diagonals.
    reach = 0.5 * (np.hypot(*a.dimensions[:2]) + np.hypot(*b.dimensions[:2]))
    near = np.linalg.norm(pa.mean(axis=1) - pb.mean(axis=1), axis=1) <= reach
    for m in np.flatnonzero(near):
        centroid = _touch(pa[m], pb[m])
        if centroid is None:
            continue
        k = both[m]
        if not refine or m == 0 or both[m - 1] != k - 1:
            return float(times[k]), centroid
        lo, hi = 0.0, 1.0  # apart at step k-1, touching at step k
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            at = [(1 - mid) * x.pose[k - 1] + mid * x.pose[k] for x in (a, b)]
            c = _touch(_pose_print(at[0], a.dimensions), _pose_print(at[1], b.dimensions))
            lo, hi, centroid = (lo, mid, c) if c is not None else (mid, hi, centroid)
        return float(times[k - 1] + hi * (times[k] - times[k - 1])), centroid
    return None


def apart_at_start(actors: tuple[Actor, ...] | list[Actor]) -> bool:
    """Whether every pair of actors is apart at the first scene time both are present (solid boxes: a
    contact begins inside the clip)."""
    for i in range(len(actors)):
        for j in range(i + 1, len(actors)):
            both = np.flatnonzero(actors[i].present & actors[j].present)
            if len(both) and _touch(footprints(actors[i])[both[0]], footprints(actors[j])[both[0]]) is not None:
                return False
    return True


def scene_collisions(actors: tuple[Actor, ...] | list[Actor], times: NDArray,
                     refine: bool = False) -> tuple[Collision, ...]:
    """First oriented-box overlap (ground footprints) of each actor pair, sorted by time.

    Two boxes touch when their footprints intersect with positive area at a
    scene time where both are present; the position is the centroid of the
    intersection (``refine``: see :func:`pair_contact`).
    """
    found = []
    for i in range(len(actors)):
        for j in range(i + 1, len(actors)):
            hit = pair_contact(actors[i], actors[j], times, refine)
            if hit is not None:
                found.append(Collision(hit[0], (actors[i].id, actors[j].id), hit[1]))
    return tuple(sorted(found, key=lambda c: (c.time, c.actors)))


SAMPLE_QUANTILES = (0.1, 0.9)
"""The first-contact time range reported over posterior samples: 10% to 90%."""


def sampled_collisions(actors: tuple[Actor, ...] | list[Actor], times: NDArray) -> tuple[Collision, ...]:
    """Each actor pair's contact over the actors' joint posterior samples (:attr:`Actor.samples`; an
    actor without samples is its mean in every one): the share of samples in which the boxes touch, the
    median and 10-90% range of the first-contact time (between scene steps: :func:`pair_contact`'s
    ``refine``), the mean and spread of the contact point.  Pairs that touch in no sample are left out;
    sorted by median time."""
    counts = [len(a.samples) for a in actors if a.samples is not None]
    if not counts:
        return ()
    n = min(counts)
    hits: dict[tuple[str, str], list[Collision]] = {}
    for k in range(n):
        variant = [a if a.samples is None else a._replace(pose=a.samples[k]) for a in actors]
        for c in scene_collisions(variant, times, refine=True):
            hits.setdefault(c.actors, []).append(c)
    found = []
    for pair, cs in hits.items():
        t = np.array([c.time for c in cs])
        pos = np.array([c.position for c in cs])
        lo, hi = np.quantile(t, SAMPLE_QUANTILES)
        found.append(Collision(float(np.median(t)), pair, pos.mean(axis=0), len(cs) / n, (float(lo), float(hi)),
                               pos.std(axis=0, ddof=1) if len(cs) > 1 else np.zeros(2), n))
    return tuple(sorted(found, key=lambda c: (c.time, c.actors)))

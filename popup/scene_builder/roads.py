"""The road under the actors: a generated straight road (and, where tracks cross, a junction of two),
or a user's SUMO network / OpenDRIVE file."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..scene import Actor, Road
from .actors import MOVING_SPEED

LANE_WIDTH = 3.5
"""Lane width of a generated road [m]."""
ROAD_MARGIN = 30.0
"""Road length added before and after the actors' paths [m]."""


def generated_road(actors: tuple[Actor, ...] | list[Actor]) -> Road:
    """A straight, flat road along the actors' main direction whose lanes cover all their footprints."""
    pts = np.concatenate([a.pose[a.present, :2] for a in actors])
    speeds = np.concatenate([np.abs(a.speed[a.present]) for a in actors])
    yaws = np.concatenate([a.pose[a.present, 3] for a in actors])
    centre = pts.mean(axis=0)
    moving = speeds > MOVING_SPEED
    if moving.any():  # the mean direction (modulo pi) of the moving traffic, weighted by speed
        w = speeds[moving]
        angle = 0.5 * math.atan2(np.sum(w * np.sin(2 * yaws[moving])), np.sum(w * np.cos(2 * yaws[moving])))
        axis = np.array([math.cos(angle), math.sin(angle)])
    elif len(pts) > 1 and np.ptp(pts, axis=0).max() > 1.0:
        axis = np.linalg.svd(pts - centre, full_matrices=False)[2][0]
    else:
        axis = np.array([math.cos(yaws[0]), math.sin(yaws[0])])
    # Point the road along the traffic that moves along it.
    if np.sum(speeds * np.cos(yaws - math.atan2(axis[1], axis[0]))) < 0:
        axis = -axis
    normal = np.array([-axis[1], axis[0]])  # to the left of the road's direction
    reach = max(math.hypot(a.dimensions.length, a.dimensions.width) / 2 for a in actors)
    along = (pts - centre) @ axis
    lateral = (pts - centre) @ normal
    centreline = centre + np.outer([along.min() - ROAD_MARGIN, along.max() + ROAD_MARGIN], axis)
    lanes_left = max(1, math.ceil((max(lateral.max(), 0.0) + reach) / LANE_WIDTH))
    lanes_right = max(1, math.ceil((max(-lateral.min(), 0.0) + reach) / LANE_WIDTH))
    return Road(centreline, LANE_WIDTH, lanes_left, lanes_right, None)


def road_from_file(path: Path) -> Road:
    """The road of a user's SUMO network (``.net.xml``) or OpenDRIVE file (``.xodr``), kept as its source.

    The centreline is the longest road's reference line (SUMO: its edge
    shape; OpenDRIVE: its plan view), with its lane counts and width.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(path, "", f"cannot read the road: {exc}") from None
    if root.tag == "net":
        return _road_from_sumo(root, path)
    if root.tag == "OpenDRIVE":
        return _road_from_opendrive(root, path)
    raise InputError(path, root.tag, "expected a SUMO network (<net>) or an OpenDRIVE file (<OpenDRIVE>)")


def _polyline_length(p: NDArray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _road_from_sumo(root: ET.Element, path: Path) -> Road:
    loc = root.find("location")
    offset = np.array([float(v) for v in loc.get("netOffset", "0,0").split(",")]) if loc is not None else np.zeros(2)
    best = None
    for edge in root.iter("edge"):
        if edge.get("function") == "internal":
            continue
        lanes = edge.findall("lane")
        if not lanes:
            continue
        shapes = [np.array([[float(v) for v in xy.split(",")[:2]] for xy in ln.get("shape", "").split()])
                  for ln in lanes]
        if any(len(s) < 2 for s in shapes):
            continue
        length = _polyline_length(shapes[0])
        if best is None or length > best[0]:
            width = float(lanes[0].get("width", 3.2))
            # Lane 0 is the rightmost: the edge's left border is half a lane left of the last lane.
            last = shapes[-1]
            d = np.gradient(last, axis=0)
            left = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
            best = (length, last + 0.5 * width * left, len(lanes), width)
    if best is None:
        raise InputError(path, "net", "no edge with lanes in the SUMO network")
    _, line, n, width = best
    return Road(line - offset, width, 0, n, str(path))


def _road_from_opendrive(root: ET.Element, path: Path) -> Road:
    best = None
    for road in root.iter("road"):
        pts: list[NDArray] = []
        for g in road.iter("geometry"):
            x, y, hdg, length = (float(g.get(k, 0)) for k in ("x", "y", "hdg", "length"))
            s = np.linspace(0.0, length, max(2, int(length // 2) + 2))
            arc = g.find("arc")
            k = float(arc.get("curvature", 0.0)) if arc is not None else 0.0
            if abs(k) < 1e-12:
                seg = np.column_stack([x + s * math.cos(hdg), y + s * math.sin(hdg)])
            else:
                seg = np.column_stack([x + (np.sin(hdg + k * s) - math.sin(hdg)) / k,
                                       y - (np.cos(hdg + k * s) - math.cos(hdg)) / k])
            pts.append(seg if not pts else seg[1:])
        if not pts:
            continue
        line = np.concatenate(pts)
        section = road.find("lanes/laneSection")
        if section is None:
            continue
        left = section.findall("left/lane")
        right = section.findall("right/lane")
        width_el = section.find(".//lane/width")
        width = float(width_el.get("a", LANE_WIDTH)) if width_el is not None else LANE_WIDTH
        length = _polyline_length(line)
        if best is None or length > best[0]:
            best = (length, Road(line, width, len(left), len(right), str(path)))
    if best is None or best[1].lanes_left + best[1].lanes_right == 0:
        raise InputError(path, "OpenDRIVE", "no road with a plan view and lanes")
    return best[1]


def surface_height(road: Road, xy: NDArray) -> NDArray[np.float64]:
    """Height [m] of the road surface under points ``(m, 2)``: 0 on a generated road (flat, at the
    world's ground plane), NaN on a user's road file (its elevation is not read: keep the estimate)."""
    xy = np.asarray(xy, dtype=float)
    return np.full(len(xy), np.nan if road.source is not None else 0.0)


CROSSING_ANGLE = math.radians(45.0)
"""Tracks whose directions differ by more than this (modulo pi) travel on crossing roads."""
MIN_TRAVEL = 5.0
"""An actor that moves less than this [m] over its track gives no direction."""


class Junction(NamedTuple):
    """Two straight roads crossing at ``centre`` ``(2,)`` [m], each a :class:`popup.scene.Road` whose
    centreline runs through the centre; ``groups`` are the actor ids travelling along each."""

    roads: tuple[Road, Road]
    centre: NDArray[np.float64]
    groups: tuple[tuple[str, ...], tuple[str, ...]]


def _direction(a: Actor) -> tuple[float, float] | None:
    """Travel direction [rad] of an actor's path (principal axis, pointed along its motion) and the
    distance it travels [m]; None when it travels less than :data:`MIN_TRAVEL`."""
    pts = a.pose[a.present, :2]
    if len(pts) < 2:
        return None
    travel = float(np.linalg.norm(pts[-1] - pts[0]))
    if travel < MIN_TRAVEL:
        return None
    axis = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][0]
    if axis @ (pts[-1] - pts[0]) < 0:
        axis = -axis
    return math.atan2(axis[1], axis[0]), travel


def _axis_gap(a: float, b: float) -> float:
    """Angle [rad] between two undirected lines of directions ``a`` and ``b``, in [0, pi/2]."""
    return abs(math.remainder(a - b, math.pi))


def _group_road(group: list[Actor]) -> Road:
    """A straight road along the travel-weighted mean direction of ``group`` (see :func:`junction`)."""
    dirs = [d for a in group if (d := _direction(a)) is not None]
    w = np.array([t for _, t in dirs])
    angle = math.atan2(np.sum(w * np.sin([h for h, _ in dirs])), np.sum(w * np.cos([h for h, _ in dirs])))
    axis = np.array([math.cos(angle), math.sin(angle)])
    normal = np.array([-axis[1], axis[0]])
    pts = np.concatenate([a.pose[a.present, :2] for a in group])
    origin = pts.mean(axis=0) + 0.5 * LANE_WIDTH * normal
    reach = max(math.hypot(a.dimensions.length, a.dimensions.width) / 2 for a in group)
    along, lateral = (pts - origin) @ axis, (pts - origin) @ normal
    line = origin + np.outer([along.min() - ROAD_MARGIN, along.max() + ROAD_MARGIN], axis)
    lanes_left = max(1, math.ceil((max(lateral.max(), 0.0) + reach) / LANE_WIDTH))
    lanes_right = max(1, math.ceil((max(-lateral.min(), 0.0) + reach) / LANE_WIDTH))
    return Road(line, LANE_WIDTH, lanes_left, lanes_right, None)


def junction(actors: tuple[Actor, ...] | list[Actor]) -> Junction | None:
    """The junction the actors' paths imply: the longest-travelling actor's direction is one road,
    the actors more than :data:`CROSSING_ANGLE` from it the other; None when no track crosses so.

    Each road runs along its group's mean direction with the group's mean path in the middle of its first
    right-hand lane (right-hand traffic), lanes covering every footprint of the group, and reaches
    :data:`ROAD_MARGIN` past its group's paths and past the other road's edge, so both meet at the crossing.
    """
    moving = [(a, d) for a in actors if (d := _direction(a)) is not None]
    if len(moving) < 2:
        return None
    lead = max(moving, key=lambda ad: ad[1][1])
    first = [a for a, d in moving if _axis_gap(d[0], lead[1][0]) <= CROSSING_ANGLE]
    second = [a for a, d in moving if _axis_gap(d[0], lead[1][0]) > CROSSING_ANGLE]
    if not second:
        return None
    roads = [_group_road(group) for group in (first, second)]
    p, q = (r.centerline for r in roads)
    u, v = (line[-1] - line[0] for line in (p, q))
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    cross = u[0] * v[1] - u[1] * v[0]
    s = ((q[0] - p[0])[0] * v[1] - (q[0] - p[0])[1] * v[0]) / cross
    centre = p[0] + s * u
    out = []
    for road, axis, other in ((roads[0], u, roads[1]), (roads[1], v, roads[0])):
        reach = 0.5 * (other.lanes_left + other.lanes_right) * other.lane_width + ROAD_MARGIN
        along = (road.centerline - centre) @ axis
        ends = centre + np.outer([min(along[0], -reach), max(along[-1], reach)], axis)
        out.append(road._replace(centerline=ends))
    return Junction((out[0], out[1]), centre, (tuple(a.id for a in first), tuple(a.id for a in second)))

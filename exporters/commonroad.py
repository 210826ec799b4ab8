"""CommonRoad export: a commonroad-io scenario with the vehicles as dynamic obstacles, and their criticality.

Files written into ``out``:

``scene.xml``
    A CommonRoad scenario (commonroad-io's XML writer, format 2020a), time
    step ``dt = 1 / scene rate`` and time step ``k`` = scene step ``k`` (scene
    time ``t0 + k dt``).  Each actor is a ``DynamicObstacle`` (type ``car``;
    ids from 1000 in scene order, listed in ``popup_commonroad.json``) with a
    ``Rectangle`` of its length and width; its initial state is its first
    present step and its trajectory the following ones, so it exists exactly
    while present.  CommonRoad's frame is Popup's world frame (x, y [m],
    orientation counter-clockwise from +x [rad]); a state's position is the
    box centre in the ground plane, which is Popup's bottom centre.  States
    carry ``velocity`` [m/s] (the scene's speed), ``acceleration`` [m/s^2]
    (its time derivative) and ``yaw_rate`` [rad/s].
    The lanelets are the generated road's lanes (one lanelet per lane along
    each road: the scene's road, or the two roads of the junction the tracks
    imply, :func:`popup.scene_builder.roads.junction`), or a user's road file's
    longest road as the scene records it; they cross without an intersection
    element.
``criticality.csv``
    For every pair of vehicles and every step both are present:
    ``distance_m`` (the smallest distance between their boxes, 0 in contact),
    ``ttc_s`` (time to collision: the first time the two boxes would touch if
    both kept their current velocity vector and heading, searched to
    :data:`TTC_HORIZON` in steps of :data:`TTC_STEP`; empty when they would
    not, 0 in contact), and ``ttc_crime_s``: commonroad-crime's ``TTC``
    (lane-based: along the first vehicle's lanelet, see its docs) where it
    is installed and can evaluate the pair, else empty.
``criticality.json``
    Per pair: first contact in the scene, the smallest TTC and distance and
    when, and which tool computed what.
"""

from __future__ import annotations

import csv
import io
import math
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from popup.export import Exporter
from popup.files import read_marker, write_json, write_text
from popup.scene import Actor, ActorPoses, Road, Scene
from popup.scene_builder.roads import junction

NAME = "commonroad"
MARKER = "popup_commonroad.json"
FIRST_ID = 1000
LANELET_ID = 100
TTC_HORIZON = 10.0
"""How far ahead [s] the constant-velocity time to collision is searched."""
TTC_STEP = 0.01
"""Time resolution [s] of the time to collision."""


def _roads(scene: Scene) -> list[Road]:
    crossing = junction(scene.actors) if scene.road.source is None else None
    return list(crossing.roads) if crossing is not None else [scene.road]


def _offset(line: NDArray, d: float) -> NDArray:
    """Polyline ``line`` (m, 2) moved ``d`` [m] to its left (per-vertex normals)."""
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    return line + d * np.column_stack([-tangent[:, 1], tangent[:, 0]])


def _dense(line: NDArray, spacing: float = 2.0) -> NDArray:
    """The polyline resampled every ``spacing`` [m] or less (CommonRoad's curvilinear frames need vertices)."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / spacing)) + 1))
    return np.column_stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])])


def lanelets(scene: Scene) -> list[Any]:
    """One ``Lanelet`` per lane of each road: right lanes along the centreline, left lanes against it."""
    from commonroad.scenario.lanelet import Lanelet, LaneletType

    out = []
    next_id = LANELET_ID
    for road in _roads(scene):
        line = _dense(road.centerline)
        w = road.lane_width
        for i in range(road.lanes_right):  # lane i: between -(i) w and -(i + 1) w, along the line
            left, right = _offset(line, -i * w), _offset(line, -(i + 1) * w)
            out.append(Lanelet(left, 0.5 * (left + right), right, next_id, lanelet_type={LaneletType.URBAN}))
            next_id += 1
        for j in range(road.lanes_left):  # against the line
            left, right = _offset(line, (j + 1) * w)[::-1], _offset(line, j * w)[::-1]
            out.append(Lanelet(left, 0.5 * (left + right), right, next_id, lanelet_type={LaneletType.URBAN}))
            next_id += 1
    return out


def _states(a: Actor, rate: float) -> list[dict[str, Any]]:
    k = np.flatnonzero(a.present)
    speed = np.nan_to_num(a.speed[k])
    accel = np.gradient(speed) * rate if len(k) > 1 else np.zeros(len(k))
    yaw_rate = np.nan_to_num(a.yaw_rate[k])
    return [{"time_step": int(j), "position": a.pose[j, :2].astype(float).copy(), "orientation": float(a.pose[j, 3]),
             "velocity": float(v), "acceleration": float(acc), "yaw_rate": float(w)}
            for j, v, acc, w in zip(k, speed, accel, yaw_rate)]


def build_scenario(scene: Scene) -> Any:
    """The commonroad-io ``Scenario`` of ``scene`` (see the module docstring)."""
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, ScenarioID
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    scenario = Scenario(dt=1.0 / scene.rate, scenario_id=ScenarioID(country_id="ZAM", map_name="Popup", map_id=1))
    for lanelet in lanelets(scene):
        scenario.lanelet_network.add_lanelet(lanelet)
    for i, a in enumerate(scene.actors):
        states = _states(a, scene.rate)
        shape = Rectangle(a.dimensions.length, a.dimensions.width)
        initial = InitialState(**states[0], slip_angle=0.0)
        prediction = None
        if len(states) > 1:
            trajectory = Trajectory(states[1]["time_step"], [CustomState(**s) for s in states[1:]])
            prediction = TrajectoryPrediction(trajectory, shape)
        scenario.add_objects(DynamicObstacle(FIRST_ID + i, ObstacleType.CAR, shape, initial, prediction))
    return scenario


def export(scene: Scene, out: Path, **opts: Any) -> Path:
    """Write ``scene.xml``, ``criticality.csv`` / ``.json`` and the marker into ``out``; returns the scenario."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.scenario.scenario import Tag

    out = Path(out)
    scenario = build_scenario(scene)
    CommonRoadFileWriter(scenario, PlanningProblemSet(), author="popup", affiliation="", source="Popup reconstruction",
                         tags={Tag.URBAN, Tag.CRITICAL}).write_to_file(str(out / "scene.xml"),
                                                                       OverwriteExistingFile.ALWAYS)
    ids = {a.id: FIRST_ID + i for i, a in enumerate(scene.actors)}
    rows, summary = criticality(scene, scenario, ids)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["time_s", "actor_a", "actor_b", "distance_m", "ttc_s", "ttc_crime_s"])
    for r in rows:
        writer.writerow([f"{r[0]:.3f}", r[1], r[2], f"{r[3]:.3f}", "" if r[4] is None else f"{r[4]:.2f}",
                         "" if r[5] is None else f"{r[5]:.2f}"])
    write_text(out / "criticality.csv", text.getvalue())
    write_json(out / "criticality.json", summary)
    write_json(out / MARKER, {"exporter": NAME, "t0": float(scene.times[0]), "rate": float(scene.rate),
                              "obstacles": {str(v): k for k, v in ids.items()}})
    return out / "scene.xml"


# --- criticality ----------------------------------------------------------------------------------

def _box(x: float, y: float, yaw: float, length: float, width: float) -> NDArray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = 0.5 * np.array([[length, width], [-length, width], [-length, -width], [length, -width]])
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _overlap(p: NDArray, q: NDArray) -> NDArray[np.bool_]:
    """Whether convex quads ``p`` and ``q`` ``(m, 4, 2)`` overlap (separating-axis test on their edges)."""
    hit = np.ones(len(p), bool)
    for poly in (p, q):
        edges = np.roll(poly, -1, axis=1) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (m, 4, 2)
        pa = np.einsum("mkd,mjd->mkj", normals, p)
        qa = np.einsum("mkd,mjd->mkj", normals, q)
        separated = (pa.max(axis=2) < qa.min(axis=2)) | (qa.max(axis=2) < pa.min(axis=2))
        hit &= ~separated.any(axis=1)
    return hit


def time_to_collision(a: tuple[float, ...], b: tuple[float, ...], horizon: float = TTC_HORIZON,
                      step: float = TTC_STEP) -> float | None:
    """First time [s] >= 0 the boxes ``(x, y, yaw, speed, length, width)`` of ``a`` and ``b`` overlap when each
    moves on at its speed along its heading; None if not within ``horizon``."""
    t = np.arange(0.0, horizon + step / 2, step)

    def boxes(v: tuple[float, ...]) -> NDArray:
        x, y, yaw, speed, length, width = v
        base = _box(x, y, yaw, length, width)
        return base[None] + (t * speed)[:, None, None] * np.array([math.cos(yaw), math.sin(yaw)])

    hit = np.flatnonzero(_overlap(boxes(a), boxes(b)))
    return float(t[hit[0]]) if len(hit) else None


def _distance(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    import shapely

    pa = shapely.Polygon(_box(a[0], a[1], a[2], a[4], a[5]))
    pb = shapely.Polygon(_box(b[0], b[1], b[2], b[4], b[5]))
    return float(pa.distance(pb))


def _crime_ttc(scenario: Any, ego: int, other: int, steps: list[int]) -> tuple[dict[int, float], str]:
    """commonroad-crime's TTC of ``other`` seen from ``ego`` at ``steps``, and a note on what happened."""
    try:
        import logging

        from commonroad_crime.data_structure.configuration import CriMeConfiguration
        from commonroad_crime.measure import TTC
    except ImportError:
        return {}, "commonroad-crime not installed"
    import contextlib

    logging.getLogger("commonroad_crime").setLevel(logging.ERROR)
    out: dict[int, float] = {}
    with contextlib.redirect_stdout(io.StringIO()):  # crime prints every value it computes
        try:
            scenario.assign_obstacles_to_lanelets()
            config = CriMeConfiguration()
            config.update(ego_id=ego, sce=scenario)
            measure = TTC(config)
        except Exception as exc:  # crime needs the ego on a lanelet from its first step, among others
            return {}, f"commonroad-crime TTC unavailable for this pair: {type(exc).__name__}"
        for k in steps:
            try:
                value = float(measure.compute(other, k))
            except Exception:  # a step crime cannot evaluate (e.g. the other vehicle off every lanelet)
                continue
            if math.isfinite(value):
                out[k] = value
    return out, "commonroad-crime TTC (lane-based, along the first vehicle's lanelet)"


def criticality(scene: Scene, scenario: Any, ids: dict[str, int]) -> tuple[list[tuple], dict[str, Any]]:
    """Rows (time, a, b, distance, ttc, crime ttc) per pair and common step, and a per-pair summary."""
    rows: list[tuple] = []
    summary: dict[str, Any] = {"format": "popup.criticality/1",
                               "ttc": f"constant velocity and heading, boxes, {TTC_STEP} s resolution, "
                                      f"{TTC_HORIZON} s horizon",
                               "pairs": []}
    for a, b in combinations(scene.actors, 2):
        both = np.flatnonzero(a.present & b.present)
        if not len(both):
            continue
        crime, note = _crime_ttc(scenario, ids[a.id], ids[b.id], [int(k) for k in both])
        ttcs, dists = [], []
        for k in both:
            va = (*a.pose[k, [0, 1, 3]], float(np.nan_to_num(a.speed[k])), a.dimensions.length, a.dimensions.width)
            vb = (*b.pose[k, [0, 1, 3]], float(np.nan_to_num(b.speed[k])), b.dimensions.length, b.dimensions.width)
            ttc, dist = time_to_collision(va, vb), _distance(va, vb)
            ttcs.append(ttc)
            dists.append(dist)
            rows.append((float(scene.times[k]), a.id, b.id, dist, ttc, crime.get(int(k))))
        finite = [(t, k) for t, k in zip(ttcs, both) if t is not None]
        contact = next((c.time for c in scene.collisions if set(c.actors) == {a.id, b.id}), None)
        i_min = int(np.argmin(dists))
        summary["pairs"].append({
            "actors": [a.id, b.id], "scene_first_contact_s": contact,
            "min_ttc_s": min(t for t, _ in finite) if finite else None,
            "min_ttc_at_s": float(scene.times[min(finite)[1]]) if finite else None,
            "first_ttc_below_1_5_s_at": next((float(scene.times[k]) for t, k in finite if t < 1.5), None),
            "min_distance_m": round(dists[i_min], 4), "min_distance_at_s": float(scene.times[both[i_min]]),
            "crime": note, "crime_steps": len(crime)})
    return rows, summary


def read_back(out: Path) -> dict[str, ActorPoses]:
    """The dynamic obstacles of ``scene.xml`` read with commonroad-io, as world poses per actor id (z = 0)."""
    from commonroad.common.file_reader import CommonRoadFileReader

    out = Path(out)
    meta = read_marker(out, MARKER, "CommonRoad")
    scenario, _ = CommonRoadFileReader(str(out / "scene.xml")).open()
    result = {}
    for obstacle in scenario.dynamic_obstacles:
        states = [obstacle.initial_state]
        if obstacle.prediction is not None:
            states += list(obstacle.prediction.trajectory.state_list)
        k = np.array([s.time_step for s in states], dtype=float)
        pose = np.array([[s.position[0], s.position[1], 0.0, s.orientation] for s in states])
        pose[:, 3] = np.unwrap(pose[:, 3])
        result[meta["obstacles"][str(obstacle.obstacle_id)]] = ActorPoses(meta["t0"] + k / meta["rate"], pose)
    return result


EXPORTER = Exporter(NAME, "commonroad", ("commonroad",), export, read_back, title="CommonRoad")

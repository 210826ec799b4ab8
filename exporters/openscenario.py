"""OpenSCENARIO 1.0 or 1.2 with an OpenDRIVE road, written as players run it with their defaults.

What is converted, once, here:

- **Reference point**: OpenSCENARIO places a vehicle by its *rear axle*
  (on the ground).  Popup's boxes carry no axle, so the rear axle is put
  :data:`REAR_AXLE` of the length ahead of the rear bumper; the bounding box
  centre is then ``x_center = L/2 - REAR_AXLE * L`` ahead of the reference
  point and ``H/2`` above it, and ``WorldPosition = bottom centre - x_center
  * heading``.
- **Frame and angles**: OpenSCENARIO's world is right-handed, z up, metres,
  heading counter-clockwise from +x in radians: Popup's world frame, unchanged.
- **Height**: ``z`` is the road surface under the vehicle
  (:func:`popup.scene_builder.roads.surface_height`: 0 on the flat generated
  road), the scene's own estimate only where the road is a user's file.
- **Time**: simulation time 0 is the scene's first time ``t0``.  Each actor is
  a ``FollowTrajectoryAction`` in ``position`` mode on a polyline whose vertex
  times are absolute simulation times, with the vehicle property
  ``plineInterpolation = segment`` (esmini then interpolates heading along
  every segment, not only near corners).  No vertex lies within
  :data:`FILTER_RADIUS` and :data:`FILTER_HEADING` of the previous one (esmini
  drops such vertices by default, ``--traj_filter 0.1``): those are left out
  here, so the polyline a player keeps is the polyline written.

A player evaluates the storyboard at step time ``t`` and the actions it starts
there move the vehicles from the next step on (esmini 2.x:
``ScenarioEngine::step``).  So every trigger is a ``SimulationTimeCondition``
set half a step before the step it must act on: the Act and the trajectories
of vehicles present at ``t0`` start at time 0 (``greaterOrEqual 0``; 1.0 has
no such rule: ``greaterThan -1``); a vehicle whose track starts later is
removed in ``Init`` (``DeleteEntityAction``) and added one step before it
appears (``AddEntityAction`` at its first pose, with its trajectory); a
vehicle whose track ends before the scene is deleted on its last step, so it
is gone from the next; the storyboard stops on the scene's last step.

With ``late_entry="wait"`` (CARLA ScenarioRunner, which spawns every vehicle
at the start and whose ``AddEntityAction`` spawns a second, unscripted actor)
a late vehicle stands at its first pose from the start instead.

``osc_version="1.0"`` (CARLA ScenarioRunner's dialect) writes revMinor 0,
``priority="overwrite"`` and the Trajectory directly under
``FollowTrajectoryAction``, valid against the 1.0, 1.1, 1.2 and 1.3 schemas;
``"1.2"`` (default) the same with 1.2's ``override`` and ``greaterOrEqual``.

- **Road**: the scene's OpenDRIVE file when it has one; otherwise, where
  tracks cross at more than 45 degrees, the junction of two roads they imply
  (:func:`popup.scene_builder.roads.junction`, through netconvert as in the
  SUMO export), else the scene's straight road (its centreline, lane counts
  and width), as OpenDRIVE 1.7 (header revMinor 7, valid against the 1.7
  schema); a user's SUMO network is converted by netconvert.

Files: ``scene.xosc``, ``road.xodr``, ``popup_openscenario.json`` (ids, t0).
:func:`play` interprets ``scene.xosc`` the way a player does (the start
triggers, entity removal and addition, the vertices its filter keeps, the
stop trigger), and :func:`read_back` returns what it plays.
"""

from __future__ import annotations

import math
import shutil
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from popup.errors import InputError
from popup.export import Exporter
from popup.files import read_marker, write_json, write_text
from popup.scene import Actor, ActorPoses, Scene
from popup.scene_builder.roads import surface_height

NAME = "openscenario"
MARKER = "popup_openscenario.json"
VERSIONS = ("1.0", "1.2")
LATE_ENTRY = ("add", "wait")
REAR_AXLE = 0.22
"""Rear axle position as a fraction of the length from the rear bumper (a typical passenger car)."""
WHEELBASE = 0.58
"""Wheelbase as a fraction of the length."""
FILTER_RADIUS = 0.1
"""esmini's default ``--traj_filter`` radius [m]: a vertex nearer than this to the last kept one ..."""
FILTER_HEADING = 0.1
"""... and turned less than this [rad] from it is dropped by esmini."""
FILTER_MARGIN = 0.005
"""Extra distance [m] / angle [rad] a kept vertex keeps from esmini's thresholds (rounding in the file)."""
_TINY = 1e-9


def x_center(length: float) -> float:
    """Distance [m] from the rear axle forward to the box centre."""
    return length / 2 - REAR_AXLE * length


# --- the road ------------------------------------------------------------------------------

def _road(scene: Scene, out: Path) -> None:
    road = scene.road
    if road.source is not None:
        src = Path(road.source)
        if not src.exists():
            raise InputError(src, "road.source", "road file not found")
        if src.suffix == ".xodr":
            shutil.copyfile(src, out / "road.xodr")
            return
        from .sumo import netconvert  # the SUMO exporter's netconvert: same binary, no re-centring

        netconvert(["--sumo-net-file", str(src), "--opendrive-output", str(out / "road.xodr")], "road.source")
        return
    from .opendrive import write_road

    write_road(scene, out / "road.xodr")


# --- writing ---------------------------------------------------------------------------------

def _el(parent: ET.Element | None, tag: str, **attrib: Any) -> ET.Element:
    """A new element (under ``parent`` unless None) with its attributes written as OpenSCENARIO text."""
    text = {k: _txt(v) for k, v in attrib.items()}
    return ET.Element(tag, text) if parent is None else ET.SubElement(parent, tag, text)


def _txt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(round(v, 9)) if math.isfinite(v) else "0"
    return str(v)


def _world(parent: ET.Element, p: NDArray) -> ET.Element:
    pos = _el(parent, "Position")
    _el(pos, "WorldPosition", x=float(p[0]), y=float(p[1]), z=float(p[2]), h=float(p[3]), p=0.0, r=0.0)
    return pos


def _time_trigger(parent: ET.Element, tag: str, name: str, threshold: float, rule: str) -> None:
    trig = _el(parent, tag)
    cond = _el(_el(trig, "ConditionGroup"), "Condition", name=name, delay=0.0, conditionEdge="none")
    _el(_el(cond, "ByValueCondition"), "SimulationTimeCondition", value=threshold, rule=rule)


SMOOTHING = (1, 3, 5, 9)
"""Centred moving-average widths [steps] whose poses :func:`path_vertices` may write instead of a scene pose."""


def path_vertices(pose: NDArray, times: NDArray, lever: float = 0.0, radius: float = FILTER_RADIUS + FILTER_MARGIN,
                  heading: float = FILTER_HEADING + FILTER_MARGIN, window: int = 30) -> tuple[NDArray, NDArray]:
    """The vertices to write for poses ``(n, 4)`` at ``times`` so that esmini's filter keeps them all:
    indices ``(m,)`` into ``times`` and their poses ``(m, 4)``.

    Every vertex is ``radius`` [m] or ``heading`` [rad] from the one before (the
    last may be nearer); its pose is the scene's or a centred moving average of
    it (:data:`SMOOTHING`: a parked car's jitter cannot be kept, its mean can).
    Among such paths (each skipping at most ``window`` steps, the last step
    reachable from any) the one whose linear interpolation in time strays least
    from the scene's poses is taken (least squares, by dynamic programming; the
    stray of a pose is its x, y distance plus ``lever`` [m] times its heading
    error [rad], about how far a corner moves), then the one with fewest
    vertices.
    """
    n = len(pose)
    if n <= 2:
        return np.arange(n), pose.copy()
    cand = np.stack([_smoothed(pose, w) for w in SMOOTHING])  # (c, n, 4)
    c = len(cand)
    best = np.full((n, c), np.inf)
    count = np.zeros((n, c), int)
    prev = np.full((n, c, 2), -1)
    d0 = pose[0] - cand[:, 0]
    best[0] = (np.hypot(d0[:, 0], d0[:, 1]) + lever * np.abs(d0[:, 3])) ** 2
    for j in range(1, n):
        lo = 0 if j == n - 1 else max(0, j - window)
        for cj in range(c):
            q = cand[cj, j]
            for i in range(j - 1, lo - 1, -1):
                p = cand[:, i]  # (c, 4): every candidate at step i
                ok = np.isfinite(best[i])
                if j < n - 1:
                    ok &= ((np.hypot(*(p[:, :2] - q[:2]).T) >= radius) | (np.abs(p[:, 3] - q[3]) >= heading))
                if not ok.any():
                    continue
                w = ((times[i:j + 1] - times[i]) / (times[j] - times[i]))[None, :, None]
                path = (1 - w) * p[:, None, :] + w * q  # (c, m, 4)
                d = pose[i + 1:j + 1] - path[:, 1:]
                stray = ((np.hypot(d[..., 0], d[..., 1]) + lever * np.abs(d[..., 3])) ** 2).sum(axis=1)
                cost = np.where(ok, best[i] + stray, np.inf)
                ci = int(np.argmin(cost + 1e-12 * count[i]))
                if cost[ci] < best[j, cj] - 1e-9 or (abs(cost[ci] - best[j, cj]) <= 1e-9
                                                     and count[i, ci] + 1 < count[j, cj]):
                    best[j, cj], count[j, cj], prev[j, cj] = cost[ci], count[i, ci] + 1, (i, ci)
                if best[j, cj] <= 1e-12:
                    break  # nothing beats exact
            if cj == 0 and best[j, 0] <= 1e-12:
                break  # the scene's own pose, exactly: no need for a smoothed one
    k, ck = n - 1, int(np.argmin(best[n - 1]))
    keep = [(k, ck)]
    while keep[-1][0] > 0:
        keep.append(tuple(int(v) for v in prev[keep[-1]]))
    keep.reverse()
    idx = np.array([k for k, _ in keep])
    return idx, np.array([cand[ci, k] for k, ci in keep])


def _smoothed(pose: NDArray, width: int) -> NDArray:
    """Centred moving average of ``width`` steps (shrinking at the ends), heading unwrapped."""
    if width <= 1:
        return pose.copy()
    half = width // 2
    cs = np.cumsum(np.vstack([np.zeros((1, pose.shape[1])), pose]), axis=0)
    lo = np.clip(np.arange(len(pose)) - half, 0, len(pose))
    hi = np.clip(np.arange(len(pose)) + half + 1, 0, len(pose))
    return (cs[hi] - cs[lo]) / (hi - lo)[:, None]


def reference_poses(scene: Scene, a: Actor) -> NDArray[np.float64]:
    """Rear-axle ``WorldPosition`` (x, y, z, h) ``(n, 4)`` of an actor at every scene time (NaN where absent)."""
    yaw = a.pose[:, 3]
    ref = a.pose[:, :2] - x_center(a.dimensions.length) * np.column_stack([np.cos(yaw), np.sin(yaw)])
    ground = surface_height(scene.road, a.pose[:, :2])
    z = np.where(np.isfinite(ground), ground, a.pose[:, 2])
    return np.column_stack([ref, z, yaw])


def _vehicle(obj: ET.Element, a: Actor, model: str, ego_type: bool) -> None:
    L, W, H = a.dimensions
    vehicle = _el(obj, "Vehicle", name=model, vehicleCategory="car")
    bbox = _el(vehicle, "BoundingBox")
    _el(bbox, "Center", x=x_center(L), y=0.0, z=H / 2)
    _el(bbox, "Dimensions", width=W, length=L, height=H)
    _el(vehicle, "Performance", maxSpeed=70.0, maxAcceleration=10.0, maxDeceleration=10.0)
    axles = _el(vehicle, "Axles")
    _el(axles, "FrontAxle", maxSteering=0.5, wheelDiameter=0.65, trackWidth=0.85 * W, positionX=WHEELBASE * L,
        positionZ=0.325)
    _el(axles, "RearAxle", maxSteering=0.0, wheelDiameter=0.65, trackWidth=0.85 * W, positionX=0.0, positionZ=0.325)
    props = _el(vehicle, "Properties")
    _el(props, "Property", name="plineInterpolation", value="segment")
    if ego_type:
        _el(props, "Property", name="type", value="ego_vehicle")


def export(scene: Scene, out: Path, *, osc_version: str = "1.2", late_entry: str = "add",
           names: dict[str, str] | None = None, models: dict[str, str] | None = None, ego: str | None = None,
           **opts: Any) -> Path:
    """Write ``scene.xosc`` and ``road.xodr`` into ``out``; returns the scenario file.

    ``names`` and ``models`` (by actor id) override the entity names (default:
    the actor ids) and the Vehicle names (default ``<name>_vehicle``); the
    actor ``ego`` gets the property ``type = ego_vehicle`` (CARLA
    ScenarioRunner's ego marker).
    """
    if osc_version not in VERSIONS:
        raise InputError(None, "--osc-version", f"expected one of {', '.join(VERSIONS)}, found '{osc_version}'")
    if late_entry not in LATE_ENTRY:
        raise ValueError(f"late_entry must be one of {LATE_ENTRY}, not {late_entry!r}")
    out = Path(out)
    _road(scene, out)
    minor = int(osc_version.split(".")[1])
    ge = (lambda t: (t, "greaterOrEqual")) if minor >= 2 else (lambda t: (t - 1.0 if t == 0 else t, "greaterThan"))
    dt = 1.0 / scene.rate
    t0 = float(scene.times[0])
    rel = scene.times - t0
    last = len(rel) - 1
    entity = {a.id: (names or {}).get(a.id, a.id) for a in scene.actors}
    if len(set(entity.values())) != len(entity):
        raise ValueError(f"entity names must be unique: {entity}")

    root = ET.Element("OpenSCENARIO")
    _el(root, "FileHeader", revMajor=1, revMinor=minor, date=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"),
        description="Popup reconstruction", author="popup")
    _el(root, "ParameterDeclarations")
    _el(root, "CatalogLocations")
    _el(_el(root, "RoadNetwork"), "LogicFile", filepath="road.xodr")
    entities = _el(root, "Entities")
    board = ET.Element("Storyboard")
    init_actions = _el(_el(board, "Init"), "Actions")
    story = _el(board, "Story", name="popup_story")
    act = _el(story, "Act", name="replay")
    privates: list[ET.Element] = []
    groups: list[ET.Element] = []
    spans: dict[str, list[int]] = {}
    for a in scene.actors:
        name = entity[a.id]
        obj = _el(entities, "ScenarioObject", name=name)
        _vehicle(obj, a, (models or {}).get(a.id, f"{name}_vehicle"), a.id == ego)
        k = np.flatnonzero(a.present)
        ref = reference_poses(scene, a)[k]
        ref[:, 3] = np.unwrap(ref[:, 3])
        first, final = int(k[0]), int(k[-1])
        spans[name] = [first, final]
        late = first > 0 and late_entry == "add"
        if late:
            ga = _el(init_actions, "GlobalAction")
            _el(_el(ga, "EntityAction", entityRef=name), "DeleteEntityAction")
        private = _el(None, "Private", entityRef=name)
        _world(_el(_el(private, "PrivateAction"), "TeleportAction"), ref[0])
        privates.append(private)

        group = _el(None, "ManeuverGroup", maximumExecutionCount=1, name=f"{name}_group")
        _el(_el(group, "Actors", selectTriggeringEntities=False), "EntityRef", entityRef=name)
        maneuver = _el(group, "Maneuver", name=f"{name}_maneuver")
        # Everything for this vehicle starts on the step before it appears (time 0 if present at t0).
        start = float(rel[first] - 1.5 * dt) if first > 0 else 0.0
        if late:
            event = _el(maneuver, "Event", name=f"{name}_enter", priority="parallel", maximumExecutionCount=1)
            action = _el(_el(event, "Action", name=f"{name}_add"), "GlobalAction")
            _world(_el(_el(action, "EntityAction", entityRef=name), "AddEntityAction"), ref[0])
            _time_trigger(event, "StartTrigger", f"{name}_enter_time", start, "greaterThan")
        if len(k) > 1:
            keep, vertices = path_vertices(ref, rel[k], lever=0.5 * math.hypot(a.dimensions.length, a.dimensions.width))
            priority = "overwrite" if minor == 0 else "override"
            event = _el(maneuver, "Event", name=f"{name}_event", priority=priority, maximumExecutionCount=1)
            routing = _el(_el(_el(event, "Action", name=f"{name}_follow"), "PrivateAction"), "RoutingAction")
            follow = _el(routing, "FollowTrajectoryAction")
            trajectory = _el(follow, "Trajectory", name=f"{name}_trajectory", closed=False)
            polyline = _el(_el(trajectory, "Shape"), "Polyline")
            for j, vertex in zip(keep, vertices):
                _world(_el(polyline, "Vertex", time=float(rel[k[j]])), vertex)
            _el(_el(follow, "TimeReference"), "Timing", domainAbsoluteRelative="absolute", scale=1.0, offset=0.0)
            _el(follow, "TrajectoryFollowingMode", followingMode="position")
            _time_trigger(event, "StartTrigger", f"{name}_start", *(ge(0.0) if first == 0 else
                                                                     (start, "greaterThan")))
        if final < last:  # the track ends before the scene: delete it on its last step
            event = _el(maneuver, "Event", name=f"{name}_leave", priority="parallel", maximumExecutionCount=1)
            action = _el(_el(event, "Action", name=f"{name}_delete"), "GlobalAction")
            _el(_el(action, "EntityAction", entityRef=name), "DeleteEntityAction")
            _time_trigger(event, "StartTrigger", f"{name}_leave_time", float(rel[final] - 0.5 * dt), "greaterThan")
        if len(maneuver):
            groups.append(group)
    init_actions.extend(privates)
    if not groups:
        raise InputError(None, "actors", "the scene has no actor to play")
    act.extend(groups)
    _time_trigger(act, "StartTrigger", "start", *ge(0.0))
    _time_trigger(board, "StopTrigger", "stop", float(rel[last] - 0.5 * dt), "greaterThan")
    root.append(board)
    ET.indent(root)
    write_text(out / "scene.xosc", '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, "unicode") + "\n")
    write_json(out / MARKER, {"exporter": NAME, "t0": t0, "rate": float(scene.rate), "osc_version": osc_version,
                              "late_entry": late_entry, "actors": {v: k for k, v in entity.items()}, "spans": spans})
    return out / "scene.xosc"


# --- playing it back as a player does ----------------------------------------------------------

def esmini_filter(vertices: NDArray, radius: float = FILTER_RADIUS, heading: float = FILTER_HEADING
                  ) -> NDArray[np.float64]:
    """The vertices ``(m, 5)`` (t, x, y, z, h) esmini keeps (``PolyLineShape::FinalizeVertices``).

    First and last are kept; a vertex within ``radius`` [m] and ``heading`` [rad]
    of the last kept one is merged away; a stand-still of more than 1 s keeps
    its start pose at its end time.
    """
    v = [row.copy() for row in vertices]
    if len(v) <= 2 or radius <= 0:
        return np.array(v).reshape(-1, 5)

    def unique(p: NDArray, q: NDArray) -> bool:
        near = math.hypot(p[1] - q[1], p[2] - q[2]) < radius + _TINY
        turned = abs(math.remainder(p[4] - q[4], 2 * math.pi)) < heading + _TINY
        return not (near and turned)

    a, b, c = 0, 1, 2
    while c < len(v):
        if not unique(v[a], v[b]):
            if not unique(v[a], v[c]):
                v[b] = v[c]
                c += 1
            else:
                if v[c][0] - v[a][0] < 1.0 + _TINY:
                    a += 1
                    v[a] = v[c]
                else:  # stand-still: B takes A's pose at B's time
                    v[b] = np.concatenate([[v[b][0]], v[a][1:]])
                    a += 1
                    v[a] = v[b]
                    a += 1
                    v[a] = v[c]
                b, c = c + 1, c + 2
        else:
            a += 1
            v[a] = v[b]
            b += 1
            c += 1
    if b < len(v):
        a += 1
        v[a] = v[b]
    return np.array(v[: a + 1])


def _fires(cond: ET.Element | None, times: NDArray) -> int | None:
    """The first step whose time satisfies a ``SimulationTimeCondition`` (None: never, or not a time condition)."""
    if cond is None:
        return None
    sim = cond.find(".//SimulationTimeCondition")
    if sim is None:
        return None
    value, rule = float(sim.get("value")), sim.get("rule")
    ok = {"greaterThan": times > value, "greaterOrEqual": times >= value, "equalTo": np.isclose(times, value),
          "lessThan": times < value, "lessOrEqual": times <= value}.get(rule)
    if ok is None:
        raise InputError(None, "SimulationTimeCondition", f"rule {rule!r} is not read back")
    hits = np.flatnonzero(ok)
    return int(hits[0]) if len(hits) else None


def _pose(pos: ET.Element | None) -> NDArray[np.float64]:
    w = pos.find("WorldPosition") if pos is not None else None
    if w is None:
        raise InputError(None, "Position", "only WorldPosition is read back")
    return np.array([float(w.get(k, 0.0)) for k in ("x", "y", "z", "h")])


def _along(vertices: NDArray, t: NDArray) -> NDArray[np.float64]:
    """Poses ``(m, 4)`` on a position-mode polyline at times ``t``: linear between vertices (segment
    interpolation of heading), held before the first, and driven on at the last segment's velocity after it."""
    vt = vertices[:, 0]
    h = np.unwrap(vertices[:, 4])
    cols = [vertices[:, 1], vertices[:, 2], vertices[:, 3], h]
    out = np.column_stack([np.interp(t, vt, c) for c in cols])
    if len(vt) > 1 and vt[-1] > vt[-2]:
        after = t > vt[-1]
        vel = (vertices[-1, 1:3] - vertices[-2, 1:3]) / (vt[-1] - vt[-2])
        out[after, :2] = vertices[-1, 1:3] + np.outer(t[after] - vt[-1], vel)
    return out


def play(out: Path, steps: int | None = None) -> dict[str, tuple[NDArray, NDArray]]:
    """Step ``scene.xosc`` as a player does at the scene's step; rear-axle poses per entity name.

    At step ``k`` (time ``k dt``) the storyboard is evaluated; what it starts
    moves vehicles from step ``k + 1``.  Entities exist from the start unless
    deleted; a trajectory is the polyline after :func:`esmini_filter`; the run
    ends on the step the stop trigger fires.  Returns ``{name: (times (m,),
    pose (m, 4) x, y, z, h)}`` for the steps where the entity exists.
    """
    out = Path(out)
    meta = read_marker(out, MARKER, "OpenSCENARIO")
    root = ET.parse(out / "scene.xosc").getroot()
    dt = 1.0 / float(meta["rate"])
    n = steps or int(round(max(s[1] for s in meta["spans"].values()))) + 10
    times = np.arange(n) * dt
    board = root.find("Storyboard")
    stop = _fires(board.find("StopTrigger"), times)
    n = n if stop is None else stop + 1
    times = times[:n]
    names = [o.get("name") for o in root.iter("ScenarioObject")]
    active = {name: np.ones(n, bool) for name in names}
    pose = {name: np.full((n, 4), np.nan) for name in names}
    for ga in board.findall("Init/Actions/GlobalAction/EntityAction"):
        if ga.find("DeleteEntityAction") is not None:
            active[ga.get("entityRef")][:] = False
    for private in board.findall("Init/Actions/Private"):
        tp = private.find(".//TeleportAction/Position")
        if tp is not None:
            pose[private.get("entityRef")][:] = _pose(tp)
    act = board.find("Story/Act")
    act_k = _fires(act.find("StartTrigger"), times)
    if act_k is None:
        raise InputError(out / "scene.xosc", "Act/StartTrigger", "the Act never starts")
    for group in act.iter("ManeuverGroup"):
        actor = group.find("Actors/EntityRef").get("entityRef")
        for event in group.iter("Event"):
            k = _fires(event.find("StartTrigger"), times)
            if k is None:
                continue
            k = max(k, act_k) + 1  # takes effect on the next step
            if k >= n:
                continue
            for ea in event.iter("EntityAction"):
                name = ea.get("entityRef")
                if ea.find("AddEntityAction") is not None:
                    active[name][k:] = True
                    pose[name][k:] = _pose(ea.find("AddEntityAction/Position"))
                if ea.find("DeleteEntityAction") is not None:
                    active[name][k:] = False
            for follow in event.iter("FollowTrajectoryAction"):
                vertices = np.array([[float(v.get("time")), *_pose(v.find("Position"))]
                                     for v in follow.iter("Vertex")])
                pose[actor][k:] = _along(esmini_filter(vertices), times[k:])
    return {name: (times[active[name]], pose[name][active[name]]) for name in names}


def read_back(out: Path) -> dict[str, ActorPoses]:
    """What a player plays of ``scene.xosc`` (:func:`play`), back to world bottom-centre poses per actor id."""
    out = Path(out)
    meta = read_marker(out, MARKER, "OpenSCENARIO")
    root = ET.parse(out / "scene.xosc").getroot()
    centres = {obj.get("name"): float(obj.find(".//BoundingBox/Center").get("x"))
               for obj in root.iter("ScenarioObject")}
    result = {}
    for name, (t, p) in play(out).items():
        yaw = np.unwrap(p[:, 3]) if len(p) else p[:, 3]
        xc = centres[name]
        world = np.column_stack([p[:, 0] + xc * np.cos(yaw), p[:, 1] + xc * np.sin(yaw), p[:, 2], yaw])
        result[meta["actors"].get(name, name)] = ActorPoses(meta["t0"] + t, world)
    return result


VARIANT_CATALOG = "popup_variants"
"""Name of the trajectory catalog that holds every variant's trajectories."""


def _header(root: ET.Element, minor: int, what: str) -> None:
    _el(root, "FileHeader", revMajor=1, revMinor=minor, date=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"),
        description=what, author="popup")


def _start_positions(root: ET.Element) -> dict[str, ET.Element]:
    """Each vehicle's ``WorldPosition`` where it starts: ``<entity>_init`` (Init's TeleportAction) and
    ``<entity>_add`` (a late vehicle's AddEntityAction)."""
    found = {}
    for private in root.iter("Private"):
        for pos in private.iter("WorldPosition"):
            found[f"{private.get('entityRef')}_init"] = pos
    for action in root.iter("EntityAction"):
        add = action.find("AddEntityAction")
        if add is not None:
            pos = add.find(".//WorldPosition")
            if pos is not None:
                found[f"{action.get('entityRef')}_add"] = pos
    return found


def _param_name(*parts: str) -> str:
    return "popup_" + "_".join("".join(c if c.isalnum() else "_" for c in p) for p in parts)


def variants(out: Path, mean: Path, variant_exports: list[Path], **opts: Any) -> Path:
    """One scenario that plays any variant, and the ParameterValueDistribution that enumerates them.

    ``variants.xosc`` is the mean export's scenario with each vehicle's trajectory taken from the
    catalog ``catalogs/popup_variants.xosc`` by a string parameter (``popup_trajectory_<entity>``);
    the catalog holds every variant export's trajectories unchanged, named ``variant-000_<entity>``.
    Where a vehicle starts (Init's teleport, a late vehicle's AddEntityAction) is set by double
    parameters (``popup_start_<entity>_init_x`` ...).  ``distribution.xosc`` (OpenSCENARIO 1.2, a
    deterministic ValueSetDistribution) sets all of a variant's parameters together, one set per
    variant, so a runner that sweeps it plays each joint sample whole, as its own export plays.
    Returns the distribution file.
    """
    out, mean = Path(out), Path(mean)
    root = ET.parse(mean / "scene.xosc").getroot()
    header = root.find("FileHeader")
    minor = int(header.get("revMinor", "2")) if header is not None else 2
    params: dict[str, str] = {}
    for follow in root.iter("FollowTrajectoryAction"):
        trajectory = follow.find("Trajectory")
        if trajectory is None:
            continue
        entity = str(trajectory.get("name"))[: -len("_trajectory")]
        params[entity] = _param_name("trajectory", entity)
        at = list(follow).index(trajectory)
        follow.remove(trajectory)
        ref = ET.Element("CatalogReference", catalogName=VARIANT_CATALOG, entryName=f"${params[entity]}")
        if minor >= 2:
            wrap = ET.Element("TrajectoryRef")
            wrap.append(ref)
            ref = wrap
        follow.insert(at, ref)
    if not params:
        raise InputError(None, "actors", "no vehicle of the scene has a trajectory to vary")
    declarations = root.find("ParameterDeclarations")
    assert declarations is not None
    for entity, name in params.items():
        _el(declarations, "ParameterDeclaration", name=name, parameterType="string",
            value=f"{variant_exports[0].parent.name}_{entity}")
    starts = _start_positions(root)
    for key, pos in starts.items():
        for axis in "xyzh":
            name = _param_name("start", key, axis)
            _el(declarations, "ParameterDeclaration", name=name, parameterType="double", value=pos.get(axis))
            pos.set(axis, f"${name}")
    locations = root.find("CatalogLocations")
    assert locations is not None
    _el(_el(locations, "TrajectoryCatalog"), "Directory", path="catalogs")
    shutil.copyfile(mean / "road.xodr", out / "road.xodr")
    ET.indent(root)
    xml = '<?xml version="1.0" encoding="UTF-8"?>\n'
    write_text(out / "variants.xosc", xml + ET.tostring(root, "unicode") + "\n")

    catalog_root = ET.Element("OpenSCENARIO")
    _header(catalog_root, minor, "Popup posterior variants: every variant's trajectories")
    catalog = _el(catalog_root, "Catalog", name=VARIANT_CATALOG)
    sets = []
    for folder in variant_exports:
        label = folder.parent.name
        vroot = ET.parse(folder / "scene.xosc").getroot()
        for trajectory in vroot.iter("Trajectory"):
            entity = str(trajectory.get("name"))[: -len("_trajectory")]
            trajectory.set("name", f"{label}_{entity}")
            catalog.append(trajectory)
        assignment = {name: f"{label}_{entity}" for entity, name in params.items()}
        vstarts = _start_positions(vroot)
        if set(vstarts) != set(starts):
            raise ValueError(f"{folder}: its vehicles start otherwise than the mean's ({sorted(vstarts)})")
        for key, pos in vstarts.items():
            assignment.update({_param_name("start", key, axis): str(pos.get(axis)) for axis in "xyzh"})
        sets.append(assignment)
    ET.indent(catalog_root)
    (out / "catalogs").mkdir()
    write_text(out / "catalogs" / f"{VARIANT_CATALOG}.xosc", xml + ET.tostring(catalog_root, "unicode") + "\n")

    dist_root = ET.Element("OpenSCENARIO")
    _header(dist_root, 2, f"Popup posterior variants: {len(sets)} joint samples of the reconstruction")
    dist = _el(dist_root, "ParameterValueDistribution")
    _el(dist, "ScenarioFile", filepath="variants.xosc")
    value_sets = _el(_el(_el(dist, "Deterministic"), "DeterministicMultiParameterDistribution"),
                     "ValueSetDistribution")
    for assignment in sets:
        vs = _el(value_sets, "ParameterValueSet")
        for name, value in assignment.items():
            _el(vs, "ParameterAssignment", parameterRef=name, value=value)
    ET.indent(dist_root)
    write_text(out / "distribution.xosc", xml + ET.tostring(dist_root, "unicode") + "\n")
    return out / "distribution.xosc"


EXPORTER = Exporter(NAME, "openscenario", ("scenariogeneration", "xmlschema"), export, read_back,
                    variants=variants, options=("osc_version",), title="OpenSCENARIO")

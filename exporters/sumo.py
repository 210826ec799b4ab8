"""SUMO export: network, one vType per actor, routes, trajectories, ``.sumocfg``, and two replays.

What is converted, once, here:

- **Position**: SUMO places a vehicle by its *front-bumper centre*;
  ``x_sumo = x + L/2 cos(yaw)``, ``y_sumo = y + L/2 sin(yaw)`` from the
  scene's bottom centre.  The network is written without netconvert's offset
  normalisation, so SUMO's x, y are Popup's world x, y [m].  SUMO is planar:
  heights are not exported and read back as SUMO's ``z`` (0 on the flat
  generated road).
- **Angle**: degrees clockwise from north (+y): ``angle = (90 - degrees(yaw)) mod 360``.
- **Time**: SUMO time 0 is the scene's first time ``t0``; step length ``1/rate``.
  The pose commanded while ``getTime() == t`` is the one SUMO's FCD labels ``t``.
- **Vehicles**: each actor a vType with its real length, width and height
  (``vt_<id>``); a vehicle exists exactly while its actor is present.

Files written into the export folder:

``net.net.xml`` (from ``road.nod.xml`` / ``road.edg.xml`` through netconvert,
or the scene's own SUMO network, or its OpenDRIVE file converted),
``vtypes.add.xml``, ``routes.rou.xml`` (one route per edge, for vehicles added
at run time), ``trajectories.fcd.xml`` (the scene as SUMO floating-car data),
``replay.fcd.xml`` (the same, as SUMO's ``fcd-replay`` device reads it: see
below), ``scene.sumocfg`` (a plain ``sumo -c scene.sumocfg`` replays the
trajectories through that device) and ``popup_sumo.json`` (ids, times).

Presence: a vehicle exists exactly while its actor is present, in both
replays.  The ``fcd-replay`` device inserts a vehicle at its first FCD time
but, after its last entry, drives it on at that entry's speed to the end of
its one-edge route (SUMO 1.28 sets no arrival position).  So in
``replay.fcd.xml`` the last entry of a track that ends before the scene
carries the speed that takes the vehicle past its route's end within one
step (it arrives, and is removed, on the next step); its pose is the
scene's, only that entry's speed is not (vTypes allow ``maxSpeed`` 1e5 m/s
for it).  Each entry also names the lane under the vehicle and its position
on it (the device builds its route from them and inserts a vehicle there, on
the lane's centre: a vehicle off its lane's centre is there for its first
step).  The device keeps a vehicle on its route's normal edges, so one whose
track ends inside a junction is reported on the lane before it, where SUMO's
junction collision check does not look; the TraCI replay places vehicles on
the junction's internal lanes and sees such a crash.

Network: the scene's own network or OpenDRIVE file; otherwise, where tracks
cross at more than 45 degrees, two roads meeting at a junction node
(:func:`popup.scene_builder.roads.junction`; netconvert builds the junction
and every connection), else the scene's straight road.

:func:`replay` runs SUMO headless (libsumo) either commanding every pose with
``moveToXY`` (``keepRoute=2``: exact, also off the road) or through the
``fcd-replay`` device (which follows lanes in their direction, and was seen
to insert the second of two vehicles departing on one lane a step late, so
that vehicle replays its path one step behind), and writes SUMO's FCD and
collision output.
SUMO only sees collisions between vehicles on lanes, so the replay also
reports oriented-box overlaps of the poses SUMO wrote.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from popup.errors import InputError
from popup.export import Exporter
from popup.files import read_marker, write_json, write_text
from popup.geometry import wrap_angle
from popup.scene import Actor, ActorPoses, Collision, Road, Scene
from popup.scene_builder.collisions import scene_collisions
from popup.scene_builder.roads import Junction, junction

NAME = "sumo"
MARKER = "popup_sumo.json"
MODES = ("traci", "fcd-replay")
LANE_SLACK = 0.5
"""How far beyond a lane a vehicle's side may reach and still count as on it [m]."""
LANE_EXTENSION = 10.0
"""Length of lane added before and after an actor's own path [m]."""
LANE_WIDTH = 3.5
"""Width of the lane along an actor's own path, at least its width + 1 m [m]."""
LEAVE_MAX_SPEED = 1.0e5
"""vType ``maxSpeed`` [m/s], so that a track's last ``fcd-replay`` entry can carry it off its route in one step."""


def _sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


def _binary(name: str) -> str:
    return str(_sumo_home() / "bin" / name)


def sumo_angle(yaw: np.ndarray) -> np.ndarray:
    """SUMO's angle [deg, clockwise from north] of world yaws [rad, counter-clockwise from +x]."""
    return np.mod(90.0 - np.degrees(yaw), 360.0)


def yaw_from_sumo(angle: np.ndarray) -> np.ndarray:
    """Inverse of :func:`sumo_angle` (wrapped to (-pi, pi])."""
    return wrap_angle(np.radians(90.0 - np.asarray(angle, dtype=float)))


def vehicle_ids(actors: tuple[Actor, ...]) -> dict[str, str]:
    """SUMO vehicle id per actor id (characters SUMO rejects become '_', kept unique)."""
    out: dict[str, str] = {}
    for a in actors:
        base = re.sub(r"[^A-Za-z0-9_.\-]", "_", a.id) or "actor"
        vid, n = base, 1
        while vid in out.values():
            n += 1
            vid = f"{base}_{n}"
        out[a.id] = vid
    return out


def _fmt(v: float) -> str:
    return f"{v:.4f}"


def _write_network(scene: Scene, out: Path) -> None:
    """``net.net.xml``: the scene's road, plus a lane along every actor path that leaves its lanes."""
    road = scene.road
    base = out / "base.net.xml"
    if road.source is not None:
        src = Path(road.source)
        if not src.exists():
            raise InputError(src, "road.source", "road file not found")
        if src.suffix == ".xml":
            shutil.copyfile(src, base)
        else:
            netconvert(["--opendrive-files", str(src), "-o", str(base)], "road.source")
    else:
        crossing = junction(scene.actors)
        nodes, edges = road_xml(scene.road) if crossing is None else junction_xml(crossing)
        _write_xml(nodes, out / "road.nod.xml")
        _write_xml(edges, out / "road.edg.xml")
        netconvert(["--node-files", str(out / "road.nod.xml"), "--edge-files", str(out / "road.edg.xml"),
                     "-o", str(base)], "road")
    extra_nodes, extra_edges = _actor_lanes(scene, base)
    if len(extra_edges):
        _write_xml(extra_nodes, out / "actors.nod.xml")
        _write_xml(extra_edges, out / "actors.edg.xml")
        netconvert(["--sumo-net-file", str(base), "--node-files", str(out / "actors.nod.xml"),
                     "--edge-files", str(out / "actors.edg.xml"), "-o", str(out / "net.net.xml")], "road")
        base.unlink()
    else:
        base.rename(out / "net.net.xml")


def road_xml(road: Road) -> tuple[ET.Element, ET.Element]:
    """Nodes and edges of a straight generated road: ``road`` (its right lanes, along the centreline) and
    ``road_back`` (its left lanes, the other way); lanes spread to the right of each edge's line."""
    line = road.centerline
    nodes = ET.Element("nodes")
    for nid, p in (("start", line[0]), ("end", line[-1])):
        ET.SubElement(nodes, "node", id=nid, x=_fmt(p[0]), y=_fmt(p[1]))
    edges = ET.Element("edges")
    for eid, count, pts, ends in (("road", road.lanes_right, line, ("start", "end")),
                                  ("road_back", road.lanes_left, line[::-1], ("end", "start"))):
        if count:
            ET.SubElement(edges, "edge", id=eid, attrib={"from": ends[0], "to": ends[1]}, numLanes=str(count),
                          width=_fmt(road.lane_width), shape=_shape(pts), speed="50")
    return nodes, edges


def junction_xml(crossing: Junction) -> tuple[ET.Element, ET.Element]:
    """Nodes and edges of two crossing roads meeting at node ``junction``: road ``i`` is ``road<i>_in`` /
    ``road<i>_out`` (its right lanes, into and out of the junction) and ``road<i>_back_in`` /
    ``road<i>_back_out`` (its left lanes); netconvert makes the junction and all its connections."""
    nodes, edges = ET.Element("nodes"), ET.Element("edges")
    ET.SubElement(nodes, "node", id="junction", x=_fmt(crossing.centre[0]), y=_fmt(crossing.centre[1]))
    for i, road in enumerate(crossing.roads):
        a, b = f"road{i}_a", f"road{i}_b"
        for nid, p in ((a, road.centerline[0]), (b, road.centerline[-1])):
            ET.SubElement(nodes, "node", id=nid, x=_fmt(p[0]), y=_fmt(p[1]))
        for eid, count, ends in ((f"road{i}_in", road.lanes_right, (a, "junction")),
                                 (f"road{i}_out", road.lanes_right, ("junction", b)),
                                 (f"road{i}_back_in", road.lanes_left, (b, "junction")),
                                 (f"road{i}_back_out", road.lanes_left, ("junction", a))):
            if count:
                ET.SubElement(edges, "edge", id=eid, attrib={"from": ends[0], "to": ends[1]}, numLanes=str(count),
                              width=_fmt(road.lane_width), speed="50")
    return nodes, edges


def _shape(pts: np.ndarray) -> str:
    return " ".join(f"{_fmt(x)},{_fmt(y)}" for x, y in pts)


def netconvert(args: list[str], what: str) -> None:
    proc = subprocess.run([_binary("netconvert"), *args, "--no-turnarounds", "true",
                           "--offset.disable-normalization", "true", "--no-warnings", "true"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or [""]
        raise InputError(None, what, f"netconvert failed: {tail[0]}")


def _front(a: Actor) -> np.ndarray:
    """Front-bumper centres ``(n, 2)`` [m] (NaN where the actor is absent)."""
    yaw = a.pose[:, 3]
    return a.pose[:, :2] + 0.5 * a.dimensions.length * np.column_stack([np.cos(yaw), np.sin(yaw)])


def _actor_lanes(scene: Scene, net: Path) -> tuple[ET.Element, ET.Element]:
    """Nodes and edges of a one-lane road along each actor path that strays off every lane of ``net``.

    SUMO places such a vehicle exactly with ``moveToXY(keepRoute=2)``, but
    a vehicle far from every lane crashes SUMO 1.28's FCD output, and none of
    its collisions could be seen on a lane.
    """
    import warnings

    network = _read_net(net)
    ids = vehicle_ids(scene.actors)  # unique: two actor ids cannot give one edge id
    nodes, edges = ET.Element("nodes"), ET.Element("edges")
    for a in scene.actors:
        pts = _front(a)[a.present]
        reach = 0.5 * a.dimensions.width + LANE_SLACK
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # sumolib: "rtree not available", the brute-force search is fine here
            off = [not network.getNeighboringLanes(float(x), float(y), reach) for x, y in pts]
        if not any(off):
            continue
        heading = a.pose[a.present, 3]
        ext = np.vstack([pts[0] - LANE_EXTENSION * np.array([np.cos(heading[0]), np.sin(heading[0])]),
                         pts, pts[-1] + LANE_EXTENSION * np.array([np.cos(heading[-1]), np.sin(heading[-1])])])
        keep = [0]
        for i in range(1, len(ext) - 1):
            if np.linalg.norm(ext[i] - ext[keep[-1]]) >= 1.0:
                keep.append(i)
        keep.append(len(ext) - 1)
        path = ext[keep]
        eid = f"path_{ids[a.id]}"
        ET.SubElement(nodes, "node", id=f"{eid}_from", x=_fmt(path[0, 0]), y=_fmt(path[0, 1]))
        ET.SubElement(nodes, "node", id=f"{eid}_to", x=_fmt(path[-1, 0]), y=_fmt(path[-1, 1]))
        ET.SubElement(edges, "edge", id=eid, attrib={"from": f"{eid}_from", "to": f"{eid}_to"}, numLanes="1",
                      width=_fmt(max(LANE_WIDTH, a.dimensions.width + 1.0)), shape=_shape(path), speed="50",
                      spreadType="center")
    return nodes, edges


def _write_xml(root: ET.Element, path: Path) -> None:
    ET.indent(root)
    write_text(path, '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n")


def _read_net(net: Path, internal: bool = False) -> Any:
    """The network through sumolib (its warning that rtree is missing is silenced: lane search is small here)."""
    import warnings

    import sumolib

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sumolib.net.readNet(str(net), withInternal=internal)


def _edges(net: Path) -> list[str]:
    """Ids of the network's normal (non-internal) edges that a passenger car may use."""
    return [e.getID() for e in _read_net(net).getEdges() if e.allows("passenger")]


def export(scene: Scene, out: Path, **opts: Any) -> Path:
    """Write the SUMO files for ``scene`` into the empty folder ``out``; returns ``scene.sumocfg``."""
    out = Path(out)
    _write_network(scene, out)
    ids = vehicle_ids(scene.actors)
    end = float(scene.times[-1] - scene.times[0])

    add = ET.Element("additional")
    for a in scene.actors:
        L, W, H = a.dimensions
        vtype = ET.SubElement(add, "vType", id=f"vt_{ids[a.id]}", length=_fmt(L), width=_fmt(W), height=_fmt(H),
                              vClass="passenger", guiShape="passenger", minGap="0", maxSpeed=_fmt(LEAVE_MAX_SPEED))
        if a.kind == "ego":
            vtype.set("color", "yellow")
    _write_xml(add, out / "vtypes.add.xml")

    routes = ET.Element("routes")
    edges = _edges(out / "net.net.xml")
    if not edges:
        raise InputError(scene.road.source, "road", "the SUMO network has no edge for passenger cars")
    for e in edges:
        ET.SubElement(routes, "route", id=f"r_{e}", edges=e)
    _write_xml(routes, out / "routes.rou.xml")

    fcd = ET.Element("fcd-export")
    front = {a.id: _front(a) for a in scene.actors}
    for k, t in enumerate(scene.times):
        step = ET.SubElement(fcd, "timestep", time=f"{t - scene.times[0]:.2f}")
        for a in scene.actors:
            if a.present[k]:
                ET.SubElement(step, "vehicle", id=ids[a.id], x=_fmt(front[a.id][k, 0]), y=_fmt(front[a.id][k, 1]),
                              angle=_fmt(float(sumo_angle(a.pose[k, 3]))), type=f"vt_{ids[a.id]}",
                              speed=_fmt(abs(float(a.speed[k]))))
    _write_xml(fcd, out / "trajectories.fcd.xml")
    _write_xml(_leaving(fcd, scene, ids, _read_net(out / "net.net.xml", internal=True)),
               out / "replay.fcd.xml")

    cfg = ET.Element("configuration")
    inp = ET.SubElement(cfg, "input")
    ET.SubElement(inp, "net-file", value="net.net.xml")
    ET.SubElement(inp, "route-files", value="routes.rou.xml")
    ET.SubElement(inp, "additional-files", value="vtypes.add.xml")
    tim = ET.SubElement(cfg, "time")
    ET.SubElement(tim, "begin", value="0")
    ET.SubElement(tim, "end", value=f"{end + 1.0 / scene.rate:.2f}")
    ET.SubElement(tim, "step-length", value=f"{1.0 / scene.rate:g}")
    dev = ET.SubElement(cfg, "device")
    ET.SubElement(dev, "device.fcd-replay.files", value="replay.fcd.xml")
    res = ET.SubElement(cfg, "output")
    ET.SubElement(res, "fcd-output", value="fcd-replay.out.xml")
    ET.SubElement(res, "collision-output", value="collisions.out.xml")
    ET.SubElement(res, "precision", value="4")
    proc = ET.SubElement(cfg, "processing")
    ET.SubElement(proc, "collision.action", value="warn")
    ET.SubElement(proc, "collision.check-junctions", value="true")
    rep = ET.SubElement(cfg, "report")
    ET.SubElement(rep, "no-step-log", value="true")
    ET.SubElement(rep, "no-warnings", value="true")
    _write_xml(cfg, out / "scene.sumocfg")

    write_json(out / MARKER, {
        "exporter": NAME, "t0": float(scene.times[0]), "rate": float(scene.rate), "steps": len(scene.times),
        "vehicles": {vid: aid for aid, vid in ids.items()},
        "dimensions": {ids[a.id]: list(a.dimensions) for a in scene.actors},
        "route": f"r_{edges[0]}",
        "actors": {ids[a.id]: {"first": int(np.argmax(a.present)),
                               "last": int(len(a.present) - 1 - np.argmax(a.present[::-1]))} for a in scene.actors},
    })
    return out / "scene.sumocfg"


def _lane_at(network: Any, x: float, y: float, angle: float, reach: float) -> tuple[str, float] | None:
    """The lane (internal ones included) nearest the front bumper ``x, y`` whose direction is within 45
    degrees of the vehicle's SUMO ``angle`` [deg], within ``reach`` [m], and the position on it [m]."""
    import warnings

    best = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        near = network.getNeighboringLanes(x, y, reach, includeJunctions=True)
    for lane, dist in near:
        pos = lane.getClosestLanePosAndDist((x, y))[0]
        p, q = _segment_at(lane.getShape(), pos)
        lane_angle = float(sumo_angle(np.array(math.atan2(q[1] - p[1], q[0] - p[0]))))
        if abs((lane_angle - angle + 180.0) % 360.0 - 180.0) < 45.0 and (best is None or dist < best[2]):
            best = (lane.getID(), pos, dist)
    return None if best is None else (best[0], best[1])


def _segment_at(shape: list, pos: float) -> tuple:
    """The segment of a polyline ``shape`` that holds the offset ``pos`` [m] (the last one past the end)."""
    done = 0.0
    for p, q in zip(shape[:-1], shape[1:]):
        done += math.dist(p, q)
        if done >= pos:
            return p, q
    return shape[-2], shape[-1]


def _leaving(fcd: ET.Element, scene: Scene, ids: dict[str, str], network: Any) -> ET.Element:
    """The scene's FCD as the ``fcd-replay`` device needs it: each entry names its lane, and the last entry
    of each track ending early drives the vehicle off its route's end.

    Without lanes the device routes a vehicle on the edge nearest its first
    entry only and keeps it there; with them its route follows the lanes.  The
    leaving speed, the network's whole length of lanes per step (at most
    :data:`LEAVE_MAX_SPEED`), takes it past any route's end within one step.
    """
    import copy

    out = copy.deepcopy(fcd)
    steps = list(out.iter("timestep"))
    for step in steps:
        for v in step.iter("vehicle"):
            found = _lane_at(network, float(v.get("x")), float(v.get("y")), float(v.get("angle")), 2 * LANE_WIDTH)
            if found is not None:  # the device inserts a vehicle at its first entry's lane and position
                v.set("lane", found[0])
                v.set("pos", _fmt(found[1]))
    total = sum(lane.getLength() for edge in network.getEdges() for lane in edge.getLanes())
    speed = min(LEAVE_MAX_SPEED, (total + 5.0) * scene.rate)
    for a in scene.actors:
        last = int(np.flatnonzero(a.present)[-1])
        if last == len(scene.times) - 1:
            continue
        entry = next(v for v in steps[last].iter("vehicle") if v.get("id") == ids[a.id])
        entry.set("speed", _fmt(speed))
    return out


def _marker(out: Path) -> dict[str, Any]:
    return read_marker(out, MARKER, "SUMO")


def _traci_replay(out: Path, meta: dict[str, Any], folder: Path) -> None:
    import libsumo as T

    frames = _scene_fcd(out / "trajectories.fcd.xml")
    dt = 1.0 / meta["rate"]
    T.start([_binary("sumo"), "-n", str(out / "net.net.xml"), "-r", str(out / "routes.rou.xml"),
             "-a", str(out / "vtypes.add.xml"), "--step-length", f"{dt:g}", "--begin", "0",
             "--fcd-output", str(folder / "fcd.xml"), "--collision-output", str(folder / "collisions.xml"),
             "--collision.action", "warn", "--collision.check-junctions", "true", "--precision", "4",
             "--no-step-log", "true", "--no-warnings", "true"])
    try:
        live: set[str] = set()
        for k in range(meta["steps"]):
            rows = frames.get(k, {})
            for vid in sorted(live - rows.keys()):
                T.vehicle.remove(vid)
                live.discard(vid)
            for vid, (x, y, angle) in rows.items():
                if vid not in live:
                    T.vehicle.add(vid, meta["route"], typeID=f"vt_{vid}", depart="now")
                    live.add(vid)
                T.vehicle.moveToXY(vid, "", -1, x, y, angle, keepRoute=2)
            T.simulationStep()
    finally:
        T.close()


def _scene_fcd(path: Path) -> dict[int, dict[str, tuple[float, float, float]]]:
    """The exported trajectories by step: vehicle id -> (x, y, angle)."""
    out: dict[int, dict[str, tuple[float, float, float]]] = {}
    for k, ts in enumerate(ET.parse(path).getroot().iter("timestep")):
        out[k] = {v.get("id"): (float(v.get("x")), float(v.get("y")), float(v.get("angle")))
                  for v in ts.iter("vehicle")}
    return out


def replay(out: Path, mode: str | None = None, **opts: Any) -> list[str]:
    """Run SUMO headless on an export; writes ``replay-<mode>/fcd.xml`` and ``collisions.xml``.

    ``mode`` is ``"traci"`` (libsumo ``moveToXY``, the default) or
    ``"fcd-replay"`` (SUMO's own device, as ``scene.sumocfg`` configures).
    """
    out = Path(out)
    meta = _marker(out)
    mode = mode or "traci"
    if mode not in MODES:
        raise InputError(None, "--mode", f"expected one of {', '.join(MODES)}, found '{mode}'")
    folder = out / f"replay-{mode}"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir()
    if mode == "traci":
        _traci_replay(out, meta, folder)
    else:
        proc = subprocess.run([_binary("sumo"), "-c", str(out / "scene.sumocfg"), "--fcd-output",
                               str(folder / "fcd.xml"), "--collision-output", str(folder / "collisions.xml")],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise InputError(out / "scene.sumocfg", "", f"sumo failed: {proc.stderr.strip().splitlines()[-1:]}")
    poses = read_fcd(folder / "fcd.xml", meta)
    sumo_events = read_collisions(folder / "collisions.xml", meta)
    lines = [f"sumo {mode}: {meta['steps']} steps of {1.0 / meta['rate']:g} s, {len(poses)} vehicles; "
             f"fcd {folder / 'fcd.xml'}"]
    wanted = _scene_fcd(out / "trajectories.fcd.xml")
    got = {(k, vid): xy for k, rows in _scene_fcd(folder / "fcd.xml").items() for vid, xy in rows.items()}
    gaps = [math.dist(xy[:2], got[k, vid][:2]) for k, rows in wanted.items() for vid, xy in rows.items()
            if (k, vid) in got]
    if gaps:
        absent = sum(len(r) for r in wanted.values()) - len(gaps)
        lines.append(f"largest distance from the scene's front-bumper positions: {max(gaps):.3f} m "
                     f"({len(gaps)} vehicle steps, {absent} not in SUMO's output)")
    missing = sorted(set(meta["vehicles"].values()) - poses.keys())
    if missing:
        lines.append(f"vehicles missing from SUMO's output: {', '.join(missing)}")
    for t, a, b in sumo_events:
        lines.append(f"SUMO collision at t={t:.2f} s: {a} / {b}")
    for c in box_collisions(poses, meta):
        lines.append(f"box overlap in SUMO's poses at t={c.time:.2f} s: {c.actors[0]} / {c.actors[1]} "
                     f"at ({c.position[0]:.2f}, {c.position[1]:.2f}) m")
    if not sumo_events:
        lines.append("SUMO reported no collision")
    return lines


def read_fcd(path: Path, meta: dict[str, Any]) -> dict[str, ActorPoses]:
    """SUMO FCD back to world poses per actor id (front bumper to bottom centre, angle to yaw)."""
    rows: dict[str, list[tuple[float, float, float, float, float]]] = {}
    for ts in ET.parse(path).getroot().iter("timestep"):
        t = float(ts.get("time"))
        for v in ts.iter("vehicle"):
            rows.setdefault(v.get("id"), []).append(
                (t, float(v.get("x")), float(v.get("y")), float(v.get("z", 0.0)), float(v.get("angle"))))
    out = {}
    for vid, r in rows.items():
        a = np.array(r)
        yaw = np.unwrap(yaw_from_sumo(a[:, 4]))
        half = 0.5 * meta["dimensions"][vid][0]
        pose = np.column_stack([a[:, 1] - half * np.cos(yaw), a[:, 2] - half * np.sin(yaw), a[:, 3], yaw])
        out[meta["vehicles"].get(vid, vid)] = ActorPoses(meta["t0"] + a[:, 0], pose)
    return out


def read_collisions(path: Path, meta: dict[str, Any]) -> list[tuple[float, str, str]]:
    """SUMO's collision events: (scene time [s], collider actor id, victim actor id)."""
    if not path.exists():
        return []
    names = meta["vehicles"]
    return [(meta["t0"] + float(c.get("time")), names.get(c.get("collider"), c.get("collider")),
             names.get(c.get("victim"), c.get("victim"))) for c in ET.parse(path).getroot().iter("collision")]


def box_collisions(poses: dict[str, ActorPoses], meta: dict[str, Any]) -> tuple:
    """First oriented-box overlap per pair in poses read back from SUMO (scene times)."""
    from popup.geometry import Dimensions

    times = meta["t0"] + np.arange(meta["steps"]) / meta["rate"]
    by_actor = {aid: vid for vid, aid in meta["vehicles"].items()}
    actors = []
    for aid, p in poses.items():
        k = np.rint((p.times - meta["t0"]) * meta["rate"]).astype(int)
        ok = (k >= 0) & (k < len(times))
        present = np.zeros(len(times), bool)
        present[k[ok]] = True
        pose = np.full((len(times), 4), np.nan)
        pose[k[ok]] = p.pose[ok]
        nan = np.full(len(times), np.nan)
        actors.append(Actor(aid, "car", Dimensions(*meta["dimensions"][by_actor[aid]]), present, pose, nan, nan,
                            np.full((len(times), 3), np.nan)))
    return scene_collisions(actors, times)


def read_back(out: Path) -> dict[str, ActorPoses]:
    """World poses from SUMO's own FCD of a ``moveToXY`` replay, run afresh on the files as they are."""
    out = Path(out)
    meta = _marker(out)
    replay(out, "traci")
    return read_fcd(out / "replay-traci" / "fcd.xml", meta)


def collisions(out: Path) -> dict[str, tuple[Collision, ...]]:
    """After a TraCI replay: SUMO's own collision events (position unknown: NaN), and the first
    oriented-box overlap of each pair in the poses SUMO wrote."""
    out = Path(out)
    meta = _marker(out)
    folder = out / "replay-traci"
    own = tuple(Collision(t, (a, b), np.full(2, np.nan))
                for t, a, b in read_collisions(folder / "collisions.xml", meta))
    return {"sumo": own, "sumo_boxes": box_collisions(read_fcd(folder / "fcd.xml", meta), meta)}


EXPORTER = Exporter(NAME, "sumo", ("sumo", "sumolib", "libsumo"), export, read_back, replay=replay,
                    collisions=collisions, title="SUMO")

"""OpenSCENARIO 1.2 with an OpenDRIVE road, written with scenariogeneration.

What is converted, once, here:

- **Reference point**: OpenSCENARIO places a vehicle by its *rear axle*
  (on the ground).  Popup's boxes carry no axle, so the rear axle is put
  :data:`REAR_AXLE` of the length ahead of the rear bumper; the bounding box
  centre is then ``x_center = L/2 - REAR_AXLE * L`` ahead of the reference
  point and ``H/2`` above it, and ``WorldPosition = bottom centre - x_center
  * heading``.
- **Frame and angles**: OpenSCENARIO's world is right-handed, z up, metres,
  heading counter-clockwise from +x in radians: Popup's world frame, unchanged.
- **Time**: each actor is a ``FollowTrajectoryAction`` in ``position`` mode on
  a polyline whose vertex times are absolute simulation times, simulation
  time 0 being the scene's first time ``t0``; a vehicle not yet present at
  ``t0`` waits at its first pose.  The story stops one step after the end.
- **Road**: the scene's OpenDRIVE file when it has one; otherwise the scene's
  straight road (its centreline, lane counts and width) as OpenDRIVE 1.7
  (revMinor 5); a user's SUMO network is converted by netconvert.

Files: ``scene.xosc``, ``road.xodr``, ``popup_openscenario.json`` (ids, t0).
"""

from __future__ import annotations

import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from popup.errors import InputError
from popup.export import Exporter
from popup.files import read_marker, write_json
from popup.scene import ActorPoses, Scene

NAME = "openscenario"
MARKER = "popup_openscenario.json"
REAR_AXLE = 0.22
"""Rear axle position as a fraction of the length from the rear bumper (a typical passenger car)."""
WHEELBASE = 0.58
"""Wheelbase as a fraction of the length."""


def x_center(length: float) -> float:
    """Distance [m] from the rear axle forward to the box centre."""
    return length / 2 - REAR_AXLE * length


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
    from scenariogeneration import xodr

    start, end = road.centerline[0], road.centerline[-1]
    length = float(np.linalg.norm(end - start))
    odr_road = xodr.create_road(xodr.Line(length), id=0, left_lanes=road.lanes_left, right_lanes=road.lanes_right,
                                lane_width=road.lane_width)
    odr_road.planview.set_start_point(float(start[0]), float(start[1]),
                                      math.atan2(end[1] - start[1], end[0] - start[0]))
    odr = xodr.OpenDrive("popup_road")
    odr.add_road(odr_road)
    odr.adjust_roads_and_lanes()
    odr.write_xml(str(out / "road.xodr"))


def export(scene: Scene, out: Path, **opts: Any) -> Path:
    """Write ``scene.xosc`` and ``road.xodr`` into ``out``; returns the scenario file."""
    from scenariogeneration import xosc

    out = Path(out)
    _road(scene, out)
    t0 = float(scene.times[0])
    duration = float(scene.times[-1] - t0)
    entities = xosc.Entities()
    init = xosc.Init()
    act = xosc.Act("replay", xosc.ValueTrigger("start", 0, xosc.ConditionEdge.none,
                                                xosc.SimulationTimeCondition(0, xosc.Rule.greaterThan)))
    names: dict[str, str] = {}
    still: dict[str, float] = {}
    for a in scene.actors:
        L, W, H = a.dimensions
        name = a.id
        names[name] = a.id
        xc = x_center(L)
        bbox = xosc.BoundingBox(W, L, H, xc, 0, H / 2)
        front = xosc.Axle(0.5, 0.65, 0.85 * W, WHEELBASE * L, 0.325)
        rear = xosc.Axle(0.0, 0.65, 0.85 * W, 0.0, 0.325)
        category = xosc.VehicleCategory.car
        entities.add_scenario_object(name, xosc.Vehicle(f"{name}_vehicle", category, bbox, front, rear, 70, 10, 10))
        k = np.flatnonzero(a.present)
        yaw = a.pose[k, 3]
        ref = a.pose[k, :2] - xc * np.column_stack([np.cos(yaw), np.sin(yaw)])
        positions = [xosc.WorldPosition(float(x), float(y), float(z), float(h))
                     for (x, y), z, h in zip(ref, a.pose[k, 2], yaw)]
        init.add_init_action(name, xosc.TeleportAction(positions[0]))
        if len(k) == 1:  # seen once: it stands at its one pose (a polyline needs two vertices)
            still[name] = float(scene.times[k[0]] - t0)
            continue
        trajectory = xosc.Trajectory(f"{name}_trajectory", False)
        trajectory.add_shape(xosc.Polyline([float(t - t0) for t in scene.times[k]], positions))
        follow = xosc.FollowTrajectoryAction(trajectory, xosc.FollowingMode.position, xosc.ReferenceContext.absolute,
                                             1, 0)
        event = xosc.Event(f"{name}_event", xosc.Priority.override)
        event.add_action(f"{name}_follow", follow)
        event.add_trigger(xosc.ValueTrigger(f"{name}_start", 0, xosc.ConditionEdge.none,
                                            xosc.SimulationTimeCondition(0, xosc.Rule.greaterThan)))
        maneuver = xosc.Maneuver(f"{name}_maneuver")
        maneuver.add_event(event)
        group = xosc.ManeuverGroup(f"{name}_group")
        group.add_actor(name)
        group.add_maneuver(maneuver)
        act.add_maneuver_group(group)
    story = xosc.Story("popup_story")
    story.add_act(act)
    stop = xosc.ValueTrigger("stop", 0, xosc.ConditionEdge.rising,
                             xosc.SimulationTimeCondition(duration + 1.0 / scene.rate, xosc.Rule.greaterThan), "stop")
    board = xosc.StoryBoard(init, stop)
    board.add_story(story)
    scenario = xosc.Scenario("Popup reconstruction", "popup", xosc.ParameterDeclarations(), entities, board,
                             xosc.RoadNetwork(roadfile="road.xodr"), xosc.Catalog(), osc_minor_version=2)
    scenario.write_xml(str(out / "scene.xosc"))
    write_json(out / MARKER, {"exporter": NAME, "t0": t0, "rate": float(scene.rate), "actors": names, "still": still})
    return out / "scene.xosc"


def read_back(out: Path) -> dict[str, ActorPoses]:
    """The trajectories of ``scene.xosc`` back to world bottom-centre poses per actor id."""
    out = Path(out)
    meta = read_marker(out, MARKER, "OpenSCENARIO")
    root = ET.parse(out / "scene.xosc").getroot()
    centres = {obj.get("name"): float(obj.find(".//BoundingBox/Center").get("x"))
               for obj in root.iter("ScenarioObject")}
    vertices = {}
    for group in root.iter("ManeuverGroup"):
        name = group.find(".//Actors/EntityRef").get("entityRef")
        vertices[name] = [(float(v.get("time")), v.find("Position/WorldPosition")) for v in group.iter("Vertex")]
    for private in root.iter("Private"):
        name = private.get("entityRef")
        if name in meta.get("still", {}):
            vertices[name] = [(meta["still"][name], private.find(".//TeleportAction/Position/WorldPosition"))]
    result = {}
    for name, rows in vertices.items():
        a = np.array([[t] + [float(w.get(k, 0.0)) for k in ("x", "y", "z", "h")] for t, w in rows])
        yaw = np.unwrap(a[:, 4])
        xc = centres[name]
        pose = np.column_stack([a[:, 1] + xc * np.cos(yaw), a[:, 2] + xc * np.sin(yaw), a[:, 3], yaw])
        result[meta["actors"].get(name, name)] = ActorPoses(meta["t0"] + a[:, 0], pose)
    return result


EXPORTER = Exporter(NAME, "openscenario", ("scenariogeneration", "xmlschema"), export, read_back)

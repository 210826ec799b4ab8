"""A road that fits the crash: where tracks cross at more than 45 degrees the generated network is a junction of
two roads (SUMO's net through netconvert, and OpenDRIVE), with lanes under the vehicles, so SUMO's own collision
check sees the synthetic crash (issue 12)."""

from __future__ import annotations

import math
import os
import subprocess
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from exporter_scenes import crossing_scene, kitti_scene

from popup.scene import load_scene
from popup.scene_builder.roads import junction

SYNTHETIC = Path(__file__).resolve().parents[1] / "scenes" / "synthetic-crash" / "scene.json"
sumo = pytest.importorskip("popup_exporters.sumo")


@pytest.fixture(scope="module")
def crash():
    return load_scene(SYNTHETIC)


@pytest.fixture(scope="module")
def crash_sumo(crash, tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo")
    sumo.export(crash, out)
    return out


def test_crossing_tracks_make_a_junction(crash):
    j = junction(crash.actors)
    assert j is not None and sorted(j.groups) == [("car-1",), ("car-2",)]
    (a, b) = (r.centerline[-1] - r.centerline[0] for r in j.roads)
    angle = math.degrees(math.acos(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b)))
    assert angle == pytest.approx(90.0, abs=3.0)  # the sample's two roads are perpendicular
    # The roads cross where the cars do: within a lane width of the scene's first contact.
    assert np.linalg.norm(j.centre - crash.collisions[0].position) < 3.5


def test_no_junction_where_traffic_runs_one_way():
    assert junction(kitti_scene().actors) is None  # parked cars and the ego on one road
    assert junction(crossing_scene().actors) is not None


def _net(out):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import sumolib

        return sumolib.net.readNet(str(out / "net.net.xml"), withInternal=True)


def test_sumo_net_is_a_junction_with_lanes_under_the_paths(crash, crash_sumo):
    net = _net(crash_sumo)
    node = net.getNode("junction")
    normal = [e for e in node.getIncoming() + node.getOutgoing() if e.getFunction() != "internal"]
    assert node.getType() == "priority" and len(normal) == 8 and len(node.getInternal()) >= 8
    # Every way through is connected: from each road's incoming edges onto the other road.
    for i in (0, 1):
        outs = {e.getID() for e in net.getEdge(f"road{i}_in").getOutgoing()}
        assert f"road{1 - i}_out" in outs and f"road{1 - i}_back_out" in outs
    assert not [e for e in net.getEdges() if e.getID().startswith("path_")]  # no lane added off the roads
    for a in crash.actors:
        front = sumo._front(a)[a.present]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            on = [bool(net.getNeighboringLanes(float(x), float(y), 0.5 * a.dimensions.width, includeJunctions=True))
                  for x, y in front]
        assert all(on), a.id


def test_sumo_reports_the_crash_within_one_step(crash, crash_sumo):
    """TraCI replay (read_back's).  The fcd-replay device keeps car-1, whose track ends inside the junction, on
    its last normal lane, where SUMO's junction check does not look (see the SUMO exporter's docstring)."""
    mode = "traci"
    sumo.replay(crash_sumo, mode)
    events = sumo.read_collisions(crash_sumo / f"replay-{mode}" / "collisions.xml", sumo._marker(crash_sumo))
    assert events, "SUMO saw no collision"
    assert abs(events[0][0] - crash.collisions[0].time) <= 1.0 / crash.rate + 1e-9
    assert set(events[0][1:]) == {"car-1", "car-2"}


def test_opendrive_junction_is_valid_and_under_the_paths(crash, tmp_path):
    scenariogeneration = pytest.importorskip("scenariogeneration")
    xmlschema = pytest.importorskip("xmlschema")
    from popup_exporters import openscenario

    openscenario.export(crash, tmp_path)
    xodr = tmp_path / "road.xodr"
    schemas = os.path.join(os.path.dirname(os.path.dirname(scenariogeneration.__file__)), "schemas")
    assert list(xmlschema.XMLSchema(os.path.join(schemas, "opendrive_17_core.xsd")).iter_errors(str(xodr))) == []
    root = ET.parse(xodr).getroot()
    assert root.find("header").get("revMinor") == "7"
    (j,) = root.findall("junction")
    assert len(j.findall("connection")) >= 8
    # Read back by netconvert: the OpenDRIVE lanes lie under both cars' paths.
    net = tmp_path / "back.net.xml"
    subprocess.run([sumo._binary("netconvert"), "--opendrive-files", str(xodr), "-o", str(net),
                    "--offset.disable-normalization", "true", "--no-warnings", "true"], check=True, capture_output=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import sumolib

        back = sumolib.net.readNet(str(net), withInternal=True)
    for a in crash.actors:
        pts = a.pose[a.present, :2]
        assert all(back.getNeighboringLanes(float(x), float(y), 0.5 * a.dimensions.width, includeJunctions=True)
                   for x, y in pts), a.id

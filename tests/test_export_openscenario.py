"""OpenSCENARIO 1.2 and OpenDRIVE export, validated against the XSDs scenariogeneration ships."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scene_cases import HEIGHT, PITCH, tracks_from_world

from popup.scene_builder import build_scene

scenariogeneration = pytest.importorskip("scenariogeneration")
xmlschema = pytest.importorskip("xmlschema")
from popup_exporters import openscenario  # noqa: E402

SCHEMAS = os.path.join(os.path.dirname(os.path.dirname(scenariogeneration.__file__)), "schemas")
KEY_TIMES = np.arange(0.0, 4.01, 0.5)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    scene = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    out = tmp_path_factory.mktemp("osc")
    return scene, out, openscenario.export(scene, out)


def test_valid_against_the_xsds(export):
    _, out, main = export
    osc = xmlschema.XMLSchema(os.path.join(SCHEMAS, "OpenSCENARIO_1_2.xsd"))
    assert list(osc.iter_errors(str(main))) == []
    odr_xsd = [f for f in os.listdir(SCHEMAS) if f.startswith("opendrive_17_core")][0]
    assert list(xmlschema.XMLSchema(os.path.join(SCHEMAS, odr_xsd)).iter_errors(str(out / "road.xodr"))) == []


def test_rear_axle_reference_and_round_trip(export):
    scene, out, main = export
    back = openscenario.read_back(out)
    for a in scene.actors:
        p = back[a.id]
        np.testing.assert_allclose(p.times, scene.times[a.present], atol=1e-9)
        assert np.abs(p.pose[:, :3] - a.pose[a.present, :3]).max() < 0.01
        assert np.degrees(np.abs(p.pose[:, 3] - a.pose[a.present, 3])).max() < 0.1
    # car-b drives east: its WorldPosition (rear axle) is x_center behind the box centre.
    from xml.etree import ElementTree as ET

    b = scene.actor("car-b")
    vertex = ET.parse(main).getroot().find(".//ManeuverGroup[@name='car-b_group']//Vertex/Position/WorldPosition")
    assert float(vertex.get("x")) == pytest.approx(b.pose[0, 0] - openscenario.x_center(b.dimensions.length), abs=1e-6)


def test_an_actor_seen_once_stands_still(export, tmp_path):
    scene, _, _ = export
    a = scene.actor("car-a")
    once = np.zeros_like(a.present)
    once[5] = True
    nan = np.full_like(a.pose, np.nan)
    single = a._replace(present=once, pose=np.where(once[:, None], a.pose, nan))
    main = openscenario.export(scene._replace(actors=(single, scene.actor("car-b"))), tmp_path)
    osc = xmlschema.XMLSchema(os.path.join(SCHEMAS, "OpenSCENARIO_1_2.xsd"))
    assert list(osc.iter_errors(str(main))) == []
    p = openscenario.read_back(tmp_path)["car-a"]
    assert p.times == pytest.approx([scene.times[5]])
    assert np.abs(p.pose[0, :3] - a.pose[5, :3]).max() < 0.01


def test_a_users_sumo_network_becomes_the_opendrive_road_in_place(export, tmp_path):
    """A .net.xml road is converted without netconvert re-centring it: the road stays under the actors."""
    import xml.etree.ElementTree as ET

    from popup_exporters import sumo

    scene, _, _ = export
    sumo.export(scene, tmp_path / "sumo")
    net = next((tmp_path / "sumo").glob("*.net.xml"))
    out = tmp_path / "osc"
    out.mkdir()
    openscenario.export(scene._replace(road=scene.road._replace(source=str(net))), out)
    starts = np.array([[float(g.get("x")), float(g.get("y"))]
                       for g in ET.parse(out / "road.xodr").getroot().iter("geometry")])
    shapes = np.array([[float(v) for v in xy.split(",")] for lane in ET.parse(net).getroot().iter("lane")
                       for xy in lane.get("shape").split()])
    # Each OpenDRIVE road piece starts on the SUMO network's own lanes (within a lane width), so both
    # sit in the scene's world frame; a re-centred conversion would move them by the network's extent.
    d = np.min(np.linalg.norm(starts[:, None, :] - shapes[None, :, :], axis=-1), axis=1)
    assert len(starts) and np.all(d < scene.road.lane_width), d

"""OpenSCENARIO 1.0 / 1.2 and OpenDRIVE export, validated against the XSDs scenariogeneration ships, and
played back the way esmini plays it with its defaults (start trigger, entity removal and addition, its
vertex filter, the stop trigger): each of issue 12's player findings is a test here."""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, partial_scene, slow_scene
from scene_cases import HEIGHT, PITCH, tracks_from_world

from popup.scene_builder import build_scene

scenariogeneration = pytest.importorskip("scenariogeneration")
xmlschema = pytest.importorskip("xmlschema")
from popup_exporters import openscenario  # noqa: E402

SCHEMAS = os.path.join(os.path.dirname(os.path.dirname(scenariogeneration.__file__)), "schemas")
KEY_TIMES = np.arange(0.0, 4.01, 0.5)
OSC_XSD = {"1.0": "OpenSCENARIO_1_0.xsd", "1.1": "OpenSCENARIO_1_1.xsd", "1.2": "OpenSCENARIO_1_2.xsd",
           "1.3": "OpenSCENARIO_1_3_1.xsd"}
CLAIMS = {"1.0": ("1.0", "1.1", "1.2", "1.3"), "1.2": ("1.2", "1.3")}
"""The schemas each written version must satisfy (CARLA ScenarioRunner validates 1.0 files with the 1.0 XSD)."""


@functools.cache
def schema(name: str):
    return xmlschema.XMLSchema(os.path.join(SCHEMAS, name))


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    scene = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    out = tmp_path_factory.mktemp("osc")
    return scene, out, openscenario.export(scene, out)


def _export(scene, tmp_path, **opts):
    main = openscenario.export(scene, tmp_path, **opts)
    return main, ET.parse(main).getroot()


@pytest.mark.parametrize("version", ["1.0", "1.2"])
def test_valid_against_every_schema_it_claims(version, tmp_path):
    main, root = _export(partial_scene(), tmp_path, osc_version=version)
    header = root.find("FileHeader")
    assert (header.get("revMajor"), header.get("revMinor")) == ("1", version[-1])
    for v in CLAIMS[version]:
        assert list(schema(OSC_XSD[v]).iter_errors(str(main))) == [], v
    assert list(schema("opendrive_17_core.xsd").iter_errors(str(tmp_path / "road.xodr"))) == []


def test_opendrive_claims_the_version_it_is_valid_against(export):
    """The header says 1.7 (the schema it validates against), and no profile is empty (invalid in 1.5)."""
    _, out, _ = export
    root = ET.parse(out / "road.xodr").getroot()
    assert (root.find("header").get("revMajor"), root.find("header").get("revMinor")) == ("1", "7")
    assert all(len(p) for p in root.iter("elevationProfile"))
    assert list(schema("opendrive_17_core.xsd").iter_errors(str(out / "road.xodr"))) == []


def test_carla_dialect_is_openscenario_1_0(tmp_path):
    """ScenarioRunner: revMinor 0, priority overwrite, the Trajectory itself under FollowTrajectoryAction."""
    _, root = _export(partial_scene(), tmp_path, osc_version="1.0")
    assert root.find("FileHeader").get("revMinor") == "0"
    assert {e.get("priority") for e in root.iter("Event") if e.find(".//FollowTrajectoryAction") is not None} \
        == {"overwrite"}
    for follow in root.iter("FollowTrajectoryAction"):
        assert follow.find("Trajectory") is not None and follow.find("TrajectoryRef") is None
    assert not [c for c in root.iter("SimulationTimeCondition") if c.get("rule") not in ("greaterThan", "lessThan",
                                                                                         "equalTo")]


@pytest.mark.parametrize("version", ["1.0", "1.2"])
def test_every_vehicle_moves_from_the_first_step(version, export, tmp_path):
    """The Act starts at t = 0, so at t = dt every vehicle is already on its path (not frozen at its teleport)."""
    scene, _, _ = export
    _export(scene, tmp_path, osc_version=version)
    act = ET.parse(tmp_path / "scene.xosc").getroot().find(".//Act/StartTrigger")
    assert openscenario._fires(act, np.array([0.0])) == 0
    back = openscenario.read_back(tmp_path)
    for a in scene.actors:
        assert np.abs(back[a.id].pose[1, :2] - a.pose[1, :2]).max() < 1e-3, a.id
    assert_poses_match(scene, back, position_m=0.01, yaw_deg=0.1)


def test_heading_is_interpolated_along_every_segment(export):
    """``plineInterpolation = segment`` on every vehicle: esmini's default in position mode averages headings."""
    _, out, main = export
    root = ET.parse(main).getroot()
    for obj in root.iter("ScenarioObject"):
        props = {p.get("name"): p.get("value") for p in obj.iter("Property")}
        assert props.get("plineInterpolation") == "segment", obj.get("name")


def test_no_vertex_that_esminis_filter_drops(tmp_path):
    """Slow and parked cars: every written vertex survives esmini's --traj_filter 0.1 (its default), and what
    esmini plays stays within the filter radius of the scene."""
    scene = slow_scene()
    _, root = _export(scene, tmp_path)
    counts = {}
    for group in root.iter("ManeuverGroup"):
        v = np.array([[float(x.get("time"))] + [float(x.find(".//WorldPosition").get(k)) for k in "xyzh"]
                      for x in group.iter("Vertex")])
        np.testing.assert_array_equal(openscenario.esmini_filter(v), v)
        counts[group.find(".//EntityRef").get("entityRef")] = len(v)
    assert counts["car-parked"] == 2 and 3 <= counts["car-slow"] < 61, counts
    back = openscenario.read_back(tmp_path)
    # Vertices 0.1 m apart cannot both be kept (the creeping car's stand-still ends, the parked car's
    # 2 cm jitter): what is written is what esmini plays, 7 cm off the scene here.
    for a, tol in ((scene.actor("car-slow"), 0.08), (scene.actor("car-parked"), 0.08)):
        got = back[a.id]
        np.testing.assert_allclose(got.times, scene.times[a.present], atol=1e-9)
        assert np.linalg.norm(got.pose[:, :2] - a.pose[a.present, :2], axis=1).max() < tol, a.id


def test_esmini_filter_drops_close_vertices():
    """The port of esmini's filter: 5 cm steps on a straight line keep every other vertex or fewer."""
    t = np.arange(11) * 0.1
    v = np.column_stack([t, 0.5 * t, np.zeros((11, 3))])
    kept = openscenario.esmini_filter(v)
    assert kept[0, 0] == 0.0 and kept[-1, 0] == pytest.approx(1.0)
    assert len(kept) < 8
    assert np.all(np.diff(kept[1:-1, 1]) >= 0.1 - 1e-9)


@pytest.mark.parametrize("version", ["1.0", "1.2"])
def test_vehicles_enter_when_they_appear_and_leave_when_their_track_ends(version, tmp_path):
    """car-2 appears at 0.5 s, car-1's track ends at 2.0 s: the player has each exactly while it is present,
    and the run ends on the scene's last step."""
    scene = partial_scene()
    _, root = _export(scene, tmp_path, osc_version=version)
    back = openscenario.read_back(tmp_path)
    assert_poses_match(scene, back, position_m=0.01, yaw_deg=0.1)
    played = openscenario.play(tmp_path)
    assert max(t.max() for t, _ in played.values()) == pytest.approx(scene.times[-1] - scene.times[0])


def test_a_late_vehicle_waits_at_its_first_pose_for_scenario_runner(tmp_path):
    """``late_entry="wait"``: no AddEntityAction (ScenarioRunner's spawns a second actor); it stands still."""
    scene = partial_scene()
    _, root = _export(scene, tmp_path, osc_version="1.0", late_entry="wait")
    assert not list(root.iter("AddEntityAction"))
    got = openscenario.read_back(tmp_path)["car-2"]
    b = scene.actor("car-2")
    assert got.times[0] == pytest.approx(scene.times[0])
    k = np.flatnonzero(b.present)
    np.testing.assert_allclose(got.pose[: k[0] + 1, :2], np.repeat(b.pose[k[:1], :2], k[0] + 1, axis=0), atol=0.01)


def test_vehicles_stand_on_the_generated_road(tmp_path):
    """Heights come from the flat generated road (z = 0), not from the noisy estimate."""
    scene = slow_scene()
    assert np.abs(np.concatenate([a.pose[:, 2] for a in scene.actors])).max() > 0.3
    _, root = _export(scene, tmp_path)
    assert {float(w.get("z")) for w in root.iter("WorldPosition")} == {0.0}
    assert all(np.all(p.pose[:, 2] == 0.0) for p in openscenario.read_back(tmp_path).values())


def test_a_users_road_keeps_the_estimated_height(tmp_path):
    from popup_exporters import opendrive

    scene = slow_scene()
    opendrive.write_generated_road(scene, tmp_path / "user.xodr")
    out = tmp_path / "osc"
    out.mkdir()
    openscenario.export(scene._replace(road=scene.road._replace(source=str(tmp_path / "user.xodr"))), out)
    back = openscenario.read_back(out)
    a = scene.actors[1]
    assert np.abs(back[a.id].pose[[0, -1], 2] - a.pose[[0, -1], 2]).max() < 1e-6


def test_rear_axle_reference_and_round_trip(export):
    scene, out, main = export
    back = openscenario.read_back(out)
    for a in scene.actors:
        p = back[a.id]
        np.testing.assert_allclose(p.times, scene.times[a.present], atol=1e-9)
        assert np.abs(p.pose[:, :2] - a.pose[a.present, :2]).max() < 0.01
        assert np.degrees(np.abs(p.pose[:, 3] - a.pose[a.present, 3])).max() < 0.1
    # car-b drives east: its WorldPosition (rear axle) is x_center behind the box centre.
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
    assert list(schema(OSC_XSD["1.2"]).iter_errors(str(main))) == []
    p = openscenario.read_back(tmp_path)["car-a"]
    assert p.times == pytest.approx([scene.times[5]])
    assert np.abs(p.pose[0, :2] - a.pose[5, :2]).max() < 0.01


def test_an_unknown_version_is_a_one_line_input_error(export, tmp_path):
    from popup.errors import InputError

    scene, _, _ = export
    with pytest.raises(InputError, match="--osc-version.*1.0, 1.2"):
        openscenario.export(scene, tmp_path, osc_version="1.1")
    assert not any(tmp_path.iterdir())


def test_a_users_sumo_network_becomes_the_opendrive_road_in_place(export, tmp_path):
    """A .net.xml road is converted without netconvert re-centring it: the road stays under the actors."""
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

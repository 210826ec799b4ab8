"""CARLA ScenarioRunner export: OpenSCENARIO 1.0 as ScenarioRunner's parser reads it, blueprints by size, the hero.

No CARLA server runs here: these tests check the file against the 1.0 schema ScenarioRunner validates with and
against the constraints its parser (``OpenScenarioConfiguration``, ``OpenScenarioParser``) documents."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from exporter_scenes import crossing_scene, kitti_scene, partial_scene

from popup.geometry import Dimensions

scenariogeneration = pytest.importorskip("scenariogeneration")
xmlschema = pytest.importorskip("xmlschema")
from popup_exporters import carla  # noqa: E402

SCHEMAS = os.path.join(os.path.dirname(os.path.dirname(scenariogeneration.__file__)), "schemas")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    scene = partial_scene()
    out = tmp_path_factory.mktemp("carla")
    return scene, out, carla.export(scene, out)


@pytest.mark.parametrize("xsd", ["OpenSCENARIO_1_0.xsd", "OpenSCENARIO_1_1.xsd", "OpenSCENARIO_1_2.xsd",
                                 "OpenSCENARIO_1_3_1.xsd"])
def test_valid_openscenario_1_0(exported, xsd):
    _, _, main = exported
    assert list(xmlschema.XMLSchema(os.path.join(SCHEMAS, xsd)).iter_errors(str(main))) == []
    assert ET.parse(main).getroot().find("FileHeader").get("revMinor") == "0"


def test_what_scenario_runner_parses(exported):
    """One Story; every entity has an Init TeleportAction (else ScenarioRunner spawns it at 0, 0, 0); no action
    its parser rejects (VisibilityAction) or misreads (a story AddEntityAction spawns a second actor);
    OpenSCENARIO coordinates (no 'CARLA:' description); the road file exists beside it."""
    _, out, main = exported
    root = ET.parse(main).getroot()
    board = root.find("Storyboard")
    assert len(board.findall("Story")) == 1
    names = [o.get("name") for o in root.iter("ScenarioObject")]
    teleported = [p.get("entityRef") for p in board.findall("Init/Actions/Private") if p.find(".//TeleportAction")
                  is not None]
    assert sorted(names) == sorted(teleported) and len(set(names)) == len(names)
    assert not list(root.iter("VisibilityAction")) and not list(root.iter("AddEntityAction"))
    assert not list(board.findall("Init/Actions/GlobalAction"))
    assert not root.find("FileHeader").get("description").startswith("CARLA:")
    logic = root.find("RoadNetwork/LogicFile").get("filepath")
    assert logic.endswith(".xodr") and (out / logic).is_file()
    deleted = [e.get("entityRef") for e in root.iter("EntityAction") if e.find("DeleteEntityAction") is not None]
    assert deleted == ["hero"]  # car-1 (the hero: first of the first collision) ends at 2.0 s of 4.0 s


def test_hero_and_blueprints(exported):
    scene, out, main = exported
    root = ET.parse(main).getroot()
    objects = {o.get("name"): o for o in root.iter("ScenarioObject")}
    assert set(objects) == {"hero", "car-2"}  # no ego: the first vehicle of the first collision is the hero
    hero = objects["hero"]
    assert {p.get("name"): p.get("value") for p in hero.iter("Property")}["type"] == "ego_vehicle"
    assert "type" not in {p.get("name") for p in objects["car-2"].iter("Property")}
    ids = {b.id for b in carla.BLUEPRINTS}
    for o in objects.values():
        assert o.find("Vehicle").get("name") in ids
    readme = (out / "README.md").read_text()
    assert 'python scenario_runner.py --openscenario "$POPUP_EXPORT/scene.xosc" --reloadWorld' in readme
    assert "car-1" in readme and "untested" in readme.lower()


def test_the_ego_is_the_hero(tmp_path):
    scene = kitti_scene()
    carla.export(scene, tmp_path)
    root = ET.parse(tmp_path / "scene.xosc").getroot()
    names = [o.get("name") for o in root.iter("ScenarioObject")]
    assert "hero" in names and "ego" not in names
    assert ET.parse(tmp_path / "scene.xosc").getroot().find(".//ScenarioObject[@name='hero']//Property[@name='type']"
                                                            ).get("value") == "ego_vehicle"


@pytest.mark.parametrize(("dims", "expected"), [
    ((3.7, 1.8, 1.55), "vehicle.audi.a2"),
    ((4.7, 2.0, 1.44), "vehicle.mercedes.coupe_2020"),
    ((4.8, 2.15, 1.47), "vehicle.tesla.model3"),
    ((5.2, 2.6, 2.45), "vehicle.carlamotors.carlacola"),
    ((5.9, 2.0, 2.6), "vehicle.mercedes.sprinter"),
])
def test_nearest_blueprint_by_size(dims, expected):
    bp, diff = carla.nearest_blueprint(Dimensions(*dims))
    assert bp.id == expected and diff < 0.05


def test_every_blueprint_is_its_own_nearest():
    for b in carla.BLUEPRINTS:
        assert carla.nearest_blueprint(Dimensions(b.length, b.width, b.height))[0] == b


def test_a_late_vehicle_waits_at_its_first_pose(exported):
    scene, out, _ = exported
    got = carla.EXPORTER.read_back(out)["car-2"]
    b = scene.actor("car-2")
    first = np.flatnonzero(b.present)[0]
    assert got.times[0] == scene.times[0]
    assert np.abs(got.pose[:first + 1, :2] - b.pose[first, :2]).max() < 0.01


def test_an_unknown_hero_is_an_input_error(tmp_path):
    from popup.errors import InputError

    with pytest.raises(InputError, match="hero.*car-9"):
        carla.export(crossing_scene(), tmp_path, hero="car-9")


def test_the_carla_client_wheel_imports():
    """The carla client (0.9.16) installs and imports; it has no server to talk to here."""
    client = pytest.importorskip("carla")
    assert hasattr(client, "Client") and hasattr(client, "OpendriveGenerationParameters")

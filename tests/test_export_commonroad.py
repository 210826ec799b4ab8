"""CommonRoad export read back with commonroad-io, and the criticality file beside it (issue 12)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, kitti_scene, partial_scene

from popup.scene import load_scene

pytest.importorskip("commonroad")
from popup_exporters import commonroad  # noqa: E402

SYNTHETIC = Path(__file__).resolve().parents[1] / "scenes" / "synthetic-crash" / "scene.json"
TRUE_CONTACT = 3.45  # scenes/synthetic-crash/README.md


@pytest.fixture(scope="module")
def crash(tmp_path_factory):
    scene = load_scene(SYNTHETIC)
    out = tmp_path_factory.mktemp("commonroad")
    commonroad.export(scene, out)
    return scene, out


def test_commonroad_io_reads_the_obstacles(crash):
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.scenario.obstacle import ObstacleType

    scene, out = crash
    scenario, problems = CommonRoadFileReader(str(out / "scene.xml")).open()
    assert scenario.dt == pytest.approx(1.0 / scene.rate)
    assert len(scenario.dynamic_obstacles) == len(scene.actors) and not list(problems.planning_problem_dict)
    meta = json.loads((out / commonroad.MARKER).read_text())
    for obstacle in scenario.dynamic_obstacles:
        a = scene.actor(meta["obstacles"][str(obstacle.obstacle_id)])
        assert obstacle.obstacle_type == ObstacleType.CAR
        assert (obstacle.obstacle_shape.length, obstacle.obstacle_shape.width) == pytest.approx(
            (a.dimensions.length, a.dimensions.width))
        assert obstacle.prediction.final_time_step == np.flatnonzero(a.present)[-1]
    assert len(scenario.lanelet_network.lanelets) >= 4  # the junction's two roads, both directions
    assert_poses_match(scene, commonroad.read_back(out), position_m=1e-3, yaw_deg=0.01)


def test_a_vehicle_exists_only_while_present(tmp_path):
    scene = partial_scene()
    commonroad.export(scene, tmp_path)
    assert_poses_match(scene, commonroad.read_back(tmp_path), position_m=1e-3, yaw_deg=0.01)


def test_time_to_collision_of_a_head_on_approach():
    """Two 4 m cars 30 m apart (centres), closing at 10 + 5 m/s: the boxes touch after (30 - 4) / 15 s."""
    a = (0.0, 0.0, 0.0, 10.0, 4.0, 1.8)
    b = (30.0, 0.0, math.pi, 5.0, 4.0, 1.8)
    assert commonroad.time_to_collision(a, b) == pytest.approx(26.0 / 15.0, abs=commonroad.TTC_STEP)
    assert commonroad.time_to_collision(a, (30.0, 5.0, math.pi, 5.0, 4.0, 1.8)) is None  # they pass
    assert commonroad.time_to_collision(a, (1.0, 0.5, 0.3, 0.0, 4.0, 1.8)) == 0.0  # in contact


def test_the_crash_is_foreseen_at_its_true_time(crash):
    """Both cars keep their speed up to the impact: TTC at t = 0 is the true first contact (3.45 s)."""
    scene, out = crash
    with open(out / "criticality.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == int(np.sum(scene.actors[0].present & scene.actors[1].present))
    assert float(rows[0]["ttc_s"]) == pytest.approx(TRUE_CONTACT, abs=0.02)
    # TTC falls one step per step until contact, then is 0 while the boxes overlap.
    ttc = np.array([float(r["ttc_s"]) for r in rows[:30]])
    np.testing.assert_allclose(np.diff(ttc), -0.1, atol=0.011)
    pair = json.loads((out / "criticality.json").read_text())["pairs"][0]
    assert pair["scene_first_contact_s"] == scene.collisions[0].time
    assert pair["min_ttc_s"] == 0.0 and pair["min_ttc_at_s"] == pytest.approx(scene.collisions[0].time)
    assert pair["min_distance_m"] == 0.0


def test_a_drive_without_conflict_has_no_short_ttc(tmp_path):
    """KITTI 0001: the ego passes parked cars: no pair comes within 1.5 s."""
    commonroad.export(kitti_scene(), tmp_path)
    pairs = json.loads((tmp_path / "criticality.json").read_text())["pairs"]
    assert len(pairs) == 6 and all(p["first_ttc_below_1_5_s_at"] is None for p in pairs)

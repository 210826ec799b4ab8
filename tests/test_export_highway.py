"""highway-env exporter: the registered env passes gymnasium's checker and replays the scene exactly."""

from __future__ import annotations

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, crossing_scene, kitti_scene

highway_exporter = pytest.importorskip("popup_exporters.highway")


@pytest.fixture(scope="module", params=["crossing", "kitti-0001"])
def exported(request, tmp_path_factory):
    scene = kitti_scene() if request.param == "kitti-0001" else crossing_scene()
    out = tmp_path_factory.mktemp("highway")
    return scene, highway_exporter.export(scene, out)


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    scene = crossing_scene()
    return scene, highway_exporter.export(scene, tmp_path_factory.mktemp("highway"))


def make(replay_file, **config):
    import gymnasium

    highway_exporter.register_env()
    return gymnasium.make("popup-replay-v0", config={"replay_file": str(replay_file), **config}).unwrapped


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")  # highway-env's unbounded Kinematics
def test_env_checker_passes(exported):
    from gymnasium.utils.env_checker import check_env

    _, replay_file = exported
    check_env(make(replay_file, idm_vehicles=2), skip_render_check=True)


def test_replayed_positions_match_within_1_cm(exported):
    scene, replay_file = exported
    back = highway_exporter.read_back(replay_file.parent)
    assert_poses_match(scene, back, 0.01, 0.1)


def test_agent_in_car_1s_place_crashes_at_the_scene_collision(crossing):
    """Coasting straight at car-1's speed, the agent follows car-1's path and is hit by car-2 when car-1 was."""
    scene, replay_file = crossing
    env = make(replay_file, agent_actor="car-1")
    env.reset(seed=0)
    assert [v.track["id"] for v in env.replayed] == ["car-2"]
    for k in range(1, len(scene.times)):
        _, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        if scene.times[k] < scene.collisions[0].time - 0.3:  # before car-2's approach nudges it
            np.testing.assert_allclose(env.vehicle.position, scene.actors[0].pose[k, :2] * [1, -1], atol=0.01)
        if terminated:
            break
    assert terminated and info["crashed"] and reward == -1.0
    assert abs(scene.times[k] - scene.collisions[0].time) <= 1 / scene.rate + 1e-9


def test_rgb_render_is_not_blank(crossing):
    _, replay_file = crossing
    import gymnasium

    highway_exporter.register_env()
    env = gymnasium.make("popup-replay-v0", render_mode="rgb_array",
                         config={"replay_file": str(replay_file), "idm_vehicles": 1})
    env.reset(seed=0)
    env.step(np.zeros(2, dtype=np.float32))
    frame = env.render()
    env.close()
    assert frame.shape == (300, 1200, 3) and frame.std() > 2.0  # road, lane lines and cars, not a black frame


def test_replay_file_of_another_format_is_refused(tmp_path):
    from popup.errors import InputError

    (tmp_path / "replay.json").write_text('{"format": "popup.highway-replay/2"}')
    with pytest.raises(InputError, match="popup.highway-replay/1"):
        highway_exporter.load_replay(tmp_path / "replay.json")

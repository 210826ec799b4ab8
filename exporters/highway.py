"""highway-env export: a replay file and the gymnasium environment ``popup-replay-v0`` that plays it.

``export`` writes ``replay.json`` (format ``popup.highway-replay/1``) in
highway-env's own frame, converted once here:

- highway-env is 2-D with x forward and y to the *right* (down on screen) and
  headings clockwise on screen, so from Popup's world frame (x, y left, yaw
  CCW): ``x_he = x``, ``y_he = -y``, ``heading_he = -yaw`` [rad].
- A vehicle's position is its box centre in the ground plane, which is Popup's
  bottom-centre (x, y); the bottom z [m] is kept in the file only so that
  :func:`read_back` can return full poses (highway-env does not simulate it).
- Per actor: ``length``, ``width`` [m], and per scene step ``present``, ``x``,
  ``y``, ``heading``, ``speed`` [m/s], ``z`` (``null`` where absent).
- The road: one ``PolyLaneFixedWidth`` per lane of the scene road, all in the
  centreline's direction, lane centres offset from the centreline by
  (i + 1/2) lane widths, as ``road.lanes`` (x, y) polylines in the same frame.

The environment (register it with :func:`register_env`, then
``gymnasium.make("popup-replay-v0", config={"replay_file": ...})``): every
reconstructed actor is a ``ReplayVehicle`` placed exactly at its recorded pose
at each step (one env step = one scene step: simulation and policy frequency
are the scene rate); it is on the road (``env.road.vehicles``: observed,
rendered, collidable) exactly while its track is present, added when it
appears and removed when it ends; the
agent is a ``ContinuousAction`` vehicle (``[acceleration, steering]`` in
[-1, 1]) starting on lane ``agent_lane`` at ``agent_longitudinal`` [m] along
the road with ``agent_speed`` [m/s], or, with ``agent_actor`` set to an actor
id, in that actor's place (its first pose and speed; it is then not
replayed).  ``idm_vehicles`` IDM cars are added ahead of the agent, 20 m
apart.  Observation: highway-env ``Kinematics``.  Reward: the agent's speed
/ 30 m/s clipped to [0, 1], or -1 when crashed.  The episode terminates when
the agent crashes and is truncated at the scene's end.  For rendering use
``render_mode="rgb_array"``; do not set ``SDL_VIDEODRIVER=dummy`` (it yields
black frames: use ``offscreen`` or leave it unset).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from popup.export import Exporter
from popup.files import read_json, write_json
from popup.scene import ActorPoses, Scene

ENV_ID = "popup-replay-v0"
FORMAT = "popup.highway-replay/1"
REPLAY = "replay.json"
REWARD_SPEED = 30.0  # [m/s] speed that earns the full reward


def _nullable(values: NDArray, present: NDArray) -> list:
    return [float(v) if p else None for v, p in zip(values, present)]


def _lane_centres(scene: Scene) -> list[NDArray]:
    """World (m, 2) polylines of the lane centres, right-most first."""
    road = scene.road
    d = np.gradient(road.centerline, axis=0)
    left = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    return [road.centerline + (i + 0.5) * road.lane_width * left for i in range(-road.lanes_right, road.lanes_left)]


def export(scene: Scene, out: Path, **opts) -> Path:
    """Write ``replay.json`` (highway-env frame) into ``out``; returns its path."""
    flip = np.array([1.0, -1.0])
    actors = [
        {"id": a.id, "kind": a.kind, "length": float(a.dimensions.length), "width": float(a.dimensions.width),
         "present": [bool(p) for p in a.present],
         "x": _nullable(a.pose[:, 0], a.present), "y": _nullable(-a.pose[:, 1], a.present),
         "heading": _nullable(-a.pose[:, 3], a.present), "speed": _nullable(a.speed, a.present),
         "z": _nullable(a.pose[:, 2], a.present)}
        for a in scene.actors
    ]
    document = {
        "format": FORMAT,
        "rate": float(scene.rate),
        "times": [float(t) for t in scene.times],
        "road": {"lane_width": float(scene.road.lane_width),
                 "lanes": [(lane * flip).tolist() for lane in _lane_centres(scene)]},
        "actors": actors,
    }
    path = Path(out) / REPLAY
    write_json(path, document)
    return path


def load_replay(path: str | Path) -> dict:
    """Read a replay file, with per-actor arrays (NaN where absent); rejects another format."""
    from popup.errors import InputError

    document = read_json(path)
    if document.get("format") != FORMAT:
        raise InputError(path, "format", f"expected {FORMAT!r}, found {document.get('format')!r}")
    for actor in document["actors"]:
        for key in ("x", "y", "heading", "speed", "z"):
            actor[key] = np.array([np.nan if v is None else v for v in actor[key]], dtype=float)
        actor["present"] = np.array(actor["present"], dtype=bool)
    return document


@functools.cache
def replay_vehicle_class() -> type:
    """The ``ReplayVehicle`` class (built on first use: importing this module does not import highway-env)."""
    from highway_env.vehicle.kinematics import Vehicle

    class ReplayVehicle(Vehicle):
        """A vehicle that follows a recorded track exactly, one track step per ``step``."""

        def __init__(self, road, track: dict, index: int):
            self.track, self.k = track, 0
            self.parking = np.array([-1e4 - 50.0 * index, 0.0])
            super().__init__(road, self._position(0), self._heading(0), self._speed(0))
            self.LENGTH, self.WIDTH = track["length"], track["width"]
            self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))
            self.check_collisions = False  # replayed cars ignore each other; the agent still checks them
            self.collidable = bool(track["present"][0])

        def _position(self, k: int) -> NDArray:
            if self.track["present"][k]:
                return np.array([self.track["x"][k], self.track["y"][k]])
            return self.parking.copy()

        def _heading(self, k: int) -> float:
            return float(self.track["heading"][k]) if self.track["present"][k] else 0.0

        def _speed(self, k: int) -> float:
            return float(self.track["speed"][k]) if self.track["present"][k] else 0.0

        def act(self, action=None) -> None:
            pass

        def advance(self) -> None:
            """Move to the track's next step (the env calls this before each simulation step)."""
            self.k = min(self.k + 1, len(self.track["present"]) - 1)
            self.position, self.heading, self.speed = self._position(self.k), self._heading(self.k), self._speed(self.k)
            self.collidable = bool(self.track["present"][self.k])
            self.impact = None
            self.on_state_update()

        def step(self, dt: float) -> None:
            pass  # the track, not physics, moves it (advance)

    return ReplayVehicle


@functools.cache
def replay_env_class() -> type:
    """The ``ReplayEnv`` class (built on first use, so importing this module does not import highway-env)."""
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.road.lane import LineType, PolyLaneFixedWidth
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    ReplayVehicle = replay_vehicle_class()

    class ReplayEnv(AbstractEnv):
        """Reconstructed actors replay their tracks while the agent drives among them."""

        @classmethod
        def default_config(cls) -> dict:
            config = super().default_config()
            config.update({
                "observation": {"type": "Kinematics"},
                "action": {"type": "ContinuousAction"},
                "replay_file": None,
                "agent_actor": None,
                "agent_lane": 0,
                "agent_longitudinal": 0.0,
                "agent_speed": 10.0,
                "idm_vehicles": 0,
                "offscreen_rendering": True,
                "screen_width": 1200,
                "screen_height": 300,
            })
            return config

        def configure(self, config: dict) -> None:
            super().configure(config)
            if self.config["replay_file"] is None:
                raise ValueError(f"{ENV_ID} needs config['replay_file'], the replay.json written by the export")
            self.replay = load_replay(self.config["replay_file"])
            self.config["simulation_frequency"] = self.config["policy_frequency"] = self.replay["rate"]

        def _reset(self) -> None:
            network = RoadNetwork()
            lanes = self.replay["road"]["lanes"]
            for i, points in enumerate(lanes):
                # (side at negative lateral = world left, side at positive lateral = world right)
                lines = (LineType.CONTINUOUS_LINE if i == len(lanes) - 1 else LineType.STRIPED,
                         LineType.CONTINUOUS_LINE if i == 0 else LineType.NONE)
                network.add_lane("start", "end", PolyLaneFixedWidth(points, self.replay["road"]["lane_width"], lines))
            self.road = Road(network=network, np_random=self.np_random, record_history=False)
            tracks = self.replay["actors"]
            agent_track = next((t for t in tracks if t["id"] == self.config["agent_actor"]), None)
            if self.config["agent_actor"] is not None and agent_track is None:
                raise ValueError(f"agent_actor {self.config['agent_actor']!r} is not an actor of the replay")
            agent = _agent(self, network, agent_track)
            agent.color = (50, 200, 0)
            self.controlled_vehicles = [agent]
            self.road.vehicles.append(agent)
            for j in range(self.config["idm_vehicles"]):
                self.road.vehicles.append(IDMVehicle.make_on_lane(
                    self.road, ("start", "end", j % len(lanes)), agent.lane.local_coordinates(agent.position)[0]
                    + 20.0 * (j + 1), speed=self.config["agent_speed"]))
            self.replayed = [ReplayVehicle(self.road, t, i) for i, t in enumerate(tracks) if t is not agent_track]
            self._sync_presence()

        def _sync_presence(self) -> None:
            sync_presence(self.road, self.replayed)

        def _simulate(self, action=None) -> None:
            for v in self.replayed:
                v.advance()
            self._sync_presence()
            super()._simulate(action)

        def _reward(self, action) -> float:
            if self.vehicle.crashed:
                return -1.0
            return float(np.clip(self.vehicle.speed / REWARD_SPEED, 0.0, 1.0))

        def _is_terminated(self) -> bool:
            return bool(self.vehicle.crashed)

        def _is_truncated(self) -> bool:
            return self.steps >= len(self.replay["times"]) - 1

    return ReplayEnv


def _agent(env, network, agent_track: dict | None):
    """The controlled vehicle: in ``agent_track``'s place (its first pose and speed), else on the configured lane."""
    if agent_track is not None:
        k = int(np.argmax(agent_track["present"]))
        start = [agent_track["x"][k], agent_track["y"][k]]
        agent = env.action_type.vehicle_class(env.road, start, agent_track["heading"][k], agent_track["speed"][k])
        agent.LENGTH, agent.WIDTH = agent_track["length"], agent_track["width"]
        agent.diagonal = float(np.hypot(agent.LENGTH, agent.WIDTH))
        return agent
    lane = network.get_lane(("start", "end", env.config["agent_lane"]))
    s = env.config["agent_longitudinal"]
    return env.action_type.vehicle_class(env.road, lane.position(s, 0), lane.heading_at(s), env.config["agent_speed"])


def sync_presence(road, replayed: list) -> None:
    """A replayed vehicle is on ``road`` (observed, drawn, collidable) exactly while its track is present."""
    for v in replayed:
        on = v in road.vehicles
        if v.track["present"][v.k] and not on:
            road.vehicles.append(v)
        elif not v.track["present"][v.k] and on:
            road.vehicles.remove(v)


def make_env(**kwargs):
    """Gymnasium entry point of ``popup-replay-v0``: ``ReplayEnv(config=..., render_mode=...)``."""
    return replay_env_class()(**kwargs)


make_env.metadata = {"render_modes": ["human", "rgb_array"]}


def register_env() -> None:
    """Register ``popup-replay-v0`` with gymnasium (once per process)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:make_env")


def read_back(out: Path) -> dict[str, ActorPoses]:
    """Run ``popup-replay-v0`` on ``out/replay.json`` (agent coasting) and return the replayed poses.

    Each actor's pose is read from the simulated vehicle after reset and after
    every step where it is on the road, converted back to Popup's world
    frame (y and yaw negated; z from the replay file).
    """
    import gymnasium

    register_env()
    path = Path(out) / REPLAY
    env = gymnasium.make(ENV_ID, config={"replay_file": str(path)}).unwrapped
    env.reset(seed=0)
    times = np.array(env.replay["times"])
    poses = np.full((len(env.replayed), len(times), 4), np.nan)
    on_road = np.zeros((len(env.replayed), len(times)), bool)
    for k in range(len(times)):
        if k:
            env.step(np.zeros(2, dtype=np.float32))
        for j, vehicle in enumerate(env.replayed):
            on_road[j, k] = vehicle in env.road.vehicles
            z = vehicle.track["z"][k]
            poses[j, k] = [vehicle.position[0], -vehicle.position[1], np.nan if z is None else z, -vehicle.heading]
    env.close()
    return {v.track["id"]: ActorPoses(times[on_road[j]], poses[j, on_road[j]]) for j, v in enumerate(env.replayed)}


EXPORTER = Exporter("highway", "highway", ("highway_env", "gymnasium"), export, read_back)

"""CARLA export: a folder CARLA ScenarioRunner runs with ``scenario_runner.py --openscenario``.

Files: ``scene.xosc`` (OpenSCENARIO 1.0, the only version ScenarioRunner
accepts, :mod:`popup_exporters.openscenario` with ``late_entry="wait"``),
``road.xodr`` (the scene's road; ScenarioRunner builds a CARLA world from it
with ``generate_opendrive_world`` when the file's map is not loaded),
``blueprints.json`` (the blueprint chosen for each actor and why),
``README.md`` (the command) and ``popup_openscenario.json``.

What ScenarioRunner (0.9.x, ``OpenScenarioConfiguration``) takes from the file:

- **Blueprint**: the ``Vehicle`` element's ``name`` is the blueprint it
  spawns.  Each actor gets the blueprint of :data:`BLUEPRINTS` nearest to its
  length, width and height (:func:`nearest_blueprint`).
- **Role name**: the ``ScenarioObject`` name becomes the actor's
  ``role_name``.  The hero (CARLA's name for the car an agent drives, and
  ScenarioRunner's ego: property ``type = ego_vehicle``) is named ``hero``:
  the scene's ego vehicle, or else the first vehicle of the scene's first
  collision, or else its first actor (``hero=`` chooses another); the others
  keep their actor ids.
- **Spawn**: every vehicle is spawned at the start at its ``Init``
  TeleportAction; ScenarioRunner's ``AddEntityAction`` would spawn a second,
  unscripted actor and it does not implement ``VisibilityAction``, so a
  vehicle that appears later in the scene stands at its first pose until it
  does.  A track that ends early is destroyed (``DeleteEntityAction``, which
  ScenarioRunner implements as ``ActorDestroy``).
- **Coordinates**: OpenSCENARIO's right-handed world (the file's description
  does not start with ``CARLA:``); ScenarioRunner negates y and the heading
  for CARLA's left-handed world, as CARLA does for the OpenDRIVE road.

Nothing here was run against a CARLA server (none runs on this machine):
see ``docs/CARLA.md`` for what is tested and what is not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from popup.errors import InputError
from popup.export import Exporter
from popup.files import write_json, write_text
from popup.geometry import Dimensions
from popup.scene import Scene

from . import openscenario

NAME = "carla"
HERO = "hero"


class Blueprint(NamedTuple):
    """A CARLA vehicle blueprint and its bounding box: length, width, height [m] (2 x ``bounding_box.extent``)."""

    id: str
    length: float
    width: float
    height: float


BLUEPRINTS = (
    Blueprint("vehicle.audi.a2", 3.71, 1.79, 1.56),
    Blueprint("vehicle.nissan.micra", 3.63, 1.85, 1.56),
    Blueprint("vehicle.mini.cooper_s", 3.81, 1.97, 1.39),
    Blueprint("vehicle.citroen.c3", 3.99, 1.85, 1.52),
    Blueprint("vehicle.audi.tt", 4.18, 1.99, 1.39),
    Blueprint("vehicle.seat.leon", 4.19, 1.82, 1.48),
    Blueprint("vehicle.toyota.prius", 4.51, 2.01, 1.45),
    Blueprint("vehicle.mercedes.coupe_2020", 4.67, 2.00, 1.44),
    Blueprint("vehicle.ford.mustang", 4.72, 1.90, 1.30),
    Blueprint("vehicle.tesla.model3", 4.79, 2.16, 1.47),
    Blueprint("vehicle.lincoln.mkz_2020", 4.89, 2.23, 1.50),
    Blueprint("vehicle.dodge.charger_2020", 5.01, 2.10, 1.53),
    Blueprint("vehicle.chevrolet.impala", 5.36, 2.03, 1.40),
    Blueprint("vehicle.jeep.wrangler_rubicon", 3.87, 1.91, 1.86),
    Blueprint("vehicle.volkswagen.t2_2021", 4.44, 1.77, 1.98),
    Blueprint("vehicle.nissan.patrol_2021", 5.57, 2.15, 2.03),
    Blueprint("vehicle.carlamotors.carlacola", 5.20, 2.61, 2.47),
    Blueprint("vehicle.mercedes.sprinter", 5.92, 1.99, 2.58),
    Blueprint("vehicle.ford.ambulance", 6.36, 2.39, 2.43),
    Blueprint("vehicle.tesla.cybertruck", 6.27, 2.39, 2.10),
)
"""Four-wheeled CARLA 0.9.15/0.9.16 blueprints with their box sizes.  The heights are twice the bounding-box
centre heights CARLA 0.9.15 reports; lengths and widths are from published blueprint dumps (a few cm);
none was read from a running CARLA here."""


def nearest_blueprint(dims: Dimensions) -> tuple[Blueprint, float]:
    """The blueprint whose box is nearest ``dims`` (largest relative difference of length, width, height),
    and that difference (0.1 = 10 %)."""
    sizes = np.array([b[1:] for b in BLUEPRINTS])
    rel = np.abs(sizes / np.array(dims, dtype=float) - 1.0)
    score = rel.max(axis=1) + 1e-3 * rel.sum(axis=1)  # ties: the nearer on the other two
    i = int(np.argmin(score))
    return BLUEPRINTS[i], float(rel[i].max())


def hero_actor(scene: Scene, hero: str | None = None) -> str:
    """The actor id that becomes ``hero``: ``hero`` if given, else the ego, the first collision's first
    vehicle, or the first actor."""
    ids = [a.id for a in scene.actors]
    if hero is not None:
        if hero not in ids:
            raise InputError(None, "hero", f"no actor '{hero}' in the scene (expected one of {', '.join(ids)})")
        return hero
    ego = [a.id for a in scene.actors if a.kind == "ego"]
    if ego:
        return ego[0]
    if scene.collisions:
        return scene.collisions[0].actors[0]
    return ids[0]


README = """# CARLA ScenarioRunner export of a Popup scene

`scene.xosc` is OpenSCENARIO 1.0 (revMinor 0), valid against the 1.0 schema ScenarioRunner validates with.
`road.xodr` is the scene's road; ScenarioRunner loads it as the CARLA world.

With a CARLA 0.9.16 server running and a ScenarioRunner checkout for it (its own requirements installed),
from the ScenarioRunner folder:

```
POPUP_EXPORT=$(cd "<this folder>" && pwd)
python scenario_runner.py --openscenario "$POPUP_EXPORT/scene.xosc" --reloadWorld
```

The hero (role_name `hero`, property `type = ego_vehicle`) is `{hero_id}`.  Vehicles and blueprints:

| actor | ScenarioObject | blueprint | actor L x W x H [m] | blueprint L x W x H [m] | largest difference |
|---|---|---|---|---|---|
{rows}

What to expect (ScenarioRunner 0.9.x, read from its parser, not run here):
- Every vehicle is spawned at the start at its first pose; a vehicle that appears later in the scene
  ({late}) stands there until its track starts.  A track that ends early is destroyed on its last step.
- ScenarioRunner drives a FollowTrajectoryAction with its own waypoint follower at the vertex times, so the
  replayed poses are CARLA's physics following the path, not the path itself; the blueprint's box differs from
  the reconstructed box by the percentages above.
- Untested here: no CARLA server ran when this was written.  See Popup's docs/CARLA.md.
"""


def export(scene: Scene, out: Path, *, hero: str | None = None, **opts: Any) -> Path:
    """Write ``scene.xosc``, ``road.xodr``, ``blueprints.json`` and ``README.md`` into ``out``."""
    out = Path(out)
    hero_id = hero_actor(scene, hero)
    names = {a.id: HERO if a.id == hero_id else (a.id if a.id != HERO else f"{HERO}_actor") for a in scene.actors}
    chosen = {a.id: nearest_blueprint(a.dimensions) for a in scene.actors}
    main = openscenario.export(scene, out, osc_version="1.0", late_entry="wait", names=names,
                               models={k: b.id for k, (b, _) in chosen.items()}, ego=hero_id)
    rows, doc = [], {}
    for a in scene.actors:
        b, diff = chosen[a.id]
        L, W, H = a.dimensions
        rows.append(f"| {a.id} | {names[a.id]} | {b.id} | {L:.2f} x {W:.2f} x {H:.2f} | "
                    f"{b.length:.2f} x {b.width:.2f} x {b.height:.2f} | {100 * diff:.0f} % |")
        doc[a.id] = {"scenario_object": names[a.id], "blueprint": b.id, "hero": a.id == hero_id,
                     "actor_size_m": [L, W, H], "blueprint_size_m": [b.length, b.width, b.height],
                     "largest_relative_difference": round(diff, 4)}
    late = [a.id for a in scene.actors if not a.present[0]]
    write_json(out / "blueprints.json", {"format": "popup.carla-blueprints/1", "hero": hero_id, "actors": doc})
    write_text(out / "README.md", README.format(hero_id=hero_id, rows="\n".join(rows),
                                                late=", ".join(late) if late else "none in this scene"))
    return main


EXPORTER = Exporter(NAME, "openscenario", ("scenariogeneration", "xmlschema"), export, openscenario.read_back,
                    options=("hero",), title="CARLA ScenarioRunner")

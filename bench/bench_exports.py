"""Benchmark: what each consumer replays or reads back of the sample scenes, against the scene and the truth.

For each sample scene (``kitti-0001`` and ``synthetic-crash``, reconstructed with ``pf`` and built into a
scene as ``popup demo`` does, :data:`popup.demo.RECIPES`) and each exporter: the largest position [m] and
heading [deg] error between the scene and the exporter's ``read_back`` (through the simulator where it runs
one: SUMO's TraCI replay, MuJoCo, highway-env, esmini's stepping for OpenSCENARIO / CARLA, commonroad-io's
reader), the steps where the consumer has a vehicle the scene has not or misses one it has, and the first
contact each reports: the box overlap of the poses it read back, and the simulator's own detection where it
has one (SUMO's collision check, MuJoCo's contacts), beside the scene's and the true one.  Heights are not
compared (SUMO, highway-env and CommonRoad are planar; OpenSCENARIO stands cars on the road).

Run from the repository root (about a minute on two cores)::

    MUJOCO_GL=egl python bench/bench_exports.py [--scenes kitti-0001,synthetic-crash] [--out DIR]

Prints one markdown table per scene.
"""

from __future__ import annotations

import argparse
import importlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from popup.annotations import load_annotations
from popup.demo import RECIPES, recipe_ego_poses, shipped_scenes, true_collision
from popup.estimators.reconstruct import reconstruct, save_reconstruction
from popup.geometry import wrap_angle
from popup.scene import Actor, ActorPoses, Scene, load_scene
from popup.scene_builder import build_scene_cli
from popup.scene_builder.collisions import scene_collisions

EXPORTERS = ("sumo", "mujoco", "usd", "openscenario", "carla", "highway", "kitti", "commonroad")


def scene_of(name: str, work: Path) -> Path:
    """``popup reconstruct --method pf`` and ``popup scene`` of a sample, as the demo runs them."""
    folder, recipe = shipped_scenes() / name, RECIPES[name]
    ann = folder / "annotations.json"
    result = reconstruct(load_annotations(ann), "pf", progress=False, ego_poses=recipe_ego_poses(folder, recipe))
    tracks, _ = save_reconstruction(result, ann, work)
    return build_scene_cli(tracks, work / "scene.json", camera_height=recipe.camera_height,
                           ego_poses=folder / recipe.ego_poses if recipe.ego_poses else None,
                           calib=folder / recipe.calib if recipe.calib else None)


def compare(scene: Scene, back: dict[str, ActorPoses]) -> tuple[float, float, int, int]:
    """Largest xy error [m] and heading error [deg] at the steps both have; steps the consumer has an actor
    the scene has not (extra), and the reverse (missing)."""
    pos = yaw = 0.0
    extra = missing = 0
    for a in scene.actors:
        got = back.get(a.id)
        k = (np.rint((got.times - scene.times[0]) * scene.rate).astype(int) if got is not None
             else np.zeros(0, int))
        inside = (k >= 0) & (k < len(scene.times))
        have = np.zeros(len(scene.times), bool)
        have[k[inside]] = True
        extra += int(np.sum(~inside)) + int(np.sum(have & ~a.present))
        missing += int(np.sum(a.present & ~have))
        both = inside & a.present[np.clip(k, 0, len(scene.times) - 1)]
        if got is not None and both.any():
            d = got.pose[both, :2] - a.pose[k[both], :2]
            pos = max(pos, float(np.linalg.norm(d, axis=1).max()))
            dyaw = wrap_angle(got.pose[both, 3] - a.pose[k[both], 3])
            yaw = max(yaw, float(np.degrees(np.abs(dyaw)).max()))
    return pos, yaw, extra, missing


def contact_of(scene: Scene, back: dict[str, ActorPoses]) -> float | None:
    """First box overlap [s] of the poses read back (each actor's box from the scene)."""
    n = len(scene.times)
    actors = []
    for a in scene.actors:
        got = back.get(a.id)
        present = np.zeros(n, bool)
        pose = np.full((n, 4), np.nan)
        if got is not None:
            k = np.rint((got.times - scene.times[0]) * scene.rate).astype(int)
            ok = (k >= 0) & (k < n)
            present[k[ok]] = True
            pose[k[ok]] = got.pose[ok]
        nan = np.full(n, np.nan)
        actors.append(Actor(a.id, a.kind, a.dimensions, present, pose, nan, nan, np.full((n, 3), np.nan)))
    found = scene_collisions(actors, scene.times)
    return min((c.time for c in found), default=None)


def _t(v: float | None) -> str:
    return "none" if v is None else f"{v:.2f}"


def bench_scene(name: str, work: Path) -> list[str]:
    start = time.perf_counter()
    scene_path = scene_of(name, work)
    scene = load_scene(scene_path)
    truth = true_collision(shipped_scenes() / name, RECIPES[name])
    own_contact = min((c.time for c in scene.collisions if c.likely), default=None)
    unlikely = "".join(f"; unlikely {c.describe()}" for c in scene.collisions if not c.likely)
    lines = [f"### {name} (pf reconstruction, {len(scene.actors)} actors, {len(scene.times)} steps; "
             f"first contact [s]: truth {_t(truth)}, scene {_t(own_contact)}{unlikely})", "",
             "| exporter | largest xy error [m] | largest heading error [deg] | extra / missing steps | "
             "first contact, read-back boxes [s] | first contact, simulator's own [s] | seconds |",
             "|---|---|---|---|---|---|---|"]
    for exporter_name in EXPORTERS:
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(f"popup_exporters.{exporter_name}")
        except ImportError as exc:
            lines.append(f"| {exporter_name} | not installed ({exc.name}) | | | | | |")
            continue
        out = work / "export" / exporter_name
        out.mkdir(parents=True)
        module.EXPORTER.export(scene, out)
        back = module.EXPORTER.read_back(out)
        pos, yaw, extra, missing = compare(scene, back)
        own = "n/a"
        if module.EXPORTER.collisions is not None:
            if module.EXPORTER.name != "sumo":  # sumo's read_back has just run its TraCI replay
                module.EXPORTER.replay(out)
            reports = module.EXPORTER.collisions(out)
            own = "; ".join(f"{who} {_t(min((c.time for c in found), default=None))}"
                            for who, found in reports.items() if who != "sumo_boxes")
        if exporter_name == "commonroad":
            pairs = json.loads((out / "criticality.json").read_text())["pairs"]
            ttc0 = [p["min_ttc_at_s"] for p in pairs if p["min_ttc_s"] == 0.0]
            first = min(ttc0, default=None)
            own = "TTC > 0 throughout" if first is None else f"TTC 0 at {_t(first)}"
        lines.append(f"| {exporter_name} | {pos:.3f} | {yaw:.2f} | {extra} / {missing} "
                     f"| {_t(contact_of(scene, back))} | {own} | {time.perf_counter() - t0:.1f} |")
    lines += ["", f"({time.perf_counter() - start:.0f} s in all)", ""]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="kitti-0001,synthetic-crash")
    parser.add_argument("--out", type=Path, default=None, help="keep the exports here (default: a temp folder)")
    args = parser.parse_args()
    for name in args.scenes.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            work = (args.out / name) if args.out else Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            print("\n".join(bench_scene(name, work)), flush=True)


if __name__ == "__main__":
    main()

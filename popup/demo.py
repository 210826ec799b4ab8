"""``popup demo``: the whole flow on the shipped sample scenes, with where each output is and key numbers.

:func:`run_demo` is the entry point.  For each scene under ``scenes/`` it runs
the stages the commands run, in order, into ``<out>/<scene>/``:

=============  =====================================================  ======================================
stage          function                                               writes
=============  =====================================================  ======================================
reconstruct    :func:`popup.reconstruct.reconstruct` (pf)             ``tracks.json``, ``filtering.json``
scene          :func:`popup.scene.build_scene_cli`                    ``scene.json``
export         :func:`popup.export.export_scene` (every exporter)     ``export/<exporter>/``
replay         :func:`popup.export.replay_export` (every replay)      ``export/sumo/replay-traci/`` ...
overlay        :func:`popup.overlay.overlay_cli`                      ``overlay/``
verify         :func:`popup.verify.verify_cli`                        ``verify/``
=============  =====================================================  ======================================

The camera of each scene is placed as its :data:`RECIPES` entry says
(``kitti-0001``: moving, from its KITTI ego poses; ``synthetic-crash``: a
static camera of known height).  The key numbers -- position error against
the scene's ``truth.json``, and the first collision as the scene (its first
likely contact, :attr:`popup.scene.Collision.likely`), SUMO and
MuJoCo report it beside the true one (from the sample's own ``scene.json``, or
the scene built from its truth) -- go
to ``<out>/summary.json`` and into the returned lines.

The demo owns its output folder: a folder it wrote before (it holds
``summary.json`` with ``"format": "popup.demo/1"``) is replaced; any other
existing, non-empty folder is refused.  On failure nothing is left behind.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .annotations import load_annotations
from .errors import InputError
from .estimators.reconstruct import reconstruct, save_reconstruction
from .export import export_scene, exporter_names, exporters_with, replay_export
from .files import read_json, write_json
from .poses import EgoPoses
from .render.overlay import overlay_cli
from .samples.synthetic_crash import CAMERA_HEIGHT
from .scene import Collision, load_scene
from .scene_builder import build_scene, build_scene_cli
from .scene_builder.placement import read_ego_poses
from .tracks import Tracks, load_tracks
from .verify import verify_cli

FORMAT = "popup.demo/1"
def shipped_scenes() -> Path:
    """The sample scenes shipped with Popup: the ``popup_scenes`` data package (a checkout's ``scenes/``)."""
    spec = importlib.util.find_spec("popup_scenes")
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    if not locations:
        raise InputError(None, "--scenes-dir", "the sample scenes are not installed; give --scenes-dir")
    return Path(locations[0])


class Recipe(NamedTuple):
    """How a sample scene's camera is placed: a static camera's height [m], or ego-pose and calib files."""

    camera_height: float | None = None
    ego_poses: str | None = None
    calib: str | None = None


RECIPES = {
    "kitti-0001": Recipe(ego_poses="oxts.txt", calib="calib.txt"),
    "synthetic-crash": Recipe(camera_height=CAMERA_HEIGHT),
}


class Collisions(NamedTuple):
    """First collision time [s] of a scene by each reporter (None: none reported).

    ``simulators`` holds what every exporter with the ``collisions`` capability
    reports after its replay, by reporter (``sumo``: SUMO's own detection,
    ``sumo_boxes``: box overlap of the poses SUMO wrote, ``mujoco``: MuJoCo's
    contacts of the box geoms).
    """

    truth: float | None
    scene: float | None
    simulators: dict[str, float | None]

    def by_reporter(self) -> dict[str, float | None]:
        return {"truth": self.truth, "scene": self.scene, **self.simulators}


class SceneResult(NamedTuple):
    """One scene's demo run: where each output is, and the key numbers."""

    name: str
    outputs: dict[str, Path]
    position_error: NDArray[np.float64]  # [m] per estimated state with truth (empty: no truth)
    collisions: Collisions
    replay: dict[str, list[str]]
    verified: bool | None
    seconds: float
    contacts: tuple[str, ...] = ()  # the scene's contacts with their probability (Collision.describe)

    def summary(self) -> list[str]:
        lines = [f"{self.name} ({self.seconds:.1f} s):"]
        lines += [f"  {stage:<20}{path}" for stage, path in self.outputs.items()]
        e = self.position_error
        if len(e):
            lines.append(f"  position error vs truth: median {np.median(e):.2f} m, max {e.max():.2f} m "
                         f"({len(e)} states)")
        c = self.collisions.by_reporter()
        if any(v is not None for v in c.values()):
            lines.append("  first collision: " + "; ".join(
                f"{who} {'none' if t is None else f'{t:.2f} s'}" for who, t in c.items()))
        else:
            lines.append(f"  no collision (none reported by {', '.join(c)})")
        lines += [f"  scene: {line}" for line in self.contacts]
        for name, replay in self.replay.items():
            lines += [f"  {name} replay: {replay[0]}"] + [f"    {line}" for line in replay[1:]]
        if self.verified is not None:
            lines.append(f"  verify: {'all exports agree with the scene' if self.verified else 'DISCREPANCIES'}")
        return lines

    def to_json(self) -> dict[str, Any]:
        e = self.position_error
        return {"outputs": {k: str(v) for k, v in self.outputs.items()},
                "position_error_m": {"median": float(np.median(e)), "max": float(e.max()), "states": len(e)}
                if len(e) else None,
                "collision_time_s": self.collisions.by_reporter(), "contacts": list(self.contacts),
                "verified": self.verified,
                "seconds": round(self.seconds, 2)}


def position_errors(tracks: Tracks, truth: Tracks) -> NDArray[np.float64]:
    """Bottom-centre distances [m] of every ``ok`` estimated state to the truth at the same frame."""
    truth_by = truth.by_target()
    out = []
    for track in tracks.tracks:
        t = truth_by.get(track.target)
        if t is None:
            continue
        row = {int(f): i for i, f in enumerate(t.frames) if t.ok[i]}
        for i in np.flatnonzero(track.ok):
            j = row.get(int(track.frames[i]))
            if j is not None:
                out.append(float(np.linalg.norm(track.states[i, :3] - t.states[j, :3])))
    return np.array(out)


def _first(collisions: Iterable[Collision]) -> float | None:
    """The first likely contact [s] (:attr:`popup.scene.Collision.likely`); None when there is none."""
    return min((c.time for c in collisions if c.likely), default=None)


def simulator_collisions(export: Path) -> dict[str, float | None]:
    """First collision [s] by every reporter of the exporters with the ``collisions`` capability, after their
    replays have run."""
    return {reporter: _first(found) for e in exporters_with("collisions") if (export / e.name).is_dir()
            for reporter, found in e.collisions(export / e.name).items()}  # type: ignore[misc]


def true_collision(folder: Path, recipe: Recipe) -> float | None:
    """The sample's true first contact [s]: its own ``scene.json``'s ``source.first_contact`` (or first
    collision), else the first collision of the scene built from its ``truth.json``; None when none."""
    if (folder / "scene.json").exists():
        truth = load_scene(folder / "scene.json")
        return truth.source.get("first_contact", _first(truth.collisions))
    if not (folder / "truth.json").exists():
        return None
    poses = recipe_ego_poses(folder, recipe)
    truth_tracks = load_tracks(folder / "truth.json", family="popup.truth")
    return _first(build_scene(truth_tracks, camera_height=recipe.camera_height, ego_poses=poses).collisions)


def recipe_ego_poses(folder: Path, recipe: Recipe) -> EgoPoses | None:
    """The sample's camera poses, when its camera moves."""
    if not recipe.ego_poses:
        return None
    return read_ego_poses(folder / recipe.ego_poses, folder / recipe.calib if recipe.calib else None)


def demo_scene(name: str, out: Path, progress: bool = True, scenes_dir: Path | None = None) -> SceneResult:
    """Run every stage on ``<scenes_dir>/<name>`` into ``out`` (see the module docstring)."""
    folder, recipe = (scenes_dir or shipped_scenes()) / name, RECIPES[name]
    start = time.perf_counter()

    def stage(what: str) -> None:
        if progress:
            print(f"demo {name}: {what} ({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    out.mkdir(parents=True)
    outputs: dict[str, Path] = {}
    stage("reconstruct (pf)")
    ann_path = folder / "annotations.json"
    # As popup reconstruct --ego-poses: a moving camera's known poses let the filter find what stands still.
    result = reconstruct(load_annotations(ann_path), "pf", progress=progress,
                         ego_poses=recipe_ego_poses(folder, recipe))
    tracks_path, outputs["filtering"] = save_reconstruction(result, ann_path, out)
    outputs["tracks"] = tracks_path
    truth_path = folder / "truth.json"
    errors = (position_errors(result.tracks, load_tracks(truth_path, family="popup.truth"))
              if truth_path.exists() else np.array([]))

    stage("scene")
    scene_path = build_scene_cli(tracks_path, out / "scene.json", camera_height=recipe.camera_height,
                                 ego_poses=folder / recipe.ego_poses if recipe.ego_poses else None,
                                 calib=folder / recipe.calib if recipe.calib else None)
    outputs["scene"] = scene_path

    stage("export")
    export = out / "export"
    for exporter_name, main in export_scene(scene_path, export, exporter_names()):
        outputs[f"export {exporter_name}"] = main

    replay = {}
    for e in exporters_with("replay"):
        stage(f"{e.name} replay")
        replay[e.name] = replay_export(export / e.name)
    scene_contacts = load_scene(scene_path).collisions
    collisions = Collisions(true_collision(folder, recipe), _first(scene_contacts), simulator_collisions(export))

    stage("overlay")
    overlay_cli(tracks_path, out / "overlay", annotations=ann_path, truth=truth_path if truth_path.exists() else None,
                scene=scene_path)
    outputs["overlay"] = out / "overlay" / "contact_sheet.png"
    stage("verify")
    verified, _ = verify_cli(export, out / "verify", annotations=ann_path)
    outputs["verify"] = out / "verify" / "summary.txt"
    return SceneResult(name, outputs, errors, collisions, replay, verified, time.perf_counter() - start,
                       tuple(c.describe() for c in scene_contacts))


def _claim(out: Path) -> None:
    """Remove a previous demo output at ``out``; refuse any other non-empty folder or a file."""
    if not out.exists():
        return
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()
        return
    marker = out / "summary.json"
    doc = read_json(marker) if out.is_dir() and marker.exists() else None
    if not (isinstance(doc, dict) and doc.get("format") == FORMAT):
        raise InputError(out, "", "exists and is not a popup demo output (no summary.json); choose another --out")
    shutil.rmtree(out)


def run_demo(out: str | Path, scenes: list[str] | None = None, progress: bool = True,
             scenes_dir: str | Path | None = None) -> list[str]:
    """Run the demo on ``scenes`` (default: all of :data:`RECIPES`) of ``scenes_dir`` (default: the shipped
    sample scenes) into ``out``; the lines to print."""
    root = Path(scenes_dir) if scenes_dir is not None else shipped_scenes()
    out = Path(out)
    names = list(RECIPES) if scenes is None else [s.strip() for s in scenes if s.strip()]
    unknown = [n for n in names if n not in RECIPES]
    if unknown or not names:
        raise InputError(None, "--scenes", f"unknown scene '{unknown[0] if unknown else ''}' "
                                           f"(expected a comma list of {', '.join(RECIPES)})")
    missing = [n for n in names if not (root / n / "annotations.json").exists()]
    if missing:
        raise InputError(root / missing[0], "annotations.json", "sample scene not found")
    _claim(out)
    start = time.perf_counter()
    try:
        results = [demo_scene(name, out / name, progress, root) for name in names]
        seconds = time.perf_counter() - start
        write_json(out / "summary.json", {"format": FORMAT, "seconds": round(seconds, 2),
                                          "scenes": {r.name: r.to_json() for r in results}})
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    lines = [line for r in results for line in r.summary()]
    return lines + [f"summary: {out / 'summary.json'}", f"demo finished in {seconds:.1f} s"]

"""What joint posterior samples cost (issue 13): sampling, exporting and SUMO replay of every variant.

For both sample scenes, from their ``pf`` tracks (reconstructed once, timed too): the single-scene
pipeline (scene without samples or posterior, export to sumo, openscenario, mujoco and usd, one SUMO
replay) and, for N = 20 and N = 100, the same with N samples (scene with samples, export with
``--samples N``, SUMO replay of the mean and of every variant).  Prints seconds and ratios to the
single-scene pipeline.

    .venv/bin/python bench/bench_samples.py [--n 20,100] [--to sumo,openscenario,mujoco,usd]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from popup.annotations import load_annotations
from popup.demo import RECIPES, recipe_ego_poses
from popup.estimators.reconstruct import reconstruct
from popup.export import export_scene, replay_export
from popup.samples import synthetic_crash
from popup.scene import save_scene
from popup.scene_builder import build_scene
from popup.scene_builder.placement import read_ego_poses

ROOT = Path(__file__).resolve().parents[1] / "scenes"


def scene_options(name: str) -> dict:
    if name == "kitti-0001":
        return {"ego_poses": read_ego_poses(ROOT / name / "oxts.txt", ROOT / name / "calib.txt")}
    return {"camera_height": synthetic_crash.CAMERA_HEIGHT}


def run(tracks, name: str, n: int, to: list[str], tmp: Path) -> dict[str, float]:
    """Seconds of each stage for ``n`` samples (0: the single-scene pipeline, without the posterior)."""
    out = tmp / f"{name}-{n}"
    out.mkdir()
    t = time.perf_counter()
    scene = build_scene(tracks if n else tracks._replace(posterior=None), samples=n, **scene_options(name))
    save_scene(scene, out / "scene.json")
    times = {"scene": time.perf_counter() - t}
    t = time.perf_counter()
    export_scene(out / "scene.json", out / "export", to, samples=n)
    times["export"] = time.perf_counter() - t
    t = time.perf_counter()
    replay_export(out / "export" / "sumo")
    for k in range(n):
        replay_export(out / "export" / f"variant-{k:03d}" / "sumo")
    times["sumo replay"] = time.perf_counter() - t
    times["total"] = sum(times.values())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", default="20,100")
    parser.add_argument("--to", default="sumo,openscenario,mujoco,usd")
    args = parser.parse_args()
    ns = [int(v) for v in args.n.split(",")]
    to = args.to.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("synthetic-crash", "kitti-0001"):
            t = time.perf_counter()
            tracks = reconstruct(load_annotations(ROOT / name / "annotations.json"), "pf", progress=False,
                                 ego_poses=recipe_ego_poses(ROOT / name, RECIPES[name])).tracks
            print(f"{name}: reconstruct (pf, keeping the posterior) {time.perf_counter() - t:.1f} s")
            base = run(tracks, name, 0, to, Path(tmp))
            print("  single scene: " + ", ".join(f"{k} {v:.2f} s" for k, v in base.items()))
            for n in ns:
                got = run(tracks, name, n, to, Path(tmp))
                print(f"  N = {n:3d}: " + ", ".join(f"{k} {v:.2f} s ({v / base[k]:.1f}x)" for k, v in got.items()))


if __name__ == "__main__":
    main()

"""The shared ground's cost and accuracy: pf on KITTI clips re-seen from the study's viewpoints.

    python bench/bench_ground.py [--kitti ../shared/data/kitti_tracking] [--sequences 0000,0011]
        [--viewpoints level,pole-30deg] [--particles 2000] [--seed 0] [--filter-seed S]

For every clip and viewpoint (:data:`popup.study.clips.VIEWPOINTS`) the paper's crowd is simulated with
the study's seed and ``pf`` runs as the study runs it (:func:`popup.study.evaluate.run_condition`), with
the ground estimated and with it switched off (``pf:no-shared-ground``).  Prints per run the seconds,
the estimated pitch and roll [deg], camera height [m] and f [px], and the median position [m] and
orientation [deg] errors against the truth; then per viewpoint the pooled medians over all clips and
their ratio, as the study's viewpoint table has them.  ``--filter-seed`` reruns the filter with other
random numbers on the same crowd (default: ``--seed``), which measures how far the seed alone moves them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from popup.errors import InputError
from popup.study.clips import VIEWPOINTS, load_clip, seen_from, simulate_clip
from popup.study.crowd import CrowdModel
from popup.study.evaluate import _clip_seed, parse_viewpoints, run_condition, viewpoint_name

CONDITIONS = ("pf", "pf:no-shared-ground")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default=str(Path(__file__).resolve().parents[2] / "shared/data/kitti_tracking"))
    parser.add_argument("--sequences", default="0000,0011")
    parser.add_argument("--viewpoints", default=None, help="a comma list of the study's viewpoints (default all)")
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0, help="the study's seed: each clip's crowd")
    parser.add_argument("--filter-seed", type=int, default=None, help="the filter's seed (default --seed)")
    args = parser.parse_args()
    views = [v for v in VIEWPOINTS if v.name in parse_viewpoints(args.viewpoints and args.viewpoints.split(","))]
    filter_seed = args.seed if args.filter_seed is None else args.filter_seed
    pooled: dict[tuple[str, str], list[np.ndarray]] = {}
    print("clip  viewpoint               condition            seconds  pitch  roll  height  f     position  "
          "orientation")
    for seq in args.sequences.split(","):
        base = load_clip(args.kitti, f"{int(seq):04d}")
        if base.truth is None:
            print(f"{base.sequence}: skipped ({base.choice.reason})")
            continue
        for view in views:
            clip = seen_from(base, view)
            sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(args.seed, clip.sequence))
            assert clip.truth is not None
            for cond in CONDITIONS:
                start = time.perf_counter()
                run, cam = run_condition(base.sequence, viewpoint_name(cond, view.name), None, sim.annotations,
                                         clip.truth, args.particles, filter_seed, clip.attitude or (0.0, 0.0))
                seconds = time.perf_counter() - start
                pooled.setdefault((view.name, cond), []).append(np.stack([run.position, run.orientation]))
                print(f"{base.sequence}  {view.name:22s}  {cond:19s}  {seconds:7.1f}  "
                      f"{np.degrees(cam['pitch']):5.1f}  {np.degrees(cam['roll']):4.1f}  {cam['height']:6.2f}  "
                      f"{cam['f']:4.0f}  {np.nanmedian(run.position):8.2f}  "
                      f"{np.degrees(np.nanmedian(run.orientation)):11.1f}", flush=True)
    print(f"\npooled over the clips ({args.particles} particles, crowd seed {args.seed}, filter seed {filter_seed}): "
          "median position [m] / orientation [deg]")
    for view in views:
        rows = {c: np.concatenate(pooled[view.name, c], axis=1) for c in CONDITIONS if (view.name, c) in pooled}
        if len(rows) < len(CONDITIONS):
            continue
        med = {c: (np.nanmedian(r[0]), np.degrees(np.nanmedian(r[1]))) for c, r in rows.items()}
        (p, o), (p0, o0) = med["pf"], med["pf:no-shared-ground"]
        print(f"  {view.name:22s}  pf {p:.2f} / {o:.1f}   no shared ground {p0:.2f} / {o0:.1f}   "
              f"ratio {p / p0:.2f}x / {o / o0:.2f}x")


if __name__ == "__main__":
    try:
        main()
    except InputError as exc:
        raise SystemExit(f"bench_ground: {exc}") from None

"""What a moving camera's known poses are worth to pf: the study's KITTI clips with and without them.

    python bench/bench_ego_poses.py [--kitti ../shared/data/kitti_tracking] [--sequences 0,1,...,20]
        [--particles 10000] [--seed 0]

For every clip the study would choose (its target, its sampled frames) the paper's crowd is simulated
with the study's seed, and ``pf`` reconstructs it three times: as ``popup reconstruct`` does without
poses (the camera frame), with the clip's oxts poses (``--ego-poses``: the world, each target filtered
moving and parked, f from the parked ones' parallax), and with the poses and the target given moving
(``--moving``: the study's targets are moving cars, as an engineer who watched the clip knows).  Prints
per clip the motion model kept and its log odds, f and its std [px], and the median position [m] and
orientation [deg] errors; then, pooled over the clips and per split (tuning 0000-0010, held-out
0011-0020), the median errors and how often x and z fall within 1, 2 and 3 reported std (issue 13's
band: 63-73 / 93-97 at 1 / 2 std).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from popup.annotations import with_motions
from popup.errors import InputError
from popup.estimators.reconstruct import reconstruct
from popup.geometry import orientation_error
from popup.kitti import read_oxts_poses
from popup.study.clips import check_sequence, load_clip, simulate_clip
from popup.study.crowd import CrowdModel
from popup.study.evaluate import HELD_OUT, _clip_seed

CONDITIONS = ("camera frame", "ego poses", "poses, moving")


def run(ann, truth, particles: int, seed: int, poses, moving: bool = False) -> dict:
    """One reconstruction scored against the clip's one target (given ``moving``: ``--moving`` it):
    per-state errors and std ratios."""
    start = time.perf_counter()
    if moving:
        ann = with_motions(ann, [t.id for t in ann.targets])
    tracks = reconstruct(ann, "pf", particles=particles, seed=seed, progress=False, ego_poses=poses).tracks
    est, true = tracks.tracks[0], truth.tracks[0]
    ok = est.has_pose
    err = np.column_stack([est.states[:, 0] - true.states[:, 0], est.states[:, 2] - true.states[:, 2]])[ok]
    post = tracks.posterior
    return {"seconds": time.perf_counter() - start,
            "position": np.linalg.norm(est.states[ok, :3] - true.states[ok, :3], axis=1),
            "orientation": np.degrees(orientation_error(true.states[ok, 3], est.states[ok, 3])),
            "ratio": np.abs(err) / est.std[ok][:, [0, 2]],
            "f": tracks.camera.f, "f_std": post.f_std if post is not None else np.nan,
            "motion": est.posterior.motion if est.posterior is not None else "-",
            "odds": est.posterior.parked_log_odds if est.posterior is not None else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default=str(Path(__file__).resolve().parents[2] / "shared/data/kitti_tracking"))
    parser.add_argument("--sequences", default=",".join(str(s) for s in range(21)))
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pooled: dict[tuple[str, bool], list[dict]] = {}
    print("clip  condition     seconds  motion  parked odds  f +- std [px]  position [m]  orientation [deg]")
    for seq in args.sequences.split(","):
        clip = load_clip(args.kitti, f"{int(seq):04d}")
        if clip.truth is None:
            print(f"{clip.sequence}: skipped ({clip.choice.reason})")
            continue
        _, paths = check_sequence(args.kitti, clip.sequence)
        sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(args.seed, clip.sequence))
        for cond in CONDITIONS:
            poses = read_oxts_poses(paths.oxts, paths.calib) if cond != "camera frame" else None
            r = run(sim.annotations, clip.truth, args.particles, args.seed, poses, cond == "poses, moving")
            pooled.setdefault((cond, clip.sequence in HELD_OUT), []).append(r)
            odds = "" if r["odds"] is None else f"{r['odds']:+.0f}"
            print(f"{clip.sequence}  {cond:12s}  {r['seconds']:7.1f}  {r['motion']:6s}  {odds:>11s}  "
                  f"{r['f']:5.0f} +- {r['f_std']:4.0f}  {np.median(r['position']):12.2f}  "
                  f"{np.median(r['orientation']):17.1f}", flush=True)
    print(f"\npooled ({args.particles} particles, seed {args.seed}): median position [m] / orientation [deg]; "
          "x and z within 1 / 2 / 3 std [%]")
    for split, held in (("tuning", False), ("held-out", True), ("all", None)):
        for cond in CONDITIONS:
            runs = [r for (c, h), rs in pooled.items() if c == cond and (held is None or h == held) for r in rs]
            if not runs:
                continue
            pos = np.concatenate([r["position"] for r in runs])
            ori = np.concatenate([r["orientation"] for r in runs])
            ratio = np.concatenate([r["ratio"] for r in runs])
            cover = " / ".join(f"{100 * np.mean(ratio[:, 0] <= k):.0f}" for k in (1, 2, 3))
            cover_z = " / ".join(f"{100 * np.mean(ratio[:, 1] <= k):.0f}" for k in (1, 2, 3))
            print(f"  {split:8s}  {cond:12s}  {len(runs):2d} clips  {np.median(pos):.2f} m / {np.median(ori):.1f} deg  "
                  f"x {cover}  z {cover_z}")


if __name__ == "__main__":
    try:
        main()
    except InputError as exc:
        raise SystemExit(f"bench_ego_poses: {exc}") from None

"""The shared ground's cost and accuracy: pf on KITTI clips re-seen from each study viewpoint.

    python bench/bench_ground.py [--kitti ../shared/data/kitti_tracking] [--sequences 0000,0011]
                                 [--particles 2000] [--seed 0]

For every clip and viewpoint (:data:`popup.study.clips.VIEWPOINTS`: KITTI's level camera, a camera
raised to 6 m and pitched 15 and 30 degrees) the paper's crowd is simulated and
:func:`popup.estimators.pf.estimate_video` runs with the ground estimated and with it switched off.
Prints the seconds of each, the estimated pitch, roll [deg], camera height [m] and f [px], and the
median position [m] and orientation [deg] errors against the truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from popup.estimators.engine import kernels  # noqa: E402
from popup.estimators.observations import frame_lines  # noqa: E402
from popup.estimators.pf import PFConfig, estimate_video  # noqa: E402
from popup.filtering import filter_outliers  # noqa: E402
from popup.geometry import orientation_error  # noqa: E402
from popup.study.clips import VIEWPOINTS, load_clip, seen_from, simulate_clip  # noqa: E402
from popup.study.crowd import CrowdModel  # noqa: E402
from popup.study.evaluate import _clip_seed  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default=str(Path(__file__).resolve().parents[2] / "shared/data/kitti_tracking"))
    parser.add_argument("--sequences", default="0000,0011")
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    k = kernels()
    print("clip  viewpoint   ground   seconds  pitch  roll  height  f     position  orientation")
    for seq in args.sequences.split(","):
        base = load_clip(args.kitti, seq)
        for view in VIEWPOINTS:
            clip = seen_from(base, view)
            sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(args.seed, clip.sequence))
            clean, _ = filter_outliers(sim.annotations)
            obs = [(frame_lines(clean, t.id), t.dimensions) for t in clean.targets]
            truth = clip.truth.tracks[0]
            for shared in (True, False):
                cfg = PFConfig(particles=args.particles, shared_ground=shared)
                start = time.perf_counter()
                video = estimate_video(obs, None, clean.camera.cx, clean.camera.cy, cfg, args.seed, k)
                seconds = time.perf_counter() - start
                est, cam = video.targets[0], video.camera
                pos = np.median(np.linalg.norm(est.states[:, :3] - truth.states[:, :3], axis=1))
                ori = np.degrees(np.median(orientation_error(truth.states[:, 3], est.states[:, 3])))
                print(f"{seq}  {view.name:10s}  {'shared' if shared else 'off   '}  {seconds:7.1f}  "
                      f"{np.degrees(cam.attitude[0]):5.1f}  {np.degrees(cam.attitude[1]):4.1f}  "
                      f"{cam.ground.height if cam.ground else float('nan'):6.2f}  "
                      f"{cam.f:4.0f}  {pos:8.2f}  {ori:11.1f}", flush=True)


if __name__ == "__main__":
    main()

"""How well the pf posterior's spread covers the truth (issue 13): 1/2/3-sigma coverage on KITTI clips.

For each sequence: the study's clip and simulated crowd (``popup.study.clips``, read-only use, seed 0),
``popup reconstruct``'s pf (which keeps the posterior), then at every annotated frame with a pose the
error against the truth in units of the reported std, for x, z [m], yaw (mod pi) and the shared f; and the
same coverage from 200 joint samples' central intervals (:func:`popup.estimators.posterior.joint_samples`),
which must agree with the std's since the samples have the smoother's marginals.  Prints a table.
Then the contact probabilities of the two sample scenes' vehicle pairs against their truth (the
synthetic crash: contact; kitti-0001's parked cars: none), with their Brier score.

    .venv/bin/python bench/bench_calibration.py [--kitti ../shared/data/kitti_tracking] [--sequences 0000,0002]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from popup.errors import InputError
from popup.estimators.posterior import joint_samples
from popup.estimators.reconstruct import reconstruct
from popup.study.clips import load_clip, simulate_clip
from popup.study.crowd import CrowdModel

SIGMAS = (1, 2, 3)
GAUSSIAN = (68.3, 95.4, 99.7)


def clip_errors(kitti: Path, sequence: str) -> dict[str, np.ndarray]:
    """Per quantity, ``(states, 2)``: |error| / std and the |error|'s rank among 200 samples' |deviations|."""
    clip = load_clip(kitti, sequence)
    sim = simulate_clip(clip, CrowdModel.paper(), seed=0)
    tracks = reconstruct(sim.annotations, "pf", progress=False).tracks
    truth = clip.truth.by_target()
    js = joint_samples(tracks, 200, seed=0)
    out: dict[str, list] = {"x": [], "z": [], "yaw": [], "f": []}
    for t in tracks.tracks:
        g = truth[t.target]
        for i, frame in enumerate(t.frames):
            if not t.has_pose[i] or frame not in g.frames:
                continue
            want = g.states[list(g.frames).index(frame)]
            samples = js.states[t.target][:, i]
            for name, j in (("x", 0), ("z", 2), ("yaw", 3)):
                err = t.states[i, j] - want[j]
                dev = samples[:, j] - t.states[i, j]
                if name == "yaw":
                    err = np.angle(np.exp(2j * err)) / 2
                    dev = np.angle(np.exp(2j * dev)) / 2
                # The quantile of |error| among the samples' |deviations| gives the sample interval's coverage.
                out[name].append((abs(err) / t.std[i, j], float(np.mean(np.abs(dev) < abs(err)))))
    f_true = clip.truth.camera.f
    out["f"].append((abs(tracks.camera.f - f_true) / tracks.posterior.f_std if tracks.posterior.f_std > 0 else np.inf,
                     float(np.mean(np.abs(js.f - tracks.camera.f) < abs(tracks.camera.f - f_true)))))
    return {k: np.array(v) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
                        / "kitti_tracking")
    parser.add_argument("--sequences", default="0000,0002,0003,0004,0005,0006,0007,0008,0009,0010,0011,0012")
    args = parser.parse_args()
    everything: dict[str, list] = {"x": [], "z": [], "yaw": [], "f": []}
    for seq in args.sequences.split(","):
        try:
            errs = clip_errors(args.kitti, seq)
        except InputError as exc:  # a clip the study has no target in
            print(f"{seq}: skipped ({exc.message})")
            continue
        for k, v in errs.items():
            everything[k].append(v)
        print(f"{seq}: " + ", ".join(f"{k} {len(v)} states, within 2 std {100 * np.mean(v[:, 0] <= 2):.0f}%"
                                     for k, v in errs.items()))
    print(f"\ncoverage [%] of the reported 1/2/3-sigma (a calibrated Gaussian: {GAUSSIAN}); in brackets the "
          "same central intervals of 200 joint samples")
    for k, parts in everything.items():
        v = np.concatenate(parts)
        by_std = [100 * np.mean(v[:, 0] <= s) for s in SIGMAS]
        by_samples = [100 * np.mean(v[:, 1] <= g / 100) for g in GAUSSIAN]
        print(f"  {k:4s} n={len(v):4d}: " + " / ".join(f"{a:.1f} ({b:.1f})" for a, b in zip(by_std, by_samples)))
    contact_calibration()


def contact_calibration() -> None:
    """Each vehicle pair's contact probability in the sample scenes against whether the truth touches."""
    from popup.annotations import load_annotations
    from popup.samples import synthetic_crash
    from popup.scene_builder import build_scene
    from popup.scene_builder.placement import read_ego_poses
    from popup.tracks import load_tracks

    scenes = Path(__file__).resolve().parents[1] / "scenes"
    cases = {"synthetic-crash": {"camera_height": synthetic_crash.CAMERA_HEIGHT},
             "kitti-0001": {"ego_poses": read_ego_poses(scenes / "kitti-0001" / "oxts.txt",
                                                        scenes / "kitti-0001" / "calib.txt")}}
    scores = []
    print("\ncontact probability of each vehicle pair against the truth")
    for name, opts in cases.items():
        tracks = reconstruct(load_annotations(scenes / name / "annotations.json"), "pf", progress=False).tracks
        truth = load_tracks(scenes / name / "truth.json", family="popup.truth")
        est = {c.actors: c for c in build_scene(tracks, **opts).collisions}
        true = {c.actors for c in build_scene(truth, **opts).collisions}
        ids = sorted(t.target for t in tracks.tracks)
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                c = est.get((a, b))
                p = c.probability if c is not None and c.probability is not None else 0.0
                hit = (a, b) in true
                scores.append((p - hit) ** 2)
                print(f"  {name} {a}/{b}: p = {p:.2f}, truth {'contact' if hit else 'none'}")
    print(f"  Brier score over {len(scores)} pairs: {np.mean(scores):.3f} (always 0.5: 0.25)")


if __name__ == "__main__":
    main()

"""How well the pf posterior's spread covers the truth (issue 13): 1/2/3-sigma coverage on KITTI clips.

For each sequence: the study's clip and simulated crowd (``popup.study.clips``, the study's seed per clip),
``pf`` as ``popup reconstruct`` runs it (the outlier filter, then
:func:`popup.estimators.pf.estimate_video`, the shared focal length), then at every sampled frame the error
against the truth in units of the reported std, for x, z [m], yaw (mod pi), the shared f and the estimated
pitch and camera height (a camera whose attitude is searched; KITTI's own camera's height against its
nominal mounting, 1.65 m up); and the same
coverage from the central intervals of 200 joint samples (:func:`popup.estimators.posterior.joint_samples`,
as ``popup scene --samples`` draws them), which must
agree with the std's since the samples have the smoother's marginals.  Prints a table per split (the
study's tuning clips 0000-0010 and held-out clips 0011-0020) and pf's median position error [m].
``--ground known`` gives the filter the camera's true attitude (no ground search: quicker, and what is
measured is the same posterior spread); ``--ground estimate`` runs the study's ground search too.
``--viewpoint`` re-sees the vehicles from one of the study's cameras (``popup.study.clips.VIEWPOINTS``) or
from KITTI's place with another focal length (``FOCAL_VIEWPOINTS``: is the spread calibrated away from
the centre of f's prior?).
``--contacts`` adds the contact probabilities of the two sample scenes' vehicle pairs against their truth
(the synthetic crash: contact; kitti-0001's parked cars: none), with their Brier score.

    .venv/bin/python bench/bench_calibration.py [--kitti ../shared/data/kitti_tracking] [--sequences 0000,0002]
        [--particles 20000] [--ground known|estimate] [--seed 0] [--option line_correlation=0] [--contacts]
        [--viewpoint level|wide-560px|tele-930px|1080p|static-level|pole-15deg|...] [--option f_bounds=500,1000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from popup.annotations import with_camera
from popup.errors import InputError
from popup.estimators.pf import PFConfig
from popup.estimators.posterior import joint_samples
from popup.estimators.reconstruct import reconstruct
from popup.study.clips import (
    KITTI_CAMERA_HEIGHT,
    LEVEL,
    VIEWPOINTS,
    Viewpoint,
    load_clip,
    seen_from,
    simulate_clip,
)
from popup.study.crowd import CrowdModel
from popup.study.evaluate import HELD_OUT, TUNING, _clip_seed

SIGMAS = (1, 2, 3)
GAUSSIAN = (68.3, 95.4, 99.7)
QUANTITIES = ("x", "z", "yaw", "f", "pitch", "height")


def clip_errors(kitti: Path, sequence: str, config: PFConfig, particles: int, known_ground: bool,
                seed: int = 0, view: Viewpoint = LEVEL) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Per quantity, ``(states, 2)``: |error| / std and the |error|'s rank among 200 samples' |deviations|;
    and the clip's point errors (median position error [m], f error [px]) and f's std [px].

    ``pf`` runs as ``popup reconstruct`` does (the study's seed) and the samples are the ones ``popup
    scene --samples`` draws (:func:`popup.estimators.posterior.joint_samples`)."""
    clip = seen_from(load_clip(kitti, sequence), view)
    sim = simulate_clip(clip, CrowdModel.paper(), _clip_seed(seed, clip.sequence))
    assert clip.truth is not None  # simulate_clip refuses a clip without a target
    pitch, roll = clip.attitude or (0.0, 0.0)
    ann = with_camera(sim.annotations, pitch=pitch, roll=roll) if known_ground else sim.annotations
    tracks = reconstruct(ann, "pf", particles=particles, seed=seed, progress=False, options=config).tracks
    est, truth = tracks.tracks[0], clip.truth.tracks[0]
    assert tracks.posterior is not None
    f, f_true = tracks.camera.f, clip.truth.camera.f
    f_std = tracks.posterior.f_std if np.isfinite(tracks.posterior.f_std) else 0.0
    samples = joint_samples(tracks, 200, seed)
    pos, f_k = samples.states[est.target], samples.f
    out: dict[str, list] = {k: [] for k in QUANTITIES}
    for i in np.flatnonzero(est.ok):
        for name, j in (("x", 0), ("z", 2), ("yaw", 3)):
            err = est.states[i, j] - truth.states[i, j]
            if name == "yaw":
                err = np.angle(np.exp(2j * err)) / 2
                rank = np.nan  # the samples' yaw is axial about the smoothed one: not compared here
            else:
                rank = float(np.mean(np.abs(pos[:, i, j] - est.states[i, j]) < abs(err)))
            out[name].append((abs(err) / est.std[i, j], rank))
    f_err = abs(f - f_true)
    if f_std > 0 or f_err > 0:  # not a given f
        out["f"].append((f_err / f_std if f_std > 0 else np.inf, float(np.mean(np.abs(f_k - f) < f_err))))
    g = tracks.ground
    if g is not None and g.attitude != "given":  # one pitch per clip, no samples
        if clip.attitude is not None:
            out["pitch"].append((abs(g.pitch - pitch) / g.pitch_std if g.pitch_std > 0 else np.inf, np.nan))
        # KITTI's own camera against its nominal mounting, 1.65 m over the road near the car: the road
        # under the vehicles farther ahead may slope, so that truth is approximate.
        h_true = view.height if view.height is not None else KITTI_CAMERA_HEIGHT
        out["height"].append((abs(g.height - h_true) / g.height_std if g.height_std > 0 else np.inf, np.nan))
    position = np.linalg.norm(est.states[est.ok, :3] - truth.states[est.ok, :3], axis=1)
    heading = np.degrees(np.abs(np.angle(np.exp(1j * (est.states[est.ok, 3] - truth.states[est.ok, 3])))))
    point = {"position_median_m": float(np.median(position)), "f_error_px": float(f_err), "f_std_px": float(f_std),
             "f_px": float(f), "position_m": position, "heading_deg": heading,
             "turn_deg_s": turn_rate_deg_s(truth.states[:, 3], truth.times),
             "pitch": "" if g is None else f", pitch {np.degrees(g.pitch):.1f} +- {np.degrees(g.pitch_std):.1f} deg, "
                                           f"height {g.height:.2f} +- {g.height_std:.2f} m"}
    return {k: np.array(v).reshape(-1, 2) for k, v in out.items()}, point


TURNING_DEG_S = 5.0
"""A target turning faster than this [deg/s] between two sampled frames counts as a turner."""


def turn_rate_deg_s(yaw: np.ndarray, times: np.ndarray) -> float:
    """The fastest turn between consecutive truth states, in the camera frame (axial yaw [rad], times [s])."""
    step = np.abs(np.angle(np.exp(2j * np.diff(yaw))) / 2)
    return float(np.degrees(np.max(step / np.maximum(np.diff(times), 1e-3)))) if len(step) else 0.0


def coverage_rows(parts: dict[str, list[np.ndarray]]) -> dict[str, dict[str, float]]:
    """Per quantity: states and the percentage within 1, 2, 3 std (and the samples' central intervals)."""
    rows = {}
    for k, chunks in parts.items():
        v = np.concatenate(chunks) if chunks else np.zeros((0, 2))
        if not len(v):
            continue
        rows[k] = {"n": len(v), **{f"std{s}": float(100 * np.mean(v[:, 0] <= s)) for s in SIGMAS},
                   **{f"samples{s}": float(100 * np.nanmean(v[:, 1] <= g / 100)) if np.isfinite(v[:, 1]).any()
                      else float("nan") for s, g in zip(SIGMAS, GAUSSIAN)}}
    return rows


def _option(text: str) -> tuple[str, object]:
    name, _, value = text.partition("=")
    default = getattr(PFConfig(), name)
    if "," in value or default is None:  # a range, e.g. f_bounds=500,1000
        return name, tuple(float(v) for v in value.split(","))
    return name, type(default)(value) if not isinstance(default, bool) else value.lower() in ("1", "true")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
                        / "kitti_tracking")
    parser.add_argument("--sequences", default=",".join(TUNING + HELD_OUT))
    parser.add_argument("--particles", type=int, default=PFConfig().particles)
    parser.add_argument("--ground", choices=("known", "estimate"), default="known")
    parser.add_argument("--option", action="append", default=[], help="a PFConfig field=value (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="the study's seed: each clip's crowd and the filter")
    parser.add_argument("--contacts", action="store_true")
    # The static poles' reference: a camera at KITTI's height, level, standing where the poles stand.
    still = (Viewpoint("static-level", KITTI_CAMERA_HEIGHT, static=True),
             Viewpoint("static-level-calibrated", KITTI_CAMERA_HEIGHT, f_known=True, static=True))
    views = {v.name: v for v in VIEWPOINTS + still}
    parser.add_argument("--viewpoint", choices=sorted(views), default=LEVEL.name,
                        help="the camera the clips' vehicles are re-seen from (popup.study.clips)")
    args = parser.parse_args()
    config = PFConfig()._replace(**dict(_option(o) for o in args.option))
    per_split: dict[str, dict[str, list]] = {s: {k: [] for k in QUANTITIES} for s in ("tuning", "held-out")}
    points: dict[str, list] = {"tuning": [], "held-out": []}
    for seq in args.sequences.split(","):
        seq = f"{int(seq):04d}"
        start = time.perf_counter()
        try:
            errs, point = clip_errors(args.kitti, seq, config, args.particles, args.ground == "known", args.seed,
                                      views[args.viewpoint])
        except InputError as exc:  # a clip the study has no target in
            print(f"{seq}: skipped ({exc.message})")
            continue
        split = "tuning" if seq in TUNING else "held-out"
        for k, v in errs.items():
            per_split[split][k].append(v)
        points[split].append(point)
        print(f"{seq} ({split}, {time.perf_counter() - start:.0f} s): position median "
              f"{point['position_median_m']:.2f} m, "
              f"f {point['f_px']:.0f} +- {point['f_std_px']:.1f} px (error {point['f_error_px']:.0f}){point['pitch']}; "
              + ", ".join(f"{k} within 1/2 std {100 * np.mean(v[:, 0] <= 1):.0f}/{100 * np.mean(v[:, 0] <= 2):.0f}%"
                          for k, v in errs.items() if k not in ("f", "pitch", "height")), flush=True)
    print(f"\n{args.particles} particles, viewpoint {args.viewpoint}, ground {args.ground}, seed {args.seed}, "
          f"options {args.option or 'default'}")
    print(f"coverage [%] of the reported 1/2/3-sigma (a calibrated Gaussian: {GAUSSIAN}); in brackets the "
          "same central intervals of 200 joint samples")
    for split, parts in per_split.items():
        if not points[split]:
            continue
        pos = [p["position_median_m"] for p in points[split]]
        print(f" {split}: {len(points[split])} clips, median of the clips' median position errors "
              f"{np.median(pos):.2f} m (mean {np.mean(pos):.2f}), median f error "
              f"{np.median([p['f_error_px'] for p in points[split]]):.0f} px, median f std "
              f"{np.median([p['f_std_px'] for p in points[split]]):.1f} px; pooled over the states: median "
              f"position error {np.median(np.concatenate([p['position_m'] for p in points[split]])):.2f} m, "
              f"heading error {np.median(np.concatenate([p['heading_deg'] for p in points[split]])):.1f} deg")
        for k, row in coverage_rows(parts).items():
            print(f"  {k:4s} n={row['n']:4d}: " + " / ".join(f"{row[f'std{s}']:.1f} ({row[f'samples{s}']:.1f})"
                                                            for s in SIGMAS))
        for turning in (True, False):
            yaw = [v for v, p in zip(parts["yaw"], points[split]) if (p["turn_deg_s"] > TURNING_DEG_S) == turning]
            if yaw:
                v = np.concatenate(yaw)[:, 0]
                print(f"  yaw of the {len(yaw)} clips {'faster' if turning else 'no faster'} than {TURNING_DEG_S:.0f} "
                      f"deg/s: n={len(v)}: " + " / ".join(f"{100 * np.mean(v <= s):.1f}" for s in SIGMAS))
    if args.contacts:
        contact_calibration()


def contact_calibration() -> None:
    """Each vehicle pair's contact probability in the sample scenes against whether the truth touches."""
    from popup.annotations import load_annotations
    from popup.estimators.reconstruct import reconstruct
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
        # As the demo: a moving camera's poses go to reconstruct too.
        tracks = reconstruct(load_annotations(scenes / name / "annotations.json"), "pf", progress=False,
                             ego_poses=opts.get("ego_poses")).tracks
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

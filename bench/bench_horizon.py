"""How far a pole camera's lines tell its focal length from its pitch: evidence along the horizon row.

    python bench/bench_horizon.py [--kitti ../shared/data/kitti_tracking] [--sequences 0005,0010,0018]
        [--viewpoint pole-30deg] [--results docs/evaluation/results.json] [--particles 5000]

A camera pitched down by ``p`` with focal length ``f`` has its horizon ``f tan(p)`` above the principal
point.  For every clip the paper's crowd is simulated on the viewpoint with the study's seed, and the
ground search's filters (:func:`popup.estimators.pf.attitude_log_evidence_terms`, f and pitch given,
roll 0) score points along that row through the truth, ``p + (-8, -4, 0, 4, 8)`` deg with the ``f`` that
keeps the row, and the study's own answer for the clip (``--results``, the ``pf@VIEWPOINT`` run's
camera).  Prints each score minus the truth's [nats], with independent lines and with the filter's
correlated lines (``PFConfig.line_correlation``), averaged over two fresh sets of random numbers, and how
far those two differ: a difference within that noise is one the lines do not make.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from popup.annotations import undistorted
from popup.estimators.engine import kernels
from popup.estimators.observations import frame_lines
from popup.estimators.pf import PFConfig, attitude_log_evidence_terms, robust_log_evidence
from popup.estimators.reconstruct import method_config, with_focal_bounds
from popup.filtering import filter_outliers
from popup.study.clips import VIEWPOINTS, load_clip, seen_from, simulate_clip
from popup.study.crowd import CrowdModel
from popup.study.evaluate import _clip_seed

OFFSETS_DEG = (-8.0, -4.0, 0.0, 4.0, 8.0)


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=root.parent / "shared" / "data" / "kitti_tracking")
    parser.add_argument("--sequences", default="0005,0010,0018")
    parser.add_argument("--viewpoint", default="pole-30deg", choices=[v.name for v in VIEWPOINTS if v.pitch])
    parser.add_argument("--results", type=Path, default=root / "docs" / "evaluation" / "results.json")
    parser.add_argument("--particles", type=int, default=5000)
    args = parser.parse_args()
    view = {v.name: v for v in VIEWPOINTS}[args.viewpoint]
    runs = json.loads(args.results.read_text())["runs"]
    answers = {r["sequence"]: (r["camera"]["pitch"], r["camera"]["f"]) for r in runs
               if r["condition"] == f"pf@{args.viewpoint}" and r["self_filter"] is None}
    k = kernels("auto")
    print(f"{args.viewpoint}, {args.particles} particles; score - truth's [nats], independent / correlated lines")
    for seq in (f"{int(s):04d}" for s in args.sequences.split(",")):
        clip = seen_from(load_clip(args.kitti, seq), view)
        ann = undistorted(simulate_clip(clip, CrowdModel.paper(), _clip_seed(0, seq)).annotations)
        clean, _ = filter_outliers(ann)
        obs = [(frame_lines(clean, t.id), t.dimensions) for t in ann.targets]
        cfg = with_focal_bounds(method_config("pf", PFConfig(), particles=args.particles), ann.video.image_size[0])
        cfg = cfg._replace(ground_particles=args.particles)
        f_true, p_true = clip.truth.camera.f, clip.attitude[0]
        points = [(p_true + np.radians(d), f_true * np.tan(p_true) / np.tan(p_true + np.radians(d)))
                  for d in OFFSETS_DEG]
        if seq in answers:
            points.append(answers[seq])
        rows = []
        for rho in (0.0, cfg.line_correlation):
            c = cfg._replace(line_correlation=rho)
            scores = [robust_log_evidence(np.array([attitude_log_evidence_terms(
                obs, p, 0.0, f, ann.camera.cx, ann.camera.cy, c, 0, k, stream=s) for p, f in points]), c.frame_cap)
                for s in (1, 2)]
            mean = np.mean(scores, axis=0)
            rows.append((mean - mean[OFFSETS_DEG.index(0.0)], np.abs(scores[0] - scores[1]).max()))
        labels = [f"{d:+.0f} deg ({f:.0f} px)" for d, (_, f) in zip(OFFSETS_DEG, points)]
        if seq in answers:
            labels.append(f"answer {np.degrees(points[-1][0]):.1f} deg ({points[-1][1]:.0f} px)")
        print(f"{seq}: truth {np.degrees(p_true):.0f} deg, {f_true:.0f} px")
        for label, a, b in zip(labels, rows[0][0], rows[1][0]):
            print(f"  {label:28s} {a:8.1f} / {b:6.1f}")
        print(f"  two random streams differ by up to {rows[0][1]:.1f} / {rows[1][1]:.1f}")


if __name__ == "__main__":
    main()

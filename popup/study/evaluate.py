"""The paper's KITTI study, reproduced and extended: ``popup evaluate``.

For every selected clip (:func:`popup.crowd.select_target`) the crowd is
simulated (:mod:`popup.crowd`, seeded per clip), every condition reconstructs
the target from the annotations alone, and each estimate is compared with
KITTI's ground truth at every sampled frame:

* position error: Euclidean distance of the bottom centres [m] (DistanceDiff);
* orientation error modulo pi, in [0, pi/2] [rad], with the paper's
  AngularDiff ``|(theta_g - theta_e) mod pi/2|`` beside it;
* focal-length error ``|f_est - f_true|`` [px] (one value per clip);
* coverage: frames with an ``ok`` estimate / frames asked.

Statistics are given with and without the paper's 1.5 x IQR outlier drop,
with Wilcoxon rank-sum p-values (:func:`scipy.stats.ranksums`) and the
relative error reduction against the baseline, for the tuning clips
0000-0010, the held-out clips 0011-0020 and all clips.  The
missing-annotation study repeats the headline conditions with 10, 30 and
50% of entries self-filtered.  The viewpoint study re-sees every clip's
vehicles from a camera on a pole (:data:`popup.study.clips.VIEWPOINTS`: raised
to 6 m, pitched down 15 and 30 degrees) and compares ``pf`` there, with the
shared ground estimated, switched off, and given, against KITTI's own level
camera.  :func:`evaluate` is the entry point.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from ..annotations import Annotations, undistorted
from ..errors import InputError
from ..estimators.engine import kernels
from ..estimators.observations import frame_lines
from ..estimators.pf import PFConfig, VideoEstimate, estimate_video
from ..estimators.reconstruct import ESTIMATORS, method_config, reconstruct, with_focal_bounds
from ..files import output_folder, write_json, write_text
from ..filtering import filter_outliers
from ..geometry import orientation_error, paper_angular_diff, wrap_angle
from ..tracks import Tracks
from .clips import LEVEL, PRIOR_SPREAD, VIEWPOINTS, KittiClip, Viewpoint, load_clip, seen_from, simulate_clip
from .crowd import CrowdModel
from .stats import (
    CALIBRATED,
    DISTANCE_BINS_M,
    GAUSSIAN_COVERAGE,
    SIGMAS,
    Run,
    compare,
    coverage,
    crowd_statistics,
    distance_matched_median,
    pooled,
    statistics_table,
    summarise,
)

TUNING = tuple(f"{s:04d}" for s in range(0, 11))
HELD_OUT = tuple(f"{s:04d}" for s in range(11, 21))
SPLITS = {"tuning (0000-0010)": TUNING, "held-out (0011-0020)": HELD_OUT, "all": TUNING + HELD_OUT}

ABLATIONS: dict[str, dict[str, Any]] = {
    "pf:no-shared-focal": {"shared_focal": False},
    "pf:no-cv-motion": {"motion": "random-walk"},
    "pf:no-smoother": {"smoother": False},
    "pf:no-robust": {"robust": False},
    "pf:no-yaw-from-motion": {"yaw_from_motion": False},
    "pf:no-visibility": {"visibility": False},
    "pf:no-shared-ground": {"shared_ground": False},
}
"""Each ablation switches off one of ``pf``'s improvements (:class:`popup.pf.PFConfig`)."""
KNOWN_GROUND = "pf:known-ground"
"""``pf`` given the camera's true pitch and roll over the ground (and no height)."""
CONDITIONS = ("baseline", "paper-pf:w1", "paper-pf:w3", "paper-pf:w5", "paper-pf:w10", "pf", *ABLATIONS, KNOWN_GROUND)
VIEWPOINT_CONDITIONS = ("pf", "pf:no-shared-ground", KNOWN_GROUND)
QUICK_VIEWPOINT_CONDITIONS = ("pf", "pf:no-shared-ground")
"""Run on every viewpoint; a pitched viewpoint's runs are named ``condition@viewpoint``."""
QUICK_CONDITIONS = ("baseline", "paper-pf:w1", "paper-pf:w3", "pf")
MISSING_LEVELS = (0.1, 0.3, 0.5)
MISSING_CONDITIONS = ("baseline", "paper-pf:w3", "pf")
FULL_PARTICLES, QUICK_PARTICLES = 50_000, 2_000
QUICK_CLIPS = 2
COMPARISONS = (("paper-pf:w1", "baseline"), ("paper-pf:w3", "paper-pf:w1"), ("paper-pf:w3", "baseline"),
               ("pf", "baseline"), ("pf", "paper-pf:w3"))
"""The paper's Evaluations 1-3, then ours."""


def parse_conditions(names: list[str] | None, quick: bool) -> tuple[str, ...]:
    """Validate ``--conditions``; default all (``--quick``: the paper's headline ones and ``pf``)."""
    return _chosen(names, CONDITIONS, QUICK_CONDITIONS if quick else CONDITIONS, "--conditions", "condition")


def _chosen(names: list[str] | None, known: tuple[str, ...], default: tuple[str, ...], option: str,
            what: str) -> tuple[str, ...]:
    """A comma-list option's names (each one of ``known``, first mention kept), ``default`` when not given."""
    if names is None:
        return default
    names = [n.strip() for n in names if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise InputError(None, option, f"unknown {what} '{unknown[0] if unknown else ''}' "
                                       f"(expected a comma list of {', '.join(known)})")
    return tuple(dict.fromkeys(names))


def _method(condition: str) -> tuple[str, int, PFConfig | None]:
    condition = condition.split("@")[0]
    if condition == KNOWN_GROUND:
        return "pf", 3, PFConfig()
    if condition.startswith("paper-pf:w"):
        return "paper-pf", int(condition.removeprefix("paper-pf:w")), None
    if condition in ABLATIONS:
        return "pf", 3, PFConfig()._replace(**ABLATIONS[condition])
    return condition, 3, None


def _clip_seed(seed: int, sequence: str) -> int:
    return int(np.random.SeedSequence([seed, int(sequence)]).generate_state(1)[0])


def _pf_video(annotations: Annotations, config: PFConfig, particles: int, seed: int,
              attitude: tuple[float, float] | None) -> VideoEstimate:
    """``pf`` as :func:`popup.estimators.reconstruct.reconstruct` runs it (outlier filter, then every target
    with the shared camera), with the camera's attitude given when ``attitude`` is."""
    cfg = with_focal_bounds(method_config("pf", config, particles=particles), annotations.video.image_size[0])
    annotations = undistorted(annotations)  # a lens viewpoint's lines, as reconstruct undistorts them
    clean, _ = filter_outliers(annotations)
    obs = [(frame_lines(clean, t.id), t.dimensions) for t in annotations.targets]
    pitch, roll = attitude if attitude is not None else (None, None)
    return estimate_video(obs, annotations.camera.f, annotations.camera.cx, annotations.camera.cy, cfg, seed,
                          kernels("auto"), pitch=pitch, roll=roll)


def run_condition(sequence: str, condition: str, self_filter: float | None, annotations: Annotations,
                  truth_tracks: Tracks, particles: int, seed: int,
                  attitude: tuple[float, float] | None = None) -> tuple[Run, dict[str, float]]:
    """Reconstruct one clip's simulated crowd work with one condition and score it against the truth.

    ``pf`` conditions run :func:`popup.estimators.pf.estimate_video` (the shared ground and focal length);
    ``attitude`` is the camera's true ``(pitch, roll)`` [rad], given to ``pf:known-ground``.  Returns the
    run and the camera it estimated (f [px], pitch and roll [rad], height [m], NaN where not estimated).
    """
    method, window, options = _method(condition)
    start = time.perf_counter()
    truth = truth_tracks.tracks[0]
    camera = {"f": float("nan"), "pitch": float("nan"), "roll": float("nan"), "height": float("nan")}
    if method == "pf":
        known = (attitude or (0.0, 0.0)) if condition.split("@")[0] == KNOWN_GROUND else None
        video = _pf_video(annotations, options or PFConfig(), particles, seed, known)
        est_t = video.targets[0]
        cam = video.camera
        ok, states, std = est_t.ok, est_t.states, est_t.std
        f_est = cam.f if cam.f is not None else (float(np.median(states[ok, 4])) if ok.any() else None)
        f_std = cam.f_std if cam.f is not None else float("nan")
        pitch, roll = cam.attitude
        camera = {"f": float(cam.f if cam.f is not None else np.nan), "pitch": pitch, "roll": roll,
                  "height": cam.ground.height if cam.ground is not None else float("nan")}
    else:
        # The baseline has no particles (reconstruct refuses them).
        n = particles if "particles" in getattr(ESTIMATORS[method].config, "_fields", ()) else None
        rec = reconstruct(annotations, method, window=window, particles=n, seed=seed, progress=False,
                          options=options)
        est = rec.tracks.tracks[0]
        ok, states, std, f_est = est.ok, est.states, est.std, rec.tracks.camera.f
        f_std = float("nan")
    seconds = time.perf_counter() - start
    est_states = np.where(ok[:, None], states, np.nan)
    err = np.abs(np.stack([est_states[:, 0] - truth.states[:, 0], est_states[:, 2] - truth.states[:, 2],
                           orientation_error(truth.states[:, 3], est_states[:, 3])], axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        std_ratio = np.where(ok[:, None], err / std[:, [0, 2, 3]], np.nan)
    f_err = float(abs(f_est - truth_tracks.camera.f)) if f_est is not None else float("nan")
    f_ratio = f_err / f_std if np.isfinite(f_std) and f_std > 0 else (np.inf if f_std == 0 and f_err > 0 else np.nan)
    run = Run(sequence, condition, self_filter, truth.frames, np.linalg.norm(truth.states[:, :3], axis=1),
              np.linalg.norm(est_states[:, :3] - truth.states[:, :3], axis=1),
              err[:, 2],  # NaN where not ok
              np.where(ok, paper_angular_diff(truth.states[:, 3], est_states[:, 3]), np.nan),
              f_err, seconds,
              np.where(ok, np.abs(wrap_angle(truth.states[:, 3] - est_states[:, 3])), np.nan), std_ratio, f_ratio)
    return run, camera


def _run_job(job: tuple) -> tuple[Run, dict[str, float]]:
    return run_condition(*job)


def parse_viewpoints(names: list[str] | None) -> tuple[str, ...]:
    """Validate ``viewpoints`` (names of :data:`popup.study.clips.VIEWPOINTS`); default all of them."""
    known = tuple(v.name for v in VIEWPOINTS)
    return _chosen(names, known, known, "--viewpoints", "viewpoint")


def viewpoint_name(condition: str, view: str) -> str:
    """A run's condition name on a viewpoint: the plain name on KITTI's own camera."""
    return condition if view == LEVEL.name else f"{condition}@{view}"


def summary_tables(runs: list[Run], conditions: tuple[str, ...], splits: dict[str, tuple[str, ...]],
                   self_filter: float | None = None) -> dict[str, Any]:
    """Per split: each condition's statistics and the comparisons, with and without the IQR drop."""
    out: dict[str, Any] = {}
    for split, seqs in splits.items():
        per: dict[str, Any] = {}
        for c in conditions:
            pos = pooled(runs, c, seqs, self_filter, "position")
            if len(pos) == 0:
                continue
            f_err = [r.f_error for r in runs
                     if r.condition == c and r.sequence in seqs and r.self_filter == self_filter]
            heading = pooled(runs, c, seqs, self_filter, "heading")
            per[c] = {"coverage": float(np.mean(np.isfinite(pos))), "frames": int(len(pos)),
                      "f_error_median_px": float(np.nanmedian(f_err)) if np.isfinite(f_err).any() else float("nan"),
                      # Front and back told apart: the share of estimated frames within 90 deg of the true heading.
                      "heading_correct": float(np.mean(heading[np.isfinite(heading)] < np.pi / 2))
                      if np.isfinite(heading).any() else float("nan"),
                      # How often the truth is within 1, 2, 3 reported std (issue 13's calibration).
                      "calibration": coverage(runs, c, seqs, self_filter)}
            for drop in (False, True):
                key = "iqr_dropped" if drop else "all_points"
                per[c][key] = {m: summarise(pooled(runs, c, seqs, self_filter, m), drop)
                               for m in ("position", "orientation", "angular_diff")}
        comps = {}
        for a, b in [(c, "baseline") for c in conditions if c != "baseline"] + list(COMPARISONS):
            if a in per and b in per and f"{a} vs {b}" not in comps:
                comps[f"{a} vs {b}"] = {
                    ("iqr_dropped" if drop else "all_points"): {
                        m: compare(pooled(runs, a, seqs, self_filter, m), pooled(runs, b, seqs, self_filter, m), drop)
                        for m in ("position", "orientation")}
                    for drop in (False, True)}
        out[split] = {"conditions": per, "comparisons": comps}
    return out


def evaluate(kitti_root: str | Path, out: str | Path, *, sequences: list[str] | None = None,
             conditions: list[str] | None = None, quick: bool = False, particles: int | None = None,
             seed: int = 0, force: bool = False, workers: int | None = None,
             viewpoints: list[str] | None = None) -> Path:
    """Run the study and write ``results.json``, ``REPORT.md`` and the figures into ``out``.

    ``sequences`` are KITTI tracking sequence numbers (default 0000-0020);
    ``--quick`` uses :data:`QUICK_PARTICLES` and at most :data:`QUICK_CLIPS`
    clips (one tuning, one held-out where possible).  ``viewpoints`` names
    :data:`popup.study.clips.VIEWPOINTS` (default all): each runs
    :data:`VIEWPOINT_CONDITIONS` (quick: :data:`QUICK_VIEWPOINT_CONDITIONS`)
    on the same clips and crowd model.  Returns the report path.
    """
    root = Path(kitti_root)
    if not root.is_dir():
        raise InputError(root, "--kitti", "no such KITTI tracking folder")
    wanted = tuple(f"{int(s):04d}" for s in (sequences or range(21)))
    conds = parse_conditions(conditions, quick)
    views = [v for v in VIEWPOINTS if v.name in parse_viewpoints(viewpoints)]
    view_conds = QUICK_VIEWPOINT_CONDITIONS if quick else VIEWPOINT_CONDITIONS
    particles = particles or (QUICK_PARTICLES if quick else FULL_PARTICLES)
    if particles < 100:
        raise InputError(None, "--particles", f"expected at least 100 particles, found {particles}")
    clips = [load_clip(root, s) for s in wanted]
    chosen = [c for c in clips if c.truth is not None]
    if quick:
        firsts = [next((c for c in chosen if c.sequence in split), None) for split in (TUNING, HELD_OUT)]
        picked = [c for c in firsts if c is not None] or chosen
        chosen = (picked + [c for c in chosen if c not in picked])[:QUICK_CLIPS]
    if not chosen:
        raise InputError(None, "--sequences", "no selected clip has a usable target")
    levels: list[float | None] = [None, *((0.5,) if quick else MISSING_LEVELS)]
    missing_conds = tuple(c for c in MISSING_CONDITIONS if c in conds)
    cost = {"paper-pf:w10": 10, "paper-pf:w5": 5, "paper-pf:w3": 3, "baseline": 0.3}
    # Each clip's crowd is simulated once per self-filtering level and shared by all its conditions.
    sims = {(c.sequence, lvl): simulate_clip(c, replace(CrowdModel.paper(), self_filter=lvl),
                                             _clip_seed(seed, c.sequence))
            for c in chosen for lvl in levels}
    jobs: list[tuple] = [(c.sequence, cond, lvl, sims[c.sequence, lvl].annotations, c.truth, particles, seed)
                         for c in chosen for lvl in levels for cond in (conds if lvl is None else missing_conds)]
    # The viewpoint study: the same clips re-seen from each viewpoint, the crowd simulated with the clip's seed.
    seen: dict[tuple[str, str], KittiClip] = {}
    for view in views:
        for c in chosen:
            clip = seen_from(c, view)
            seen[c.sequence, view.name] = clip
            sim = sims[c.sequence, None] if view.name == LEVEL.name else simulate_clip(
                clip, CrowdModel.paper(), _clip_seed(seed, c.sequence))
            for cond in view_conds:
                if view.name == LEVEL.name and cond in conds:
                    continue  # already run
                jobs.append((c.sequence, viewpoint_name(cond, view.name), None, sim.annotations, clip.truth, particles,
                             seed, clip.attitude or (0.0, 0.0)))
    jobs.sort(key=lambda j: -cost.get(j[1], 8 if j[1].split("@")[0] in ("pf", "pf:no-shared-focal") else 2))
    workers = workers or min(2, os.cpu_count() or 1)
    started = time.perf_counter()
    runs: list[Run] = []
    cameras: list[dict[str, float]] = []
    with tqdm(total=len(jobs), desc="popup evaluate", unit="run") as bar:
        if workers > 1:
            # Spawned, not forked: numba's OpenMP runtime in this process must not be forked.
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                for run, cam in pool.map(_run_job, jobs):
                    runs.append(run)
                    cameras.append(cam)
                    bar.update()
        else:
            for job in jobs:
                run, cam = _run_job(job)
                runs.append(run)
                cameras.append(cam)
                bar.update()
    wall = time.perf_counter() - started

    stats = crowd_statistics([(sims[c.sequence, None], c.truth) for c in chosen if c.truth is not None])
    splits = {k: tuple(s for s in v if s in {c.sequence for c in chosen}) for k, v in SPLITS.items()}
    splits = {k: v for k, v in splits.items() if v}
    summary = summary_tables(runs, conds, splits)
    missing = {str(lvl): summary_tables(runs, missing_conds, {"all": splits["all"]}, lvl)["all"] for lvl in levels}
    viewpoint = viewpoint_tables(runs, cameras, [v.name for v in views], view_conds, seen, splits["all"])
    across_f = calibration_across_f(runs, [v.name for v in views], view_conds, splits)
    on_poles = calibration_on_poles(runs, views, splits)
    params = {"particles": particles, "seed": seed, "quick": quick, "conditions": list(conds),
              "viewpoints": [v.name for v in views], "viewpoint_conditions": list(view_conds),
              "sequences": list(wanted), "workers": workers, "wall_seconds": round(wall, 1)}
    results = {
        "format": "popup.evaluation/1", "params": params,
        "clips": [{"sequence": c.sequence, "target": c.choice.track_id, "frames": list(c.choice.frames),
                   "reason": c.choice.reason, "used": c in chosen,
                   "excluded_tracks": [{"track": t, "reason": r} for t, r in c.choice.excluded]} for c in clips],
        "crowd": {"figures": stats.figures(), "counts": {k: getattr(stats, k) for k in
                  ("sets", "sets_dropped", "entries", "entries_self_filtered", "lines", "lines_dropped")}},
        "summary": summary, "missing_annotation": missing, "viewpoints": viewpoint,
        "calibration_across_f": across_f, "calibration_on_poles": on_poles,
        "runs": [{"sequence": r.sequence, "condition": r.condition, "self_filter": r.self_filter,
                  "frames": r.frames.tolist(), "distance_m": _list(r.distance), "position_error_m": _list(r.position),
                  "orientation_error_rad": _list(r.orientation), "angular_diff_rad": _list(r.angular_diff),
                  "heading_error_rad": _list(r.heading) if r.heading is not None else None,
                  "f_error_px": _num(r.f_error), "coverage": r.coverage, "seconds": round(r.seconds, 2),
                  "error_in_std": {"x": _list(r.std_ratio[:, 0]), "z": _list(r.std_ratio[:, 1]),
                                   "yaw": _list(r.std_ratio[:, 2]), "f": _num(r.f_std_ratio)}
                  if r.std_ratio is not None else None,
                  "camera": {k: _num(v) for k, v in cam.items()}}
                 for r, cam in zip(runs, cameras)],
    }
    from .figures import draw_figures

    with output_folder(out, force) as tmp:
        write_json(tmp / "results.json", _clean(results))
        figures = draw_figures(tmp, runs, conds, stats, missing_conds, levels)
        write_text(tmp / "REPORT.md", report_markdown(results, runs, statistics_table(stats), figures))
    return Path(out) / "REPORT.md"


def calibration_across_f(runs: list[Run], views: list[str], conditions: tuple[str, ...],
                         splits: dict[str, tuple[str, ...]]) -> dict[str, dict[str, Any]]:
    """Per split and condition, the coverage (:func:`~popup.study.stats.coverage`) pooled over the
    viewpoints of :data:`~popup.study.clips.PRIOR_SPREAD`, whose true focal lengths spread over f's prior;
    empty unless all of them ran."""
    if not set(PRIOR_SPREAD) <= set(views):
        return {}
    return {split: {c: coverage(runs, tuple(viewpoint_name(c, v) for v in PRIOR_SPREAD), seqs, None)
                    for c in conditions} for split, seqs in splits.items()}


def calibration_on_poles(runs: list[Run], views: list[Viewpoint] | tuple[Viewpoint, ...],
                         splits: dict[str, tuple[str, ...]]) -> dict[str, dict[str, Any]]:
    """Per split, ``pf``'s coverage (:func:`~popup.study.stats.coverage`) on each pitched viewpoint, keyed by
    its condition name (``pf@pole-15deg``, ...); empty without one."""
    pitched = [viewpoint_name("pf", v.name) for v in views if v.pitch != 0.0]
    return {split: {c: coverage(runs, c, seqs, None) for c in pitched} for split, seqs in splits.items()} \
        if pitched else {}


def _reference_ratios(pos: NDArray, ori: NDArray, ref_pos: NDArray, ref_ori: NDArray) -> dict[str, float]:
    """Median position and orientation errors as ratios to the reference's (NaN without reference runs)."""
    if not len(ref_pos):
        return {"position_ratio_to_reference": np.nan, "orientation_ratio_to_reference": np.nan}
    return {"position_ratio_to_reference": float(np.nanmedian(pos) / np.nanmedian(ref_pos)),
            "orientation_ratio_to_reference": float(np.nanmedian(ori) / np.nanmedian(ref_ori))}


def _at_distance(pos: NDArray, distance: NDArray, ref_pos: NDArray, ref_distance: NDArray) -> float:
    """The median position error's ratio to the reference's at the viewpoint's own true distances
    (:func:`popup.study.stats.distance_matched_median`; NaN where they cannot be matched)."""
    ref = distance_matched_median(distance[np.isfinite(pos)], ref_pos, ref_distance)
    return float(np.nanmedian(pos) / ref) if np.isfinite(ref) and ref > 0 else float("nan")


def viewpoint_tables(runs: list[Run], cameras: list[dict[str, float]], views: list[str],
                     conditions: tuple[str, ...], seen: dict[tuple[str, str], KittiClip],
                     sequences: tuple[str, ...]) -> dict[str, Any]:
    """Per viewpoint and condition: pooled median position [m] and orientation [rad] errors, their ratio to
    ``pf`` on KITTI's level camera and to the same condition on the viewpoint's reference (a lens: the same
    camera without it), the position's also at the viewpoint's distances (:func:`_at_distance`), and the
    estimated attitude's median error [rad] against the truth."""
    def pool(name: str, field: str) -> NDArray:
        return pooled(runs, name, sequences, None, field)

    reference = {v.name: v.reference for v in VIEWPOINTS}

    level_pos, level_ori = np.nanmedian(pool("pf", "position")), np.nanmedian(pool("pf", "orientation"))
    out: dict[str, Any] = {}
    for view in views:
        per: dict[str, Any] = {}
        ref_view = reference.get(view, LEVEL.name)
        for cond in conditions:
            name = viewpoint_name(cond, view)
            pos, ori = pool(name, "position"), pool(name, "orientation")
            if not len(pos):
                continue
            pitch_err, roll_err = [], []
            for r, cam in zip(runs, cameras):
                if r.condition == name and r.self_filter is None and r.sequence in sequences:
                    true = seen[r.sequence, view].attitude or (0.0, 0.0)
                    pitch_err.append(cam["pitch"] - true[0])
                    roll_err.append(cam["roll"] - true[1])
            ref_name = viewpoint_name(cond, ref_view)
            ref_pos = pool(ref_name, "position")
            per[cond] = {"frames": int(len(pos)), "position_median_m": float(np.nanmedian(pos)),
                         "orientation_median_rad": float(np.nanmedian(ori)),
                         "position_ratio_to_level_pf": float(np.nanmedian(pos) / level_pos),
                         "orientation_ratio_to_level_pf": float(np.nanmedian(ori) / level_ori),
                         "reference": ref_view,
                         **_reference_ratios(pos, ori, ref_pos, pool(ref_name, "orientation")),
                         "position_ratio_to_reference_at_distance": _at_distance(
                             pos, pool(name, "distance"), ref_pos, pool(ref_name, "distance")),
                         "pitch_error_median_rad": float(np.nanmedian(np.abs(pitch_err))) if pitch_err else np.nan,
                         "roll_error_median_rad": float(np.nanmedian(np.abs(roll_err))) if roll_err else np.nan}
        out[view] = per
    return out


def _num(v: float) -> float | None:
    # Six significant digits, not decimals: p-values below 5e-7 must not turn into 0.
    return float(f"{float(v):.6g}") if np.isfinite(v) else None


def _list(a: NDArray) -> list[float | None]:
    return [_num(v) for v in a]


def _clean(doc: Any) -> Any:
    """Replace NaN/inf by null so the document is valid JSON."""
    if isinstance(doc, dict):
        return {k: _clean(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [_clean(v) for v in doc]
    if isinstance(doc, float):
        return _num(doc)
    if isinstance(doc, np.integer):
        return int(doc)
    return doc


# --- REPORT.md -----------------------------------------------------------------

def regenerate_command(particles: int) -> str:
    """The make line that regenerates the committed study at ``particles`` particles."""
    make, option = ("", "") if particles == FULL_PARTICLES else (f" PARTICLES={particles}", f" --particles {particles}")
    return (f"make evaluation-docs{make}   # popup evaluate --kitti ../shared/data/kitti_tracking "
            f"--out docs/evaluation --force{option}, then docs/EVALUATION.md")


def _f(v: float | None, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _deg(v: float | None) -> float | None:
    return None if v is None else float(np.degrees(v))


def _p(v: float | None) -> str:
    return "–" if v is None or not np.isfinite(v) else ("< .001" if v < 0.001 else f"{v:.3f}")


def _excluded_summary(excluded: list[dict]) -> str:
    kinds: dict[str, int] = {}
    for e in excluded:
        key = e["reason"].split(" (")[0].split(",")[0]
        kinds[key] = kinds.get(key, 0) + 1
    return "; ".join(f"{n} {k}" for k, n in sorted(kinds.items())) or "–"


def calibration_markdown(summary: dict[str, Any]) -> list[str]:
    """REPORT.md's table of how often the truth lies within 1, 2, 3 reported std, per split and condition."""
    gauss = " / ".join(f"{100 * g:.1f}" for g in GAUSSIAN_COVERAGE)
    lines = ["## Calibration of the reported std", "",
             "How often the true value lies within 1, 2 and 3 reported standard deviations of the estimate "
             f"[%] (a calibrated Gaussian: {gauss}): x and z [m] and the yaw (mod pi) over every estimated state, "
             "f over the clips (one shared value each).  The std includes f's uncertainty (a box's depth "
             "scales with f).  `pf`'s two correlation parameters (`PFConfig.line_correlation`, `frame_correlation`) "
             "were fitted on the tuning clips 0000-0010 only; the held-out clips 0011-0020 check them.  "
             "Pass line (issue 13), held-out: x and z 63-73% within 1 std and 93-97% within 2; f within 2 std "
             "in at least 90% of clips.", ""]
    blocks = {split: {c: st.get("calibration") or {} for c, st in block["conditions"].items()}
              for split, block in summary.items()}
    return lines + _coverage_table(blocks) + [""]


def _coverage_table(blocks: dict[str, dict[str, Any]]) -> list[str]:
    """A markdown table of coverages (:func:`~popup.study.stats.coverage`) by split and condition."""
    lines = ["| split | condition | " + " | ".join(f"{k} (n) within 1 / 2 / 3 std" for k in CALIBRATED) + " |",
             "|---|---|" + "---:|" * len(CALIBRATED)]
    for split, per in blocks.items():
        for c, cal in per.items():
            if not cal:
                continue
            cells = [f"({cal[k]['n']}) " + " / ".join(f"{100 * cal[k][f'within_{s}']:.0f}" for s in SIGMAS)
                     if k in cal else "–" for k in CALIBRATED]
            lines.append(f"| {split} | {c} | " + " | ".join(cells) + " |")
    return lines


def calibration_across_f_markdown(across: dict[str, dict[str, Any]]) -> list[str]:
    """REPORT.md's coverage table pooled over cameras whose focal lengths spread over f's prior."""
    if not across:
        return []
    lines = ["### Across focal lengths", "",
             "The same coverage, pooled over the clips seen by KITTI's camera and by the same camera with f = 560 "
             "and 930 px (viewpoints " + ", ".join(f"`{v}`" for v in PRIOR_SPREAD) + ": the 53rd, 16th and 90th "
             "percentiles of f's prior).  A posterior is calibrated when the truth is drawn from its prior; "
             "KITTI's 721.5 px alone is one draw near the prior's centre, where a posterior that barely leaves "
             "its prior looks over-dispersed in depth.", ""]
    return lines + _coverage_table(across) + [""]


def calibration_on_poles_markdown(on_poles: dict[str, dict[str, Any]]) -> list[str]:
    """REPORT.md's coverage table of ``pf`` on the pitched viewpoints."""
    if not on_poles:
        return []
    lines = ["### On pitched cameras", "",
             "The same coverage for `pf` on each pitched viewpoint (pitch and roll searched; f too unless the "
             "viewpoint is `-calibrated`).  The pitch's std counts the ground search's own error "
             "(`PFConfig.pitch_search_std_deg`) and f's std the pitch's (`popup.estimators.pf.focal_std_over_pitch`: "
             "the pitch-f trade's upper bound, so f's and the depth's std err wide).", ""]
    return lines + _coverage_table(on_poles) + [""]


def report_markdown(results: dict[str, Any], runs: list[Run], crowd_table: str, figures: dict[str, str]) -> str:
    """The study's REPORT.md (also committed as docs/EVALUATION.md for the full study)."""
    prm = results["params"]
    used = [c for c in results["clips"] if c["used"]]
    lines = ["# Popup's KITTI study: the paper reproduced, and `pf`", "",
             "Regenerate (full study; writes `docs/evaluation/` and `docs/EVALUATION.md`):", "", "```",
             regenerate_command(prm["particles"]), "```", "",
             f"{len(used)} clips, {prm['particles']:,} particles, seed {prm['seed']}, "
             f"{'quick mode, ' if prm['quick'] else ''}{prm['workers']} processes, "
             f"wall time {prm['wall_seconds']:.0f} s for the reconstructions.  Every per-frame error is in "
             "`results.json`.  Metrics as DESIGN.md fixes them: position error = Euclidean distance of the "
             "bottom centres [m]; orientation error modulo pi in [0, 90] deg; the paper's AngularDiff "
             "`|(theta_g - theta_e) mod pi/2|` beside it; focal-length error |f_est - f_true| per clip [px]; "
             "coverage = frames with an estimate / frames asked.  Statistics pool all sampled frames of the clips; "
             "p-values are Wilcoxon rank-sum (scipy.stats.ranksums); reductions are relative to the second "
             "condition of the pair.  'IQR-dropped' applies the paper's 1.5 x IQR outlier drop per condition "
             "first (as the paper did for all its comparisons); 'all points' does not.", "",
             "## Target selection", "",
             "Rule (`popup.crowd.select_target`): a Car/Van track labelled in all 10 frames s, s+5, ..., s+45 "
             "(2 fps) for some start s (earliest used) that moves more than 3 m in the world over those 4.5 s "
             "(ego motion removed with the oxts poses); of those, the one with the tallest median 2D box.", "",
             "| clip | target | frames | why chosen | other Car/Van tracks not chosen |", "|---|---|---|---|---|"]
    for c in results["clips"]:
        frames = f"{c['frames'][0]}-{c['frames'][-1]}" if c["frames"] else "–"
        target = f"KITTI id {c['target']}" if c["target"] is not None else "**clip excluded**"
        note = c["reason"] + ("" if c["used"] or c["target"] is None else " (not run: --quick/--sequences)")
        lines.append(f"| {c['sequence']} | {target} | {frames} | {note} | {_excluded_summary(c['excluded_tracks'])} |")
    lines += ["", "## Simulated crowd against the paper's figures", "",
              "Pooled over the clips run here; the model was calibrated on clips 0000-0010 only "
              "(`popup.crowd.CrowdModel.paper`).", "", crowd_table, ""]

    for split, block in results["summary"].items():
        lines += [f"## Results: {split}", "",
                  "| condition | coverage | position median / mean [m] (all points) | position median / mean [m] "
                  "(IQR-dropped) | orientation median / mean [deg] (IQR-dropped) | AngularDiff mean [deg] | "
                  "f error median [px] | heading within 90 deg (moving targets) |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for c, st in block["conditions"].items():
            a, d = st["all_points"], st["iqr_dropped"]
            lines.append(
                f"| {c} | {100 * st['coverage']:.0f}% | {_f(a['position']['median'])} / {_f(a['position']['mean'])} | "
                f"{_f(d['position']['median'])} / {_f(d['position']['mean'])} | "
                f"{_f(np.degrees(d['orientation']['median']) if d['orientation']['n'] else None, 1)} / "
                f"{_f(np.degrees(d['orientation']['mean']) if d['orientation']['n'] else None, 1)} | "
                f"{_f(np.degrees(d['angular_diff']['mean']) if d['angular_diff']['n'] else None, 1)} | "
                f"{_f(st['f_error_median_px'], 0)} | "
                f"{_f(100 * st['heading_correct'], 0) + '%' if np.isfinite(st['heading_correct']) else '–'} |")
        lines += ["", "| comparison | position: mean / median reduction, p (IQR-dropped) | same, all points | "
                  "orientation: mean / median reduction, p (IQR-dropped) |", "|---|---:|---:|---:|"]
        for name, cmp in block["comparisons"].items():
            d, a = cmp["iqr_dropped"], cmp["all_points"]
            lines.append(
                f"| {name} | {_f(d['position']['mean_reduction_pct'], 0)}% / "
                f"{_f(d['position']['median_reduction_pct'], 0)}%, p {_p(d['position']['p'])} | "
                f"{_f(a['position']['mean_reduction_pct'], 0)}% / {_f(a['position']['median_reduction_pct'], 0)}%, "
                f"p {_p(a['position']['p'])} | {_f(d['orientation']['mean_reduction_pct'], 0)}% / "
                f"{_f(d['orientation']['median_reduction_pct'], 0)}%, p {_p(d['orientation']['p'])} |")
        lines.append("")

    lines += calibration_markdown(results["summary"])
    lines += calibration_across_f_markdown(results.get("calibration_across_f") or {})
    lines += calibration_on_poles_markdown(results.get("calibration_on_poles") or {})
    lines += ["## Missing-annotation study (all clips)", "",
              "The same clips and crowd (same drawn lines), with a forced fraction of entries self-filtered "
              "(hardest entries most likely; 'crowd' = the simulated crowd's own rate).", "",
              "| self-filtered | condition | coverage | position median [m] | orientation median [deg] |",
              "|---|---|---:|---:|---:|"]
    for lvl, block in results["missing_annotation"].items():
        label = "crowd" if lvl == "None" else f"{100 * float(lvl):.0f}%"
        for c in MISSING_CONDITIONS:
            st = block["conditions"].get(c)
            if st:
                a = st["all_points"]
                lines.append(f"| {label} | {c} | {100 * st['coverage']:.0f}% | {_f(a['position']['median'])} | "
                             f"{_f(np.degrees(a['orientation']['median']) if a['orientation']['n'] else None, 1)} |")
    if results.get("viewpoints"):
        lines += ["", "## Viewpoints: poles, lenses, focal lengths", "",
                  "The same clips' vehicles re-seen by a virtual camera riding where KITTI's does, raised to 6 m "
                  "and pitched down (`popup.study.clips.seen_from`; 1242 x 1000 px, KITTI's focal length), the "
                  "crowd simulated on them with the clip's seed.  `pf` estimates the ground (pitch, roll) and f "
                  "jointly from all lines; `pf:no-shared-ground` keeps boxes upright in the camera frame (a level "
                  "camera); `pf:known-ground` is given the true pitch and roll.  `x level`: ratios to `pf` on "
                  "KITTI's level camera; the pass line is 1.25x (position) and 1.5x (orientation) with the pitch "
                  "unknown.  `calibrated` is KITTI's camera with its focal length given, `lens` the same seen "
                  "through a strong barrel lens (`popup.study.clips.BARREL_LENS`, its coefficients given): the "
                  "crowd draws on the distorted frames, reconstruct undistorts the lines; `x ref.` is its ratio "
                  "to `calibrated` (pass line 1.1x).  `pole-15deg-calibrated` and `pole-30deg-calibrated` are "
                  "the poles with the focal length given and the attitude unknown (a calibrated traffic camera "
                  "whose mounting nobody measured), compared with `calibrated`: with f unknown as well, the "
                  "lines of one car trade a pitch for a focal length (a depth scale c moves the pitch to "
                  "about atan(tan(pitch) / c)), and its ratio mixes the two estimates.  The `static-pole-*` "
                  "viewpoints are traffic cameras: the same heights and pitches, standing where KITTI's camera "
                  "was at the clip's first frame while the vehicles drive past (the ego's motion taken out with "
                  "its oxts poses), so the vehicles are seen at other, mostly larger, distances than from KITTI's "
                  "camera.  `wide-560px`, "
                  "`tele-930px` and `1080p` are KITTI's level camera with another lens, at KITTI's place "
                  "(`popup.study.clips.FOCAL_VIEWPOINTS`; 1080p: 1920 x 1080 px with KITTI's field of view, "
                  "f 1115 px, searched over the paper's range scaled to the width).",
                  "", "`x ref. at its distances` is the position's ratio to the same condition on the reference "
                  "(`level` where no other is named) with the reference's states reweighted to the viewpoint's "
                  "distribution of true distances (`popup.study.stats.distance_matched_median`, bins "
                  f"{', '.join(f'{e:g}' for e in DISTANCE_BINS_M[1:-1])} m): a depth error grows with the "
                  "distance, and a static pole sees the vehicles farther away than KITTI's camera does.",
                  "", "| viewpoint | condition | position median [m] | x level | x ref. | x ref. at its distances | "
                  "orientation median [deg] | x level | x ref. | pitch error [deg] | roll error [deg] |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for view, per in results["viewpoints"].items():
            for cond, st in per.items():
                ref = view != st.get("reference", LEVEL.name)
                lines.append(
                    f"| {view} | {cond} | {_f(st['position_median_m'])} | {_f(st['position_ratio_to_level_pf'])} | "
                    f"{_f(st['position_ratio_to_reference']) if ref else ''} | "
                    f"{_f(st.get('position_ratio_to_reference_at_distance')) if view != LEVEL.name else ''} | "
                    f"{_f(np.degrees(st['orientation_median_rad']), 1)} | {_f(st['orientation_ratio_to_level_pf'])} | "
                    f"{_f(st['orientation_ratio_to_reference']) if ref else ''} | "
                    f"{_f(_deg(st['pitch_error_median_rad']), 1)} | {_f(_deg(st['roll_error_median_rad']), 1)} |")
    conds = list(results["params"]["conditions"])
    lines += ["", "## Per clip (crowd's own self-filtering)", "",
              "Median position error [m] (coverage when below 100%).", "",
              "| clip | " + " | ".join(conds) + " |", "|---|" + "---:|" * len(conds)]
    for c in used:
        cells = []
        for cond in conds:
            r = next((r for r in runs if r.sequence == c["sequence"] and r.condition == cond and r.self_filter is None),
                     None)
            if r is None:
                cells.append("–")
                continue
            cov = "" if r.coverage == 1.0 else f" ({100 * r.coverage:.0f}%)"
            cells.append(_f(float(np.nanmedian(r.position)) if np.isfinite(r.position).any() else None) + cov)
        lines.append(f"| {c['sequence']} | " + " | ".join(cells) + " |")
    lines += ["", "## Figures", ""]
    for caption, name in figures.items():
        lines += [f"**{caption}**", "", f"![{caption}]({name})", ""]
    return "\n".join(lines) + "\n"

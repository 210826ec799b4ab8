"""Annotations in, 3D tracks out: the outlier filter followed by one estimator.

:func:`reconstruct` is the entry point behind ``popup reconstruct``.  Every
target gets a state for every frame of the video: ``ok`` or
``underdetermined``, never dropped.  All targets share one camera, so when
``f`` is unknown the ``pf`` method estimates it once from all of them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from ..annotations import Annotations, CameraSpec, Target, undistorted
from ..errors import InputError
from ..files import write_json
from ..filtering import FilterReport, filter_outliers
from ..geometry import Camera
from ..poses import EgoPoses, interpolate_poses, write_pose_csv
from ..tracks import (
    ESTIMATED,
    FRONT_ANSWERS,
    OK,
    PREDICTED,
    UNDERDETERMINED,
    UNOBSERVED,
    WITH_POSE,
    CameraGround,
    CameraMotion,
    FilterSummary,
    Track,
    Tracks,
    TracksPosterior,
    save_tracks,
)
from .baseline import BaselineConfig, fit_frame
from .engine import Kernels, kernels
from .heading import answered_lines, apply_front_answers, front_votes
from .observations import FrameLines, focal_bounds, frame_lines
from .paper_pf import PaperPFConfig, estimate_frame
from .pf import PFConfig, TargetEstimate, VideoEstimate, estimate_video, filter_runs, focal_prior_std
from .posterior import TRANSITION_FIELDS, summary_of

EGO_POSES_FILE = "ego-poses.csv"
"""Where :func:`save_reconstruction` keeps the camera poses the filter used, beside ``tracks.json``."""


class Reconstruction(NamedTuple):
    tracks: Tracks
    filtering: FilterReport
    ego_poses: EgoPoses | None = None  # the moving camera's poses the filter used

    def summary(self) -> list[str]:
        c = self.filtering
        out = [f"outlier filter: dropped {len(c.dropped_sets)} of {c.sets_total} annotation sets, "
               f"{len(c.dropped_lines)} of {c.lines_total} lines"]
        for t in self.tracks.tracks:
            counts = {s: t.status.count(s) for s in (OK, PREDICTED, UNOBSERVED, UNDERDETERMINED) if s in t.status}
            p = t.posterior
            odds = None if p is None else p.parked_log_odds
            verdict = "" if odds is None else (f"parked {odds:+.1f} nats against moving" if odds > -1e4 else
                                               "parked below -10000 nats against moving")
            motion = "" if p is None or odds is None and not p.motion_given else (
                f"; {p.motion} (given{'; the lines: ' + verdict if verdict else ''})" if p.motion_given
                else f"; {p.motion} ({verdict})")
            out.append(f"{t.target}: {counts.get(OK, 0)} of {len(t.status)} frames from their lines"
                       + "".join(f", {n} {s}" for s, n in counts.items() if s != OK) + motion)
        post = self.tracks.posterior
        f_std = f" +- {post.f_std:.1f}" if post is not None and np.isfinite(post.f_std) and post.f_std > 0 else ""
        out.append(f"focal length: {self.tracks.camera.f:.1f}{f_std} px")
        bounds = tuple(self.tracks.params.get("f_bounds") or focal_bounds(self.tracks.camera.width))
        if f_std and post is not None and post.f_std > 0.5 * focal_prior_std(bounds):
            lo, hi = bounds
            fov = [np.degrees(2 * np.arctan(self.tracks.camera.width / 2 / f)) for f in (hi, lo)]
            out.append(f"  the lines barely pin it (knowing nothing, f's std over {lo:.0f}-{hi:.0f} px, a "
                       f"{fov[0]:.0f}-{fov[1]:.0f} deg field of view, is {focal_prior_std(bounds):.0f} px), and "
                       "every depth scales with it: give --f or --camera (popup calibrate) when the camera is "
                       "known, or --f-range for a lens outside that range")
        g = self.tracks.ground
        if g is not None:
            def pm(value: float, std: float, scale: float, unit: str) -> str:
                spread = f" +- {std * scale:.1f}" if np.isfinite(std) and std > 0 else ""
                return f"{value * scale:.1f}{spread}{unit}"
            out.append(f"ground ({g.attitude}): pitch {pm(g.pitch, g.pitch_std, 180 / np.pi, ' deg')}, "
                       f"roll {pm(g.roll, g.roll_std, 180 / np.pi, ' deg')}, "
                       f"camera {pm(g.height, g.height_std, 1.0, ' m')} above it")
            if g.attitude == ESTIMATED and f_std and post is not None and g.pitch != 0.0:
                # Measured on the study's 30-deg poles: the evidence moves 0-6 nats along that row over
                # +-4 deg (f -+18%), as little as between two seeds of the filters.
                horizon = self.tracks.camera.f * np.tan(g.pitch)
                out.append("  f and the pitch were estimated together, and the lines hardly tell them apart: a "
                           "steeper pitch with a shorter lens that keeps the horizon's row (here "
                           f"{horizon:.0f} px above the principal point's) fits them about as well, and every "
                           "depth follows; give --f or --camera (popup calibrate) when the camera is known")
        return out


def save_reconstruction(result: Reconstruction, annotations: Path, out: Path) -> tuple[Path, Path]:
    """Write ``out/tracks.json`` (naming its annotations, relative to it) and ``out/filtering.json``; with a
    moving camera's poses, those too, as a pose CSV beside them (:data:`EGO_POSES_FILE`), which ``popup
    scene`` reads when given no other camera placement."""
    out.mkdir(parents=True, exist_ok=True)
    params = {**result.tracks.params, "annotations": os.path.relpath(Path(annotations).resolve(), out.resolve())}
    if result.ego_poses is not None:
        write_pose_csv(result.ego_poses, out / EGO_POSES_FILE)
        params["ego_poses"] = EGO_POSES_FILE
    save_tracks(result.tracks._replace(params=params), out / "tracks.json")
    write_json(out / "filtering.json", result.filtering.to_json())
    return out / "tracks.json", out / "filtering.json"


def _progress(total: int, enabled: bool, desc: str, unit: str = "frame") -> tqdm:
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, leave=False)


class Problem(NamedTuple):
    """What every estimator is given: the targets with their lines by frame, and the shared camera."""

    observations: list[tuple[Target, list[FrameLines]]]
    f: float | None  # known focal length [px], or None to estimate it
    cx: float
    cy: float
    seed: int
    kernels: Kernels
    progress: bool
    known: CameraSpec | None = None  # what the annotations know of the camera's pose over the ground
    world_from_camera: NDArray | None = None  # (K, 4, 4) a moving camera's known poses, one per frame
    poses_scaled_by_f: bool = False  # their metric scale was set with the f the estimator searches


class Estimates(NamedTuple):
    """Per target: states ``(n, 5)``, std ``(n, 5)``, ok ``(n,)``; the shared focal length and its std [px];
    per target the filter's summaries for joint samples (None: the estimator keeps none)."""

    per_target: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    f: float | None
    f_std: float
    summaries: list[FilterSummary | None] | None = None
    ground: CameraGround | None = None  # the shared ground, where the estimator models one
    motion: CameraMotion | None = None  # the camera's known motion the summaries' world follows


def _baseline(problem: Problem, cfg: BaselineConfig) -> Estimates:
    n_frames = len(problem.observations[0][1]) if problem.observations else 0
    out = []
    with _progress(len(problem.observations) * n_frames, problem.progress, "baseline") as bar:
        for i, (target, obs) in enumerate(problem.observations):
            rng = np.random.default_rng([problem.seed, i])
            fits = []
            for o in obs:
                fits.append(fit_frame(o, target.dimensions, problem.f, problem.cx, problem.cy, cfg, rng))
                bar.update()
            out.append((np.array([ft.state for ft in fits]).reshape(-1, 5), np.full((len(obs), 5), np.nan),
                        np.array([ft.ok for ft in fits], dtype=bool)))
    return Estimates(out, problem.f, 0.0 if problem.f is not None else np.nan)


def _paper_pf(problem: Problem, cfg: PaperPFConfig) -> Estimates:
    n_frames = len(problem.observations[0][1]) if problem.observations else 0
    out = []
    with _progress(len(problem.observations) * n_frames, problem.progress, f"paper-pf w{cfg.window}") as bar:
        for i, (target, obs) in enumerate(problem.observations):
            rng = np.random.default_rng([problem.seed, i])
            rows = []
            for t in range(n_frames):
                rows.append(estimate_frame(obs, t, target.dimensions, problem.f, problem.cx, problem.cy, cfg, rng,
                                           problem.kernels))
                bar.update()
            out.append((np.array([r.state for r in rows]).reshape(-1, 5),
                        np.array([r.std for r in rows]).reshape(-1, 5), np.array([r.ok for r in rows], dtype=bool)))
    return Estimates(out, problem.f, 0.0 if problem.f is not None else np.nan)


def _pf(problem: Problem, cfg: PFConfig) -> Estimates:
    known = problem.known or CameraSpec(problem.f, problem.cx, problem.cy)
    obs = [(o, t.dimensions) for t, o in problem.observations]
    usable = sum(any(len(o.entries) for o in lines) for lines, _ in obs)
    moving = problem.world_from_camera is not None
    total = filter_runs(cfg, len(obs), usable, problem.f, known.pitch, known.roll, known.height, moving)
    with _progress(total, problem.progress, "pf (ground, focal length, targets)", unit="filter") as bar:
        video = estimate_video(obs, problem.f, problem.cx, problem.cy, cfg, problem.seed, problem.kernels,
                               pitch=known.pitch, roll=known.roll, height=known.height,
                               world_from_camera=problem.world_from_camera,
                               motions=[t.motion for t, _ in problem.observations],
                               focal_parallax=not problem.poses_scaled_by_f, progress=bar.update)
        bar.update(total - bar.n)  # the height tie's runs, when its targets did not need it
    out = [(e.states, e.std, e.ok) for e in video.targets]
    f_use, f_std = video.camera.f, video.camera.f_std
    summaries = [_summary(o, e, f_use, cfg) for o, e in zip(problem.observations, video.targets)]
    return Estimates(out, f_use, f_std, summaries, _ground(video, known), video.motion)


def _ground(video: VideoEstimate, known: CameraSpec) -> CameraGround | None:
    """The shared ground of ``video`` as the tracks report it, with whether the annotations say the camera
    moves; None when the filter assumed a level camera without modelling the ground."""
    g = video.camera.ground
    return None if g is None else g._replace(moving=known.moving)


def _summary(obs: tuple[Target, list[FrameLines]], est: TargetEstimate, f: float | None,
             cfg: PFConfig) -> FilterSummary | None:
    """What joint samples need of a target's filter: its forward pass's per-frame summaries (in the
    ground frame).  Only for the smoothed model with one shared f, which the samples are exact for."""
    if not cfg.smoother or f is None or est.forward_pass is None or not est.ok.any():
        return None
    return summary_of(est.forward_pass, np.array([o.time for o in obs[1]]))._replace(
        motion=est.motion, parked_log_odds=est.parked_log_odds, depth_elasticity=est.depth_elasticity,
        motion_given=est.motion_given)


class Estimator(NamedTuple):
    """One ``--method``: its configuration type and the function that runs it."""

    config: type
    run: Callable[[Problem, Any], Estimates]


ESTIMATORS: dict[str, Estimator] = {
    "pf": Estimator(PFConfig, _pf),
    "paper-pf": Estimator(PaperPFConfig, _paper_pf),
    "baseline": Estimator(BaselineConfig, _baseline),
}
"""The estimators by ``--method`` name; the command line takes its choices from here."""
METHODS = tuple(ESTIMATORS)


def method_config(method: str, options: Any = None, *, window: int | None = None,
                  particles: int | None = None) -> Any:
    """The configuration of ``method``: ``options`` (of the method's config type) or the default,
    with ``particles`` and ``window`` (paper-pf) applied when given, validated."""
    if method not in ESTIMATORS:
        raise InputError(None, "--method", f"expected one of {', '.join(METHODS)}, found '{method}'")
    kind = ESTIMATORS[method].config
    if options is not None and not isinstance(options, kind):
        raise TypeError(f"options for {method} must be a {kind.__name__}, not {type(options).__name__}")
    cfg: Any = options if options is not None else kind()
    if particles is not None:
        if "particles" not in cfg._fields:
            raise InputError(None, "--particles", f"{method} has no particles")
        cfg = cfg._replace(particles=particles)
    if window is not None and "window" in cfg._fields:
        cfg = cfg._replace(window=window)
    cfg.validate()
    return cfg


def with_focal_bounds(cfg: Any, width_px: float) -> Any:
    """``pf``'s configuration with f's prior range set from the frames' width when it is unset
    (:func:`~popup.estimators.observations.focal_bounds`); any other configuration as it is."""
    if isinstance(cfg, PFConfig) and cfg.f_bounds is None:
        return cfg._replace(f_bounds=focal_bounds(width_px))
    return cfg


def reconstruct(ann: Annotations, method: str = "pf", *, window: int | None = None, particles: int | None = None,
                seed: int = 0, engine: str = "auto", progress: bool = True,
                options: PFConfig | PaperPFConfig | BaselineConfig | None = None,
                ego_poses: EgoPoses | None = None, poses_scaled_by_f: bool = False) -> Reconstruction:
    """Filter outliers and estimate every target's per-frame state with ``method``.

    ``options`` (of the method's config type) overrides its configuration (the evaluation's ablations);
    ``particles`` and ``window`` (paper-pf), when given, override its fields.  ``ego_poses``, a moving
    camera's poses at every frame of the video, let ``pf`` filter in the world (vehicles that stand still
    filtered as parked: :func:`~popup.estimators.pf.estimate_motion_model`); the tracks stay in the camera
    frame.  ``poses_scaled_by_f``: the poses' metric scale was set with this video's estimated f, so the
    parked cars' parallax is not asked for f; poses that say so themselves (``EgoPoses.scale_focal_px``:
    ``popup egomotion``'s, ``--ego-poses auto``) count as that.
    """
    cfg = method_config(method, options, window=window, particles=particles)
    if ego_poses is not None and method != "pf":
        raise InputError(None, "--ego-poses", f"only --method pf filters with the camera's poses, not {method}")
    ann = undistorted(ann)
    clean, report = filter_outliers(ann)
    W, H = ann.video.image_size
    cfg = with_focal_bounds(cfg, W)
    problem = Problem([(t, frame_lines(clean, t.id)) for t in ann.targets], ann.camera.f, ann.camera.cx,
                      ann.camera.cy, seed, kernels(engine), progress, ann.camera,
                      None if ego_poses is None else
                      interpolate_poses(ego_poses, np.array([fr.index for fr in ann.video.frames], dtype=float),
                                        "the annotations"),
                      poses_scaled_by_f or (ego_poses is not None and ego_poses.scale_focal_px is not None))
    est = ESTIMATORS[method].run(problem, cfg)
    params: dict[str, Any] = {"seed": seed, "engine": engine, **_params(method, cfg)}

    tracks = []
    frames = np.array([fr.index for fr in ann.video.frames], dtype=np.int64)
    times = np.array([fr.time for fr in ann.video.frames])
    f_est = est.f if est.f is not None else np.nan
    summaries = est.summaries or [None] * len(est.per_target)
    for (target, obs), (states, std, ok), summary in zip(problem.observations, est.per_target, summaries):
        lines = np.array([len(o.entries) for o in obs], dtype=np.int64)
        status = honest_status(ok, lines)
        pose = np.isin(status, WITH_POSE)
        states = np.where(pose[:, None], states, np.nan)
        # The front/back ambiguity, where the workers answered which end is the front.
        cam = Camera(float(f_est), ann.camera.cx, ann.camera.cy, W, H)
        votes = front_votes(states, target.dimensions, cam,
                            answered_lines([s for s in clean.submissions if s.target == target.id], frames),
                            None if est.ground is None else est.ground.camera_from_ground)
        states = apply_front_answers(states, votes)
        tracks.append(Track(target.id, target.dimensions, frames, times, states, np.where(pose[:, None], std, np.nan),
                            tuple(str(s) for s in status), lines, FRONT_ANSWERS if np.any(votes) else None,
                            summary))
    f_shared = est.f
    if f_shared is None:
        # Per-frame estimates of f (baseline, paper-pf, pf without a shared f): report their median.
        fs = np.concatenate([states[ok, 4] for states, _, ok in est.per_target]) if est.per_target else np.array([])
        f_shared = float(np.median(fs)) if len(fs) else np.nan
    camera = Camera(float(f_shared), ann.camera.cx, ann.camera.cy, W, H)
    posterior = None
    if any(s is not None for s in summaries) and est.f is not None:
        posterior = TracksPosterior(float(est.f), float(est.f_std),
                                    {k: getattr(cfg, k) for k in TRANSITION_FIELDS}, est.motion)
    return Reconstruction(Tracks(method, params, camera, tuple(tracks), posterior=posterior, ground=est.ground),
                          report, ego_poses)


def honest_status(estimated: NDArray[np.bool_], lines_used: NDArray[np.int64]) -> NDArray[np.str_]:
    """Each frame's status (:mod:`popup.tracks`): ``unobserved`` outside the span of frames with lines,
    ``ok`` where this frame's lines were used, ``predicted`` where an estimate has no lines of its own,
    ``underdetermined`` where the estimator gave none."""
    status = np.where(estimated, np.where(lines_used > 0, OK, PREDICTED), UNDERDETERMINED).astype(object)
    seen = np.flatnonzero(lines_used > 0)
    outside = np.ones(len(status), bool)
    if len(seen):
        outside[seen[0]:seen[-1] + 1] = False
    status[outside] = UNOBSERVED
    return status.astype(str)


def _params(method: str, cfg: Any) -> dict[str, Any]:
    """The configuration written into ``tracks.json``'s ``params``."""
    if method == "paper-pf":
        return {"particles": cfg.particles, "window": cfg.window, "sigma_px": cfg.sigma_px}
    return dict(cfg._asdict())

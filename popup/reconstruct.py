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
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from .annotations import Annotations
from .baseline import BaselineConfig, fit_frame
from .filtering import FilterReport, filter_outliers
from .geometry import Camera
from .likelihood import FrameLines, kernels
from .paper_pf import PaperPFConfig, estimate_frame
from .pf import PFConfig, estimate_target, focal_search
from .files import write_json
from .tracks import OK, UNDERDETERMINED, Track, Tracks, save_tracks

METHODS = ("pf", "paper-pf", "baseline")


class Reconstruction(NamedTuple):
    tracks: Tracks
    filtering: FilterReport

    def summary(self) -> list[str]:
        c = self.filtering
        out = [f"outlier filter: dropped {len(c.dropped_sets)} of {c.sets_total} annotation sets, "
               f"{len(c.dropped_lines)} of {c.lines_total} lines"]
        for t in self.tracks.tracks:
            n_ok = sum(s == OK for s in t.status)
            out.append(f"{t.target}: {n_ok} of {len(t.status)} frames estimated"
                       + ("" if n_ok == len(t.status) else f", {len(t.status) - n_ok} underdetermined"))
        out.append(f"focal length: {self.tracks.camera.f:.1f} px")
        return out


def save_reconstruction(result: Reconstruction, annotations: Path, out: Path) -> tuple[Path, Path]:
    """Write ``out/tracks.json`` (naming its annotations, relative to it) and ``out/filtering.json``."""
    out.mkdir(parents=True, exist_ok=True)
    params = {**result.tracks.params, "annotations": os.path.relpath(Path(annotations).resolve(), out.resolve())}
    save_tracks(result.tracks._replace(params=params), out / "tracks.json")
    write_json(out / "filtering.json", result.filtering.to_json())
    return out / "tracks.json", out / "filtering.json"


def frame_lines(ann: Annotations, target: str) -> list[FrameLines]:
    """The target's kept lines grouped by frame, for every frame of the video in order."""
    out = []
    for fr in ann.video.frames:
        subs = [s for s in ann.submissions if s.frame == fr.index and s.target == target]
        pts = [ln.points for s in subs for ln in s.lines]
        out.append(FrameLines(
            frame=fr.index, time=fr.time,
            points=np.array(pts, dtype=float).reshape(-1, 2, 2),
            entries=np.array([ln.entry for s in subs for ln in s.lines], dtype=np.int64),
            sets=np.array([i for i, s in enumerate(subs) for _ in s.lines], dtype=np.int64),
        ))
    return out


def _progress(total: int, enabled: bool, desc: str) -> tqdm:
    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, file=sys.stderr, leave=False)


def reconstruct(ann: Annotations, method: str = "pf", *, window: int | None = None, particles: int | None = None,
                seed: int = 0, engine: str = "auto", progress: bool = True,
                options: PFConfig | PaperPFConfig | BaselineConfig | None = None) -> Reconstruction:
    """Filter outliers and estimate every target's per-frame state with ``method``.

    ``options`` overrides the method's configuration (the evaluation's
    ablations); ``particles`` and ``window`` (paper-pf), when given, override its fields.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    clean, report = filter_outliers(ann)
    W, H = ann.video.image_size
    cx, cy, f_known = ann.camera.cx, ann.camera.cy, ann.camera.f
    engine_kernels = kernels(engine)
    observations = [(t, frame_lines(clean, t.id)) for t in ann.targets]
    n_frames = len(ann.video.frames)
    params: dict[str, Any] = {"seed": seed, "engine": engine}
    f_std = 0.0 if f_known is not None else np.nan
    f_shared = f_known  # one focal length for the whole video, when a method has one
    estimates = []

    if method == "baseline":
        cfg = options if isinstance(options, BaselineConfig) else BaselineConfig()
        params.update(cfg._asdict())
        bar = _progress(len(observations) * n_frames, progress, "baseline")
        for i, (target, obs) in enumerate(observations):
            rng = np.random.default_rng([seed, i])
            fits = []
            for o in obs:
                fits.append(fit_frame(o, target.dimensions, f_known, cx, cy, cfg, rng))
                bar.update()
            estimates.append((np.array([ft.state for ft in fits]), np.full((n_frames, 5), np.nan),
                              np.array([ft.ok for ft in fits])))
        bar.close()

    elif method == "paper-pf":
        cfg = options if isinstance(options, PaperPFConfig) else PaperPFConfig()
        cfg = cfg._replace(window=window if window is not None else cfg.window,
                           particles=particles or cfg.particles)
        if cfg.window < 1:
            raise ValueError("window must be >= 1")
        params.update({"particles": cfg.particles, "window": cfg.window, "sigma_px": cfg.sigma_px})
        bar = _progress(len(observations) * n_frames, progress, f"paper-pf w{cfg.window}")
        for i, (target, obs) in enumerate(observations):
            rng = np.random.default_rng([seed, i])
            rows = []
            for t in range(n_frames):
                rows.append(estimate_frame(obs, t, target.dimensions, f_known, cx, cy, cfg, rng, engine_kernels))
                bar.update()
            estimates.append((np.array([r.state for r in rows]), np.array([r.std for r in rows]),
                              np.array([r.ok for r in rows])))
        bar.close()

    else:
        cfg = options if isinstance(options, PFConfig) else PFConfig()
        cfg = cfg._replace(particles=particles or cfg.particles)
        params.update(cfg._asdict())
        f_use = f_known
        if f_known is None and cfg.shared_focal:
            usable = [(obs, t.dimensions) for t, obs in observations if any(len(o.entries) for o in obs)]
            if usable:
                with _progress(len(usable), progress, "pf focal length") as bar:
                    f_use, f_std, _, _ = focal_search(usable, cx, cy, cfg, seed, engine_kernels)
                    bar.update(len(usable))
                f_shared = f_use
        bar = _progress(len(observations) * n_frames, progress, "pf")
        for i, (target, obs) in enumerate(observations):
            rng = np.random.default_rng([seed, i])
            est = estimate_target(obs, target.dimensions, f_use, cx, cy, cfg, rng, engine_kernels, f_std)
            estimates.append((est.states, est.std, est.ok))
            bar.update(n_frames)
        bar.close()

    tracks = []
    frames = np.array([fr.index for fr in ann.video.frames], dtype=np.int64)
    times = np.array([fr.time for fr in ann.video.frames])
    for (target, obs), (states, std, ok) in zip(observations, estimates):
        states = np.where(ok[:, None], states, np.nan)
        tracks.append(Track(target.id, target.dimensions, frames, times, states, np.where(ok[:, None], std, np.nan),
                            tuple(OK if k else UNDERDETERMINED for k in ok),
                            np.array([len(o.entries) for o in obs], dtype=np.int64)))
    if f_shared is None:
        # Per-frame estimates of f (baseline, paper-pf, pf without a shared f): report their median.
        fs = np.concatenate([states[ok, 4] for states, _, ok in estimates])
        f_shared = float(np.median(fs)) if len(fs) else np.nan
    camera = Camera(float(f_shared), cx, cy, W, H)
    return Reconstruction(Tracks(method, params, camera, tuple(tracks)), report)

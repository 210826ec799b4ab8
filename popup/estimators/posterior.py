"""Joint posterior samples of whole trajectories, exact for the ``pf`` filter's model.

The filter (:mod:`popup.estimators.pf`) summarises each frame's particle cloud by a Gaussian of
``[x, y, z, vx, vy, vz]`` (its mode's mean and covariance) and an axial Gaussian of the yaw, and
smooths them with the linear constant-velocity transition ``(F, Q)`` (:func:`~popup.estimators.pf.transition`,
Rauch-Tung-Striebel).  Forward-filtering backward-sampling over the same summaries draws whole
trajectories from the very distribution the smoother's means and covariances describe:

    x_{K-1} ~ N(m_{K-1}, P_{K-1}),
    x_k | x_{k+1} ~ N(m_k + J_k (x_{k+1} - F m_k), P_k - J_k F P_k),  J_k = P_k F^T (F P_k F^T + Q)^-1,

and the yaw likewise under its random walk (``yaw_sigma``).  The samples' marginal mean and covariance
are the smoother's, and their frame-to-frame correlation is the model's, so a sampled car that is too
far at one frame stays too far at the next (a per-state std cannot say that).

Every target of a video shares the camera: sample ``k`` of every vehicle is drawn under one focal
length ``f_k ~ N(f, f_std)`` (a box of known size seen in a fixed image is as deep as ``f`` is long and
no further right or down, so its camera-frame depth is multiplied by ``f_k / f``) and, where the
ground's attitude was estimated, one pitch and roll (:func:`camera_draws`).  The summaries are in
the ground frame of the tracks' :class:`~popup.tracks.CameraGround` (the samples are drawn under its
attitude and turned into the camera frame); the scene builder places each sample's static camera
at the sample's attitude (:mod:`popup.scene_builder.builder`), or, for tracks without a ground,
fits it to the sample's boxes.  When the camera's motion was known (:attr:`TracksPosterior.camera_motion
<popup.tracks.TracksPosterior>`), the summaries are in the filter's world and each sampled frame is moved
into that frame's ground frame; a parked track is sampled under the parked transition, and its depth
follows ``f_k`` only as far as its parallax leaves it free (``(f_k / f) ** depth_elasticity``,
:class:`~popup.tracks.FilterSummary`).
:func:`joint_samples` is the entry point.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..geometry import PARKED
from ..tracks import ESTIMATED, FilterSummary, Tracks
from .moving_camera import states_in_frames
from .pf import LINEAR, ForwardPass, PFConfig, rts_smooth, transition

TRANSITION_FIELDS = ("motion", "accel_sigma", "vertical_accel_sigma", "walk_sigma", "y_sigma", "yaw_sigma",
                     "parked_accel_sigma", "parked_yaw_sigma")
"""The :class:`~popup.estimators.pf.PFConfig` fields the transition (and so the sampler) depends on."""


def motion_config(params: dict, summary: FilterSummary | None = None) -> PFConfig:
    """The transition's configuration from a ``tracks.json`` posterior block's ``transition`` (defaults
    elsewhere), for the motion model ``summary`` was filtered with."""
    config = PFConfig(**{k: params[k] for k in TRANSITION_FIELDS if k in params})
    return config.parked() if summary is not None and summary.motion == PARKED else config


def summary_of(fp: ForwardPass, times: NDArray) -> FilterSummary:
    """What a forward pass leaves for sampling: its per-frame Gaussian summaries."""
    return FilterSummary(np.asarray(times, float), fp.mean.copy(), fp.cov.copy(), fp.yaw.copy(), fp.yaw_var.copy())


def smoothed(summary: FilterSummary, config: PFConfig) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The RTS smoother's means ``(K, 6)``, covariances ``(K, 6, 6)``, yaw ``(K,)`` and its variance."""
    K = len(summary.times)
    fp = ForwardPass(summary.mean, summary.cov, summary.yaw, summary.yaw_var, np.zeros((K, 8)), np.zeros((K, 2)), ())
    return rts_smooth(fp, summary.times, config)


def _gaussian(mean: NDArray, cov: NDArray, rng: np.random.Generator) -> NDArray:
    """Rows ``mean (n, d)`` plus draws of ``N(0, cov)``: the symmetric square root, robust to a
    covariance that round-off left a little indefinite."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    root = v * np.sqrt(np.maximum(w, 0.0))
    return mean + rng.standard_normal(mean.shape) @ root.T


def sample_trajectories(summary: FilterSummary, config: PFConfig, n: int,
                        rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``n`` joint draws of one target's whole trajectory: ``(n, K, 6)`` linear states and ``(n, K)``
    unwrapped axial yaw [rad] (forward-filtering backward-sampling)."""
    K = len(summary.times)
    m, P = summary.mean, summary.cov
    x = np.empty((n, K, LINEAR))
    x[:, -1] = _gaussian(np.repeat(m[-1][None], n, 0), P[-1], rng)
    yaw_f = np.unwrap(summary.yaw * 2.0) / 2.0
    yv = summary.yaw_var
    yaw = np.empty((n, K))
    yaw[:, -1] = yaw_f[-1] + np.sqrt(yv[-1]) * rng.standard_normal(n)
    for k in range(K - 2, -1, -1):
        dt = max(summary.times[k + 1] - summary.times[k], 1e-3)
        F, Q = transition(dt, config)
        # pinv, as the smoother: a frame before the first with lines has a flat (1e6) covariance.
        J = P[k] @ F.T @ np.linalg.pinv(F @ P[k] @ F.T + Q)
        mean = m[k] + (x[:, k + 1] - F @ m[k]) @ J.T
        x[:, k] = _gaussian(mean, P[k] - J @ F @ P[k], rng)
        g = yv[k] / (yv[k] + config.yaw_sigma**2 * dt)
        yaw[:, k] = yaw_f[k] + g * (yaw[:, k + 1] - yaw_f[k]) + np.sqrt(max(yv[k] * (1 - g), 0.0)) * \
            rng.standard_normal(n)
    return x, yaw


class JointSamples(NamedTuple):
    """``n`` joint samples of every track of a video: per target, states ``(n, K, 5)`` in
    :data:`popup.tracks.STATE_FIELDS` order (camera frame, NaN where the track has no pose), the
    focal length ``f (n,)`` [px] each sample was drawn under, and its ground's pitch and roll ``(n,)``
    [rad] where the attitude was estimated (None where it was given, level or not modelled)."""

    states: dict[str, NDArray[np.float64]]
    f: NDArray[np.float64]
    seed: int
    pitch: NDArray[np.float64] | None = None
    roll: NDArray[np.float64] | None = None


def camera_draws(tracks: Tracks, n: int, seed: int, batch: int = 0) -> tuple[NDArray, NDArray | None, NDArray | None]:
    """``n`` draws of the camera the tracks share: focal length [px], and pitch and roll [rad] when the
    ground's attitude was estimated (else None), each with its reported mean and std, drawn apart.

    Apart, not along the horizon's trade (:func:`~popup.estimators.pf.focal_std_over_pitch`'s, a
    correlation of about -1 at the reported stds): on the study's pole viewpoints with f unknown
    (``docs/EVALUATION.md``) the errors of f and the pitch correlate -0.76 / -0.88 at 30 deg (riding /
    static) and +0.37 / -0.37 at 15 deg, where f's prior bounds cut the trade short, and the horizon row
    ``f tan(pitch)`` is off by an RMS 47 / 56 and 72 / 57 px.  Drawn apart at the reported stds (f about
    140 px, the pitch 4 deg) its spread is about 104 px at 30 deg and 67 at 15 (wide, and about right);
    along the trade, under 20 px (far too narrow)."""
    post = tracks.posterior
    f = float(post.f) if post is not None and post.f is not None else float(tracks.camera.f)
    f_std = float(post.f_std) if post is not None and np.isfinite(post.f_std) else 0.0
    f_k = np.maximum(f + f_std * np.random.default_rng([seed, batch, 0]).standard_normal(n), 1.0)
    g = tracks.ground
    if g is None or g.attitude != ESTIMATED:
        return f_k, None, None
    z = np.random.default_rng([seed, batch, 2]).standard_normal((n, 2))
    pitch_std, roll_std = float(np.nan_to_num(g.pitch_std)), float(np.nan_to_num(g.roll_std))
    return f_k, g.pitch + pitch_std * z[:, 0], g.roll + roll_std * z[:, 1]


def joint_samples(tracks: Tracks, n: int, seed: int, batch: int = 0) -> JointSamples:
    """``n`` joint posterior samples of every track that carries the filter's summaries (seeded; each
    ``batch`` of one seed its own random numbers, for drawing more).

    A sample's yaw keeps the track's choice of front (front answers, travel): it is the track's yaw plus
    the sampled axial deviation from the smoothed axial yaw.  Tracks without a posterior are left out.
    """
    if n < 1:
        raise ValueError(f"expected at least one sample, found {n}")
    post = tracks.posterior
    if post is None:
        return JointSamples({}, np.full(n, tracks.camera.f), seed)
    f = float(post.f) if post.f is not None else float(tracks.camera.f)
    f_k, pitch_k, roll_k = camera_draws(tracks, n, seed, batch)
    out = {}
    for i, tr in enumerate(tracks.tracks):
        if tr.posterior is None:
            continue
        config = motion_config(post.transition, tr.posterior)
        x, yaw = sample_trajectories(tr.posterior, config, n, np.random.default_rng([seed, batch, 1, i]))
        _, _, yaw_s, _ = smoothed(tr.posterior, config)
        states = np.full((n, len(tr.frames), 5), np.nan)
        pose = tr.has_pose
        pos = x[:, :, :3]
        if post.camera_motion is not None:
            pos = states_in_frames(pos, post.camera_motion)  # the filter's world -> each frame's ground frame
        if tracks.ground is not None:
            # The filter ran in the ground frame (FilterSummary); states are in the camera frame.
            pos = pos @ tracks.ground.camera_from_ground.T
        # A box of known size at a fixed place in the image is as deep as f is long, no further right or
        # down; a parked car under a known motion less so, as far as its parallax pins the depth.
        pos[:, :, 2] *= ((f_k / f) ** tr.posterior.depth_elasticity)[:, None]
        states[:, :, :3] = pos
        # The axial deviation (mod pi, about 0) on top of the track's resolved yaw.
        dev = np.mod(yaw - yaw_s + np.pi / 2, np.pi) - np.pi / 2
        states[:, :, 3] = tr.states[None, :, 3] + dev
        states[:, :, 4] = f_k[:, None]
        states[:, ~pose] = np.nan
        out[tr.target] = states
    return JointSamples(out, f_k, seed, pitch_k, roll_k)

"""Popup's own particle filter (method ``pf``), built to beat the paper's.

What it changes, each switchable in :class:`PFConfig` so the evaluation can
measure its worth:

``shared_focal``
    The focal length is one camera's constant.  It is estimated once for the
    whole video, as the posterior mean of p(f | all lines of all targets)
    (:func:`focal_search`), and the final pass runs with f fixed there.
    Off: ``f`` is a per-particle random walk, as in the paper.
``motion``
    ``"cv"``: constant velocity in all three camera axes driven by white
    acceleration noise (small vertically), scaled by the real time gap
    between sampled frames, so a pitched traffic camera's vehicles, whose
    camera-frame height changes with depth, are followed too;
    ``"random-walk"``: the paper's uncorrelated position noise.  The same
    linear-Gaussian transition ``(F, Q)`` (:func:`transition`) moves the
    particles and drives the smoother.
``smoother``
    Estimates are Rauch-Tung-Striebel smoothed means over the whole clip,
    computed from the filtered particle clouds' Gaussian summaries (yaw as an
    axial, mod-pi, quantity).  Off: the argmax particle of each filtered cloud.
``robust``
    Each line's endpoints are Gaussian about the matched edge with a broad
    outlier component (:func:`popup.likelihood.robust_loglik`).
    Off: the paper's ERR.
``visibility``
    People draw the edges they can see: a line matched to a hidden edge
    costs ``log(hidden_edge)``.  This breaks the depth-reversal (Necker)
    ambiguity, yaw against ``pi - yaw``, that a distant box otherwise has.
``yaw_from_motion``
    A symmetric box's yaw is ambiguous by pi; where the smoothed track moves
    faster than ``min_speed`` roughly along its length, the heading is taken
    pointing along the motion (relative to the camera: right for a static
    camera; the scene builder re-resolves with ego motion when it is known).

``shared_ground``
    Vehicles stand upright on one ground plane shared by all targets, seen by
    the camera at an attitude ``(pitch, roll)`` (:mod:`popup.geometry`'s ground
    frame).  Unless given, the attitude is estimated once for the whole video
    from every line of every target (:func:`ground_search`: the filter's own
    marginal likelihood, f integrated out as in :func:`focal_search`), and the
    particles live in the ground frame, so the motion model's "vertical" is the
    ground normal.  Off: boxes upright in the camera frame (a level camera).

A moving camera's known poses (``world_from_camera`` of :func:`estimate_video`)
    Each target is filtered in the world (:mod:`popup.estimators.moving_camera`), both ``moving`` and
    ``parked`` (:meth:`PFConfig.parked`: nearly still, not turning), and the better by
    ``parked_prior_nats`` is kept (:func:`estimate_motion_model`); parked cars' parallax then gives f
    (:func:`parallax_focal_search`).  The ground and camera-frame focal searches do not use the poses.

``line_correlation``, ``frame_correlation``
    An honest spread (issue 13).  A crowd's lines of one frame share most of their error (every worker
    misjudges the same rounded car body), so each frame's line likelihood is raised to the power
    ``1 / (1 + (n - 1) rho)`` (:func:`line_weight`: n lines are worth that many independent ones); the
    focal length's evidence of a target's frames is discounted the same way across frames, and its std
    is at least the sandwich std of the frames' disagreement (:func:`focal_search`).  Both correlations
    were fitted on the study's tuning clips 0000-0010 and checked on the held-out clips 0011-0020
    (``bench/bench_calibration.py``).  With independent lines (0) the 1-sigma intervals of x and z held
    the truth for about half of the states and f's 2-sigma interval for a quarter of the clips.

Other fixed choices: each frame's likelihood is taken by adaptive tempering
(at most ``temper`` stages, each as large as keeps half the particles
effective, with resampling and kernel roughening of the pose between them);
the initial cloud mixes a uniform prior over :attr:`PFConfig.bounds` with a
proposal from the height lines (``z = f H / h``), and after the first frame the
velocities are drawn afresh from their prior; each frame is summarised by the
mode that holds the best particle; resampling is systematic when the effective
sample size drops below half.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import MOVING, PARKED, Dimensions, camera_from_ground_rotation
from ..tracks import ESTIMATED, GIVEN, LEVEL, CameraGround, CameraMotion
from .engine import Kernels
from .likelihood import paper_err
from .moving_camera import FramePose, camera_motion, covariances_in_frames, frame_poses, states_in_frames
from .observations import BOUNDS, FrameLines, check_config
from .resampling import effective_sample_size, normalised_weights, systematic_resample


class PFConfig(NamedTuple):
    particles: int = 20_000
    shared_focal: bool = True
    motion: str = "cv"  # "cv" or "random-walk"
    smoother: bool = True
    robust: bool = True
    yaw_from_motion: bool = True
    visibility: bool = True
    sigma_px: float = 8.0
    """Endpoint noise of a good line [px] (robust likelihood)."""
    outlier_prob: float = 0.15
    outlier_px: float = 60.0
    """Spread of a gross line's endpoints [px] (robust likelihood)."""
    hidden_edge: float = 0.1
    """Chance that a line is drawn on an edge the camera cannot see (visibility)."""
    accel_sigma: float = 2.0
    """White acceleration noise [m/s^2] (cv)."""
    walk_sigma: float = 3.0
    """Position random-walk noise [m/sqrt(s)] (random-walk)."""
    vertical_accel_sigma: float = 0.3
    """White acceleration noise along the camera's y axis [m/s^2] (cv)."""
    y_sigma: float = 0.1
    """Vertical random walk of the bottom centre [m/sqrt(s)] (random-walk)."""
    yaw_sigma: float = 0.3
    """Yaw random walk [rad/sqrt(s)]: 12 deg of turn at 1 std between frames 0.5 s apart, what the study's
    turning cars do (up to 25-33 deg/s).  Measured with ``bench/bench_calibration.py --particles 10000``
    over seeds 0-2: at 0.15 the yaw's 1/2-std intervals held the truth in 64/85% of the tuning clips' states
    and 53/86% of the held-out ones (cars turning faster than 5 deg/s: 41/73%); at 0.3, 66/91% and 66/94%,
    the held-out median heading error 7.9 to 5.8 deg (tuning 4.2 to 4.8), positions within the seeds'
    spread."""
    f_sigma: float = 10.0
    """Focal random walk when not shared [px/sqrt(s)]."""
    speed_prior: float = 10.0
    """Initial velocity spread across the ground [m/s]."""
    vertical_speed_prior: float = 1.0
    """Initial velocity spread along the camera's y axis [m/s]."""
    world_lateral_speed: float | None = 1.0
    """In the world of a moving camera's poses, the ``moving`` model's velocity spread across the vehicle's
    heading [m/s] (along it: ``speed_prior``), and its velocity turns with its yaw: a car drives along
    its length.  None: the camera frame's velocity, as free sideways as along (:meth:`in_world`).  The
    smoother and the posterior sampler keep the isotropic :func:`transition`, looser across the heading
    than the filter.  On the study's 18 clips with their oxts poses (``bench/bench_ego_poses.py``, each a
    lone moving car): pooled median 1.35 to 1.25 m on the lines' verdict (0002's car no longer parked) and
    1.25 to 1.18 m with each car given moving (camera frame 1.21 m); kitti-0001's parked cars stay parked,
    by 10-19 nats rather than 15-27."""
    world_lateral_accel: float = 0.5
    """White acceleration noise across the heading [m/s^2] in that world (along it: ``accel_sigma``)."""
    lateral_speed_prior: float | None = None
    """Set by :meth:`in_world`: the velocity's spread across the heading [m/s]; None: isotropic."""
    bounds: tuple[tuple[float, float], ...] = ((-60.0, 60.0), (-10.0, 30.0), (1.0, 140.0))
    """Where the initial cloud may put a bottom centre: x, y, z [m].  Wider than the paper's in y, so
    an elevated traffic camera (vehicles far below the optical axis) is covered."""
    search_particles: int = 10_000
    """Particles of the focal-length pass."""
    focal_draws: int = 1_000
    """Posterior draws per frame that score each focal length in the ground search."""
    temper: int = 8
    """Most tempering stages per frame."""
    shrinkage: bool = False
    """Roughen with kernel shrinkage (:func:`roughened_resample`): set by :meth:`parked`."""
    uniform_fraction: float = 0.05
    min_speed: float = 1.5
    """[m/s] below this yaw is not resolved from motion."""
    shared_ground: bool = True
    pitch_grid_deg: tuple[float, ...] = (-5.0, 0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
    """Coarse pitch grid of the ground search [deg]; refined around its best point."""
    local_pitch_deg: tuple[float, ...] = ()
    """Fine pitch offsets of the ground search [deg] around the coarse estimate (none: measured on KITTI
    clips, the filters' evidence is too noisy within +-2 deg, tens of nats, to refine the coarse vertex)."""
    roll_grid_deg: tuple[float, ...] = (-6.0, -3.0, 0.0, 3.0, 6.0)
    """Roll grid of the ground search [deg], at the pitch found."""
    ground_particles: int = 5_000
    """Particles of each coarse pitch's filter in the ground search."""
    level_prior_nats: float = 25.0
    """Log prior odds plus Occam factor of a level camera (pitch = roll = 0) against a tilted one [nats]:
    a ground search keeps the level camera, and otherwise roll = 0, unless an attitude's evidence beats
    it by more (0: never); the level camera is judged on fresh filters with the correlated lines
    (:attr:`level_confirmations`).  Measured on that likelihood (seeds 0-2, KITTI's level clips
    0002/0004/0011/0015 seen by KITTI's camera and through :data:`~popup.study.clips.BARREL_LENS`): the best
    of a search's 15 attitudes beat level by 0-79 nats, the same attitude on fresh filters by -84 to +20;
    15-degree poles (riding and static, f unknown) beat it on fresh filters by 99-409, except a static pole
    over 0004 (0-14: its lines do not tell its pitch)."""
    frame_cap: float = 50.0
    """[nats] a frame's evidence counts at most this far below the best attitude's (:func:`robust_log_evidence`)."""
    fine_particles: int = 5_000
    """Particles of each fine pitch's and roll's filter in the ground search."""
    level_confirmations: int = 2
    """Fresh sets of filters (``fine_particles``, their own random numbers) on which the ground search
    scores the level camera against the attitude it found, for :attr:`level_prior_nats`: the best of many
    noisy scores beats level by the noise alone (the winner's curse), a fresh score of that one attitude
    does not (0: judge on the search's own scores)."""
    height_sigma: float = 0.15
    """Spread of a bottom centre's depth below a camera of known height [m]."""
    shared_height: bool = True
    """With a shared ground and two or more targets, run them again tied to the camera height they imply
    together (:func:`camera_height`), so all stand on one plane."""
    line_correlation: float = 0.15
    """Correlation of the errors of two lines of one frame (:func:`line_weight`): each frame's lines count as
    ``n / (1 + (n - 1) rho)`` independent ones.  Fitted on the study's tuning clips 0000-0010 (with
    ``frame_correlation``: 1-sigma coverage of x and z over the tuning clips' states 0.15, against 0.1
    and 0.3) and checked on the held-out clips 0011-0020 (``bench/bench_calibration.py``); 0 is the
    independent-lines likelihood of before."""
    frame_correlation: float = 0.3
    """Correlation of the focal-length evidence of two frames of one target (:func:`focal_search`): a
    target's ``K`` frames count as ``K / (1 + (K - 1) rho)`` independent ones.  Fitted on the tuning clips
    0000-0010 (f within 2 std in 9 of 11 at 0.3, 6 of 11 at 0), checked on the held-out ones."""
    parked_accel_sigma: float = 0.05
    """White acceleration noise of a ``parked`` vehicle [m/s^2], in all three axes (a camera with known motion:
    :meth:`parked`)."""
    parked_speed_prior: float = 0.3
    """Initial velocity spread of a ``parked`` vehicle [m/s]."""
    parked_yaw_sigma: float = 0.005
    """Yaw random walk of a ``parked`` vehicle [rad/sqrt(s)]: it does not turn, and a sample whose heading
    wanders by esmini's 0.1-rad trajectory filter cannot be replayed."""
    parallax_travel: float = 0.25
    """A parked target joins :func:`parallax_focal_search` when the camera drove at least this fraction of
    its median depth between its first and last frames with lines: less, and its image barely grows (a
    camera waiting at a light, KITTI 0002's: 0.2 m against 28 m, and f went 696 to 601 px on noise)."""
    parallax_targets: int = 2
    """:func:`parallax_focal_search` runs when at least this many targets are parked (and seen with parallax):
    one "parked" car may be a slow one that a parked hypothesis at another depth explains as well (KITTI
    0014's target approaches at 2.5 m/s, is filtered parked by 24 nats, and its parallax alone gave f 612
    px, true 721.5, and 7.6 m errors)."""
    parallax_grid: int = 11
    """Focal lengths over the prior's range (:meth:`PFConfig.focal_range`) at which
    :func:`parallax_focal_search` filters each parked target."""
    parked_shrinkage: bool = True
    """Roughen a ``parked`` vehicle's position with Liu and West's kernel shrinkage (:func:`roughened_resample`):
    it is a static parameter, and plain roughening widens the cloud at every resampling (up to 8 times a
    frame, with tempering), which lets a parked filter follow a moving car for little evidence.  KITTI
    0018's target, driving ahead at about 5 m/s: parked by +13 nats with plain roughening (its filtered
    mean drifting 11 m, where the model allows 2; 7.25 m error), moving by 2 nats with shrinkage (2.06 m;
    by 9 nats, 2.18 m, once the moving car drives along its heading: :attr:`world_lateral_speed`).
    kitti-0001's parked cars with the oxts poses and the crowd's f (``bench/bench_egomotion.py --scenes``):
    median world error 0.89 to 0.33 m, f from their parallax 726.7 +- 49.9 px (true 721.5)."""
    parked_prior_nats: float = 5.0
    """With the camera's motion known each target is filtered both ``moving`` and ``parked`` and the
    parked model is kept when its evidence beats the moving one's by more than this [nats].  Measured on
    kitti-0001 (three parked cars, 10.5 m/s ego): parked by 10-19 nats; the synthetic drive of
    ``tests/test_moving_camera.py``: its car driving away, moving by 230 nats and more."""
    f_bounds: tuple[float, float] | None = None
    """The focal length's prior range [px] (log-uniform); None: the paper's 500-1000 px.
    :func:`popup.estimators.reconstruct.reconstruct` sets it from the frames' width
    (:func:`~popup.estimators.observations.focal_bounds`)."""
    pitch_search_std_deg: float = 4.0
    """The ground search's own error in the pitch [deg], added (in quadrature) to its Laplace std: the search
    scores 5-degree steps and their half steps with filters whose evidence is noisy by tens of nats, and the
    parabola's curvature knows of neither.  Fitted on the study's tuning clips 0000-0010 re-seen from its
    pole viewpoints (RMS pitch error 3.4-5.9 deg, f given or not, riding or static; Laplace std 0.4-0.8
    deg); held-out 2.1-7.2 deg."""
    roll_search_std_deg: float = 1.4
    """The ground search's own error in the roll [deg], added (in quadrature) to its Laplace std as
    :attr:`pitch_search_std_deg` is to the pitch's: the roll grid's 3-degree steps, and a camera kept square
    or not on evidence noisy by tens of nats.  Fitted on the study's tuning clips 0000-0010 re-seen from
    its pole viewpoints (true roll 0; kept square in 78 of 88 runs, the rest 0.3-6 deg off: RMS 1.42 deg,
    against a parabola's std of tenths of a degree); held-out RMS 0.81 deg."""
    level_tilt_std_deg: float = 1.0
    """The pitch's and roll's std [deg] when the ground search keeps the level camera: then the tilt left is
    the road under the vehicles against the camera's own, not the search's error.  A road's cross slope
    is about 2% (1.1 deg), and its grade changes along it; on KITTI's level clips the camera's height
    over the vehicles' plane is off its nominal 1.65 m by an angle of RMS 0.58 deg (tuning clips) and 0.93
    deg (held-out) times their distance.  The camera height's std counts it."""
    min_height: float = 0.5
    """On a shared ground the camera is at least this far above it [m]: a bottom centre less deep below
    the camera is penalised (a one-sided Gaussian of 0.1 m), so an attitude that needs vehicles above the
    camera loses its evidence."""

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first field out of its range."""
        check_config(self, {"particles": 1, "search_particles": 1, "focal_draws": 1, "temper": 1,
                            "ground_particles": 1, "fine_particles": 1, "parallax_grid": 2, "parallax_targets": 1,
                            "level_confirmations": 0},
                     positive=("sigma_px", "outlier_px", "accel_sigma", "walk_sigma", "yaw_sigma", "f_sigma",
                               "parked_accel_sigma", "parked_speed_prior", "parked_yaw_sigma", "world_lateral_accel"))
        if self.world_lateral_speed is not None and not self.world_lateral_speed > 0.0:
            raise InputError(None, "world_lateral_speed", f"expected a speed > 0 [m/s] or null, "
                             f"found {self.world_lateral_speed!r}")
        if self.motion not in ("cv", "random-walk"):
            raise InputError(None, "motion", f"expected 'cv' or 'random-walk', found {self.motion!r}")
        for name in ("line_correlation", "frame_correlation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(None, name, f"expected a correlation in [0, 1], found {getattr(self, name)!r}")
        for name in ("pitch_search_std_deg", "roll_search_std_deg", "level_tilt_std_deg"):
            if not 0.0 <= getattr(self, name) < 90.0:
                raise InputError(None, name, f"expected [0, 90) deg, found {getattr(self, name)!r}")
        if not 0.0 <= self.outlier_prob < 1.0 or not 0.0 <= self.hidden_edge < 1.0:
            raise InputError(None, "outlier_prob", "expected probabilities in [0, 1)")
        if self.f_bounds is not None:
            try:
                lo, hi = (float(v) for v in self.f_bounds)
            except (TypeError, ValueError):
                found = f"found {self.f_bounds!r}"
                raise InputError(None, "f_bounds", f"expected two focal lengths [px], {found}") from None
            if not 0.0 < lo < hi < np.inf:
                raise InputError(None, "f_bounds", f"expected 0 < low < high < inf [px], found {self.f_bounds!r}")

    def focal_range(self) -> tuple[float, float]:
        """:attr:`f_bounds`, or the paper's 500-1000 px when unset [px]."""
        return BOUNDS[4] if self.f_bounds is None else (float(self.f_bounds[0]), float(self.f_bounds[1]))

    def in_world(self) -> PFConfig:
        """This configuration for a ``moving`` vehicle in the world of a moving camera's poses: its velocity
        along its heading (:attr:`world_lateral_speed`).  In the camera frame of a moving camera a car's
        velocity is its own minus the camera's, which has no reason to follow its heading."""
        return self._replace(lateral_speed_prior=self.world_lateral_speed)

    def parked(self) -> PFConfig:
        """This configuration for a vehicle that stands still in the world (``parked_*`` fields)."""
        return self._replace(accel_sigma=self.parked_accel_sigma, yaw_sigma=min(self.yaw_sigma, self.parked_yaw_sigma),
                             vertical_accel_sigma=min(self.vertical_accel_sigma, self.parked_accel_sigma),
                             speed_prior=self.parked_speed_prior,
                             vertical_speed_prior=min(self.vertical_speed_prior, self.parked_speed_prior),
                             shrinkage=self.parked_shrinkage)


# Rows of a particle cloud: position [m], velocity [m/s] in the camera frame, yaw [rad].
X, Y, Z, VX, VY, VZ, YAW = range(7)
LINEAR = 6
"""The rows 0-5 move linearly (:func:`transition`); yaw is a separate random walk."""


class ForwardPass(NamedTuple):
    """Per-frame filtered summaries of one target."""

    mean: NDArray[np.float64]  # (K, 6): x, y, z, vx, vy, vz
    cov: NDArray[np.float64]  # (K, 6, 6)
    yaw: NDArray[np.float64]  # (K,) axial mean in [0, pi)
    yaw_var: NDArray[np.float64]  # (K,)
    argmax: NDArray[np.float64]  # (K, 8): x, y, z, vx, vy, vz, yaw, f of the best particle
    f: NDArray[np.float64]  # (K, 2): mean and std of f over the cloud
    clouds: tuple[NDArray[np.float64], ...]  # per frame with lines: (6, keep) equally weighted posterior draws
    log_evidence: float = 0.0  # log p(all lines of the target | camera), the filter's estimate
    frame_log_evidence: NDArray[np.float64] | None = None  # (K,) each frame's share of it
    predictive: tuple[tuple[NDArray[np.float64], NDArray[np.float64]], ...] = ()
    """Per frame with lines, when asked: the cloud before that frame's lines were weighed in, ``(7, n)``,
    with its log-weights ``(n,)``: a sample of the frame's predictive distribution."""


class TargetEstimate(NamedTuple):
    states: NDArray[np.float64]  # (K, 5) x, y, z, yaw, f
    std: NDArray[np.float64]  # (K, 5)
    ok: NDArray[np.bool_]
    ground_y: NDArray[np.float64]  # (K,) depth of the bottom centre below the camera, along the ground normal [m]
    ground_y_std: NDArray[np.float64]  # (K,)
    forward_pass: ForwardPass | None = None  # the filter's own pass (ground frame, or the world), None without lines
    motion: str = MOVING  # the motion model it was filtered with
    parked_log_odds: float | None = None  # log p(lines | parked) - log p(lines | moving) when both were tried
    depth_elasticity: float = 1.0  # d log z / d log f: how far the depth follows f
    motion_given: bool = False  # the motion model was the user's word, not the evidence's verdict


def transition(dt: float, config: PFConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Linear-Gaussian transition of ``[x, y, z, vx, vy, vz]`` over ``dt`` [s]: ``(F, Q)``.

    Constant velocity in all three camera axes: a vehicle on the ground seen by
    a pitched camera moves in y as well.  Vertical acceleration noise is small
    (``vertical_accel_sigma``), so for a level camera y stays nearly constant.
    """
    F = np.eye(LINEAR)
    Q = np.zeros((LINEAR, LINEAR))
    if config.motion == "cv":
        F[X, VX] = F[Y, VY] = F[Z, VZ] = dt
        block = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        for pos, vel, sigma in ((X, VX, config.accel_sigma), (Y, VY, config.vertical_accel_sigma),
                                (Z, VZ, config.accel_sigma)):
            Q[np.ix_([pos, vel], [pos, vel])] = sigma**2 * block
    else:
        Q[X, X] = Q[Z, Z] = config.walk_sigma**2 * dt
        Q[Y, Y] = config.y_sigma**2 * dt
        Q[VX, VX] = Q[VY, VY] = Q[VZ, VZ] = 1e-12  # velocities unused
    return F, Q


def line_weight(lines: int, rho: float) -> float:
    """The power on a frame's line likelihood: ``1 / (1 + (n - 1) rho)`` for ``n`` lines whose errors are
    correlated ``rho`` (the design effect of equicorrelated errors, Kish), so ``n`` lines carry the
    information of ``n / (1 + (n - 1) rho)`` independent ones.

    The likelihood treats every line as independent, but a crowd's lines of one frame are not: every
    worker sees the same ambiguous car body (where a rounded corner "ends"), so lines on one edge share
    most of their error.  Counted as independent, 15 lines would pin a corner to ``sigma_px / sqrt(15)``
    however far the shared error put it, and the posterior would be over-confident by that factor."""
    return 1.0 / (1.0 + max(lines - 1, 0) * rho)


def in_frame(p: NDArray, pose: FramePose) -> NDArray:
    """World particles ``p`` (rows :data:`X` .. :data:`YAW`) in the ground frame of ``pose``'s frame."""
    q = np.empty_like(p)
    q[[X, Y, Z]] = pose.to_frame(p[[X, Y, Z]])
    q[[VX, VY, VZ]] = pose.to_frame(p[[VX, VY, VZ]], vectors=True)
    q[YAW] = np.mod(p[YAW] - pose.heading, np.pi)
    return q


def from_frame(p: NDArray, pose: FramePose) -> NDArray:
    """Particles ``p`` in the ground frame of ``pose``'s frame, in the world (:func:`in_frame`'s inverse)."""
    q = np.empty_like(p)
    q[[X, Y, Z]] = pose.from_frame(p[[X, Y, Z]])
    q[[VX, VY, VZ]] = pose.from_frame(p[[VX, VY, VZ]], vectors=True)
    q[YAW] = np.mod(p[YAW] + pose.heading, np.pi)
    return q


def _frame_loglik(p: NDArray, f: NDArray, obs: FrameLines, dims: Dimensions, cx: float, cy: float,
                  config: PFConfig, kernels: Kernels, ground: NDArray | None = None,
                  height: float | None = None, pose: FramePose | None = None) -> NDArray:
    """Log-likelihood of a frame's lines for particles ``p`` (ground frame; ``ground`` the camera-from-ground
    rotation, None for a level camera; with a moving camera's ``pose``, the world); ``height`` [m], when
    known, ties every bottom centre to the ground."""
    if pose is not None:
        p = in_frame(p, pose)
    hidden = -2.0 * config.sigma_px**2 * np.log(config.hidden_edge) if config.visibility else 0.0
    power = line_weight(len(obs.entries), config.line_correlation)
    x, y, z = p[X], p[Y], p[Z]
    extra = {}
    if ground is not None:
        x, y, z = ground @ p[[X, Y, Z]]
        extra = {"ground": ground}
    if config.robust:
        ll = kernels.robust(x, y, z, p[YAW], f, dims, cx, cy, obs.points, obs.entries, hidden,
                            config.sigma_px, config.outlier_prob, config.outlier_px, **extra)
    else:
        r2, dlen = kernels.residuals(x, y, z, p[YAW], f, dims, cx, cy, obs.points, obs.entries, hidden, **extra)
        assert dlen is not None  # residuals computes lengths by default
        ll = np.log(paper_err(r2, dlen) + 1e-300)
    if power != 1.0:
        ll = power * ll
    if height is not None:
        ll = ll - 0.5 * ((p[Y] - height) / config.height_sigma) ** 2
    elif ground is not None:
        ll = ll - 0.5 * (np.maximum(config.min_height - p[Y], 0.0) / 0.1) ** 2
    return ll


def _initial_cloud(obs: FrameLines, dims: Dimensions, f: NDArray, cx: float, cy: float, n: int,
                   config: PFConfig, rng: np.random.Generator, ground: NDArray | None = None,
                   pose: FramePose | None = None) -> NDArray:
    """Rows as :data:`X` ... :data:`YAW`; a mix of the bounds-uniform prior (ground frame) and a height-line
    proposal (made in the camera frame, then turned into the ground frame); with ``pose``, in the world."""
    bounds = np.array(config.bounds)
    lo, hi = bounds.T
    p = np.zeros((7, n))  # the yaw 0 until drawn: velocities along the heading are redrawn at the first frame
    p[[X, Y, Z]] = lo[:3, None] + (hi - lo)[:3, None] * rng.random((3, n))
    _draw_velocities(p, config, rng)
    p[YAW] = np.pi * rng.random(n)
    heights = obs.points[obs.entries == 2]
    if len(heights):
        k = int(n * (1 - config.uniform_fraction))
        pick = heights[rng.integers(len(heights), size=k)]
        h_px = np.maximum(np.hypot(*(pick[:, 1] - pick[:, 0]).T), 1.0)
        bottom = np.where((pick[:, 1, 1] > pick[:, 0, 1])[:, None], pick[:, 1], pick[:, 0])
        fk = f[:k]
        z = np.clip(fk * dims.height / h_px * np.exp(0.1 * rng.standard_normal(k)), *bounds[2])
        p[Z, :k] = z
        p[X, :k] = np.clip((bottom[:, 0] - cx) * z / fk + dims.width * rng.standard_normal(k), *bounds[0])
        p[Y, :k] = np.clip((bottom[:, 1] - cy) * z / fk + 0.2 * rng.standard_normal(k), *bounds[1])
        if ground is not None:
            p[[X, Y, Z], :k] = ground.T @ p[[X, Y, Z], :k]
    return p if pose is None else from_frame(p, pose)


def _draw_velocities(p: NDArray, config: PFConfig, rng: np.random.Generator) -> None:
    """Velocities from their prior, in place: ``speed_prior`` across the ground, less vertically; with
    :attr:`PFConfig.lateral_speed_prior`, ``speed_prior`` along each particle's heading and that across."""
    n = p.shape[1]
    if config.lateral_speed_prior is None:
        p[[VX, VZ]] = config.speed_prior * rng.standard_normal((2, n))
    else:
        along = config.speed_prior * rng.standard_normal((n,))
        across = config.lateral_speed_prior * rng.standard_normal((n,))
        p[[VX, VZ]] = _from_heading(along, across, p[YAW])
    p[VY] = config.vertical_speed_prior * rng.standard_normal(n)


def _from_heading(along: NDArray, across: NDArray, yaw: NDArray) -> NDArray[np.float64]:
    """Ground-plane vectors ``(2, n)`` (x, z) from their components along the heading ``(cos yaw, -sin yaw)``
    and across it ``(sin yaw, cos yaw)`` (:mod:`popup.geometry`'s yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([along * c + across * s, -along * s + across * c])


def _near(p: NDArray, i: int) -> NDArray[np.bool_]:
    """Particles in the mode of particle ``i``: within 3 scaled units in position and 30 deg in yaw.

    Scales: 1 m across, 0.3 m vertically, 10% of the depth along the view.
    """
    scale = np.array([1.0, 0.3, 0.1 * max(p[Z, i], 1.0)])
    d2 = (((p[:3] - p[:3, i : i + 1]) / scale[:, None]) ** 2).sum(axis=0)
    dyaw = np.abs(np.angle(np.exp(2j * (p[YAW] - p[YAW, i])))) / 2
    return (d2 < 9.0) & (dyaw < np.radians(30.0))


class Cloud(NamedTuple):
    """A weighted particle cloud: states ``(7, n)`` (rows :data:`X` .. :data:`YAW`; positions and velocities in
    the ground frame, which is the camera frame for a level camera), focal lengths ``(n,)`` [px], log-weights
    ``(n,)``, and the log marginal likelihood of the lines weighed in so far."""

    p: NDArray[np.float64]
    fs: NDArray[np.float64]
    log_w: NDArray[np.float64]
    log_z: float = 0.0


class Summary(NamedTuple):
    """One frame of a forward pass: the best particle, the mode's linear mean/cov, axial yaw, f's mean/std."""

    best: NDArray[np.float64]  # (8,)
    mean: NDArray[np.float64]  # (LINEAR,)
    cov: NDArray[np.float64]  # (LINEAR, LINEAR)
    yaw: float
    yaw_var: float
    f_stats: NDArray[np.float64]  # (2,)


def roughened_resample(cloud: Cloud, rng: np.random.Generator, shrinkage: bool = False) -> Cloud:
    """Systematic resampling, then Gaussian roughening of the pose (not the velocities); weights reset.

    With ``shrinkage`` each resampled position is first drawn towards the cloud's weighted mean by
    ``sqrt(1 - h^2)`` (Liu and West 2001), so the jitter keeps the cloud's spread instead of widening it:
    for a position that is a static parameter, as a parked car's is."""
    p, fs, log_w, _ = cloud
    n = len(log_w)
    w = normalised_weights(log_w)
    idx = systematic_resample(log_w, rng)
    # Roughen the pose only (Silverman's factor for 4 dimensions): jittering the
    # velocities too would keep them from ever being learnt.
    h = (4.0 / (n * 6)) ** (1.0 / 8)
    mean = p @ w
    std = np.sqrt(np.maximum(((p - mean[:, None]) ** 2) @ w, 1e-12))
    std[[VX, VY, VZ]] = 0.0
    jitter = h * std[:, None] * rng.standard_normal(p.shape)
    p = p[:, idx]
    if shrinkage:
        # The position only: the yaw's cloud can hold two modes (length and width swapped), which
        # shrinking would merge into a heading between them.
        pos = [X, Y, Z]
        p[pos] = mean[pos, None] + np.sqrt(1.0 - h * h) * (p[pos] - mean[pos, None])
    p = p + jitter
    p[YAW] = np.mod(p[YAW], np.pi)
    return Cloud(p, fs[idx], np.zeros(n), cloud.log_z)


def predict(cloud: Cloud, dt: float, config: PFConfig, f_walk: tuple[float, float] | None,
            rng: np.random.Generator) -> Cloud:
    """Move every particle ``dt`` [s] by the motion model; ``f_walk`` (bounds [px]) when f is in the state."""
    p, fs, log_w, log_z = cloud
    n = len(log_w)
    F, Q = transition(dt, config)
    if config.lateral_speed_prior is not None and config.motion == "cv":
        return _predict_along_heading(cloud, dt, config, f_walk, rng, F, Q)
    L = np.linalg.cholesky(Q + 1e-12 * np.eye(LINEAR))
    p[:LINEAR] = F @ p[:LINEAR] + L @ rng.standard_normal((LINEAR, n))
    p[YAW] = np.mod(p[YAW] + config.yaw_sigma * np.sqrt(dt) * rng.standard_normal(n), np.pi)
    if f_walk is not None:
        fs = np.clip(fs + config.f_sigma * np.sqrt(dt) * rng.standard_normal(n), *f_walk)
    return Cloud(p, fs, log_w, log_z)


def _predict_along_heading(cloud: Cloud, dt: float, config: PFConfig, f_walk: tuple[float, float] | None,
                           rng: np.random.Generator, F: NDArray, Q: NDArray) -> Cloud:
    """:func:`predict` for a car that drives along its length: the yaw walks and the velocity turns with
    it, then the acceleration (constant over ``dt``) is ``accel_sigma`` along the new heading and
    :attr:`PFConfig.world_lateral_accel` across it; vertically as :func:`transition` says."""
    p, fs, log_w, log_z = cloud
    n = len(log_w)
    turn = config.yaw_sigma * np.sqrt(dt) * rng.standard_normal(n)
    p[[VX, VZ]] = _from_heading(*_to_heading(p[VX], p[VZ], p[YAW]), p[YAW] + turn)
    p[YAW] = np.mod(p[YAW] + turn, np.pi)
    accel = _from_heading(config.accel_sigma * rng.standard_normal(n),
                          config.world_lateral_accel * rng.standard_normal(n), p[YAW])
    p[[X, Z]] += p[[VX, VZ]] * dt + 0.5 * dt * dt * accel
    p[[VX, VZ]] += dt * accel
    vertical = np.linalg.cholesky(Q[np.ix_([Y, VY], [Y, VY])] + 1e-12 * np.eye(2))
    p[[Y, VY]] = F[np.ix_([Y, VY], [Y, VY])] @ p[[Y, VY]] + vertical @ rng.standard_normal((2, n))
    if f_walk is not None:
        fs = np.clip(fs + config.f_sigma * np.sqrt(dt) * rng.standard_normal(n), *f_walk)
    return Cloud(p, fs, log_w, log_z)


def _to_heading(vx: NDArray, vz: NDArray, yaw: NDArray) -> tuple[NDArray, NDArray]:
    """The inverse of :func:`_from_heading`: components along and across the heading."""
    c, s = np.cos(yaw), np.sin(yaw)
    return vx * c - vz * s, vx * s + vz * c


def tempered_update(cloud: Cloud, obs: FrameLines, dims: Dimensions, cx: float, cy: float, config: PFConfig,
                    kernels: Kernels, rng: np.random.Generator, ground: NDArray | None = None,
                    height: float | None = None, pose: FramePose | None = None) -> Cloud:
    """Weight by the frame's lines in the largest powers that keep half the particles effective,
    resampling and roughening between the stages (adaptive tempering); each stage adds its
    normalising constant to ``log_z``."""
    n = len(cloud.log_w)
    done = 0.0
    for stage in range(config.temper):
        if stage:
            cloud = roughened_resample(cloud, rng, config.shrinkage)
        ll = _frame_loglik(cloud.p, cloud.fs, obs, dims, cx, cy, config, kernels, ground, height, pose)
        phi = 1.0 - done
        if stage < config.temper - 1 and effective_sample_size(cloud.log_w + phi * ll) < n / 2:
            lo_phi, hi_phi = 0.0, phi
            for _ in range(12):
                mid = 0.5 * (lo_phi + hi_phi)
                lo_phi, hi_phi = (mid, hi_phi) if effective_sample_size(cloud.log_w + mid * ll) >= n / 2 \
                    else (lo_phi, mid)
            phi = max(lo_phi, 1e-3)
        norm = cloud.log_w - np.logaddexp.reduce(cloud.log_w)
        cloud = cloud._replace(log_w=cloud.log_w + phi * ll,
                               log_z=cloud.log_z + float(np.logaddexp.reduce(norm + phi * ll)))
        done += phi
        if done >= 1.0 - 1e-9:
            break
    return cloud


def summarise(cloud: Cloud, pose: FramePose | None = None) -> Summary:
    """The frame's summary of the mode that holds the best particle: the cloud can keep a second
    mode (another depth, the mirrored yaw) and its plain mean would fall between.  With a moving
    camera's ``pose`` the mode is judged by the depth in that frame."""
    p, fs, log_w, _ = cloud
    w = normalised_weights(log_w)
    i = int(np.argmax(w))
    wl = w * _near(p if pose is None else in_frame(p, pose), i)
    wl /= wl.sum()
    mean = p[:LINEAR] @ wl
    d = p[:LINEAR] - mean[:, None]
    c2 = np.sum(wl * np.exp(2j * p[YAW]))
    f_var = max(float(((fs - fs @ w) ** 2) @ w), 0.0)
    return Summary(np.array([*p[:, i], fs[i]]), mean, (d * wl) @ d.T, float(np.mod(0.5 * np.angle(c2), np.pi)),
                   max(-0.5 * float(np.log(max(float(abs(c2)), 1e-12))), 1e-8),  # axial variance
                   np.array([fs @ w, np.sqrt(f_var)]))


def forward(obs: list[FrameLines], dims: Dimensions, f: float | str, cx: float, cy: float,
            n: int, config: PFConfig, rng: np.random.Generator,
            kernels: Kernels, keep: int = 0, ground: NDArray | None = None,
            height: float | None = None, keep_predictive: bool = False,
            poses: tuple[FramePose, ...] | None = None) -> ForwardPass:
    """Filter one target through its frames (states in the ground frame of ``ground``, the
    camera-from-ground rotation; None: a level camera, the camera frame; with a moving camera's ``poses``,
    one per frame, in their world: :mod:`popup.estimators.moving_camera`).

    ``f`` is a known focal length [px] or ``"walk"`` (a per-particle random
    walk, as in the paper).  ``keep`` > 0 also returns that many posterior
    draws per frame with lines, and ``keep_predictive`` each such frame's predictive cloud (for
    :func:`focal_search`).  ``height`` [m],
    when known, ties the bottom centres to the ground below the camera.
    """
    K = len(obs)
    f_lo, f_hi = config.focal_range()
    in_state = f == "walk"
    fs = np.exp(rng.uniform(np.log(f_lo), np.log(f_hi), n)) if in_state else np.full(n, float(f))
    clouds = []
    first = next((k for k, o in enumerate(obs) if len(o.entries)), 0)
    cloud = Cloud(_initial_cloud(obs[first], dims, fs, cx, cy, n, config, rng, ground,
                                 None if poses is None else poses[first]), fs, np.zeros(n))
    mean = np.zeros((K, LINEAR))
    cov = np.zeros((K, LINEAR, LINEAR))
    yaw = np.zeros(K)
    yaw_var = np.zeros(K)
    best = np.zeros((K, 8))
    f_stats = np.zeros((K, 2))
    # Frames before the first with lines carry no information: a flat summary lets
    # the smoother extrapolate back into them.
    cov[:first] = 1e6 * np.eye(LINEAR)
    yaw_var[:first] = 1e3
    frame_z = np.zeros(K)
    predictive: list[tuple[NDArray, NDArray]] = []

    for k in range(first, K):
        if k > first:
            cloud = predict(cloud, max(obs[k].time - obs[k - 1].time, 1e-3), config,
                            (f_lo, f_hi) if in_state else None, rng)
        if len(obs[k].entries):
            if keep_predictive:
                predictive.append((cloud.p.copy(), cloud.log_w.copy()))
            before = cloud.log_z
            cloud = tempered_update(cloud, obs[k], dims, cx, cy, config, kernels, rng, ground, height,
                                    None if poses is None else poses[k])
            frame_z[k] = cloud.log_z - before
            if k == first:
                # One frame says nothing about velocity: resample the pose and draw the
                # velocity afresh from its prior, so the cloud keeps every speed.
                cloud = roughened_resample(cloud, rng, config.shrinkage)
                _draw_velocities(cloud.p, config, rng)
        best[k], mean[k], cov[k], yaw[k], yaw_var[k], f_stats[k] = summarise(cloud, None if poses is None else poses[k])
        if keep and len(obs[k].entries):
            draw = systematic_resample(cloud.log_w, rng)[:: max(n // keep, 1)]
            clouds.append(cloud.p[:, draw].copy())
        if effective_sample_size(cloud.log_w) < n / 2 and k < K - 1:
            cloud = roughened_resample(cloud, rng, config.shrinkage)
    best[:first] = best[first]
    f_stats[:first] = f_stats[first]
    return ForwardPass(mean, cov, yaw, yaw_var, best, f_stats, tuple(clouds), cloud.log_z, frame_z,
                       tuple(predictive))


def rts_smooth(fp: ForwardPass, times: NDArray, config: PFConfig) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """RTS-smoothed ``[x, y, z, vx, vy, vz]`` means and covariances, and smoothed axial yaw and its variance."""
    K = len(times)
    m = fp.mean.copy()
    P = fp.cov.copy()
    yaw = np.unwrap(fp.yaw * 2.0) / 2.0
    yv = fp.yaw_var.copy()
    for k in range(K - 2, -1, -1):
        dt = max(times[k + 1] - times[k], 1e-3)
        F, Q = transition(dt, config)
        P_pred = F @ P[k] @ F.T + Q
        G = P[k] @ F.T @ np.linalg.pinv(P_pred)
        m[k] = m[k] + G @ (m[k + 1] - F @ m[k])
        P[k] = P[k] + G @ (P[k + 1] - P_pred) @ G.T
        yv_pred = yv[k] + config.yaw_sigma**2 * dt
        g = yv[k] / yv_pred
        yaw[k] = yaw[k] + g * (yaw[k + 1] - yaw[k])
        yv[k] = yv[k] + g**2 * (yv[k + 1] - yv_pred)
    return m, P, yaw, yv


def resolve_yaw(yaw: NDArray, velocity: NDArray, min_speed: float) -> NDArray:
    """Pick ``yaw`` or ``yaw + pi`` so the heading points along the x-z velocity where moving."""
    heading = np.stack([np.cos(yaw), -np.sin(yaw)], axis=1)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    along = np.abs(np.sum(heading * velocity, axis=1)) > np.cos(np.radians(45.0)) * speed
    moving = (speed > min_speed) & along
    flip = np.sum(heading * velocity, axis=1) < 0
    if not moving.any():
        return yaw
    # Frames that do not move take the choice of the nearest moving frame.
    idx = np.flatnonzero(moving)
    nearest = idx[np.argmin(np.abs(np.arange(len(yaw))[:, None] - idx[None, :]), axis=1)]
    return yaw + np.pi * flip[nearest]


def estimate_target(obs: list[FrameLines], dims: Dimensions, f: float | None, cx: float, cy: float,
                    config: PFConfig, rng: np.random.Generator,
                    kernels: Kernels, f_std: float = np.nan, ground: NDArray | None = None,
                    height: float | None = None, motion: CameraMotion | None = None,
                    model: str = MOVING, elasticity: float = 1.0) -> TargetEstimate:
    """States for one target's frames with a known (or per-particle, if None) focal length.

    ``ground`` is the camera-from-ground rotation (None: level camera) and ``height`` [m] the camera's
    known height over the ground, if any; ``motion``, when the camera's motion is known, one entry per
    frame (the filter then runs in its world, with the ``model`` of motion, ``moving`` or ``parked``);
    ``elasticity`` is how far the depth follows f (``d log z / d log f``: 1 but for a parked car whose
    parallax pins it, :func:`parallax_focal_search`), so how much of f's std goes into it.
    States are bottom centres in the camera frame and the yaw
    about the ground normal (:mod:`popup.geometry`); ``ground_y`` is each frame's ground-frame depth of
    the bottom centre below the camera [m] (the camera height it implies) and ``ground_y_std`` its std.
    """
    K = len(obs)
    if not any(len(o.entries) for o in obs):
        return TargetEstimate(np.full((K, 5), np.nan), np.full((K, 5), np.nan), np.zeros(K, dtype=bool),
                              np.full(K, np.nan), np.full(K, np.nan))
    times = np.array([o.time for o in obs])
    run = config.parked() if model == PARKED else config.in_world() if motion is not None else config
    fp = forward(obs, dims, "walk" if f is None else f, cx, cy, config.particles, run, rng,
                 kernels, ground=ground, height=height, poses=None if motion is None else frame_poses(motion))
    if config.smoother:
        m, P, yaw, yv = rts_smooth(fp, times, run)
        pos, vel, pos_cov = m[:, :3], m[:, 3:LINEAR], P[:, :3, :3]
    else:
        pos, vel, pos_cov = fp.argmax[:, :3], fp.argmax[:, 3:LINEAR], fp.cov[:, :3, :3]
        yaw, yv = fp.argmax[:, YAW], fp.yaw_var
    if motion is not None:
        # The filter's world -> each frame's ground frame.
        pos, vel = states_in_frames(pos, motion), states_in_frames(vel, motion, vectors=True)
        pos_cov, yaw = covariances_in_frames(pos_cov, motion), yaw - motion.heading
    states = np.zeros((K, 5))
    std = np.zeros((K, 5))
    states[:, :3] = pos
    std[:, :3] = np.sqrt(np.maximum(np.diagonal(pos_cov, axis1=1, axis2=2), 0.0))
    states[:, 3] = yaw
    std[:, 3] = np.sqrt(yv)
    if config.yaw_from_motion and config.motion == "cv":
        states[:, 3] = resolve_yaw(states[:, 3], vel[:, [0, 2]], config.min_speed)
    states[:, 3] = np.mod(states[:, 3] + np.pi, 2 * np.pi) - np.pi
    ground_y, ground_y_std = states[:, 1].copy(), std[:, 1].copy()
    if ground is not None:
        # Ground frame -> camera frame, the covariance's diagonal with it.
        states[:, :3] = states[:, :3] @ ground.T
        std[:, :3] = np.sqrt(np.maximum(np.einsum("ij,kjl,il->ki", ground, pos_cov, ground), 0.0))
    if f is None:
        states[:, 4] = fp.f[:, 0] if config.smoother else fp.argmax[:, 7]
        std[:, 4] = fp.f[:, 1]
    else:
        states[:, 4] = f
        std[:, 4] = f_std
        if np.isfinite(f_std):
            # A box of known size at a fixed place in the image is as deep as f is long, and no further
            # right or down (x = z (u - cx) / f): f's uncertainty goes into the camera-frame depth alone
            # (measured: a 10% longer f with the depth scaled moves the corners of a car 20 m away by
            # 2 px; with x, y, z all scaled, as before, by 18 px), less where parallax pins the depth.
            spread = elasticity * states[:, 2] * f_std / f
            std[:, 2] = np.hypot(std[:, 2], spread)
            normal_z = 0.0 if ground is None else float(ground[2, 1])  # the ground normal's depth component
            ground_y_std = np.hypot(ground_y_std, normal_z * spread)
    return TargetEstimate(states, std, np.ones(K, dtype=bool), ground_y, ground_y_std, fp, model,
                          depth_elasticity=elasticity)


def estimate_motion_model(obs: list[FrameLines], dims: Dimensions, f: float | None, cx: float, cy: float,
                          config: PFConfig, seed: list[int], kernels: Kernels, f_std: float,
                          ground: NDArray | None, height: float | None, motion: CameraMotion,
                          elasticity: float = 1.0, given: str | None = None) -> TargetEstimate:
    """One target under a camera of known ``motion``, filtered ``moving`` and ``parked`` (each seeded
    ``seed``; ``elasticity``, the parked depth's ``d log z / d log f``); the parked estimate when its
    evidence beats the moving one's by ``parked_prior_nats``, or the ``given`` model's (the user's word;
    the odds are still reported)."""
    runs = {model: estimate_target(obs, dims, f, cx, cy, config, np.random.default_rng(seed), kernels, f_std,
                                   ground, height, motion, model, elasticity if model == PARKED else 1.0)
            for model in (MOVING, PARKED)}
    moving, parked = runs[MOVING], runs[PARKED]
    if moving.forward_pass is None or parked.forward_pass is None:
        return runs[given or MOVING]._replace(motion_given=given is not None)
    odds = parked.forward_pass.log_evidence - moving.forward_pass.log_evidence
    if given is not None:
        return runs[given]._replace(parked_log_odds=float(odds), motion_given=True)
    best = parked if odds > config.parked_prior_nats else moving
    return best._replace(parked_log_odds=float(odds))


def depth_scaled(p: NDArray, a: float, ground: NDArray | None) -> NDArray:
    """Particles ``p`` (ground frame) with their camera-frame depth and depth rate multiplied by ``a``.

    A box of known size seen at a fixed place in the image, with focal length ``a f``, is ``a`` times as
    deep and exactly as far right and down (``x = z (u - cx) / f``): only the depth scales with f."""
    out = p.copy()
    rot = np.eye(3) if ground is None else ground
    for rows in ([X, Y, Z], [VX, VY, VZ]):
        cam = rot @ p[rows]
        cam[2] *= a
        out[rows] = rot.T @ cam
    return out


def _scaled_logliks(cloud: NDArray, o: FrameLines, dims: Dimensions, f0: float, grid: NDArray, cx: float,
                    cy: float, config: PFConfig, kernels: Kernels, ground: NDArray | None) -> NDArray:
    """A frame's line log-likelihoods of ``cloud`` (drawn at ``f0``) at each focal length of ``grid`` [px],
    the depth scaled with it (:func:`depth_scaled`), shape ``(len(grid), m)``; row ``-1`` is at ``f0``."""
    m = cloud.shape[1]
    rows = [_frame_loglik(depth_scaled(cloud, fg / f0, ground), np.full(m, fg), o, dims, cx, cy, config, kernels,
                          ground) for fg in grid]
    return np.array([*rows, _frame_loglik(cloud, np.full(m, f0), o, dims, cx, cy, config, kernels, ground)])


def _focal_log_bf_predictive(fp: ForwardPass, obs: list[FrameLines], dims: Dimensions, f0: float, grid: NDArray,
                             cx: float, cy: float, config: PFConfig, kernels: Kernels,
                             ground: NDArray | None) -> NDArray:
    """``log p(lines | f) / p(lines | f0)`` of one target frame by frame (frames with lines), shape
    ``(frames, len(grid))``: each frame's predictive draws at ``f0`` (:attr:`ForwardPass.predictive`),
    their depth scaled by ``f / f0`` (:func:`depth_scaled`), weigh that frame's lines at f and at f0, and
    the ratio of the two weighted means is the ratio of the frame's evidences (both integrals over the
    same predictive sample, so the estimate is consistent whatever the sample's spread)."""
    informative = [o for o in obs if len(o.entries)]
    out = np.zeros((len(informative), len(grid)))
    for row, (o, (cloud, log_w)) in enumerate(zip(informative, fp.predictive)):
        ll = _scaled_logliks(cloud, o, dims, f0, grid, cx, cy, config, kernels, ground)
        z = np.logaddexp.reduce(log_w + ll, axis=1)  # the normalisation of log_w cancels in the ratio
        out[row] = z[:-1] - z[-1]
    return out


def _focal_log_bf_frames(fp: ForwardPass, obs: list[FrameLines], dims: Dimensions, f0: float, grid: NDArray,
                         cx: float, cy: float, config: PFConfig, kernels: Kernels,
                         ground: NDArray | None) -> NDArray:
    """``log p(lines | f) / p(lines | f0)`` of one target frame by frame (frames with lines), shape
    ``(frames, len(grid))`` [px], from ``fp``'s posterior draws at ``f0``, their depth scaled by ``f / f0``
    (an importance sample: cheap, and biased against ``f0`` by the roughened clouds, see
    :func:`focal_search`; the ground search compares attitudes with it, each at its best f)."""
    informative = [o for o in obs if len(o.entries)]
    out = np.zeros((len(informative), len(grid)))
    for row, (o, cloud) in enumerate(zip(informative, fp.clouds)):
        ll = _scaled_logliks(cloud, o, dims, f0, grid, cx, cy, config, kernels, ground)
        out[row] = np.logaddexp.reduce(ll[:-1] - ll[-1], axis=1) - np.log(cloud.shape[1])
    return out


def _no_progress(runs: int) -> None:
    """The default ``progress`` of the searches: nobody is told."""


def focal_search(observations: list[tuple[list[FrameLines], Dimensions]], cx: float, cy: float,
                 config: PFConfig, seed: int, kernels: Kernels, ground: NDArray | None = None,
                 progress: Callable[[int], None] = _no_progress) -> tuple[float, float, NDArray, NDArray]:
    """Shared focal length [px] by its posterior mean: ``(f, std, grid, log_posterior)``.

    For a box of known size, ``(z, f) -> a (z, f)`` (camera-frame depth; x and y
    kept) changes the projection only through perspective, so one filter run at
    a reference focal length ``f0`` serves every f: each frame's predictive draws,
    their depth scaled by ``f / f0`` (:func:`depth_scaled`), estimate that frame's
    Bayes factor ``p(lines | f) / p(lines | f0)``
    (:func:`_focal_log_bf_predictive`).  The factors of all frames and all targets
    (they share the camera) are multiplied with a log-uniform prior over the
    prior's range (:meth:`PFConfig.focal_range`); the likelihood is often nearly flat in f, and then the
    posterior mean stays near the prior's centre.

    The std is the larger of that posterior's and the sandwich (Godambe) std of its mode, ``sqrt(J) / H``
    in ``log f`` with ``H`` the posterior's precision and ``J`` the sum of the frames' squared slopes
    there: where the frames disagree about f more than independent frames of the model would (their
    errors share a cause the model does not have: the lines' matching to the nearest edge, the motion
    model), the product of their factors is over-confident, and the spread of their slopes says by how
    much.  (Measured on the study's tuning clips: f errors of 10-60 px against a posterior std of 2-20 px.)
    ``ground`` is the camera-from-ground rotation of the ground the boxes stand on (None: level).
    """
    lo, hi = config.focal_range()
    f0 = float(np.sqrt(lo * hi))
    grid = np.geomspace(lo, hi, 21)
    frames = []
    for i, (obs, dims) in enumerate(observations):
        rng = np.random.default_rng([seed, i, 1])
        fp = forward(obs, dims, f0, cx, cy, config.search_particles, config, rng, kernels,
                     keep=config.focal_draws, ground=ground, keep_predictive=True)
        bf = _focal_log_bf_predictive(fp, obs, dims, f0, grid, cx, cy, config, kernels, ground)
        frames.append(line_weight(len(bf), config.frame_correlation) * bf)
        progress(1)
    per_frame = np.concatenate(frames)  # (frames, grid)
    f_best, f_std, var_u, fine, log_post = _log_uniform_posterior(grid, per_frame.sum(axis=0), (lo, hi))
    u_best = float(np.log(f_best))
    slopes = np.array([np.interp(u_best, np.log(grid), np.gradient(row, np.log(grid))) for row in per_frame])
    sandwich = var_u * float(np.sqrt(np.sum(slopes**2)))  # sqrt(J) / H in log f
    # Never wider than the prior itself: f lies within the bounds whatever the frames' disagreement.
    return f_best, min(max(f_std, f_best * sandwich), focal_prior_std((lo, hi))), fine, log_post


def _log_uniform_posterior(grid: NDArray, log_lik: NDArray,
                           bounds: tuple[float, float]) -> tuple[float, float, float, NDArray, NDArray]:
    """f's posterior under the log-uniform prior over ``bounds`` [px] from its log-likelihood at ``grid``
    [px] (interpolated in log f): its mean [px] (the exponential of the mean log f), std [px], the variance
    of log f, and the fine grid [px] with its log posterior."""
    lo, hi = bounds
    fine = np.geomspace(lo, hi, 400)
    u = np.log(fine)
    log_post = np.interp(u, np.log(grid), log_lik)  # log-uniform prior: flat in log f
    post = np.exp(log_post - log_post.max())
    post /= post.sum()
    u_best = float(u @ post)
    f_best = float(np.exp(u_best))
    return (f_best, float(np.sqrt(((fine - f_best) ** 2) @ post)), float(((u - u_best) ** 2) @ post), fine,
            log_post)


class ParallaxSearch(NamedTuple):
    """:func:`parallax_focal_search`'s answer: f and its std [px], the fine grid [px] with its log posterior,
    and each parked target's depth elasticity ``d log z / d log f`` (by target index)."""

    f: float
    f_std: float
    grid: NDArray[np.float64]
    log_posterior: NDArray[np.float64]
    elasticity: dict[int, float]


def parallax_focal_search(parked: list[tuple[int, list[FrameLines], Dimensions]], cx: float, cy: float,
                          config: PFConfig, seed: int, kernels: Kernels, ground: NDArray | None,
                          motion: CameraMotion, progress: Callable[[int], None] = _no_progress) -> ParallaxSearch:
    """Shared focal length [px] from the vehicles that stand still under a camera of known motion.

    A parked car's depth follows from how its image grows as the camera drives a known distance towards
    it, whatever f, and its size in the image then says f: the depth scale that trades freely against f
    in :func:`focal_search` is pinned, as firmly as the parallax is seen.  Each parked target ``(index,
    lines, dimensions)`` is filtered in the world at every f of a grid over the prior's range (common
    random numbers, seeded ``[seed, index, 2]``); its log evidences, discounted for its frames' correlation
    as :func:`focal_search` does, are added.  How far its depth follows f under that posterior (its
    *elasticity*, the posterior-weighted slope of log depth on log f: 1 without parallax, 0 where the
    parallax alone fixes it) is what f's uncertainty leaves in its depth.
    Measured on kitti-0001 (three parked cars, true f 721.5 px; the demo): 726.7 +- 49.9 px, against the
    camera frame's 705.0 +- 133.9."""
    lo, hi = config.focal_range()
    grid = np.geomspace(lo, hi, config.parallax_grid)
    total = np.zeros(len(grid))
    log_depth = {}
    search = config._replace(particles=config.search_particles)
    for i, obs, dims in parked:
        runs = [estimate_target(obs, dims, float(f), cx, cy, search, np.random.default_rng([seed, i, 2]), kernels,
                                0.0, ground, None, motion, PARKED) for f in grid]
        row = np.array([e.forward_pass.log_evidence for e in runs])  # type: ignore[union-attr]
        total += line_weight(sum(len(o.entries) > 0 for o in obs), config.frame_correlation) * row
        log_depth[i] = np.log(np.maximum([np.median(e.states[:, 2]) for e in runs], 1e-3))
        progress(len(grid))
    f_best, f_std, _, fine, log_post = _log_uniform_posterior(grid, total, (lo, hi))
    w = np.exp(total - total.max())
    w /= w.sum()
    u = np.log(grid) - np.log(grid) @ w
    var_u = max(float((u**2) @ w), 1e-12)
    elasticity = {i: float(np.clip(((lz - lz @ w) * u) @ w / var_u, 0.0, 1.0)) for i, lz in log_depth.items()}
    return ParallaxSearch(f_best, min(f_std, focal_prior_std((lo, hi))), fine, log_post, elasticity)


def focal_prior_std(bounds: tuple[float, float] = BOUNDS[4]) -> float:
    """Std [px] of the focal length's log-uniform prior over ``bounds`` [px] (144 px over the paper's
    [500, 1000]): what f's std is when the lines say nothing about it."""
    lo, hi = bounds
    return float(np.std(np.geomspace(lo, hi, 400)))


class GroundSearch(NamedTuple):
    """The shared ground attitude [rad] with its std, and what the search scored: the coarse pitch grid,
    the fine pitch grid and the roll grid [rad], each with its log marginal likelihoods (empty where the
    value was given)."""

    pitch: float
    pitch_std: float
    roll: float
    roll_std: float
    coarse_grid: NDArray[np.float64]
    coarse_log_evidence: NDArray[np.float64]
    pitch_grid: NDArray[np.float64]
    pitch_log_evidence: NDArray[np.float64]
    roll_grid: NDArray[np.float64]
    roll_log_evidence: NDArray[np.float64]
    level: bool = False  # the level hypothesis was kept (pitch = roll = 0; the stds are the tilted fit's)


def attitude_log_evidence(observations: list[tuple[list[FrameLines], Dimensions]], pitch: float, roll: float,
                          f: float | None, cx: float, cy: float, config: PFConfig, seed: int,
                          kernels: Kernels) -> float:
    """``log p(all lines | pitch, roll)`` [rad]: the filters' marginal likelihoods of every target
    (``ground_particles`` each), an unknown ``f`` integrated out over its log-uniform prior with
    importance-sampled Bayes factors on a coarse grid
    (:func:`_focal_log_bf_frames`).  Every attitude is scored with the same
    random numbers."""
    return float(attitude_log_evidence_terms(observations, pitch, roll, f, cx, cy, config, seed, kernels).sum())


def attitude_log_evidence_terms(observations: list[tuple[list[FrameLines], Dimensions]], pitch: float, roll: float,
                                f: float | None, cx: float, cy: float, config: PFConfig, seed: int,
                                kernels: Kernels, stream: int = 0) -> NDArray[np.float64]:
    """:func:`attitude_log_evidence` in terms that sum to it: one per frame with lines of every target (its
    predictive log-likelihood, at the best focal length of the grid when f is unknown), then one for the
    focal length's prior and the rest of its posterior.  ``stream`` picks another set of random numbers."""
    ground = camera_from_ground_rotation(pitch, roll)
    lo, hi = config.focal_range()
    f0 = float(np.sqrt(lo * hi)) if f is None else float(f)
    grid = np.geomspace(lo, hi, 11)
    frames, bfs = [], []
    for i, (obs, dims) in enumerate(observations):
        # Stream 0 keeps the random numbers the search has always drawn, so its results stand.
        rng = np.random.default_rng([seed, i, 2] if stream == 0 else [seed, i, 2, stream])
        fp = forward(obs, dims, f0, cx, cy, config.ground_particles, config, rng, kernels,
                     keep=config.focal_draws if f is None else 0, ground=ground)
        assert fp.frame_log_evidence is not None
        frames.append(fp.frame_log_evidence[[k for k, o in enumerate(obs) if len(o.entries)]])
        if f is None:
            bfs.append(_focal_log_bf_frames(fp, obs, dims, f0, grid, cx, cy, config, kernels, ground))
    terms = np.concatenate(frames)
    if f is None:
        bf = np.concatenate(bfs)  # (frames, grid)
        best = int(np.argmax(bf.sum(axis=0)))
        rest = float(np.logaddexp.reduce(bf.sum(axis=0)) - bf[:, best].sum() - np.log(len(grid)))
        return np.concatenate([terms + bf[:, best], [rest]])
    return np.concatenate([terms, [0.0]])


def robust_log_evidence(terms: NDArray, cap: float) -> NDArray[np.float64]:
    """Scores of attitudes from their evidence terms ``(attitudes, terms)``: each term counts at most ``cap``
    nats below the best attitude's, so one frame where a filter lost its target (a sampler failure, not
    evidence) cannot decide the attitude."""
    terms = np.asarray(terms, dtype=float)
    return np.maximum(terms, terms.max(axis=0) - cap).sum(axis=1)


def _parabola(grid: NDArray, ll: NDArray, points: int) -> tuple[float, float]:
    """Mean and std of the Gaussian fitted (least squares) to ``ll`` at the ``points`` grid values around
    its best; the best grid value with half a step when those are not concave."""
    best = int(np.argmax(ll))
    if len(grid) < 3:
        return float(grid[best]), float("nan")
    lo = int(np.clip(best - points // 2, 0, max(len(grid) - points, 0)))
    x, y = grid[lo : lo + points], ll[lo : lo + points]
    c2, c1, _ = np.polyfit(x - grid[best], y, 2)
    if c2 >= 0:
        return float(grid[best]), float(np.ptp(grid) / (len(grid) - 1) / 2)
    mean = float(np.clip(grid[best] - c1 / (2 * c2), x[0], x[-1]))
    return mean, float(1.0 / np.sqrt(-2.0 * c2))


def ground_search(observations: list[tuple[list[FrameLines], Dimensions]], cx: float, cy: float,
                  config: PFConfig, seed: int, kernels: Kernels, f: float | None = None,
                  pitch: float | None = None, roll: float | None = None,
                  progress: Callable[[int], None] = _no_progress) -> GroundSearch:
    """The camera's attitude over the shared ground [rad], by its marginal likelihood given all targets' lines.

    Pitch on :attr:`PFConfig.pitch_grid_deg` (roll at its known value or 0, f integrated out,
    ``ground_particles`` per filter), then half a step either side of the best, estimated by the vertex of
    the parabola through those three; every score is :func:`robust_log_evidence` (no frame counts more
    than ``frame_cap`` against an attitude).  Optionally (``local_pitch_deg``) a further pitch grid around
    it; then roll on :attr:`PFConfig.roll_grid_deg` at the pitch found (``fine_particles`` per filter), by
    a least-squares parabola (the best point when it is not concave).  Finally the level camera, pitch =
    roll = 0, is kept unless the attitude found beats its evidence by ``level_prior_nats`` on average over
    ``level_confirmations`` fresh sets of filters.  The std is
    the parabola's (a Laplace approximation, without the filters' own noise), each with the search's
    own error in quadrature (:attr:`PFConfig.pitch_search_std_deg`, :attr:`PFConfig.roll_search_std_deg`).
    A known ``pitch`` or ``roll`` is kept (std 0).  ``progress`` is told of each attitude's filters as they
    finish (one per target; :func:`filter_runs` counts them all).
    """
    # The attitude is located on the independent-lines likelihood (the frames' evidence with correlated
    # lines peaks up to 5 deg short of a 25-deg pole's pitch, tests/test_ground.py's cars); the level camera
    # is judged on the filters' own, where the noise between seeds is tens of nats, not hundreds.
    judge = config._replace(ground_particles=config.fine_particles)
    config = config._replace(line_correlation=0.0)
    fine = config._replace(ground_particles=config.fine_particles)
    r0 = 0.0 if roll is None else float(roll)
    coarse = np.radians(np.asarray(config.pitch_grid_deg, dtype=float))
    coarse_ll = np.array([])
    p_std = r_std = 0.0

    def terms(att: list[tuple[float, float]], cfg: PFConfig, stream: int = 0) -> NDArray:
        out = []
        for a, b in att:
            out.append(attitude_log_evidence_terms(observations, a, b, f, cx, cy, cfg, seed, kernels, stream))
            progress(len(observations))
        return np.array(out)

    def scores(att: list[tuple[float, float]], cfg: PFConfig, stream: int = 0) -> NDArray:
        return robust_log_evidence(terms(att, cfg, stream), config.frame_cap)

    if pitch is None:
        coarse_terms = terms([(a, r0) for a in coarse], config)
        coarse_ll = robust_log_evidence(coarse_terms, config.frame_cap)
        i = int(np.argmax(coarse_ll))
        pitch, p_std = _parabola(coarse, coarse_ll, 3)
        if len(coarse) > 1:
            # Half steps either side of the best, same filters and random numbers: the evidence is steeper
            # on the side where a roof or bonnet turns hidden, and a parabola over whole steps leans away.
            half = 0.5 * float(np.min(np.diff(coarse)))
            both = terms([(coarse[i] - half, r0), (coarse[i] + half, r0)], config)
            ll = robust_log_evidence(np.vstack([coarse_terms, both]), config.frame_cap)
            pitch, p_std = _parabola(coarse[i] + half * np.array([-1.0, 0.0, 1.0]),
                                     np.array([ll[-2], ll[i], ll[-1]]), 3)
    pitches, pitch_ll = np.array([pitch]), np.array([])
    if len(coarse_ll) and len(config.local_pitch_deg):
        pitches = pitch + np.radians(np.asarray(config.local_pitch_deg, dtype=float))
        pitch_ll = scores([(a, r0) for a in pitches], fine)
        pitch, p_std = _parabola(pitches, pitch_ll, len(pitches))
    if len(coarse_ll):
        p_std = float(np.hypot(p_std, np.radians(config.pitch_search_std_deg)))
    rolls = np.radians(np.asarray(config.roll_grid_deg, dtype=float))
    roll_ll = np.array([])
    level = False
    if roll is None:
        roll_terms = terms([(float(pitch), a) for a in rolls], fine)
        roll_ll = robust_log_evidence(roll_terms, config.frame_cap)
        roll, r_std = _parabola(rolls, roll_ll, len(rolls))
        r_std = float(np.hypot(r_std, np.radians(config.roll_search_std_deg)))
        square = np.flatnonzero(rolls == 0.0)
        if len(square) and roll_ll[square[0]] >= roll_ll.max() - config.level_prior_nats:
            roll = 0.0  # a camera mounted square to the road is kept unless the lines say otherwise
        if len(coarse_ll) and np.any(coarse == 0.0) and config.level_prior_nats > 0:
            # A level camera (a dash-cam, a tripod) is a hypothesis of its own: kept unless some attitude
            # explains the lines better by more than its prior odds and Occam factor.
            if config.level_confirmations:
                # The attitude found against level on fresh filters: the search's best of its attitudes
                # beats level by its noise alone, a fresh score of one attitude is not selected for it.
                tilted = (float(pitch), float(roll))
                margins = [np.diff(scores([(0.0, 0.0), tilted], judge, stream=k + 1))[0]
                           for k in range(config.level_confirmations)]
                level = bool(np.mean(margins) <= config.level_prior_nats)
            else:
                both = robust_log_evidence(np.vstack([coarse_terms, roll_terms]), config.frame_cap)
                level = bool(both[int(np.flatnonzero(coarse == 0.0)[0])] >= both.max() - config.level_prior_nats)
    if level:
        pitch = roll = 0.0
    return GroundSearch(float(pitch), float(p_std), float(roll), float(r_std), coarse, coarse_ll, pitches, pitch_ll,
                        rolls, roll_ll, level)


class CameraEstimate(NamedTuple):
    """The camera shared by every target: ``f`` [px] with its std (0 when given, NaN when per particle), and
    the ground every target stands on (None: not modelled, boxes upright in the camera frame)."""

    f: float | None
    f_std: float
    ground: CameraGround | None

    @property
    def attitude(self) -> tuple[float, float]:
        """``(pitch, roll)`` [rad] the targets were estimated under: the level camera's without a ground."""
        return (0.0, 0.0) if self.ground is None else (self.ground.pitch, self.ground.roll)


class VideoEstimate(NamedTuple):
    targets: list[TargetEstimate]
    camera: CameraEstimate
    search: GroundSearch | None  # the ground search's scores, None when nothing was searched
    motion: CameraMotion | None = None  # the camera's known motion the targets were filtered under


def focal_std_over_pitch(f: float, f_std: float, pitch: float, pitch_std: float,
                         bounds: tuple[float, float]) -> float:
    """f's std [px] once the searched pitch's own std [rad] is added to the std of f found at that pitch
    (``f_std``): the law of total variance along the pitch-f trade, at most the prior's std over ``bounds``.

    The lines of a car tell the horizon's place in the image, ``f tan(pitch)`` above the principal point,
    better than either (a depth scale c moves the pitch to about ``atan(tan(pitch) / c)``; on the study's
    30-deg poles the horizon is off by an RMS 47-56 px, the pitch's error alone is 66-110 px of it), so f
    moves with the pitch as ``d log f / d pitch = -2 / sin(2 pitch)``.  That is the trade's upper bound: regressed over
    the study's pole clips the slope was -1.5 at 30 deg (theory -2.3) and -1 at 15 deg (theory -4), so the
    std it adds errs wide."""
    if not (np.isfinite(pitch_std) and pitch_std > 0 and np.isfinite(f_std)) or pitch == 0.0:
        return f_std
    trade = f * 2.0 / abs(np.sin(2.0 * pitch)) * pitch_std
    return min(float(np.hypot(f_std, trade)), max(f_std, focal_prior_std(bounds)))


def camera_height(estimates: list[TargetEstimate]) -> tuple[float, float]:
    """The camera's height over the shared ground [m] and its std: the median depth of every estimated
    bottom centre below the camera along the ground normal; the std combines their spread (over the
    number of targets) with their typical own std."""
    ys = [e.ground_y[e.ok] for e in estimates if e.ok.any()]
    if not ys:
        return float("nan"), float("nan")
    own = np.concatenate([e.ground_y_std[e.ok] for e in estimates if e.ok.any()])
    per_target = np.array([np.median(y) for y in ys])
    allv = np.concatenate(ys)
    spread = 1.4826 * np.median(np.abs(allv - np.median(allv)))
    return float(np.median(allv)), float(np.hypot(spread / np.sqrt(len(per_target)), np.nanmedian(own)))


def height_std_over_attitude(estimates: list[TargetEstimate], pitch: float, pitch_std: float, roll: float,
                             roll_std: float, h_std: float) -> float:
    """The camera height's std [m] (``h_std``, found at the attitude ``pitch``, ``roll`` [rad]) once the
    attitude's own stds [rad] are counted: tilt the ground and every estimated bottom centre (camera frame)
    implies another height, by about its depth times the tilt (the delta method on :func:`camera_height`'s
    median, by central differences).  f's share is in each state's ``ground_y_std`` already."""
    ok = [e.states[e.ok, :3] for e in estimates if e.ok.any()]
    if not ok:
        return h_std
    bottoms = np.concatenate(ok)

    def height(p: float, r: float) -> float:
        return float(np.median((bottoms @ camera_from_ground_rotation(p, r))[:, 1]))

    step = 1e-3  # [rad]
    terms = [h_std]
    for std, dp, dr in ((pitch_std, step, 0.0), (roll_std, 0.0, step)):
        if np.isfinite(std) and std > 0:
            terms.append((height(pitch + dp, roll + dr) - height(pitch - dp, roll - dr)) / (2 * step) * std)
    return float(np.sqrt(np.sum(np.square(terms))))


def _searches_ground(config: PFConfig, usable: int, pitch: float | None, roll: float | None) -> bool:
    return bool(usable) and (pitch is None or roll is None) and config.shared_ground


def filter_runs(config: PFConfig, targets: int, usable: int, f: float | None, pitch: float | None = None,
                roll: float | None = None, height: float | None = None, moving: bool = False) -> int:
    """How many single-target filter runs :func:`estimate_video` makes for ``targets`` targets, ``usable``
    of them with lines (given what the user knows of the camera), for its ``progress``: the ground
    search's attitudes times the usable targets, the focal search's one per usable target, each target
    once, and once more when their shared height ties them; each target twice (both motion models) when
    the camera's motion is known (``moving``)."""
    per_target = 2 if moving else 1
    runs = per_target * targets
    if _searches_ground(config, usable, pitch, roll):
        attitudes = 0
        if pitch is None:
            coarse = len(config.pitch_grid_deg)
            attitudes += coarse + (2 if coarse > 1 else 0) + len(config.local_pitch_deg)
        if roll is None:
            attitudes += len(config.roll_grid_deg)
            if pitch is None and 0.0 in config.pitch_grid_deg and config.level_prior_nats > 0:
                attitudes += 2 * config.level_confirmations
        runs += attitudes * usable
    if f is None and config.shared_focal and usable:
        runs += usable
        if moving:  # upper bounds: the parallax search when some targets are parked, and the targets again
            runs += config.parallax_grid * usable + per_target * targets
    shared_ground = config.shared_ground or pitch is not None or roll is not None
    if height is None and shared_ground and config.shared_height and usable >= 2:
        # An upper bound: the tie is skipped when the implied height is not above min_height.
        runs += per_target * targets
    return runs


def _parallax(obs: list[FrameLines], estimate: TargetEstimate, motion: CameraMotion) -> float:
    """How far the camera drove between the target's first and last frames with lines, over its median
    depth: how much its image grows (or shrinks) from the camera's motion alone."""
    seen = [k for k, o in enumerate(obs) if len(o.entries)]
    travel = float(np.linalg.norm(motion.position[seen[-1]] - motion.position[seen[0]]))
    return travel / max(float(np.median(estimate.states[seen, 2])), 1e-3)


def estimate_video(observations: list[tuple[list[FrameLines], Dimensions]], f: float | None, cx: float, cy: float,
                   config: PFConfig, seed: int, kernels: Kernels, *, pitch: float | None = None,
                   roll: float | None = None, height: float | None = None,
                   world_from_camera: NDArray | None = None, motions: Sequence[str | None] | None = None,
                   focal_parallax: bool = True, progress: Callable[[int], None] = _no_progress) -> VideoEstimate:
    """Every target of one video with the camera they share: the ground attitude (unless given, or
    ``shared_ground`` is off: level), then the focal length at that attitude (unless given, or
    ``shared_focal`` is off: per particle), then each target (seeded ``[seed, i]``).

    ``observations`` lists each target's lines by frame and dimensions (targets without lines get no
    estimate); ``pitch``, ``roll`` [rad] and ``height`` [m] are what the user knows of the camera, and
    ``world_from_camera`` ``(K, 4, 4)``, one per frame, its poses when it moves and they are known: then
    each target is filtered in the world, both moving and parked (:func:`estimate_motion_model`; the ground
    and focal searches stay in the camera frame), keeping the model ``motions[i]`` where the user gave one;
    the parked ones' parallax then finds f unless ``focal_parallax`` is off (poses whose metric scale was
    itself set with the estimated f: their parallax cannot tell it).
    ``progress(n)`` is called as each ``n`` single-target filter runs finish (:func:`filter_runs`
    counts them).
    """
    usable = [(obs, dims) for obs, dims in observations if any(len(o.entries) for o in obs)]
    given = list(motions) if motions is not None else [None] * len(observations)
    search = None
    attitude = GIVEN  # one angle given and the other not searched (shared_ground off) is taken as 0
    if config.shared_ground or pitch is not None or roll is not None:
        if _searches_ground(config, len(usable), pitch, roll):
            search = ground_search(usable, cx, cy, config, seed, kernels, f, pitch, roll, progress)
            pitch_, p_std, roll_, r_std = search.pitch, search.pitch_std, search.roll, search.roll_std
            attitude = LEVEL if search.level else ESTIMATED
            if search.level:
                p_std = r_std = float(np.radians(config.level_tilt_std_deg))
        else:
            pitch_, p_std = (0.0, float("nan")) if pitch is None else (float(pitch), 0.0)
            roll_, r_std = (0.0, float("nan")) if roll is None else (float(roll), 0.0)
        ground: NDArray | None = camera_from_ground_rotation(pitch_, roll_)
    else:
        ground = None
    f_use, f_std = f, (0.0 if f is not None else float("nan"))
    if f is None and config.shared_focal and usable:
        f_use, f_std, _, _ = focal_search(usable, cx, cy, config, seed, kernels, ground, progress)
        if search is not None and attitude == ESTIMATED:
            f_std = focal_std_over_pitch(f_use, f_std, pitch_, p_std, config.focal_range())

    motion = None
    elasticity: dict[int, float] = {}  # the parked targets' d log z / d log f, once the parallax search ran
    if world_from_camera is not None:
        motion = camera_motion(world_from_camera, np.eye(3) if ground is None else ground)

    def each_target(cfg: PFConfig, h: float | None) -> list[TargetEstimate]:
        out = []
        for i, (obs, dims) in enumerate(observations):
            if motion is None:
                out.append(estimate_target(obs, dims, f_use, cx, cy, cfg, np.random.default_rng([seed, i]),
                                           kernels, f_std, ground, h))
                progress(1)
            else:
                out.append(estimate_motion_model(obs, dims, f_use, cx, cy, cfg, [seed, i], kernels, f_std,
                                                 ground, h, motion, elasticity.get(i, 1.0), given[i]))
                progress(2)
        return out

    targets = each_target(config, height)
    if motion is not None and f is None and config.shared_focal and focal_parallax:
        parked = [(i, obs, dims) for i, ((obs, dims), e) in enumerate(zip(observations, targets))
                  if e.motion == PARKED and _parallax(obs, e, motion) >= config.parallax_travel]
        if len(parked) >= config.parallax_targets:
            # Parked cars under a known motion pin f better than any camera-frame search: every target again at it.
            found = parallax_focal_search(parked, cx, cy, config, seed, kernels, ground, motion, progress)
            f_use, f_std, elasticity = found.f, found.f_std, found.elasticity
            targets = each_target(config, height)
    h, h_std = (float(height), 0.0) if height is not None else camera_height(targets)
    if (height is None and ground is not None and config.shared_height
            and sum(e.ok.any() for e in targets) >= 2 and np.isfinite(h) and h > config.min_height):
        # One plane for all: every target again, its bottom centres tied to the height the others agree on.
        tied = config._replace(height_sigma=float(np.hypot(config.height_sigma, h_std)))
        targets = each_target(tied, h)
    modelled = ground is not None and (search is not None or pitch is not None or roll is not None)
    if height is None and attitude in (ESTIMATED, LEVEL):
        # The tie above holds at the attitude found; what is reported also counts that attitude's own std.
        h_std = height_std_over_attitude(targets, pitch_, p_std, roll_, r_std, h_std)
    plane = CameraGround(pitch_, p_std, roll_, r_std, h, h_std, attitude) if modelled else None
    return VideoEstimate(targets, CameraEstimate(f_use, f_std, plane), search, motion)

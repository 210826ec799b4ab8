"""Per-frame 3D vehicle states: ``popup.tracks/1`` (estimates) and ``popup.truth/1``.

A :class:`Track` holds one target's states as arrays over its frames, in the
camera frame of :mod:`popup.geometry`.  A state's ``status`` says what it is
based on:

``ok``
    lines of this frame were used;
``predicted``
    inside the track (between its first and last observed frame) but no usable
    lines in this frame: the estimator's estimate from its neighbours, with the
    std that honestly has;
``unobserved``
    before the target's first or after its last observed frame: no pose;
``underdetermined``
    the estimator could not determine it (baseline: a whole entry missing).

States without a pose are NaN in the arrays and ``null`` in the file; no state
is ever dropped.

A ``pf`` track may also carry the filter's per-frame Gaussian summaries
(:class:`FilterSummary`), and the tracks the camera's focal length with its std
and the transition model (:class:`TracksPosterior`): everything
:func:`popup.estimators.posterior.joint_samples` needs to draw joint samples of
whole trajectories, exactly for the filter's model, as many as a scene wants.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .files import read_json, write_json
from .geometry import ENTRIES, MOTIONS, MOVING, Camera, Dimensions, camera_from_ground_rotation
from .jsondoc import JsonDoc, check_format, image_size

STATE_FIELDS = ("x", "y", "z", "yaw", "f")
"""Columns of :attr:`Track.states`: bottom centre [m], yaw [rad], focal length [px]."""

OK, PREDICTED, UNOBSERVED, UNDERDETERMINED = "ok", "predicted", "unobserved", "underdetermined"
STATUSES = (OK, PREDICTED, UNOBSERVED, UNDERDETERMINED)
FRONT_ANSWERS = "front answers"
WITH_POSE = (OK, PREDICTED)
"""Statuses whose state has numbers."""


class FilterSummary(NamedTuple):
    """The ``pf`` forward pass of one target, frame by frame (all of its frames): the filtered mean
    ``(K, 6)`` and covariance ``(K, 6, 6)`` of ``[x, y, z, vx, vy, vz]`` [m, m/s] in the ground frame
    of :attr:`Tracks.ground` (the camera frame when that is None; the world of :class:`CameraMotion` when
    the camera's motion was known), the axial (mod pi) filtered yaw ``(K,)`` [rad] and its variance ``(K,)``
    [rad^2], at ``times (K,)`` [s]; the motion model it was filtered with (:data:`popup.geometry.MOTIONS`)
    and, when both were tried, ``log p(lines | parked) - log p(lines | moving)`` [nats]; whether that
    model was the user's word (``motion_given``) rather than the lines' verdict; and how far its
    camera-frame depth follows the focal length, ``d log z / d log f`` (1: as deep as f is long; less for
    a parked car whose parallax under a known motion pins its depth)."""

    times: NDArray[np.float64]
    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    yaw: NDArray[np.float64]
    yaw_var: NDArray[np.float64]
    motion: str = MOVING
    parked_log_odds: float | None = None
    depth_elasticity: float = 1.0
    motion_given: bool = False


class CameraMotion(NamedTuple):
    """A moving camera's known motion as the filter used it, one row per video frame: the ground frame of
    frame ``k`` (:mod:`popup.geometry`) is at ``position[k]`` [m] in the filter's world, turned by
    ``heading[k]`` [rad] about the ground normal (the camera's y axis when level; positive turns the
    camera's x axis towards its -z, as a yaw does).  The world is the ground frame of the first frame."""

    heading: NDArray[np.float64]
    position: NDArray[np.float64]


GIVEN, ESTIMATED, LEVEL = "given", "estimated", "level"
ATTITUDES = (GIVEN, ESTIMATED, LEVEL)


class CameraGround(NamedTuple):
    """The camera over the ground every target of the video stands on (:mod:`popup.geometry`): its
    ``pitch`` and ``roll`` [rad] and ``height`` [m] above the ground, each with its std (0: given; NaN:
    unknown), how the attitude was found (``attitude``: ``given`` by the user, ``estimated`` from the
    lines, or ``level``: the level camera kept because no tilt explained the lines better by more than
    its prior odds), and ``moving`` as the annotations said (None: not said)."""

    pitch: float
    pitch_std: float
    roll: float
    roll_std: float
    height: float
    height_std: float
    attitude: str
    moving: bool | None = None

    @property
    def camera_from_ground(self) -> NDArray[np.float64]:
        """:func:`popup.geometry.camera_from_ground_rotation` of this attitude, ``(3, 3)``."""
        return camera_from_ground_rotation(self.pitch, self.roll)


class TracksPosterior(NamedTuple):
    """The camera hypotheses every track's samples share: the focal length and its std [px] (std 0: known),
    the transition model's parameters (:data:`popup.estimators.posterior.TRANSITION_FIELDS`), and the
    camera's motion when the filter knew it (its summaries are then in that world, not the camera frame)."""

    f: float | None
    f_std: float
    transition: dict[str, Any]
    camera_motion: CameraMotion | None = None


class Track(NamedTuple):
    """One target's states over its frames.

    ``states`` and ``std`` have shape ``(n, 5)`` in :data:`STATE_FIELDS` order
    (NaN where underdetermined or unknown); ``frames`` are frame indices,
    ``times`` seconds from the first frame.
    """

    target: str
    dimensions: Dimensions
    frames: NDArray[np.int64]
    times: NDArray[np.float64]
    states: NDArray[np.float64]
    std: NDArray[np.float64]
    status: tuple[str, ...]
    lines_used: NDArray[np.int64]
    heading: str | None = None
    """What fixed the front/back ambiguity of ``yaw``: ``"front answers"`` (the workers said which end
    of the length lines is the front), or None (not fixed here: a scene builder resolves it from world motion)."""
    posterior: FilterSummary | None = None
    """The filter's summaries for joint samples (``pf`` only), None when the estimator keeps none."""

    @property
    def ok(self) -> NDArray[np.bool_]:
        """States estimated from lines of their own frame."""
        return np.array([s == OK for s in self.status], dtype=bool)

    @property
    def has_pose(self) -> NDArray[np.bool_]:
        """States with numbers: ``ok`` or ``predicted`` (the track's span)."""
        return np.array([s in WITH_POSE for s in self.status], dtype=bool)


class Tracks(NamedTuple):
    """All tracks of one video with the shared camera (``camera.f`` is the estimate) and, when the
    estimator modelled it, the ground they stand on (``ground``; None: not modelled, a level camera)."""

    method: str
    params: dict[str, Any]
    camera: Camera
    tracks: tuple[Track, ...]
    format: str = "popup.tracks/1"
    posterior: TracksPosterior | None = None
    ground: CameraGround | None = None

    def by_target(self) -> dict[str, Track]:
        return {t.target: t for t in self.tracks}

    @property
    def camera_from_ground(self) -> NDArray[np.float64] | None:
        """The rotation the boxes stand upright in (:attr:`ground`), None for a level camera."""
        return None if self.ground is None else self.ground.camera_from_ground


def _num(v: float) -> float | None:
    return None if not math.isfinite(v) else round(float(v), 6)


def tracks_to_json(tracks: Tracks) -> dict[str, Any]:
    """The JSON document of ``tracks`` in the format docs/FORMATS.md documents."""
    cam = tracks.camera
    out_tracks = []
    for t in tracks.tracks:
        states = []
        for i in range(len(t.frames)):
            state: dict[str, Any] = {"frame": int(t.frames[i]), "time": _num(t.times[i]), "status": t.status[i]}
            for j, name in enumerate(STATE_FIELDS):
                state[name] = _num(t.states[i, j]) if t.status[i] in WITH_POSE else None
            if t.status[i] in WITH_POSE and np.any(np.isfinite(t.std[i])):
                state["std"] = {name: _num(t.std[i, j]) for j, name in enumerate(STATE_FIELDS)}
            else:
                state["std"] = None
            state["lines_used"] = int(t.lines_used[i])
            states.append(state)
        doc: dict[str, Any] = {"target": t.target, "dimensions": dict(zip(ENTRIES, map(float, t.dimensions))),
                               **({"heading": t.heading} if t.heading is not None else {}), "states": states}
        if t.posterior is not None:
            p = t.posterior
            doc["posterior"] = {"times": p.times.tolist(), "mean": p.mean.tolist(), "cov": p.cov.tolist(),
                                "yaw": p.yaw.tolist(), "yaw_var": p.yaw_var.tolist(), "motion": p.motion,
                                **({} if p.parked_log_odds is None else
                                   {"parked_log_odds": round(float(p.parked_log_odds), 3)}),
                                **({"motion_given": True} if p.motion_given else {}),
                                "depth_elasticity": round(float(p.depth_elasticity), 6)}
        out_tracks.append(doc)
    out = {
        "format": tracks.format,
        "method": tracks.method,
        "params": tracks.params,
        "camera": {"f": _num(cam.f), "cx": cam.cx, "cy": cam.cy, "image_size": [cam.width, cam.height],
                   **_ground_to_json(tracks.ground)},
        "tracks": out_tracks,
    }
    if tracks.posterior is not None:
        tp = tracks.posterior
        post: dict[str, Any] = {"f": tp.f, "f_std": _num(tp.f_std), "transition": tp.transition}
        if tp.camera_motion is not None:
            post["camera_motion"] = {"heading": tp.camera_motion.heading.tolist(),
                                     "position": tp.camera_motion.position.tolist()}
        out["posterior"] = post
    return out


def _ground_to_json(g: CameraGround | None) -> dict[str, Any]:
    if g is None:
        return {}
    # Attitudes at full precision: 1e-6 rad turns a car 45 m away by 45 um, more than its rounded position.
    return {"pitch": float(g.pitch), "pitch_std": _num(g.pitch_std),
            "roll": float(g.roll), "roll_std": _num(g.roll_std),
            "height": _num(g.height), "height_std": _num(g.height_std), "attitude": g.attitude, "moving": g.moving}


def _parse_ground(c: JsonDoc) -> CameraGround | None:
    """The camera block's ground fields (all or none; ``attitude`` says they are there)."""
    a = c.get("attitude")
    if a is None:
        return None
    attitude = a.str()
    if attitude not in ATTITUDES:
        raise a.fail(f"expected one of {', '.join(ATTITUDES)}, found '{attitude}'")

    def number(name: str, nonnegative: bool = False) -> float:
        v = c.get(name)
        return math.nan if v is None else v.number(nonnegative=nonnegative)

    pitch, roll = number("pitch"), number("roll")
    for name, value in (("pitch", pitch), ("roll", roll)):
        if not abs(value) < math.pi / 2:
            raise c[name].fail(f"expected an angle in (-pi/2, pi/2) rad, found {value}")
    height = number("height")
    if height <= 0:
        raise c["height"].fail(f"expected a height above the ground > 0 m, found {height}")
    mv = c.get("moving")
    moving = None if mv is None else mv.value
    if moving not in (None, True, False):
        raise mv.fail("expected true, false or null")  # type: ignore[union-attr]
    return CameraGround(pitch, number("pitch_std", True), roll, number("roll_std", True), height,
                        number("height_std", True), attitude, moving)


def save_tracks(tracks: Tracks, path: str | Path) -> None:
    """Write ``popup.tracks/1`` (or ``popup.truth/1``) atomically."""
    write_json(path, tracks_to_json(tracks))


def parse_tracks(doc: Any, source: Path | None = None, family: str = "popup.tracks") -> Tracks:
    """Validate a parsed tracks or truth document."""
    if not isinstance(doc, dict):
        raise InputError(source, "$", "expected a JSON object")
    check_format(doc, source, family)
    root = JsonDoc(source, doc)
    c = root["camera"]
    f = c.get("f")
    camera = Camera(f.number(positive=True) if f else math.nan, c["cx"].number(), c["cy"].number(),
                    *image_size(c["image_size"]))
    tracks = []
    for td in root["tracks"].items():
        d = td["dimensions"]
        dims = Dimensions(*(d[k].number(positive=True) for k in ENTRIES))
        rows = td["states"].items()
        n = len(rows)
        states = np.full((n, 5), np.nan)
        std = np.full((n, 5), np.nan)
        frames = np.zeros(n, dtype=np.int64)
        times = np.zeros(n)
        used = np.zeros(n, dtype=np.int64)
        status = []
        for i, sd in enumerate(rows):
            frames[i] = sd["frame"].integer()
            times[i] = sd["time"].number()
            st = sd["status"].str()
            if st not in STATUSES:
                raise sd["status"].fail(f"expected one of {', '.join(STATUSES)}, found '{st}'")
            status.append(st)
            if st in WITH_POSE:
                for j, name in enumerate(STATE_FIELDS):
                    v = sd.get(name)
                    if v is None and name == "f":
                        states[i, j] = camera.f
                    elif v is None:
                        raise InputError(source, f"{sd.path}.{name}", f"missing number in a '{st}' state")
                    else:
                        states[i, j] = v.number()
                sdd = sd.get("std")
                if sdd is not None:
                    for j, name in enumerate(STATE_FIELDS):
                        v = sdd.get(name)
                        std[i, j] = v.number(nonnegative=True) if v is not None else np.nan
            lu = sd.get("lines_used")
            used[i] = lu.integer() if lu is not None else 0
        hd = td.get("heading")
        heading = hd.str() if hd is not None else None
        if heading not in (None, FRONT_ANSWERS):
            raise hd.fail(f"expected '{FRONT_ANSWERS}' or null, found '{heading}'")  # type: ignore[union-attr]
        pd = td.get("posterior")
        summary = _parse_summary(pd, n) if pd is not None else None
        tracks.append(Track(td["target"].str(), dims, frames, times, states, std, tuple(status), used, heading,
                            summary))
    params = doc.get("params") or {}
    tp = root.get("posterior")
    posterior = None if tp is None else _parse_posterior(tp, tracks)
    return Tracks(str(doc.get("method", "")), params, camera, tuple(tracks), format=doc["format"],
                  posterior=posterior, ground=_parse_ground(c))


def _parse_summary(pd: JsonDoc, n: int) -> FilterSummary:
    """A track's ``posterior`` block: ``n`` frames of the filter's summaries, checked for shape and finiteness."""
    arrays = _finite_arrays(pd, {"times": (n,), "mean": (n, 6), "cov": (n, 6, 6), "yaw": (n,), "yaw_var": (n,)},
                            "state")
    if np.any(arrays["yaw_var"] < 0) or np.any(np.diagonal(arrays["cov"], axis1=1, axis2=2) < 0):
        raise pd.fail("expected non-negative variances")
    mv = pd.get("motion")
    motion = MOVING if mv is None else mv.str()
    if motion not in MOTIONS:
        raise mv.fail(f"expected one of {', '.join(MOTIONS)}, found '{motion}'")  # type: ignore[union-attr]
    odds, el, given = pd.get("parked_log_odds"), pd.get("depth_elasticity"), pd.get("motion_given")
    elasticity = 1.0 if el is None else el.number(nonnegative=True)
    if elasticity > 1.0:
        raise el.fail(f"expected a number in [0, 1], found {elasticity}")  # type: ignore[union-attr]
    if given is not None and not isinstance(given.value, bool):
        raise given.fail(f"expected true, false or null, found {given.value!r}")
    return FilterSummary(**arrays, motion=motion, parked_log_odds=None if odds is None else odds.number(),
                         depth_elasticity=elasticity, motion_given=given is not None and bool(given.value))


def _parse_posterior(tp: JsonDoc, tracks: list[Track]) -> TracksPosterior:
    """The document's ``posterior`` block: f, its std, the transition and a moving camera's motion."""
    fv, sv, trans = tp.get("f"), tp.get("f_std"), tp["transition"]
    if not isinstance(trans.value, dict):
        raise trans.fail("expected an object")
    cm = tp.get("camera_motion")
    motion = None
    if cm is not None:
        lengths = {len(t.frames) for t in tracks if t.posterior is not None}
        if len(lengths) != 1:
            raise cm.fail("expected tracks with posteriors, all over the same frames")
        motion = _parse_motion(cm, lengths.pop())
    return TracksPosterior(None if fv is None else fv.number(positive=True),
                           math.nan if sv is None else sv.number(nonnegative=True), dict(trans.value), motion)


def _parse_motion(cm: JsonDoc, n: int) -> CameraMotion:
    """The posterior's ``camera_motion`` block: ``n`` frames of heading [rad] and position [m]."""
    return CameraMotion(**_finite_arrays(cm, {"heading": (n,), "position": (n, 3)}, "frame"))


def _finite_arrays(doc: JsonDoc, shapes: dict[str, tuple[int, ...]], per: str) -> dict[str, NDArray[np.float64]]:
    """``doc``'s fields ``shapes`` names as arrays of finite numbers of those shapes (one row per ``per``)."""
    arrays = {}
    for name, shape in shapes.items():
        try:
            a = np.array(doc[name].value, dtype=float)
        except (TypeError, ValueError):
            raise doc[name].fail("expected numbers") from None
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise doc[name].fail(f"expected finite numbers of shape {shape} (one per {per})")
        arrays[name] = a
    return arrays


def load_tracks(path: str | Path, family: str = "popup.tracks") -> Tracks:
    """Read ``popup.tracks/1`` (``family="popup.truth"`` for a ground-truth sidecar)."""
    path = Path(path)
    return parse_tracks(read_json(path), path, family)

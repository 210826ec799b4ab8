"""World-frame scenes: the ``popup.scene/1`` types, reader and writer.

A :class:`Scene` is everything an exporter needs: the source camera
(intrinsics and its world pose at every scene time), one :class:`Actor` per
reconstructed vehicle (and the ego vehicle when the camera moved with it)
resampled to the scene rate, the road, and the scene's own collision
analysis.  :func:`popup.scene_builder.build_scene` makes one from tracks;
exporters read it with :func:`load_scene` and need nothing else.

Frames and units
----------------
World frame as fixed in :mod:`popup.geometry`: right-handed, z up, metres;
origin on the ground under the camera at the first frame; +x the camera's
forward direction projected onto the ground, +y to the left; yaw [rad]
counter-clockwise from +x about +z, *unwrapped* along a trajectory.  Scene
time ``k`` is ``times[k] = t0 + k / rate`` seconds on the tracks' clock
(seconds from the video's first frame); ``frames[k]`` is the matching
(fractional) source-video frame index.

Actor reference point
---------------------
``pose[k] = (x, y, z, yaw)``: ``x, y`` the *bottom centre* of the box, ``z``
the height of its bottom face, in the world frame.  The box centre is at
``z + height / 2``; the heading ``(cos yaw, sin yaw, 0)`` is the direction of
travel.  Every per-time array of an actor has one row per scene time; rows
where ``present`` is false (before the track starts, after it ends) are NaN.
Exporters convert from this once, at their edge (SUMO: front-bumper centre;
OpenSCENARIO: rear axle; MuJoCo/USD: box centre).

The ``popup.scene/1`` document
------------------------------
::

    {"format": "popup.scene/1",
     "rate": 10.0, "t0": 0.0,
     "times": [0.0, 0.1, ...], "frames": [0.0, 1.0, ...],
     "source": {"tracks": "...", "method": "pf", "annotations": "...", "video": "kitti-0001", "fps": 10.0,
                "camera": "static" | "moving", "camera_height": 1.65,       # [m] over the road
                "camera_height_from": "given" | "tracks" | "assumed",       # assumed: KITTI's rig, with a warning
                "warnings": ["..."]},                                       # what the scene could not know
     "camera": {"f": 721.54, "cx": 609.56, "cy": 172.85, "image_size": [1242, 375],
                "position": [[0, 0, 1.65], ...],               # one per scene time [m]
                "rotation": [[[r00, r01, r02], [...], [...]], ...]},   # world_from_camera, one per scene time
     "actors": [{"id": "car-1", "kind": "car" | "ego",
                 "dimensions": {"length": 3.9, "width": 1.6, "height": 1.5},
                 "present": [true, ...],
                 "x": [...], "y": [...], "z": [...], "yaw": [...],     # null where not present
                 "speed": [...], "yaw_rate": [...],                   # [m/s], [rad/s]
                 "std": {"x": [...], "y": [...], "yaw": [...]},        # 1-sigma, null where unknown
                 "heading": "front answers" | "ambiguous"}],          # absent: from its travel
     "road": {"centerline": [[x, y], ...], "lane_width": 3.5, "lanes_left": 1, "lanes_right": 1,
              "source": null | "scene-road.net.xml"},           # a user's .net.xml / .xodr, beside the scene
     "collisions": [{"time": 3.2, "actors": ["car-1", "car-2"], "position": [x, y]}]}

Posterior samples (optional)
----------------------------
A scene built from ``pf`` tracks (``popup scene --samples N``) also holds ``N``
joint posterior samples (:mod:`popup.estimators.posterior`): sample ``k`` of
every actor is one whole trajectory, and all actors' sample ``k`` share one
camera hypothesis (focal length, and a static camera's attitude where it is
estimated)::

    "samples": {"count": 50, "seed": 0, "f": [...], "pitch": [...] | null, "roll": [...] | null},
    "actors": [{..., "samples": {"x": [[...], ...], "y": [...], "z": [...], "yaw": [...]},   # N rows of n
                "cov": {"xx": [...], "xy": [...], "yy": [...]}}]                           # [m^2], per time

``samples.f`` [px], ``pitch`` / ``roll`` [rad] are each sample's camera (null:
the mean's for all); an actor's ``samples`` rows are its pose (as ``x, y, z,
yaw`` above) in each sample, null where it is not present; ``cov`` is the
world-frame covariance of its bottom centre over the samples (the ego has
neither).  Then each entry of ``collisions`` is a pair's contact over the
samples: ``probability`` (the share of samples in which the boxes touch,
out of ``samples``), ``time`` the median first-contact time, ``time_10`` /
``time_90`` its 10% and 90% quantiles [s], ``position`` the mean contact
point and ``position_std`` its spread [m].  Pairs that touch in no sample are
not listed; without samples ``probability`` is absent and a contact is the
mean trajectories' alone.

Exporters (``exporters/<name>.py``) share one interface: ``export(scene, out,
**opts) -> Path`` writes into the existing, empty folder ``out`` and returns
the main file; ``read_back(out) -> dict[str, ActorPoses]`` reads the export
back (through the simulator where it runs one) to world poses; optional
``replay(out, **opts) -> list[str]`` and ``camera_read_back(out) ->
CameraTrack | None``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from .errors import InputError
from .files import read_json, write_json
from .geometry import ENTRIES, Camera, Dimensions
from .jsondoc import JsonDoc, check_format, image_size

FORMAT = "popup.scene/1"
CAR, EGO = "car", "ego"
POSE_FIELDS = ("x", "y", "z", "yaw")
"""Columns of :attr:`Actor.pose`: bottom centre x, y [m], bottom face z [m], yaw [rad]."""
STD_FIELDS = ("x", "y", "yaw")
"""Columns of :attr:`Actor.std`: 1-sigma of x, y [m] and yaw [rad]."""


class Actor(NamedTuple):
    """One vehicle over the scene's times (rows where not ``present`` are NaN)."""

    id: str
    kind: str  # "car" (reconstructed) or "ego" (the camera vehicle)
    dimensions: Dimensions
    present: NDArray[np.bool_]  # (n,)
    pose: NDArray[np.float64]  # (n, 4) x, y, z, yaw
    speed: NDArray[np.float64]  # (n,) [m/s]
    yaw_rate: NDArray[np.float64]  # (n,) [rad/s]
    std: NDArray[np.float64]  # (n, 3) x, y [m], yaw [rad]
    heading: str = "motion"
    """What fixed which end is the front: ``motion`` (its travel in the world), ``front answers`` (the
    workers'), or ``ambiguous`` (neither: the yaw may be off by pi; its std counts that in)."""
    samples: NDArray[np.float64] | None = None
    """Joint posterior samples of the pose, ``(N, n, 4)`` as :attr:`pose` (NaN where not present), or None."""

    def cov_xy(self) -> NDArray[np.float64] | None:
        """World covariance ``(n, 2, 2)`` [m^2] of the bottom centre over the samples (None without)."""
        if self.samples is None or len(self.samples) < 2:
            return None
        d = self.samples[:, :, :2] - self.samples[:, :, :2].mean(axis=0)
        return np.einsum("kni,knj->nij", d, d) / (len(self.samples) - 1)


HEADINGS = ("motion", "front answers", "ambiguous")


class CameraTrack(NamedTuple):
    """The source camera: intrinsics, and its centre [m] and world_from_camera rotation at each scene time."""

    camera: Camera
    position: NDArray[np.float64]  # (n, 3)
    rotation: NDArray[np.float64]  # (n, 3, 3)


class Road(NamedTuple):
    """A flat road along a centreline polyline; ``source`` names a user-supplied .net.xml / .xodr."""

    centerline: NDArray[np.float64]  # (m, 2) [m]
    lane_width: float
    lanes_left: int
    lanes_right: int
    source: str | None = None


LIKELY_CONTACT = 0.5
"""A contact at least this probable over the samples is reported as a collision (first collision, red in
the pictures); a less likely one is listed with its probability, and drawn grey."""


class Collision(NamedTuple):
    """First contact of two actors: time [s], their ids, and the overlap centroid ``(2,)`` [m].

    Over posterior samples: ``probability`` of contact out of ``samples``, ``time`` the median first
    contact, ``time_range`` its 10% and 90% quantiles [s], ``position`` the mean contact point and
    ``position_std (2,)`` its spread [m].  None: the mean trajectories' contact, of unknown probability."""

    time: float
    actors: tuple[str, str]
    position: NDArray[np.float64]
    probability: float | None = None
    time_range: tuple[float, float] | None = None
    position_std: NDArray[np.float64] | None = None
    samples: int = 0

    @property
    def likely(self) -> bool:
        """At least :data:`LIKELY_CONTACT` probable, or of unknown probability (the mean's, or truth's)."""
        return self.probability is None or self.probability >= LIKELY_CONTACT

    def describe(self) -> str:
        """One line for people: who, when, where, and how likely."""
        who = f"{self.actors[0]} / {self.actors[1]}"
        if self.probability is None:
            return f"contact {who} at t = {self.time:.2f} s (the mean trajectories; probability not known)"
        lo, hi = self.time_range if self.time_range is not None else (self.time, self.time)
        return (f"contact {who}: probability {self.probability:.2f} ({self.samples} samples), first contact "
                f"t = {self.time:.2f} s (10-90%: {lo:.2f}-{hi:.2f} s)")


class SampleCameras(NamedTuple):
    """The camera hypothesis of each posterior sample: its seed, focal length ``(N,)`` [px], and a static
    camera's pitch and roll ``(N,)`` [rad] where estimated per sample (None: the mean's)."""

    seed: int
    f: NDArray[np.float64]
    pitch: NDArray[np.float64] | None = None
    roll: NDArray[np.float64] | None = None

    @property
    def size(self) -> int:
        """How many samples."""
        return len(self.f)


class Scene(NamedTuple):
    """A world-frame scene (``popup.scene/1``)."""

    rate: float
    times: NDArray[np.float64]  # (n,)
    frames: NDArray[np.float64]  # (n,)
    camera: CameraTrack
    actors: tuple[Actor, ...]
    road: Road
    collisions: tuple[Collision, ...]
    source: dict[str, Any]
    samples: SampleCameras | None = None

    def actor(self, actor_id: str) -> Actor:
        for a in self.actors:
            if a.id == actor_id:
                return a
        raise KeyError(actor_id)


class ActorPoses(NamedTuple):
    """Poses read back from an export: times ``(m,)`` [s] and world ``pose (m, 4)`` as in :class:`Actor`."""

    times: NDArray[np.float64]
    pose: NDArray[np.float64]


def camera_at(track: CameraTrack, scene_times: NDArray, t: NDArray) -> tuple[NDArray, NDArray]:
    """World-from-camera rotations ``(m, 3, 3)`` and centres ``(m, 3)`` at times ``t`` (slerp, linear)."""
    if len(track.position) != len(scene_times):
        raise ValueError(f"the camera has {len(track.position)} poses, the scene {len(scene_times)} times")
    centre = np.column_stack([np.interp(t, scene_times, track.position[:, j]) for j in range(3)])
    if len(scene_times) == 1:
        return np.repeat(track.rotation[:1], len(t), axis=0), centre
    rot = Slerp(scene_times, Rotation.from_matrix(track.rotation))(np.clip(t, scene_times[0], scene_times[-1]))
    return rot.as_matrix(), centre


def source_frames(scene: Scene) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Every whole source-video frame the scene spans, and its scene time [s]."""
    frames = np.arange(int(np.ceil(scene.frames[0] - 1e-6)), int(np.floor(scene.frames[-1] + 1e-6)) + 1)
    return frames, np.interp(frames, scene.frames, scene.times)


# --- JSON ---------------------------------------------------------------------------

def _nums(a: NDArray | float, nd: int = 6) -> Any:
    """Numbers (nested lists of them) rounded to ``nd`` decimals, NaN as null."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        v = float(a)
        return round(v, nd) if math.isfinite(v) else None
    return [_nums(v, nd) for v in a]


def scene_to_json(scene: Scene, relative_to: Path | None = None) -> dict[str, Any]:
    """The ``popup.scene/1`` document; a road file path is made relative to ``relative_to``."""
    cam = scene.camera.camera
    actors = []
    for a in scene.actors:
        doc: dict[str, Any] = {"id": a.id, "kind": a.kind,
                               "dimensions": dict(zip(ENTRIES, (float(v) for v in a.dimensions))),
                               "present": [bool(v) for v in a.present]}
        for j, name in enumerate(POSE_FIELDS):
            doc[name] = _nums(a.pose[:, j], 8 if name == "yaw" else 6)
        doc["speed"] = _nums(a.speed)
        doc["yaw_rate"] = _nums(a.yaw_rate)
        doc["std"] = {name: _nums(a.std[:, j]) for j, name in enumerate(STD_FIELDS)}
        if a.heading != "motion":
            doc["heading"] = a.heading
        if a.samples is not None:
            doc["samples"] = {name: _nums(a.samples[:, :, j], 8 if name == "yaw" else 6)
                              for j, name in enumerate(POSE_FIELDS)}
            cov = a.cov_xy()
            if cov is not None:
                doc["cov"] = {"xx": _nums(cov[:, 0, 0], 8), "xy": _nums(cov[:, 0, 1], 8), "yy": _nums(cov[:, 1, 1], 8)}
        actors.append(doc)
    road_source = scene.road.source
    if road_source is not None and relative_to is not None and Path(road_source).is_absolute():
        road_source = os.path.relpath(road_source, relative_to)
    return {
        "format": FORMAT,
        "rate": float(scene.rate),
        "t0": float(scene.times[0]),
        "times": _nums(scene.times),
        "frames": _nums(scene.frames),
        "source": scene.source,
        "camera": {"f": float(cam.f), "cx": float(cam.cx), "cy": float(cam.cy),
                   "image_size": [int(cam.width), int(cam.height)],
                   "position": _nums(scene.camera.position), "rotation": _nums(scene.camera.rotation, 9)},
        "actors": actors,
        "road": {"centerline": _nums(scene.road.centerline), "lane_width": float(scene.road.lane_width),
                 "lanes_left": int(scene.road.lanes_left), "lanes_right": int(scene.road.lanes_right),
                 "source": road_source},
        "collisions": [_collision_doc(c) for c in scene.collisions],
        **({"samples": _samples_doc(scene.samples)} if scene.samples is not None else {}),
    }


def _collision_doc(c: Collision) -> dict[str, Any]:
    doc: dict[str, Any] = {"time": round(c.time, 6), "actors": list(c.actors), "position": _nums(c.position)}
    if c.probability is not None:
        lo, hi = c.time_range if c.time_range is not None else (c.time, c.time)
        doc.update(probability=round(c.probability, 6), samples=c.samples, time_10=round(lo, 6),
                   time_90=round(hi, 6),
                   position_std=_nums(c.position_std) if c.position_std is not None else None)
    return doc


def _samples_doc(sc: SampleCameras) -> dict[str, Any]:
    return {"count": sc.size, "seed": sc.seed, "f": _nums(sc.f),
            "pitch": None if sc.pitch is None else _nums(sc.pitch, 9),
            "roll": None if sc.roll is None else _nums(sc.roll, 9)}


def save_scene(scene: Scene, path: str | Path) -> Path:
    """Write ``popup.scene/1`` atomically; returns the path."""
    path = Path(path)
    write_json(path, scene_to_json(scene, relative_to=path.resolve().parent))
    return path


def _column(d: JsonDoc, n: int, present: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """A list of ``n`` numbers; null is allowed (NaN) where ``present`` is false, or anywhere if None."""
    items = d.items()
    if len(items) != n:
        raise d.fail(f"expected {n} values (one per scene time), found {len(items)}")
    out = np.full(n, np.nan)
    for i, v in enumerate(items):
        if v.value is None:
            if present is not None and present[i]:
                raise v.fail("expected a number where the actor is present")
            continue
        out[i] = v.number()
    return out


def _rows(d: JsonDoc, n: int, width: int) -> NDArray[np.float64]:
    rows = d.items()
    if len(rows) != n:
        raise d.fail(f"expected {n} rows (one per scene time), found {len(rows)}")
    out = np.empty((n, width))
    for i, r in enumerate(rows):
        vals = r.items()
        if len(vals) != width:
            raise r.fail(f"expected {width} numbers")
        out[i] = [v.number() for v in vals]
    return out


def _parse_clock(root: JsonDoc) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    rate = root["rate"].number(positive=True)
    n = len(root["times"].items())
    if n == 0:
        raise root["times"].fail("expected at least one scene time")
    times = _column(root["times"], n)
    if np.isnan(times).any():
        raise root["times"].fail("expected numbers")
    if n > 1 and not np.allclose(np.diff(times), 1.0 / rate, atol=1e-5):
        raise root["times"].fail(f"expected times spaced 1/rate = {1.0 / rate:g} s apart")
    return rate, times, _column(root["frames"], n)


def _parse_camera(c: JsonDoc, n: int) -> CameraTrack:
    intr = Camera(c["f"].number(positive=True), c["cx"].number(), c["cy"].number(), *image_size(c["image_size"]))
    position = _rows(c["position"], n, 3)
    rot_rows = c["rotation"].items()
    if len(rot_rows) != n:
        raise c["rotation"].fail(f"expected {n} rotations (one per scene time), found {len(rot_rows)}")
    rotation = np.stack([_rows(r, 3, 3) for r in rot_rows])
    bad = np.flatnonzero(~np.all(np.isclose(rotation @ rotation.transpose(0, 2, 1), np.eye(3), atol=1e-5),
                                 axis=(1, 2)) | (np.linalg.det(rotation) < 0))
    if len(bad):
        raise InputError(c.file, f"camera.rotation[{bad[0]}]", "expected a rotation matrix")
    return CameraTrack(intr, position, rotation)


def _parse_actor(ad: JsonDoc, n: int, count: int | None = None) -> Actor:
    kind = ad["kind"].str()
    if kind not in (CAR, EGO):
        raise ad["kind"].fail(f"expected 'car' or 'ego', found '{kind}'")
    d = ad["dimensions"]
    dims = Dimensions(*(d[k].number(positive=True) for k in ENTRIES))
    pres_items = ad["present"].items()
    if len(pres_items) != n:
        raise ad["present"].fail(f"expected {n} booleans (one per scene time), found {len(pres_items)}")
    if any(not isinstance(v.value, bool) for v in pres_items):
        raise ad["present"].fail("expected booleans")
    present = np.array([v.value for v in pres_items], dtype=bool)
    pose = np.stack([_column(ad[k], n, present) for k in POSE_FIELDS], axis=1)
    speed = _column(ad["speed"], n, present)
    yaw_rate = _column(ad["yaw_rate"], n, present)
    std = np.full((n, 3), np.nan)
    sd = ad.get("std")
    if sd is not None:
        for j, name in enumerate(STD_FIELDS):
            if sd.get(name) is not None:
                std[:, j] = _column(sd[name], n)
    hd = ad.get("heading")
    heading = hd.str() if hd is not None else "motion"
    if heading not in HEADINGS:
        raise hd.fail(f"expected one of {', '.join(HEADINGS)}, found '{heading}'")  # type: ignore[union-attr]
    samples = None
    sd = ad.get("samples")
    if sd is not None:
        if count is None:
            raise sd.fail("actor samples in a scene without a top-level 'samples' block")
        cols = []
        for name in POSE_FIELDS:
            rows = sd[name].items()
            if len(rows) != count:
                raise sd[name].fail(f"expected {count} samples (samples.size), found {len(rows)}")
            cols.append(np.stack([_column(r, n, present) for r in rows]))
        samples = np.where(present[None, :, None], np.stack(cols, axis=-1), np.nan)
    return Actor(ad["id"].str(), kind, dims, present, np.where(present[:, None], pose, np.nan),
                 np.where(present, speed, np.nan), np.where(present, yaw_rate, np.nan),
                 np.where(present[:, None], std, np.nan), heading, samples)


def _parse_road(r: JsonDoc, source: Path | None) -> Road:
    pts = r["centerline"].items()
    if len(pts) < 2:
        raise r["centerline"].fail("expected at least two points")
    centerline = np.array([p.point() for p in pts])
    road_source = r.get("source")
    road_path = None
    if road_source is not None:
        name = road_source.str()
        # A scene reads its road only from beside itself: a scene file cannot point Popup at any file on disk.
        if Path(name).is_absolute() or Path(name).name != name or name in (".", ".."):
            raise road_source.fail(f"expected the name of a road file beside the scene, found '{name}' "
                                   "(popup scene --road copies the road there)")
        road_path = str(Path(source).resolve().parent / name) if source is not None else name
    lanes = [r[k].integer() for k in ("lanes_left", "lanes_right")]
    if min(lanes) < 0 or sum(lanes) == 0:
        raise r.fail("expected non-negative lane counts, at least one lane")
    return Road(centerline, r["lane_width"].number(positive=True), lanes[0], lanes[1], road_path)


def _parse_collisions(root: JsonDoc, ids: set[str]) -> tuple[Collision, ...]:
    collisions = []
    for cd in root["collisions"].items():
        pair = [v.str() for v in cd["actors"].items()]
        if len(pair) != 2 or not set(pair) <= ids:
            raise cd["actors"].fail("expected two ids of actors in this scene")
        c = Collision(cd["time"].number(), (pair[0], pair[1]), np.array(cd["position"].point()))
        pd = cd.get("probability")
        if pd is not None:
            p = pd.number(nonnegative=True)
            if p > 1:
                raise pd.fail(f"expected a probability in [0, 1], found {p}")
            ps = cd.get("position_std")
            c = c._replace(probability=p, time_range=(cd["time_10"].number(), cd["time_90"].number()),
                           position_std=None if ps is None else np.array(ps.point()),
                           samples=cd["samples"].integer())
        collisions.append(c)
    return tuple(collisions)


def _parse_samples(sd: JsonDoc) -> SampleCameras:
    count = sd["count"].integer()
    if count < 1:
        raise sd["count"].fail(f"expected at least one sample, found {count}")
    f = _column(sd["f"], count)
    if np.isnan(f).any() or np.any(f <= 0):
        raise sd["f"].fail("expected positive focal lengths [px]")
    angles = []
    for name in ("pitch", "roll"):
        a = sd.get(name)
        angles.append(None if a is None else _column(a, count))
    return SampleCameras(sd["seed"].integer(), f, *angles)


def parse_scene(doc: Any, source: Path | None = None) -> Scene:
    """Validate a parsed ``popup.scene/1`` document; a relative road file resolves against the file's folder."""
    if not isinstance(doc, dict):
        raise InputError(source, "$", "expected a JSON object")
    check_format(doc, source, "popup.scene")
    root = JsonDoc(source, doc)
    rate, times, frames = _parse_clock(root)
    camera = _parse_camera(root["camera"], len(times))
    sdoc = root.get("samples")
    samples = _parse_samples(sdoc) if sdoc is not None else None
    actors: list[Actor] = []
    for ad in root["actors"].items():
        if any(a.id == ad["id"].str() for a in actors):
            raise ad["id"].fail(f"duplicate actor id '{ad['id'].str()}'")
        actors.append(_parse_actor(ad, len(times), None if samples is None else samples.size))
    road = _parse_road(root["road"], source)
    collisions = _parse_collisions(root, {a.id for a in actors})
    src = doc.get("source") or {}
    if not isinstance(src, dict):
        raise root["source"].fail("expected an object")
    return Scene(rate, times, frames, camera, tuple(actors), road, collisions, src, samples)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a ``popup.scene/1`` file."""
    path = Path(path)
    return parse_scene(read_json(path), path)

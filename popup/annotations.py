"""Crowd annotations: reading, validating and writing ``popup.annotations/1``.

The format is documented in docs/FORMATS.md.  :func:`load_annotations` is the entry
point; every rule it enforces raises :class:`~popup.errors.InputError` naming
the file and the JSON path.  Coordinates are source-image pixels.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .files import read_json, write_json
from .geometry import ENTRIES, MOTIONS, MOVING, PARKED, Camera, Dimensions
from .jsondoc import JsonDoc, check_format, image_size
from .lens import Distortion, parse_distortion, undistort_points

FORMAT = "popup.annotations/1"


class DimensionLine(NamedTuple):
    """One drawn line: ``entry`` indexes ENTRIES, ``points`` is ``(2, 2)`` [px].

    ``closer_end`` (0, 1 or None) is the worker's answer to "is this end closer to the camera";
    ``front_end`` (length lines only; 0, 1 or None) to "which end is the front of the vehicle".
    """

    entry: int
    points: NDArray[np.float64]
    closer_end: int | None = None
    seconds: float | None = None
    front_end: int | None = None


class Skip(NamedTuple):
    """An entry the worker self-filtered ("I cannot draw") and why."""

    entry: int
    reason: str
    seconds: float | None = None


class Submission(NamedTuple):
    """One worker's annotation set for one target in one frame.

    ``crop`` is ``[x0, y0, x1, y1]`` [px] or None when no box was drawn; ``visible`` False when the
    worker said the target is not in this frame (then there is no crop and there are no lines).
    """

    worker: str
    frame: int
    target: str
    crop: NDArray[np.float64] | None
    lines: tuple[DimensionLine, ...]
    skips: tuple[Skip, ...] = ()
    visible: bool = True


class Frame(NamedTuple):
    """A sampled frame: its index in the video, time [s] from the first frame, image path."""

    index: int  # type: ignore[assignment]  # the format's name for it, though it hides tuple.index
    time: float
    image: Path | None = None


class Video(NamedTuple):
    id: str
    fps: float
    image_size: tuple[int, int]
    frames: tuple[Frame, ...]


class CameraSpec(NamedTuple):
    """What is known of the camera: ``f`` [px] or None to estimate it; principal point [px]; and, when known,
    its attitude over the ground (``pitch`` [rad, positive looking down], ``roll`` [rad]), its ``height``
    above the ground [m], whether it ``moving`` (None: not said), and its lens ``distortion``."""

    f: float | None
    cx: float
    cy: float
    pitch: float | None = None
    roll: float | None = None
    height: float | None = None
    moving: bool | None = None
    distortion: Distortion | None = None


class Target(NamedTuple):
    """A vehicle to reconstruct: its id, its dimensions [m], and its ``motion`` when the user knows it
    (:data:`~popup.geometry.MOTIONS`; None: the lines decide, where the camera's motion is known)."""

    id: str
    dimensions: Dimensions
    motion: str | None = None


class Annotations(NamedTuple):
    """A whole ``popup.annotations/1`` document, validated."""

    video: Video
    camera: CameraSpec
    targets: tuple[Target, ...]
    submissions: tuple[Submission, ...]
    source: Path | None = None

    def frame_by_index(self) -> dict[int, Frame]:
        return {fr.index: fr for fr in self.video.frames}


def _parse_video(v: JsonDoc, base: Path) -> Video:
    width, height = image_size(v["image_size"])
    frames = []
    seen: set[int] = set()
    for fd in v["frames"].items():
        index = fd["index"].integer()
        if index in seen:
            raise fd["index"].fail(f"duplicate frame index {index}")
        seen.add(index)
        image = fd.get("image")
        frames.append(Frame(index, fd["time"].number(), base / image.str() if image else None))
    if not frames:
        raise v["frames"].fail("expected at least one frame")
    frames.sort(key=lambda fr: fr.index)
    return Video(v["id"].str(), v["fps"].number(positive=True), (width, height), tuple(frames))


def camera_pose(c: JsonDoc) -> tuple[float | None, float | None, float | None, bool | None]:
    """A camera block's optional ``pitch``, ``roll`` [rad], ``height`` [m] and ``moving``, validated (the
    annotations' ``camera`` and a ``popup.camera/1`` file say them alike); InputError naming the field."""
    angles = []
    for d in (c.get("pitch"), c.get("roll")):
        a = d.number() if d else None
        if a is not None and not abs(a) < math.pi / 2:
            raise d.fail(f"expected an angle in (-90, 90) degrees, in radians, found {a}")  # type: ignore[union-attr]
        angles.append(a)
    height, moving = c.get("height"), c.get("moving")
    h = height.number() if height else None
    if height and h is not None and h <= 0:
        raise height.fail(f"expected the camera's height above the ground, a positive number of metres, found {h}")
    if moving is not None and not isinstance(moving.value, bool):
        raise moving.fail(f"expected true, false or null, found {moving.value!r}")
    return angles[0], angles[1], h, bool(moving.value) if moving is not None else None


def _parse_camera(c: JsonDoc, size: tuple[int, int]) -> CameraSpec:
    f, cx, cy, lens = c.get("f"), c.get("cx"), c.get("cy"), c.get("distortion")
    return CameraSpec(
        f.number(positive=True) if f else None,
        cx.number() if cx else size[0] / 2.0,
        cy.number() if cy else size[1] / 2.0,
        *camera_pose(c),
        parse_distortion(lens.value, c.file, lens.path) if lens is not None else None,
    )


def _parse_targets(td_list: JsonDoc) -> tuple[Target, ...]:
    targets: list[Target] = []
    for td in td_list.items():
        tid = td["id"].str()
        if any(t.id == tid for t in targets):
            raise td["id"].fail(f"duplicate target id '{tid}'")
        d, mv = td["dimensions"], td.get("motion")
        motion = None if mv is None else mv.str()
        if motion is not None and motion not in MOTIONS:
            raise mv.fail(f"expected {', '.join(MOTIONS)} or null, found '{motion}'")  # type: ignore[union-attr]
        targets.append(Target(tid, Dimensions(*(d[k].number(positive=True) for k in ENTRIES)), motion))
    if not targets:
        raise td_list.fail("expected at least one target")
    return tuple(targets)


def _parse_crop(cd: JsonDoc, size: tuple[int, int]) -> NDArray[np.float64]:
    box = cd.items()
    if len(box) != 4:
        raise cd.fail("expected [x0, y0, x1, y1]")
    crop = np.array([b.number() for b in box])
    if not (crop[0] < crop[2] and crop[1] < crop[3]):
        raise cd.fail("expected x0 < x1 and y0 < y1")
    if crop[0] < 0 or crop[1] < 0 or crop[2] > size[0] or crop[3] > size[1]:
        raise cd.fail(f"crop box outside the {size[0]}x{size[1]} image")
    return crop


def _end(d: JsonDoc | None) -> int | None:
    """An answer naming one end of a line: 0, 1 or null."""
    if d is None:
        return None
    end = d.integer()
    if end not in (0, 1):
        raise d.fail("expected 0, 1 or null")
    return end


def _parse_line(ld: JsonDoc, size: tuple[int, int]) -> DimensionLine | Skip:
    name = ld["entry"].str()
    if name not in ENTRIES:
        raise ld["entry"].fail(f"unknown entry '{name}' (expected length, width or height)")
    entry = ENTRIES.index(name)
    sec = ld.get("seconds")
    seconds = sec.number(nonnegative=True) if sec else None
    skipped = ld.get("skipped")
    if skipped is not None and skipped.value is True:
        reason = ld.get("reason")
        return Skip(entry, reason.str() if reason else "other", seconds)
    pts = ld["points"].items()
    if len(pts) != 2:
        raise ld["points"].fail("expected two endpoints [[x0, y0], [x1, y1]]")
    points = np.array([p.point() for p in pts])
    if np.any(points < 0) or np.any(points[:, 0] > size[0]) or np.any(points[:, 1] > size[1]):
        raise ld["points"].fail(f"endpoint outside the {size[0]}x{size[1]} image")
    if np.hypot(*(points[1] - points[0])) < 1e-6:
        raise ld["points"].fail("zero-length line")
    front = ld.get("front_end")
    if front is not None and entry != 0:
        raise front.fail("only a length line has a front end")
    return DimensionLine(entry, points, _end(ld.get("closer_end")), seconds, _end(front))


def _parse_submission(sd: JsonDoc, frames: set[int], targets: set[str], size: tuple[int, int]) -> Submission:
    worker = sd["worker"].str()
    frame = sd["frame"].integer()
    if frame not in frames:
        raise sd["frame"].fail(f"unknown frame {frame}")
    target = sd["target"].str()
    if target not in targets:
        raise sd["target"].fail(f"unknown target '{target}'")
    vd = sd.get("visible")
    if vd is not None and not isinstance(vd.value, bool):
        raise vd.fail("expected true or false")
    visible = vd is None or bool(vd.value)
    cd = sd.get("crop")
    crop = _parse_crop(cd, size) if cd is not None else None
    parsed = [_parse_line(ld, size) for ld in sd["lines"].items()]
    lines = tuple(x for x in parsed if isinstance(x, DimensionLine))
    if not visible and (lines or crop is not None):
        raise sd.fail("a target marked not visible has no crop and no lines")
    return Submission(worker, frame, target, crop, lines, tuple(x for x in parsed if isinstance(x, Skip)), visible)


def parse_annotations(doc: Any, source: Path | None = None) -> Annotations:
    """Validate a parsed ``popup.annotations/1`` document."""
    if not isinstance(doc, dict):
        raise InputError(source, "$", "expected a JSON object")
    check_format(doc, source, "popup.annotations")
    root = JsonDoc(source, doc)
    video = _parse_video(root["video"], source.parent if source is not None else Path("."))
    camera = _parse_camera(root["camera"], video.image_size)
    targets = _parse_targets(root["targets"])
    frames, ids = {fr.index for fr in video.frames}, {t.id for t in targets}
    submissions = []
    seen: set[tuple[str, int, str]] = set()
    for sd in root["submissions"].items():
        sub = _parse_submission(sd, frames, ids, video.image_size)
        key = (sub.worker, sub.frame, sub.target)
        if key in seen:
            raise sd.fail(f"duplicate submission by worker '{sub.worker}' for frame {sub.frame}, "
                          f"target '{sub.target}'")
        seen.add(key)
        submissions.append(sub)
    return Annotations(video, camera, targets, tuple(submissions), source)


def undistorted(ann: Annotations) -> Annotations:
    """``ann`` with every line endpoint moved from the distorted source image to the ideal pinhole image
    of the same intrinsics (``camera.distortion`` removed); unchanged without a distortion."""
    lens = ann.camera.distortion
    if lens is None:
        return ann
    if ann.camera.f is None:
        raise InputError(ann.source, "camera.f", "a lens distortion needs the focal length (give --f or --camera)")
    cam = Camera(ann.camera.f, ann.camera.cx, ann.camera.cy, *ann.video.image_size)
    subs = []
    for s in ann.submissions:
        if not s.lines:
            subs.append(s)
            continue
        ideal = undistort_points(np.array([ln.points for ln in s.lines]).reshape(-1, 2), cam, lens).reshape(-1, 2, 2)
        subs.append(s._replace(lines=tuple(ln._replace(points=p) for ln, p in zip(s.lines, ideal))))
    return ann._replace(camera=ann.camera._replace(distortion=None), submissions=tuple(subs))


def with_camera(ann: Annotations, f: float | None = None, cx: float | None = None, cy: float | None = None,
                distortion: Distortion | None = None, *, pitch: float | None = None, roll: float | None = None,
                height: float | None = None, moving: bool | None = None) -> Annotations:
    """``ann`` with the given intrinsics [px], lens and pose over the ground (pitch, roll [rad], height [m],
    moving) replacing the file's (None: keep the file's)."""
    for name, v in (("--f", f), ("--cx", cx), ("--cy", cy)):
        if v is not None and not (math.isfinite(v) and (v > 0 or name != "--f")):
            kind = "a positive number" if name == "--f" else "a number"
            raise InputError(None, name, f"expected {kind} of pixels, found {v}")
    cam = ann.camera
    return ann._replace(camera=cam._replace(f=cam.f if f is None else float(f), cx=cam.cx if cx is None else float(cx),
                                            cy=cam.cy if cy is None else float(cy),
                                            distortion=cam.distortion if distortion is None else distortion,
                                            pitch=cam.pitch if pitch is None else pitch,
                                            roll=cam.roll if roll is None else roll,
                                            height=cam.height if height is None else height,
                                            moving=cam.moving if moving is None else moving))


def with_motions(ann: Annotations, moving: Iterable[str] = (), parked: Iterable[str] = ()) -> Annotations:
    """``ann`` with the targets named in ``moving`` and ``parked`` (``--moving``, ``--parked``) given that
    motion, replacing the file's; every other target keeps its own."""
    given: dict[str, str] = {}
    ids = [t.id for t in ann.targets]
    for flag, motion, names in (("--moving", MOVING, moving), ("--parked", PARKED, parked)):
        for name in names:
            if name not in ids:
                raise InputError(None, flag, f"no target '{name}' in the annotations (they have {', '.join(ids)})")
            if given.get(name, motion) != motion:
                raise InputError(None, flag, f"target '{name}' is given both moving and parked")
            given[name] = motion
    return ann._replace(targets=tuple(t._replace(motion=given.get(t.id, t.motion)) for t in ann.targets))


def load_annotations(path: str | Path) -> Annotations:
    """Read and validate a ``popup.annotations/1`` file."""
    path = Path(path)
    return parse_annotations(read_json(path), path)


# --- writing -----------------------------------------------------------------


def annotations_to_json(ann: Annotations, relative_to: Path | None = None) -> dict[str, Any]:
    """The ``popup.annotations/1`` document for ``ann``; image paths relative to ``relative_to``."""
    import os

    def image_ref(p: Path | None) -> dict[str, str]:
        if p is None:
            return {}
        return {"image": os.path.relpath(Path(p).resolve(), relative_to) if relative_to else str(p)}

    def line_json(ln: DimensionLine) -> dict[str, Any]:
        out: dict[str, Any] = {"entry": ENTRIES[ln.entry], "points": np.round(ln.points, 3).tolist(),
                               "closer_end": ln.closer_end}
        if ln.seconds is not None:
            out["seconds"] = round(ln.seconds, 3)
        if ln.front_end is not None:
            out["front_end"] = ln.front_end
        return out

    def skip_json(sk: Skip) -> dict[str, Any]:
        out: dict[str, Any] = {"entry": ENTRIES[sk.entry], "skipped": True, "reason": sk.reason}
        if sk.seconds is not None:
            out["seconds"] = round(sk.seconds, 3)
        return out

    return {
        "format": FORMAT,
        "video": {
            "id": ann.video.id,
            "fps": ann.video.fps,
            "image_size": list(ann.video.image_size),
            "frames": [{"index": fr.index, "time": round(fr.time, 6), **image_ref(fr.image)}
                       for fr in ann.video.frames],
        },
        "camera": camera_json(ann.camera),
        "targets": [{"id": t.id, "dimensions": dict(zip(ENTRIES, map(float, t.dimensions))),
                     **({} if t.motion is None else {"motion": t.motion})} for t in ann.targets],
        "submissions": [
            {
                "worker": s.worker,
                "frame": s.frame,
                "target": s.target,
                "crop": None if s.crop is None else np.round(s.crop, 3).tolist(),
                "lines": [line_json(ln) for ln in s.lines] + [skip_json(sk) for sk in s.skips],
                **({} if s.visible else {"visible": False}),
            }
            for s in ann.submissions
        ],
    }


def camera_json(camera: CameraSpec) -> dict[str, Any]:
    """The ``camera`` block: f, cx, cy, and each optional field only where it is known."""
    out: dict[str, Any] = {"f": camera.f, "cx": camera.cx, "cy": camera.cy}
    for key in ("pitch", "roll", "height", "moving"):
        if getattr(camera, key) is not None:
            out[key] = getattr(camera, key)
    if camera.distortion is not None:
        out["distortion"] = camera.distortion.to_json()
    return out


def save_annotations(ann: Annotations, path: str | Path) -> None:
    """Write ``ann`` as ``popup.annotations/1`` (atomically); image paths relative to the file."""
    path = Path(path)
    write_json(path, annotations_to_json(ann, relative_to=path.parent.resolve() if ann.video.frames[0].image else None))

"""Crowd annotations: reading, validating and writing ``popup.annotations/1``.

The format is fixed in DESIGN.md.  :func:`load_annotations` is the entry
point; every rule it enforces raises :class:`~popup.errors.InputError` naming
the file and the JSON path.  Coordinates are source-image pixels.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .files import read_json, write_json
from .geometry import ENTRIES, Dimensions
from .jsondoc import JsonDoc, check_format, image_size

FORMAT = "popup.annotations/1"


class DimensionLine(NamedTuple):
    """One drawn line: ``entry`` indexes ENTRIES, ``points`` is ``(2, 2)`` [px]."""

    entry: int
    points: NDArray[np.float64]
    closer_end: int | None = None
    seconds: float | None = None


class Skip(NamedTuple):
    """An entry the worker self-filtered ("I cannot draw") and why."""

    entry: int
    reason: str
    seconds: float | None = None


class Submission(NamedTuple):
    """One worker's annotation set for one target in one frame.

    ``crop`` is ``[x0, y0, x1, y1]`` [px] or None when no box was drawn.
    """

    worker: str
    frame: int
    target: str
    crop: NDArray[np.float64] | None
    lines: tuple[DimensionLine, ...]
    skips: tuple[Skip, ...] = ()


class Frame(NamedTuple):
    """A sampled frame: its index in the video, time [s] from the first frame, image path."""

    index: int
    time: float
    image: Path | None = None


class Video(NamedTuple):
    id: str
    fps: float
    image_size: tuple[int, int]
    frames: tuple[Frame, ...]


class CameraSpec(NamedTuple):
    """Known intrinsics: ``f`` [px] or None to estimate it; principal point [px]."""

    f: float | None
    cx: float
    cy: float


class Target(NamedTuple):
    id: str
    dimensions: Dimensions


class Annotations(NamedTuple):
    """A whole ``popup.annotations/1`` document, validated."""

    video: Video
    camera: CameraSpec
    targets: tuple[Target, ...]
    submissions: tuple[Submission, ...]
    source: Path | None = None

    def frame_by_index(self) -> dict[int, Frame]:
        return {fr.index: fr for fr in self.video.frames}


def parse_annotations(doc: Any, source: Path | None = None) -> Annotations:
    """Validate a parsed ``popup.annotations/1`` document."""
    if not isinstance(doc, dict):
        raise InputError(source, "$", "expected a JSON object")
    check_format(doc, source, "popup.annotations")
    root = JsonDoc(source, doc)
    base = source.parent if source is not None else Path(".")

    v = root["video"]
    width, height = image_size(v["image_size"])
    frames = []
    seen_frames: set[int] = set()
    for fd in v["frames"].items():
        index = fd["index"].integer()
        if index in seen_frames:
            raise fd["index"].fail(f"duplicate frame index {index}")
        seen_frames.add(index)
        image = fd.get("image")
        frames.append(Frame(index, fd["time"].number(), base / image.str() if image else None))
    if not frames:
        raise v["frames"].fail("expected at least one frame")
    frames.sort(key=lambda fr: fr.index)
    video = Video(v["id"].str(), v["fps"].number(positive=True), (width, height), tuple(frames))

    c = root["camera"]
    f = c.get("f")
    cx, cy = c.get("cx"), c.get("cy")
    camera = CameraSpec(
        f.number(positive=True) if f else None,
        cx.number() if cx else width / 2.0,
        cy.number() if cy else height / 2.0,
    )

    targets = []
    for td in root["targets"].items():
        tid = td["id"].str()
        if any(t.id == tid for t in targets):
            raise td["id"].fail(f"duplicate target id '{tid}'")
        d = td["dimensions"]
        dims = Dimensions(*(d[k].number(positive=True) for k in ENTRIES))
        targets.append(Target(tid, dims))
    if not targets:
        raise root["targets"].fail("expected at least one target")
    target_ids = {t.id for t in targets}

    submissions = []
    seen: set[tuple[str, int, str]] = set()
    for sd in root["submissions"].items():
        worker = sd["worker"].str()
        frame = sd["frame"].integer()
        if frame not in seen_frames:
            raise sd["frame"].fail(f"unknown frame {frame}")
        target = sd["target"].str()
        if target not in target_ids:
            raise sd["target"].fail(f"unknown target '{target}'")
        key = (worker, frame, target)
        if key in seen:
            raise sd.fail(f"duplicate submission by worker '{worker}' for frame {frame}, target '{target}'")
        seen.add(key)
        crop = None
        cd = sd.get("crop")
        if cd is not None:
            box = cd.items()
            if len(box) != 4:
                raise cd.fail("expected [x0, y0, x1, y1]")
            crop = np.array([b.number() for b in box])
            if not (crop[0] < crop[2] and crop[1] < crop[3]):
                raise cd.fail("expected x0 < x1 and y0 < y1")
            if crop[0] < 0 or crop[1] < 0 or crop[2] > width or crop[3] > height:
                raise cd.fail(f"crop box outside the {width}x{height} image")
        lines, skips = [], []
        for ld in sd["lines"].items():
            name = ld["entry"].str()
            if name not in ENTRIES:
                raise ld["entry"].fail(f"unknown entry '{name}' (expected length, width or height)")
            entry = ENTRIES.index(name)
            sec = ld.get("seconds")
            seconds = sec.number(nonnegative=True) if sec else None
            skipped = ld.get("skipped")
            if skipped is not None and skipped.value is True:
                reason = ld.get("reason")
                skips.append(Skip(entry, reason.str() if reason else "other", seconds))
                continue
            pts = ld["points"].items()
            if len(pts) != 2:
                raise ld["points"].fail("expected two endpoints [[x0, y0], [x1, y1]]")
            points = np.array([p.point() for p in pts])
            if np.any(points < 0) or np.any(points[:, 0] > width) or np.any(points[:, 1] > height):
                raise ld["points"].fail(f"endpoint outside the {width}x{height} image")
            if np.hypot(*(points[1] - points[0])) < 1e-6:
                raise ld["points"].fail("zero-length line")
            ce = ld.get("closer_end")
            closer = None
            if ce is not None:
                closer = ce.integer()
                if closer not in (0, 1):
                    raise ce.fail("expected 0, 1 or null")
            lines.append(DimensionLine(entry, points, closer, seconds))
        submissions.append(Submission(worker, frame, target, crop, tuple(lines), tuple(skips)))

    return Annotations(video, camera, tuple(targets), tuple(submissions), source)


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
            "frames": [{"index": fr.index, "time": round(fr.time, 6), **image_ref(fr.image)} for fr in ann.video.frames],
        },
        "camera": {"f": ann.camera.f, "cx": ann.camera.cx, "cy": ann.camera.cy},
        "targets": [{"id": t.id, "dimensions": dict(zip(ENTRIES, map(float, t.dimensions)))} for t in ann.targets],
        "submissions": [
            {
                "worker": s.worker,
                "frame": s.frame,
                "target": s.target,
                "crop": None if s.crop is None else np.round(s.crop, 3).tolist(),
                "lines": [line_json(ln) for ln in s.lines] + [skip_json(sk) for sk in s.skips],
            }
            for s in ann.submissions
        ],
    }


def save_annotations(ann: Annotations, path: str | Path) -> None:
    """Write ``ann`` as ``popup.annotations/1`` (atomically); image paths relative to the file."""
    path = Path(path)
    write_json(path, annotations_to_json(ann, relative_to=path.parent.resolve() if ann.video.frames[0].image else None))

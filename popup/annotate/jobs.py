"""Jobs: sampling frames, following targets, assigning frames to workers, progress, and the export.

A target is *present* on a sampled frame unless the requester said otherwise:
outside its first..last frame, hidden there, or out of the picture by the
follower's account (:func:`presence`).  Workers are asked only about present
targets, and see the followed box as a hint.
"""

from __future__ import annotations

import math
import re
import secrets
import shutil
import statistics
from pathlib import Path
from typing import Any

from ..annotations import FORMAT as ANNOTATIONS_FORMAT
from ..annotations import annotations_to_json, parse_annotations
from ..errors import InputError
from ..geometry import ENTRIES
from . import camera as job_camera
from .db import Database
from .following import Box, follow, read_gray
from .vehicles import Vehicle

MAX_FOLLOW_FRAMES = 900
"""Most full-rate frames read for following; a longer span is followed on every n-th frame (said in the status)."""
FOLLOW_WIDTH_PX = 960
"""Frames wider than this are scaled down for following (boxes are scaled back)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def frame_store(db_target: str, store: str | Path | None = None) -> Path:
    """Where sampled frames are kept: ``store``, or ``<db>.frames/`` beside a SQLite file."""
    if store is not None:
        return Path(store)
    if db_target.startswith(("postgres://", "postgresql://")):
        return Path("popup-frames")
    return Path(db_target + ".frames")


def sample_video(video: Path, rate: float, count: int | None,
                 out: Path) -> tuple[list[dict[str, Any]], float, tuple[int, int]]:
    """Decode ``video`` with OpenCV and keep frames at ``rate`` per second (at most ``count``).

    Returns the frames (source frame number as ``index``, time from the first
    kept frame), the video's own frame rate and the image size.
    """
    import cv2

    if not video.is_file():
        raise InputError(video, "", "video file not found")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise InputError(video, "", "OpenCV cannot open this video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not (fps and math.isfinite(fps) and fps > 0):
        raise InputError(video, "", "the video does not state its frame rate")
    if rate <= 0:
        raise InputError(None, "--fps", "expected a positive sampling rate")
    step = max(fps / rate, 1.0)
    out.mkdir(parents=True, exist_ok=True)
    frames: list[dict[str, Any]] = []
    size = None
    n, next_keep = 0, 0.0
    try:
        while count is None or len(frames) < count:
            ok, image = cap.read()
            if not ok:
                break
            if n + 1e-9 >= next_keep:
                path = out / f"{n:06d}.png"
                if not cv2.imwrite(str(path), image):
                    raise InputError(path, "", "cannot write the sampled frame")
                size = (image.shape[1], image.shape[0])
                frames.append({"index": n, "path": str(path.resolve())})
                next_keep += step
            n += 1
    finally:
        cap.release()
    if not frames or size is None:
        raise InputError(video, "", "no frames could be decoded")
    t0 = frames[0]["index"]
    for fr in frames:
        fr["time"] = (fr["index"] - t0) / fps
    return frames, float(fps), size


def folder_frames(folder: Path, fps: float, every: int, out: Path) -> tuple[list[dict[str, Any]], tuple[int, int]]:
    """Frames from a folder of images, copied into ``out``.

    The index is the number in the file name when every name is a number
    (KITTI's ``000042.png``), else the position in name order; ``every`` keeps
    every n-th image.
    """
    import cv2

    if not folder.is_dir():
        raise InputError(folder, "", "frames folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(folder, "", "no .png or .jpg images in the folder")
    numbered = all(re.fullmatch(r"\d+", p.stem) for p in files)
    indexed = [(int(p.stem) if numbered else i, p) for i, p in enumerate(files)]
    indexed = indexed[::max(every, 1)]
    out.mkdir(parents=True, exist_ok=True)
    frames: list[dict[str, Any]] = []
    size = None
    for idx, p in indexed:
        image = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(p, "", "not a readable image")
        s = (image.shape[1], image.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise InputError(p, "", f"image is {s[0]}x{s[1]}, the first frame is {size[0]}x{size[1]}")
        dst = out / f"{idx:06d}{p.suffix.lower()}"
        shutil.copyfile(p, dst)
        frames.append({"index": idx, "path": str(dst.resolve())})
    t0 = frames[0]["index"]
    for fr in frames:
        fr["time"] = (fr["index"] - t0) / fps
    assert size is not None
    return frames, size


def assign(n_workers: int, n_frames: int, target_ids: list[str], mode: str) -> list[tuple[int, int, str]]:
    """``(worker, frame, target)`` triples in each worker's order.

    ``alternate`` is the paper's protocol: worker *i* annotates every other
    sampled frame starting at frame ``i % 2``, so each frame gets half the
    workers (with one frame, or one worker, everyone does everything).
    ``all``: every worker annotates every frame.
    """
    out = []
    for w in range(n_workers):
        if mode == "all" or n_frames == 1 or n_workers == 1:
            frames = range(n_frames)
        else:
            frames = range(w % 2, n_frames, 2)
        out += [(w, f, t) for f in frames for t in target_ids]
    return out


def create_job(db: Database, *, frames: list[dict[str, Any]], size: tuple[int, int], fps: float, video_id: str,
               source: str, targets: list[tuple[str, Vehicle]], workers: int, mode: str = "alternate",
               camera: dict[str, Any] | None = None,
               job_id: str | None = None, follow_source: dict[str, Any] | None = None,
               anchors: dict[str, tuple[int, Box]] | None = None) -> tuple[str, dict[str, str]]:
    """Register a job; returns its id and worker name -> token.

    ``camera`` holds the job's camera columns (:func:`popup.annotate.camera.columns`; default: all unknown);
    ``follow_source`` says where the full-rate frames are (``{"kind": "folder"|"video", "path": ...}``);
    ``anchors`` gives targets a requester's box ``{target id: (source frame number, box)}``, followed at once.
    """
    if workers < 1:
        raise InputError(None, "--workers", "expected at least one worker")
    if not targets:
        raise InputError(None, "--target", "expected at least one target")
    if len({t for t, _ in targets}) != len(targets):
        raise InputError(None, "--target", "duplicate target id")
    job_id = job_id or "job-" + secrets.token_hex(4)
    if db.job(job_id) is not None:
        raise InputError(None, "--id", f"a job '{job_id}' already exists")
    for fr in frames:
        fr["id"] = secrets.token_hex(8)
    names = [f"w{i + 1:02d}" for i in range(workers)]
    tokens = db.create_job(
        {"id": job_id, "video_id": video_id, "fps": fps, "width": size[0], "height": size[1], "source": source,
         **(camera or job_camera.columns())},
        frames,
        [{"id": tid, "label": v.label, "dimensions": v.dimensions._asdict(), "source": v.source} for tid, v in targets],
        names,
        assign(workers, len(frames), [t for t, _ in targets], mode),
    )
    if follow_source is not None:
        db.set_follow_source(job_id, follow_source)
    for tid, (idx, box) in (anchors or {}).items():
        db.set_anchor(job_id, tid, idx, box)
        refollow(db, job_id, tid)
    return job_id, tokens


def check_box(box: Any, size: tuple[int, int], where: str) -> Box:
    """A box ``[x0, y0, x1, y1]`` [px] inside a ``size`` image, or an InputError at ``where``."""
    if not (isinstance(box, (list, tuple)) and len(box) == 4
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in box)):
        raise InputError(None, where, "expected a box x0,y0,x1,y1 in pixels")
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x0 < x1 and y0 < y1):
        raise InputError(None, where, f"box {x0:g},{y0:g},{x1:g},{y1:g}: expected x0 < x1 and y0 < y1")
    if x0 < 0 or y0 < 0 or x1 > size[0] or y1 > size[1]:
        raise InputError(None, where, f"box {x0:g},{y0:g},{x1:g},{y1:g} is outside the {size[0]}x{size[1]} image")
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise InputError(None, where, "box smaller than 4 px")
    return (x0, y0, x1, y1)


# --- following -----------------------------------------------------------------------------

def _full_rate(job: dict[str, Any], lo: int, hi: int, keep: set[int]) -> tuple[list[int], list[Any]]:
    """Source frame numbers ``lo..hi`` and their greyscale images, from where the job's frames came.

    More than :data:`MAX_FOLLOW_FRAMES` are thinned to every n-th frame, always
    keeping the frame numbers in ``keep``.  Empty when the source is unknown or gone.
    """
    import cv2

    src = job.get("follow_source") or {}
    path = Path(src.get("path", ""))
    stride = max(math.ceil((hi - lo + 1) / MAX_FOLLOW_FRAMES), 1)
    wanted = set(range(lo, hi + 1, stride)) | {hi} | keep
    indices: list[int] = []
    images: list[Any] = []
    if src.get("kind") == "folder" and path.is_dir():
        files = {int(p.stem): p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit()}
        for idx in sorted(i for i in files if i in wanted):
            indices.append(idx)
            images += read_gray([str(files[idx])])
    elif src.get("kind") == "video" and path.is_file():
        cap = cv2.VideoCapture(str(path))
        n = 0
        try:
            while n <= hi:
                ok, image = cap.read()
                if not ok:
                    break
                if n in wanted:
                    indices.append(n)
                    images.append(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
                n += 1
        finally:
            cap.release()
    return indices, images


def refollow(db: Database, job_id: str, target_id: str) -> None:
    """Follow a target from the requester's boxes to every sampled frame and store the result."""
    import cv2

    job = db.job(job_id)
    assert job is not None
    frames = db.frames(job_id)
    anchors = db.anchors(job_id, target_id)
    if not anchors:
        db.set_target_boxes(job_id, target_id, {})
        return
    lo = min(min(anchors), frames[0]["index"])
    hi = max(max(anchors), frames[-1]["index"])
    sampled = {fr["index"] for fr in frames} | set(anchors)
    indices, images = _full_rate(job, lo, hi, sampled)
    if not set(indices) >= sampled:  # no usable source: follow over the sampled frames alone
        by_index = {fr["index"]: fr["path"] for fr in frames}
        indices = sorted(i for i in by_index)
        try:
            images = read_gray([by_index[i] for i in indices])
        except ValueError as exc:
            raise InputError(None, "frames", f"cannot follow {target_id}: {exc}") from None
        anchors = {i: b for i, b in anchors.items() if i in by_index}
        if not anchors:
            db.set_target_boxes(job_id, target_id, {})
            return
    scale = min(1.0, FOLLOW_WIDTH_PX / job["width"])
    if scale < 1.0:
        images = [cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for im in images]
    pos = {idx: k for k, idx in enumerate(indices)}
    result = follow(images, {pos[i]: tuple(v * scale for v in b) for i, b in anchors.items()})
    states: dict[str, tuple[str, Any]] = {}
    for fr in frames:
        k = pos.get(fr["index"])
        if fr["index"] in anchors:
            states[fr["id"]] = ("marked", list(anchors[fr["index"]]))
        elif k is None or result.boxes[k] is None:
            states[fr["id"]] = ("out", None)
        else:
            states[fr["id"]] = ("followed", [round(v / scale, 1) for v in result.boxes[k]])  # type: ignore[union-attr]
    db.set_target_boxes(job_id, target_id, states)


def presence(db: Database, job_id: str) -> dict[tuple[str, str], dict[str, Any]]:
    """``(target id, frame id) -> {"state", "box"}`` for every target and sampled frame.

    ``state`` is ``marked`` (the requester's box), ``followed``, ``hidden``
    (the requester's word), ``out`` (left the picture), ``outside`` (before
    the target's first or after its last frame) or ``unknown`` (the target
    has no box yet: asked without a hint).  A target is present unless the
    state is hidden, out or outside.
    """
    frames = db.frames(job_id)
    boxes = db.target_boxes(job_id)
    out = {}
    for t in db.targets(job_id):
        for fr in frames:
            if (t["first"] is not None and fr["index"] < t["first"]) or (t["last"] is not None
                                                                        and fr["index"] > t["last"]):
                out[(t["id"], fr["id"])] = {"state": "outside", "box": None}
            else:
                out[(t["id"], fr["id"])] = boxes.get((t["id"], fr["id"]), {"state": "unknown", "box": None})
    return out


ABSENT = ("hidden", "out", "outside")
"""States in which a target is not in a frame: no worker is asked about it there."""


def state_of(db: Database, job_id: str, target_id: str, frame_id: str) -> str:
    """:func:`presence`'s state of one target on one frame, in two small queries."""
    rows = db.query("SELECT t.first_idx, t.last_idx, f.idx, b.state FROM targets t "
                    "JOIN frames f ON f.job_id = t.job_id "
                    "LEFT JOIN target_boxes b ON b.job_id = t.job_id AND b.target_id = t.id AND b.frame_id = f.id "
                    "WHERE t.job_id = ? AND t.id = ? AND f.id = ?", (job_id, target_id, frame_id))
    if not rows:
        return "unknown"
    first, last, idx, state = rows[0]
    if (first is not None and idx < first) or (last is not None and idx > last):
        return "outside"
    return state or "unknown"


def targets_report(db: Database, job_id: str) -> dict[str, Any]:
    """Per target and sampled frame: the hint box ``[x0, y0, x1, y1]`` [px] (or None where absent) and its state."""
    if db.job(job_id) is None:
        raise InputError(None, "JOB", f"no job '{job_id}'")
    pres = presence(db, job_id)
    frames = db.frames(job_id)
    return {"job": job_id, "targets": [
        {"id": t["id"], "label": t["label"], "first_frame": t["first"], "last_frame": t["last"],
         "anchors": {str(i): list(b) for i, b in db.anchors(job_id, t["id"]).items()},
         "frames": [{"frame": fr["index"], "frame_id": fr["id"],
                     "box": pres[(t["id"], fr["id"])]["box"] if pres[(t["id"], fr["id"])]["state"] not in ABSENT
                     else None, "state": pres[(t["id"], fr["id"])]["state"]} for fr in frames]}
        for t in db.targets(job_id)]}


def _export_entry(s: dict[str, Any]) -> dict[str, Any]:
    """A stored submission as ``popup.annotations/1``: "not visible" is ``visible: false`` without lines."""
    who = {"worker": s["worker"], "frame": s["frame"], "target": s["target"]}
    if s["body"].get("not_visible"):
        return {**who, "visible": False, "crop": None, "lines": []}
    return {**who, "crop": s["body"]["crop"], "lines": s["body"]["lines"]}


def export_job(db: Database, job_id: str, relative_to: Path | None = None) -> tuple[dict[str, Any], list[dict]]:
    """The job's ``popup.annotations/1`` document and what was left out of it (and why).

    Left out: submissions the requester rejected, and any stored submission
    the format's own rules refuse (named, so one bad row never blocks a job).
    Image paths are absolute unless ``relative_to`` (the folder of the file
    being written) is given.
    """
    job = db.job(job_id)
    if job is None:
        raise InputError(None, "JOB", f"no job '{job_id}'")
    frames = db.frames(job_id)
    doc: dict[str, Any] = {
        "format": ANNOTATIONS_FORMAT,
        "video": {"id": job["video_id"], "fps": job["fps"], "image_size": [job["width"], job["height"]],
                  "frames": [{"index": fr["index"], "time": fr["time"], "image": fr["path"]} for fr in frames]},
        "camera": job_camera.block(job),
        "targets": [{"id": t["id"], "dimensions": t["dimensions"]} for t in db.targets(job_id)],
        "submissions": [],
    }
    left_out: list[dict[str, Any]] = []
    # each submission is checked alone against a document holding only its frame (O(1) each, not O(frames))
    by_frame = {fr["index"]: fr for fr in doc["video"]["frames"]}
    alone: dict[int, dict[str, Any]] = {}
    parsed = []
    for s in db.submissions(job_id):
        who = {"id": s["id"], "worker": s["worker"], "frame": s["frame"], "target": s["target"]}
        if s["rejected"] is not None:
            left_out.append({**who, "why": f"rejected by the requester: {s['rejected']}"})
            continue
        entry = _export_entry(s)
        if s["frame"] not in alone:
            frames_here = [by_frame[s["frame"]]] if s["frame"] in by_frame else []
            alone[s["frame"]] = {**doc, "video": {**doc["video"], "frames": frames_here}}
        try:
            parsed.append(parse_annotations({**alone[s["frame"]], "submissions": [entry]}, None).submissions[0])
        except InputError as exc:
            left_out.append({**who, "why": f"invalid: {exc.path.replace('submissions[0].', '')}: {exc.message}"})
    # the database holds one submission per worker, frame and target: the checked ones make the document as they are
    ann = parse_annotations(doc, None)._replace(submissions=tuple(parsed))
    return annotations_to_json(ann, relative_to=relative_to), left_out


def export_document(db: Database, job_id: str, relative_to: Path | None = None) -> dict[str, Any]:
    """The job's ``popup.annotations/1`` document (see :func:`export_job`), validated by :func:`parse_annotations`."""
    return export_job(db, job_id, relative_to)[0]


def job_status(db: Database, job_id: str) -> dict[str, Any]:
    """Progress of a job: frames x workers done, skips by reason, time per entry, per worker and per frame."""
    job = db.job(job_id)
    if job is None:
        raise InputError(None, "JOB", f"no job '{job_id}'")
    frames = db.frames(job_id)
    frame_index = {fr["id"]: fr["index"] for fr in frames}
    pres = presence(db, job_id)
    absent = [(n, f, t) for n, f, t in db.all_assignments(job_id) if pres[(t, f)]["state"] in ABSENT]
    assignments = [(n, f, t) for n, f, t in db.all_assignments(job_id) if pres[(t, f)]["state"] not in ABSENT]
    all_subs = db.submissions(job_id)
    subs = [s for s in all_subs if s["rejected"] is None]
    done_keys = {(s["worker"], s["frame_id"], s["target"]) for s in subs} & set(assignments)
    workers = db.workers_detail(job_id)
    per_worker: dict[str, dict[str, Any]] = {
        w["name"]: {"assigned": 0, "done": 0, "last_seen": w["last_seen"], "revoked": w["revoked"] is not None,
                    "platform": w["platform"]} for w in workers}
    per_frame: dict[int, dict[str, int]] = {fr["index"]: {"assigned": 0, "done": 0} for fr in frames}
    for name, fid, tid in assignments:
        per_worker[name]["assigned"] += 1
        per_frame[frame_index[fid]]["assigned"] += 1
        if (name, fid, tid) in done_keys:
            per_worker[name]["done"] += 1
            per_frame[frame_index[fid]]["done"] += 1
    lines = {e: 0 for e in ENTRIES}
    skips: list[dict[str, Any]] = []
    for s in subs:
        for ln in s["body"]["lines"]:
            if ln.get("skipped"):
                skips.append({"worker": s["worker"], "frame": s["frame"], "target": s["target"],
                              "entry": ln["entry"], "reason": ln.get("reason", "other")})
            else:
                lines[ln["entry"]] += 1
    # ``seconds`` is repeated on every line of an entry; count each entry of each submission once.
    per_entry_time = {}
    for e in ENTRIES:
        vals = []
        for s in subs:
            vs = [ln.get("seconds") for ln in s["body"]["lines"] if ln["entry"] == e and ln.get("seconds") is not None]
            if vs:
                vals.append(float(vs[0]))
        per_entry_time[e] = {"median_s": round(statistics.median(vals), 2) if vals else None,
                             "mean_s": round(statistics.fmean(vals), 2) if vals else None, "n": len(vals)}
    return {
        "job": job_id, "video": job["video_id"], "frames": len(frames), "workers": len(per_worker),
        "camera": job_camera.block(job), "camera_line": job_camera.summary(job),
        "closed": job["closed"] is not None,
        "targets": [t["id"] for t in db.targets(job_id)],
        "assigned": len(assignments), "done": len(done_keys), "not_asked_absent": len(absent),
        "rejected": [{"id": s["id"], "worker": s["worker"], "frame": s["frame"], "target": s["target"],
                      "reason": s["rejected"]} for s in all_subs if s["rejected"] is not None],
        "per_worker": per_worker, "per_frame": {str(k): v for k, v in per_frame.items()},
        "lines": lines, "skips": skips, "time_per_entry": per_entry_time,
    }

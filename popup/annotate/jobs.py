"""Jobs: sampling frames, assigning them to workers, progress, and the ``popup.annotations/1`` export."""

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
from .db import Database
from .vehicles import Vehicle

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def frame_store(db_target: str, store: str | Path | None = None) -> Path:
    """Where sampled frames are kept: ``store``, or ``<db>.frames/`` beside a SQLite file."""
    if store is not None:
        return Path(store)
    if db_target.startswith(("postgres://", "postgresql://")):
        return Path("popup-frames")
    return Path(db_target + ".frames")


def sample_video(video: Path, rate: float, count: int | None, out: Path) -> tuple[list[dict[str, Any]], float, tuple[int, int]]:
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
               camera: tuple[float | None, float | None, float | None] = (None, None, None),
               job_id: str | None = None) -> tuple[str, dict[str, str]]:
    """Register a job; returns its id and worker name -> token."""
    if workers < 1:
        raise InputError(None, "--workers", "expected at least one worker")
    if not targets:
        raise InputError(None, "--target", "expected at least one target")
    if len({t for t, _ in targets}) != len(targets):
        raise InputError(None, "--target", "duplicate target id")
    job_id = job_id or "job-" + secrets.token_hex(4)
    if db.job(job_id) is not None:
        raise InputError(None, "--id", f"a job '{job_id}' already exists")
    f, cx, cy = camera
    for fr in frames:
        fr["id"] = secrets.token_hex(8)
    names = [f"w{i + 1:02d}" for i in range(workers)]
    tokens = db.create_job(
        {"id": job_id, "video_id": video_id, "fps": fps, "width": size[0], "height": size[1], "f": f,
         "cx": cx, "cy": cy, "source": source},
        frames,
        [{"id": tid, "label": v.label, "dimensions": v.dimensions._asdict(), "source": v.source} for tid, v in targets],
        names,
        assign(workers, len(frames), [t for t, _ in targets], mode),
    )
    return job_id, tokens


def export_document(db: Database, job_id: str, relative_to: Path | None = None) -> dict[str, Any]:
    """The job's ``popup.annotations/1`` document, validated by :func:`parse_annotations`.

    Image paths are absolute unless ``relative_to`` (the folder of the file
    being written) is given.
    """
    job = db.job(job_id)
    if job is None:
        raise InputError(None, "JOB", f"no job '{job_id}'")
    frames = db.frames(job_id)
    doc = {
        "format": ANNOTATIONS_FORMAT,
        "video": {"id": job["video_id"], "fps": job["fps"], "image_size": [job["width"], job["height"]],
                  "frames": [{"index": fr["index"], "time": fr["time"], "image": fr["path"]} for fr in frames]},
        "camera": {"f": job["f"], "cx": job["cx"], "cy": job["cy"]},
        "targets": [{"id": t["id"], "dimensions": t["dimensions"]} for t in db.targets(job_id)],
        "submissions": [{"worker": s["worker"], "frame": s["frame"], "target": s["target"], "crop": s["body"]["crop"],
                         "lines": s["body"]["lines"]} for s in db.submissions(job_id)],
    }
    ann = parse_annotations(doc, None)
    return annotations_to_json(ann, relative_to=relative_to)


def job_status(db: Database, job_id: str) -> dict[str, Any]:
    """Progress of a job: frames x workers done, skips by reason, time per entry, per worker and per frame."""
    job = db.job(job_id)
    if job is None:
        raise InputError(None, "JOB", f"no job '{job_id}'")
    frames = db.frames(job_id)
    frame_index = {fr["id"]: fr["index"] for fr in frames}
    assignments = db.all_assignments(job_id)
    subs = db.submissions(job_id)
    done_keys = {(s["worker"], s["frame_id"], s["target"]) for s in subs}
    per_worker: dict[str, dict[str, int]] = {w["name"]: {"assigned": 0, "done": 0} for w in db.workers(job_id)}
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
        "targets": [t["id"] for t in db.targets(job_id)],
        "assigned": len(assignments), "done": len(done_keys),
        "per_worker": per_worker, "per_frame": {str(k): v for k, v in per_frame.items()},
        "lines": lines, "skips": skips, "time_per_entry": per_entry_time,
    }

"""``popup serve`` and ``popup job``: the annotation web app's commands."""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import InputError

if TYPE_CHECKING:
    from .db import Database

FRAMES_HELP = ("with --video: how many frames to sample (a number; default: the whole video); "
               "without --video: a folder of .png/.jpg frames (named by frame number, e.g. KITTI's 000000.png)")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``serve`` and ``job``."""
    p = sub.add_parser("serve", help="run the annotation web app (workers draw lines, requesters export)")
    p.add_argument("--db", default="popup.db", help="SQLite file (default popup.db) or postgresql:// URL")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--public-url", default=None,
                   help="the address workers reach this server at (worker links are built from it, never from a "
                        "request's Host header; default: each job's --url)")
    p.add_argument("--allow-submit-to", action="append", default=[], metavar="ORIGIN",
                   help="a crowd platform origin (besides MTurk's) a task page may post its final submit to")
    p.add_argument("--processes", type=int, default=1, metavar="N",
                   help="server processes sharing the port (SQLite or PostgreSQL; a dead one is restarted)")
    p.add_argument("--write-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="how long a write waits for SQLite's lock (another writer) before answering 503 with "
                        "Retry-After (default 10)")
    p.add_argument("--max-connections", type=int, default=1000, metavar="N",
                   help="open connections (and running requests) per process above which requests get 503 "
                        "(default 1000)")
    p.add_argument("--header-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="a connection that has not sent a whole request head in this time is closed (default 10)")
    p.add_argument("--token-file", type=Path, default=None,
                   help="where the requester token is written, mode 0600 (default: <db>.token beside a SQLite "
                        "file, ./popup-requester.token for PostgreSQL); it is never printed in full")
    p.set_defaults(run=_run_serve)

    job = sub.add_parser("job", help="create annotation jobs, follow them, export popup.annotations/1")
    jsub = job.add_subparsers(dest="job_command", required=True)

    c = _job_command(jsub, "create", _run_create, "sample frames, register targets, make one task link per worker",
                     job=False, description="Sample frames (from a video with OpenCV, or a folder of images), "
                                            "register the target vehicles with their real dimensions and make one "
                                            "link per worker.")
    c.add_argument("--video", type=Path, default=None, help="video file to sample frames from")
    c.add_argument("--frames", default=None, metavar="N|DIR", help=FRAMES_HELP)
    c.add_argument("--count", type=int, default=None, help="with --video: same as --frames N")
    c.add_argument("--fps", type=float, default=None,
                   help="with --video: sampling rate in frames per second (default 2); "
                        "with a folder: the frame rate the images were taken at (default 10)")
    c.add_argument("--every", type=int, default=1, help="with a folder: keep every n-th image (default 1)")
    c.add_argument("--target", action="append", required=True, metavar="ID=MODEL[@FRAME:x0,y0,x1,y1]",
                   help="a vehicle to annotate, e.g. car-1=toyota-corolla-2019 or car-1=3.9x1.6x1.5 (metres); "
                        "add @FRAME:x0,y0,x1,y1 (a box in source pixels on source frame FRAME) to point at it: "
                        "Popup follows the box through the video and shows it to workers; without a box, mark the "
                        "target on the requester page. Repeat for several; 'popup job vehicles' lists the models")
    c.add_argument("--workers", type=int, default=10, help="number of worker links (default 10)")
    c.add_argument("--assignment", choices=("alternate", "all"), default="alternate",
                   help="alternate (the paper's protocol, default): each worker does every other frame, so each "
                        "frame gets half the workers; all: every worker does every frame")
    c.add_argument("--camera", type=Path, default=None,
                   help="camera file from popup calibrate (popup.camera/1): f, cx, cy and the lens distortion go "
                        "into the job and its export (and pitch, roll, height, moving if the file has them)")
    c.add_argument("--focal", type=float, default=None,
                   help="known focal length [px] (default: --camera's, else estimated); overrides --camera")
    c.add_argument("--cx", type=float, default=None,
                   help="principal point x [px] (default: --camera's, else the image centre); overrides --camera")
    c.add_argument("--cy", type=float, default=None,
                   help="principal point y [px] (default: --camera's, else the image centre); overrides --camera")
    c.add_argument("--id", default=None, help="job id (default: generated)")
    c.add_argument("--name", default=None, help="video id in the export (default: the video or folder name)")
    c.add_argument("--store", type=Path, default=None,
                   help="folder for the sampled frames (default: <db>.frames beside a SQLite file, "
                        "./popup-frames for PostgreSQL)")
    c.add_argument("--url", default="http://127.0.0.1:8000", help="server address used in the printed links")

    s = _job_command(jsub, "status", _run_status, "progress of a job: frames x workers done, skips, time per entry")
    s.add_argument("--json", action="store_true", help="print the status as JSON")

    e = _job_command(jsub, "export", _run_export, "write the job's popup.annotations/1 file")
    e.add_argument("--out", type=Path, required=True)

    ln = _job_command(jsub, "links", _run_links, "print each worker's task link")
    ln.add_argument("--url", default=None, help="server address in the links (default: the job's --url)")

    tg = _job_command(jsub, "targets", _run_targets,
                      "per target and sampled frame: the followed hint box, or null where absent")
    tg.add_argument("--json", action="store_true", help="print as JSON")

    rj = _job_command(jsub, "reject", _run_reject,
                      "reject submissions: they are left out of the export (which says so)")
    rj.add_argument("submission", nargs="*", help="submission ids (see GET /api/jobs/JOB/submissions)")
    rj.add_argument("--worker", default=None, help="reject every submission of this worker (e.g. w03)")
    rj.add_argument("--reason", required=True, help="why (shown to the requester, kept in the database)")

    rv = _job_command(jsub, "revoke", _run_revoke, "withdraw a worker's link: it takes no more work")
    rv.add_argument("worker", help="worker name, e.g. w03")

    _job_command(jsub, "close", _run_close, "close a job: no more work is accepted (workers are told so)")

    bk = _job_command(jsub, "backup", _run_backup,
                      "copy a SQLite database while the server runs (SQLite's online backup)", job=False)
    bk.add_argument("--out", type=Path, required=True, help="the copy (a new file, mode 0600)")
    bk.add_argument("--force", action="store_true", help="replace an existing --out")

    _job_command(jsub, "list", _run_list, "list the jobs in a database", job=False)
    jsub.add_parser("vehicles", help="list the built-in vehicle sizes and their sources").set_defaults(
        run=_run_vehicles)


def _job_command(jsub: argparse._SubParsersAction, name: str, run: Callable[[argparse.Namespace], int],
                 help: str, job: bool = True, **kw: Any) -> argparse.ArgumentParser:
    """A ``popup job`` subcommand taking ``--db`` (and, with ``job``, the job id) that runs ``run``."""
    p = jsub.add_parser(name, help=help, **kw)
    p.add_argument("--db", default="popup.db")
    if job:
        p.add_argument("job")
    p.set_defaults(run=run)
    return p


def _open(target: str, must_exist: bool = True) -> Database:
    from .db import open_db

    if must_exist and not target.startswith(("postgres://", "postgresql://")) and not Path(target).is_file():
        raise InputError(target, "", "database not found (create a job first: popup job create --db ...)")
    return open_db(target)


def _run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from . import serving
    from .app import SERVE_ENV, create_app

    if not 1 <= args.processes <= 64:
        raise InputError(None, "--processes", f"expected 1 to 64 processes, found {args.processes}")
    if not 0.05 <= args.write_timeout <= 3600:
        raise InputError(None, "--write-timeout", f"expected 0.05 to 3600 seconds, found {args.write_timeout:g}")
    if not 0.1 <= args.header_timeout <= 600:
        raise InputError(None, "--header-timeout", f"expected 0.1 to 600 seconds, found {args.header_timeout:g}")
    if not 10 <= args.max_connections <= 100000:
        raise InputError(None, "--max-connections", f"expected 10 to 100000, found {args.max_connections}")
    db = _open(args.db, must_exist=False)  # created and migrated once, before any server process starts
    token = db.requester_token()
    tfile = serving.token_file(args.db, args.token_file)
    try:
        serving.write_token(tfile, token)
    except OSError as exc:
        raise InputError(tfile, "", f"cannot write the requester token: {exc.strerror}") from None
    files = serving.raise_file_limit(args.max_connections + 256)
    host = args.host
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    print(f"popup serve: database {db.shown} (schema v{db.schema_version()}), {args.processes} "
          f"process{'es' * (args.processes > 1)}, at most {args.max_connections} connections each "
          f"(file limit {files})")
    print(f"requester token: {serving.shown_token(token)} (in full in {tfile}, readable by you only)")
    print(f"requester page:  http://{shown}:{args.port}/requester (paste the token)", flush=True)
    os.environ[serving.HEADER_TIMEOUT_ENV] = str(args.header_timeout)
    options: dict = {"host": host, "port": args.port, "log_level": "warning", "timeout_graceful_shutdown": 5,
                     "http": serving.SlowClientGuard, "limit_concurrency": args.max_connections,
                     **serving.UVICORN_LIMITS}
    if args.processes == 1:
        app = create_app(args.db, public_url=args.public_url, submit_origins=tuple(args.allow_submit_to),
                         write_wait_s=args.write_timeout)
        db.close()
        uvicorn.run(app, **options)
        return 0
    db.close()
    os.environ[SERVE_ENV] = json.dumps({"db": args.db, "public_url": args.public_url,
                                        "submit_origins": list(args.allow_submit_to),
                                        "write_wait_s": args.write_timeout})  # each process builds its own app
    uvicorn.run("popup.annotate.app:app_from_environment", factory=True, workers=args.processes, **options)
    return 0


def _run_create(args: argparse.Namespace) -> int:
    """Create a job; on any failure remove what this call made (a new database file, the job's frames)."""
    import shutil

    from .vehicles import parse_target_spec

    specs = [parse_target_spec(t) for t in args.target]  # fail on a bad target before any work
    if args.workers < 1:
        raise InputError(None, "--workers", "expected at least one worker")
    if args.id is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", args.id):
        raise InputError(None, "--id", "expected letters, digits, '-', '_' or '.'")
    postgres = args.db.startswith(("postgres://", "postgresql://"))
    db_path = None if postgres else Path(args.db)
    new_db = db_path is not None and not db_path.exists()
    from .jobs import frame_store

    job_id = args.id or "job-" + secrets.token_hex(4)
    store = frame_store(args.db, args.store) / job_id
    new_store = not store.exists()
    try:
        return _create(args, specs, job_id, store)
    except BaseException:
        if new_store and store.exists():
            shutil.rmtree(store, ignore_errors=True)
            if store.parent.exists() and not any(store.parent.iterdir()):
                store.parent.rmdir()
        if new_db and db_path is not None:
            for suffix in ("", "-wal", "-shm", "-journal"):
                Path(str(db_path) + suffix).unlink(missing_ok=True)
        raise


def _check_source(args: argparse.Namespace) -> int | None:
    """Refuse bad --video/--frames/--focal before anything is written; the frame count with --video."""
    count = args.count
    if args.video is not None:
        if args.frames is not None:
            if not re.fullmatch(r"\d+", args.frames):
                raise InputError(None, "--frames", f"with --video, --frames is how many frames to sample, "
                                                   f"found '{args.frames}'")
            count = int(args.frames)
        if count is not None and count < 1:
            raise InputError(None, "--frames", "expected at least one frame")
        if not args.video.is_file():
            raise InputError(args.video, "", "video file not found")
    elif args.frames is None:
        raise InputError(None, "--frames", "give --video FILE or --frames DIR")
    elif re.fullmatch(r"\d+", args.frames) and not Path(args.frames).is_dir():
        raise InputError(None, "--frames", "a frame count needs --video; without it --frames is a folder")
    elif not Path(args.frames).is_dir():
        raise InputError(args.frames, "", "frames folder not found")
    elif (args.fps or 10.0) <= 0:
        raise InputError(None, "--fps", "expected a positive frame rate")
    for key, value in (("--focal", args.focal), ("--cx", args.cx), ("--cy", args.cy)):
        if value is not None and not (value > 0 and value < 1e6):
            raise InputError(None, key, f"expected a positive number of pixels, found {value}")
    return count


def _sample(args: argparse.Namespace, count: int | None, store: Path) -> dict:
    """Sampled frames, frame rate, size, a description and name, and where the full-rate frames are."""
    from .jobs import folder_frames, sample_video

    if args.video is not None:
        frames, fps, size = sample_video(args.video, args.fps or 2.0, count, store)
        return {"frames": frames, "fps": fps, "size": size, "source": f"video {args.video} sampled at "
                f"{args.fps or 2.0:g}/s", "name": args.name or args.video.stem,
                "follow_source": {"kind": "video", "path": str(args.video.resolve())}}
    folder = Path(args.frames)
    fps = args.fps or 10.0
    frames, size = folder_frames(folder, fps, args.every, store)
    name = args.name or folder.resolve().name
    return {"frames": frames, "fps": fps, "size": size,
            "source": f"folder {folder}" + (f", every {args.every}th image" if args.every > 1 else ""),
            "name": folder.resolve().parent.name if name == "frames" and not args.name else name,
            "follow_source": {"kind": "folder", "path": str(folder.resolve())}}


def _create(args: argparse.Namespace, specs: list, job_id: str, store: Path) -> int:
    from . import camera
    from .jobs import check_box, create_job, targets_report

    count = _check_source(args)
    file_cam, calibrated = camera.read_job_camera(args.camera) if args.camera is not None else (None, None)
    db = _open(args.db, must_exist=False)
    if db.job(job_id) is not None:
        raise InputError(None, "--id", f"a job '{job_id}' already exists")
    got = _sample(args, count, store)
    frames, size = got["frames"], got["size"]
    if calibrated is not None:
        camera.check_size(args.camera, calibrated, size)
    lo, hi = frames[0]["index"], frames[-1]["index"]
    anchors = {}
    for sp in specs:
        if sp.box is not None:
            if not lo <= sp.frame <= hi:
                raise InputError(None, "--target", f"{sp.id}: frame {sp.frame} is outside the sampled frames "
                                                   f"{lo}..{hi}")
            anchors[sp.id] = (sp.frame, check_box(sp.box, size, "--target"))
    targets = [(sp.id, sp.vehicle) for sp in specs]
    job_id, tokens = create_job(db, frames=frames, size=size, fps=got["fps"], video_id=got["name"],
                                source=got["source"], targets=targets, workers=args.workers, mode=args.assignment,
                                camera=camera.columns(file_cam, args.focal, args.cx, args.cy), job_id=job_id,
                                follow_source=got["follow_source"], anchors=anchors)
    base = args.url.rstrip("/")
    db.set_public_url(job_id, base)
    print(f"job {job_id}: {len(frames)} frames ({size[0]}x{size[1]}), targets "
          + ", ".join(f"{t}={v.label} {v.dimensions.length:g}x{v.dimensions.width:g}x{v.dimensions.height:g} m"
                      for t, v in targets)
          + f", {args.workers} workers ({args.assignment})")
    job = db.job(job_id)
    assert job is not None
    print(camera.summary(job))
    for t in targets_report(db, job_id)["targets"]:
        if t["anchors"]:
            seen = sum(f["box"] is not None for f in t["frames"])
            print(f"  {t['id']}: followed to {seen} of {len(t['frames'])} sampled frames")
        else:
            print(f"  {t['id']}: no box: mark it on the requester page so workers know which vehicle")
    for name_, token in tokens.items():
        print(f"{name_}: {base}/task/{token}")
    return 0


def _report(args: argparse.Namespace, make: Callable[[Database, str], dict[str, Any]]) -> dict[str, Any] | None:
    """``make(db, job)``; printed as JSON (and None returned) with ``--json``."""
    rep = make(_open(args.db), args.job)
    if args.json:
        print(json.dumps(rep, indent=1))
        return None
    return rep


def _run_status(args: argparse.Namespace) -> int:
    from .jobs import job_status

    st = _report(args, job_status)
    if st is None:
        return 0
    import time

    print(f"job {st['job']} ({st['video']}){' [closed]' if st['closed'] else ''}: {st['done']}/{st['assigned']} "
          f"assignments done ({st['frames']} frames x {st['workers']} workers, targets {', '.join(st['targets'])}; "
          f"{st['not_asked_absent']} not asked: the vehicle is not in the frame)")
    print(f"  {st['camera_line']}")
    for name, w in st["per_worker"].items():
        seen = "never" if w["last_seen"] is None else f"{(time.time() - w['last_seen']) / 60:.0f} min ago"
        print(f"  {name}: {w['done']}/{w['assigned']}, last active {seen}" + (" (revoked)" if w["revoked"] else ""))
    if st["rejected"]:
        print(f"  rejected (left out of the export): {len(st['rejected'])}")
    print("  lines: " + ", ".join(f"{e} {n}" for e, n in st["lines"].items())
          + f"; skipped entries: {len(st['skips'])}")
    for e, t in st["time_per_entry"].items():
        if t["n"]:
            print(f"  time per {e}: median {t['median_s']} s over {t['n']}")
    return 0


def _run_export(args: argparse.Namespace) -> int:
    from ..files import write_json
    from .jobs import export_job

    out: Path = args.out
    doc, left_out = export_job(_open(args.db), args.job, relative_to=out.parent.resolve())
    write_json(out, doc)
    print(f"wrote {out}: {len(doc['submissions'])} submissions on {len(doc['video']['frames'])} frames"
          + (f"; left out {len(left_out)}:" if left_out else ""))
    for lo in left_out:
        print(f"  {lo['id']} ({lo['worker']}, frame {lo['frame']}, {lo['target']}): {lo['why']}")
    return 0


def _job_of(args: argparse.Namespace) -> tuple[Database, dict]:
    db = _open(args.db)
    job = db.job(args.job)
    if job is None:
        raise InputError(None, "JOB", f"no job '{args.job}'")
    return db, job


def _run_links(args: argparse.Namespace) -> int:
    db, job = _job_of(args)
    base = (args.url or job["public_url"] or "http://127.0.0.1:8000").rstrip("/")
    for w in db.workers_detail(args.job):
        print(f"{w['name']}: {base}/task/{w['token']}" + (" (revoked)" if w["revoked"] else ""))
    return 0


def _run_targets(args: argparse.Namespace) -> int:
    from .jobs import targets_report

    rep = _report(args, targets_report)
    if rep is None:
        return 0
    for t in rep["targets"]:
        rng = f"frames {t['first_frame'] if t['first_frame'] is not None else 'start'}.." \
              f"{t['last_frame'] if t['last_frame'] is not None else 'end'}"
        print(f"{t['id']} ({t['label']}, {rng}):")
        for f in t["frames"]:
            box = "null" if f["box"] is None else ",".join(f"{v:.0f}" for v in f["box"])
            print(f"  frame {f['frame']:>6}: {box:<22} {f['state']}")
    return 0


def _run_reject(args: argparse.Namespace) -> int:
    db, _ = _job_of(args)
    subs = db.submissions(args.job)
    ids = list(args.submission)
    if args.worker is not None:
        if db.worker_by_name(args.job, args.worker) is None:
            raise InputError(None, "--worker", f"no worker '{args.worker}' in job '{args.job}'")
        ids += [s["id"] for s in subs if s["worker"] == args.worker]
    if not ids:
        raise InputError(None, "SUBMISSION", "give submission ids or --worker NAME")
    known = {s["id"] for s in subs}
    for sid in ids:
        if sid not in known:
            raise InputError(None, "SUBMISSION", f"no submission '{sid}' in job '{args.job}'")
    for sid in ids:
        db.reject_submission(sid, args.reason)
    print(f"rejected {len(ids)} submission{'s' * (len(ids) != 1)} of job {args.job}: left out of the export")
    return 0


def _run_revoke(args: argparse.Namespace) -> int:
    db, _ = _job_of(args)
    w = db.worker_by_name(args.job, args.worker)
    if w is None:
        raise InputError(None, "WORKER", f"no worker '{args.worker}' in job '{args.job}'")
    db.revoke_worker(w["token"])
    print(f"{args.worker}'s link of job {args.job} is withdrawn: it takes no more work")
    return 0


def _run_close(args: argparse.Namespace) -> int:
    db, _ = _job_of(args)
    db.close_job(args.job)
    print(f"job {args.job} is closed: no more work is accepted")
    return 0


def _run_backup(args: argparse.Namespace) -> int:
    """A consistent copy through SQLite's online backup API (writers are not stopped), checked, then renamed in."""
    import sqlite3

    if args.db.startswith(("postgres://", "postgresql://")):
        raise InputError(None, "--db", "back up PostgreSQL with pg_dump -Fc (see docs/DEPLOY.md)")
    db = _open(args.db)
    out: Path = args.out
    if out.exists() and not args.force:
        raise InputError(out, "", "already exists (give --force to replace it)")
    if out.exists() and not out.is_file():
        raise InputError(out, "", "exists and is not a file")
    if not out.parent.is_dir():
        raise InputError(out, "", "its folder does not exist")
    if out.resolve() == Path(args.db).resolve():
        raise InputError(out, "", "is the database itself")
    tmp = out.with_name(f".{out.name}.{secrets.token_hex(4)}.tmp")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    try:
        src = sqlite3.connect(args.db, timeout=30.0)
        dst = sqlite3.connect(tmp)
        try:
            src.backup(dst, pages=1024, sleep=0.005)  # a step at a time: writers get the lock in between
            check = dst.execute("PRAGMA integrity_check").fetchone()[0]
            dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
            jobs, n = (dst.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("jobs", "submissions"))
        finally:
            dst.close()
            src.close()
        if check != "ok":
            raise InputError(out, "", f"the copy fails SQLite's integrity check: {check}")
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    db.close()
    print(f"wrote {out}: {jobs} job{'s' * (jobs != 1)}, {n} submissions (integrity ok; restore: stop "
          f"the server, copy it over the database, remove the database's -wal and -shm files, start the server)")
    return 0


def _run_list(args: argparse.Namespace) -> int:
    for j in _open(args.db).jobs():
        print(f"{j['id']}: {j['video_id']} ({j['source']})")
    return 0


def _run_vehicles(args: argparse.Namespace) -> int:
    from .vehicles import VEHICLES

    for v in VEHICLES.values():
        d = v.dimensions
        print(f"{v.key:32s} {d.length:6.3f} x {d.width:5.3f} x {d.height:5.3f} m  {v.label}; source: {v.source}")
    return 0

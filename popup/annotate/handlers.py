"""The web app's request handlers: each reads the database from ``request.app.state.db``.

Every handler is a coroutine ``(request) -> Response``; blocking database
work runs in the thread pool.  A refused request raises
:class:`~popup.annotate.validation.ClientError`, which :func:`guarded` turns
into ``{"error": message}`` with its status.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import html
import json
import multiprocessing as mp
import os
import re
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

import anyio
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse

from ..errors import InputError
from .db import Conflict, Database, Unavailable
from .jobs import ABSENT, check_box, export_job, job_status, presence, refollow, state_of, targets_report
from .validation import ClientError, check_submission, json_body, parse_submission

STATIC = Path(__file__).parent / "static"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; "
                               "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
IMAGE_HEADERS = {**SECURITY_HEADERS, "Cache-Control": "private, max-age=3600"}
PLATFORM_SUBMIT = ("https://www.mturk.com", "https://workersandbox.mturk.com")
"""Where a task page may post its final submit (``turkSubmitTo``); ``popup serve --allow-submit-to`` adds more."""
PLATFORM_KEYS = ("assignmentId", "hitId", "workerId", "turkSubmitTo", "PROLIFIC_PID", "STUDY_ID", "SESSION_ID")
PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
TOKEN = re.compile(r"[A-Za-z0-9_-]{8,64}")
FRAME_ID = re.compile(r"[0-9a-f]{1,32}")

Handler = Callable[[Request], Awaitable[Response]]

TOUCH_EVERY_S = 20.0
"""A worker's last activity is recorded at most this often (a task fetch in between writes nothing)."""
READ_THREADS = 24
"""Threads for reads (health checks, task fetches, frames, exports) in one server process."""
WRITE_THREADS = 16
"""Threads for writes in one server process: a writer stuck on a lock holds one of these, never a read's."""
WRITE_QUEUE_S = 10.0
"""How long a write waits for a write thread before a 503 (the database's own lock wait comes after)."""


class _Limiters:
    """The process's read and write thread budgets, made inside the event loop on first use."""

    def __init__(self) -> None:
        self.reads = anyio.CapacityLimiter(READ_THREADS)
        self.writes = anyio.CapacityLimiter(WRITE_THREADS)  # a place in the queue, waited for with a timeout
        self.write_threads = anyio.CapacityLimiter(WRITE_THREADS)  # the threads (free whenever a place is held)


def _limiters(request: Request) -> _Limiters:
    lim = getattr(request.app.state, "limiters", None)
    if lim is None:
        lim = request.app.state.limiters = _Limiters()
    return lim


async def read(request: Request, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on a read thread (never queued behind writers)."""
    return await anyio.to_thread.run_sync(fn, *args, limiter=_limiters(request).reads)


async def write(request: Request, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on a write thread; :class:`Unavailable` (503) when none frees up in :data:`WRITE_QUEUE_S`."""
    lims = _limiters(request)
    with anyio.move_on_after(WRITE_QUEUE_S) as waited:
        await lims.writes.acquire()
    if waited.cancelled_caught:
        raise Unavailable("too many writes are waiting for the database; try again", retry_after_s=2)
    try:  # not cancellable from here on: a write that ran is answered as such
        return await anyio.to_thread.run_sync(fn, *args, limiter=lims.write_threads)
    finally:
        lims.writes.release()


# --- responses and guards ---------------------------------------------------------------

def ok(data: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(data, status_code=status, headers=SECURITY_HEADERS)


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=SECURITY_HEADERS)


def page(name: str, submit_origins: tuple[str, ...] = ()) -> FileResponse:
    """A static page; ``submit_origins`` are the only places its forms may post to (CSP form-action)."""
    headers = dict(SECURITY_HEADERS)
    headers["Content-Security-Policy"] += "; form-action " + " ".join(("'self'", *submit_origins))
    return FileResponse(STATIC / name, headers=headers, media_type="text/html")


def message_page(status: int, title: str, text: str) -> HTMLResponse:
    """A short page for a person (a bad or withdrawn link), not raw JSON."""
    body = (f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><title>Popup: {html.escape(title)}'
            f'</title><link rel="stylesheet" href="/static/app.css"></head><body><header><h1>Popup</h1></header>'
            f'<main><h2 id="page-title">{html.escape(title)}</h2><p id="page-text">{html.escape(text)}</p></main>'
            f'</body></html>')
    return HTMLResponse(body, status_code=status, headers=SECURITY_HEADERS)


def completion_code(request: Request, token: str) -> str:
    """A worker's completion code: a keyed hash of their link (the requester can recompute it, a worker cannot)."""
    mac = hmac.new(request.app.state.requester_token.encode(), b"popup-done:" + token.encode(), hashlib.sha256)
    return base64.b32encode(mac.digest()[:10]).decode()[:12]


def guarded(fn: Handler) -> Handler:
    """``fn`` with refusals answered as JSON errors (a missing job is a 404)."""
    async def wrapped(request: Request) -> Response:
        try:
            return await fn(request)
        except ClientError as exc:
            return error(exc.status, exc.message)
        except InputError as exc:
            return error(404 if "no job" in exc.message else 422, exc.message)
        except Unavailable as exc:
            resp = error(503, str(exc))
            resp.headers["Retry-After"] = str(exc.retry_after_s)
            return resp
    return wrapped


def db_of(request: Request) -> Database:
    return request.app.state.db


def require_requester(request: Request) -> None:
    """Refuse (401) a request without ``Authorization: Bearer <requester token>`` (constant-time compare)."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    want = request.app.state.requester_token.encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), want):
        raise ClientError(401, "missing or wrong requester token (Authorization: Bearer <token>)")


async def worker_of(request: Request, allow_revoked: bool = False) -> dict[str, Any]:
    """The worker whose token is in the path: a 404 for an unknown link, a 410 for a withdrawn one."""
    token = request.path_params["token"]
    w = await read(request, db_of(request).worker, token) if TOKEN.fullmatch(token) else None
    if w is None:
        raise ClientError(404, "no such task link")
    if w["revoked"] is not None and not allow_revoked:
        raise ClientError(410, "this task link was withdrawn by the requester")
    return w


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class BoxIn(_Body):
    frame: int
    box: Annotated[list[float], Field(min_length=4, max_length=4)] | None


class HiddenIn(_Body):
    frame: int
    hidden: bool


class RangeIn(_Body):
    first: int | None
    last: int | None


class RejectIn(_Body):
    reason: Annotated[str, Field(min_length=1, max_length=500)]


async def body_as(request: Request, model: type[_Body]) -> Any:
    data = await json_body(request)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ClientError(422, f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}") from None


def _job_or_404(db: Database, job_id: str) -> dict[str, Any]:
    job = db.job(job_id)
    if job is None:
        raise ClientError(404, f"no job '{job_id}'")
    return job


def _frame_id(db: Database, job_id: str, index: int) -> str:
    for fr in db.frames(job_id):
        if fr["index"] == index:
            return fr["id"]
    raise ClientError(422, f"frame {index} is not a sampled frame of job '{job_id}'")


def _target_or_404(db: Database, job_id: str, target_id: str) -> dict[str, Any]:
    for t in db.targets(job_id):
        if t["id"] == target_id:
            return t
    raise ClientError(404, f"no target '{target_id}' in job '{job_id}'")


EXPORT_CHUNK_BYTES = 256 * 1024
"""The export is sent in pieces of this size."""


def _export_pool(request: Request) -> ProcessPoolExecutor:
    """The process exports are built in (one per server process, started on the first export)."""
    pool = getattr(request.app.state, "export_pool", None)
    if pool is None:
        pool = request.app.state.export_pool = ProcessPoolExecutor(
            max_workers=1, mp_context=mp.get_context("spawn"), initializer=_end_with_parent, initargs=(os.getpid(),))
    return pool


def _end_with_parent(parent: int) -> None:
    """In the export process: exit when the server process is gone (even after its SIGKILL)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)
    threading.Thread(target=watch, daemon=True).start()


async def exported(request: Request, job_id: str) -> tuple[bytes, list[dict[str, Any]]]:
    """The job's export as JSON bytes, and what it leaves out, built in the export process.

    Validating every submission is CPU work for seconds on a big job; in a thread it would hold the GIL
    against the event loop (health checks and workers), in its own process it does not.
    """
    db = db_of(request)
    await read(request, _job_or_404, db, job_id)
    return await asyncio.get_running_loop().run_in_executor(_export_pool(request), export_bytes, db.target, job_id)


_EXPORT_DBS: dict[str, Database] = {}


def export_bytes(db_target: str, job_id: str) -> tuple[bytes, list[dict[str, Any]]]:
    """In the export process: :func:`~popup.annotate.jobs.export_job` as compact JSON bytes."""
    db = _EXPORT_DBS.get(db_target)
    if db is None:
        db = _EXPORT_DBS[db_target] = Database(db_target)
    doc, left_out = export_job(db, job_id)
    return json.dumps(doc, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode(), left_out


# --- pages -------------------------------------------------------------------------------

async def healthz(request: Request) -> Response:
    return ok({"ok": True, "schema": await read(request, db_of(request).schema_version)})


async def requester_page(request: Request) -> Response:
    return page("requester.html")


async def task_page(request: Request) -> Response:
    try:
        await worker_of(request)
    except ClientError as exc:
        if exc.status == 404:
            return message_page(404, "This task link does not work",
                                "Check that you copied the whole link. If it still does not work, ask the person who "
                                "sent it for a new one.")
        return message_page(exc.status, "This task link was withdrawn",
                            "The requester has withdrawn this link; there is no more work on it. Thank you.")
    return page("task.html", (*PLATFORM_SUBMIT, *request.app.state.submit_origins))


# --- requester API -----------------------------------------------------------------------

async def api_jobs(request: Request) -> Response:
    require_requester(request)
    jobs = await read(request, db_of(request).jobs)
    return ok({"jobs": [{"id": j["id"], "video": j["video_id"], "source": j["source"]} for j in jobs]})


async def api_job(request: Request) -> Response:
    require_requester(request)
    return ok(await read(request, job_status, db_of(request), request.path_params["job"]))


async def api_workers(request: Request) -> Response:
    require_requester(request)
    db, job_id = db_of(request), request.path_params["job"]
    job = await read(request, _job_or_404, db, job_id)
    base = (request.app.state.public_url or job["public_url"] or "").rstrip("/")
    workers = await read(request, db.workers_detail, job_id)
    return ok({"public_url": base or None, "workers": [
        {"name": w["name"], "link": f"{base}/task/{w['token']}" if base else f"/task/{w['token']}",
         "revoked": w["revoked"] is not None, "last_seen": w["last_seen"], "platform": w["platform"],
         "completion_code": completion_code(request, w["token"])} for w in workers]})


async def api_annotations(request: Request) -> Response:
    require_requester(request)
    job_id = request.path_params["job"]
    data, left_out = await exported(request, job_id)
    headers = dict(SECURITY_HEADERS)
    headers["X-Popup-Left-Out"] = str(len(left_out))
    if request.query_params.get("download"):
        headers["Content-Disposition"] = f'attachment; filename="{job_id}-annotations.json"'

    async def body() -> AsyncIterator[bytes]:
        view = memoryview(data)
        for at in range(0, len(view), EXPORT_CHUNK_BYTES):
            yield bytes(view[at:at + EXPORT_CHUNK_BYTES])
    return StreamingResponse(body(), headers=headers, media_type="application/json")


async def api_frame(request: Request) -> Response:
    require_requester(request)
    fr = await read(request, db_of(request).frame, request.path_params["frame"])
    if fr is None:
        raise ClientError(404, "no such frame")
    return FileResponse(fr["path"], headers=IMAGE_HEADERS)


async def api_left_out(request: Request) -> Response:
    require_requester(request)
    _, left_out = await exported(request, request.path_params["job"])
    return ok({"left_out": left_out})


async def api_submissions(request: Request) -> Response:
    """Every submission with everything stored: front answers, "not visible", rejection."""
    require_requester(request)
    db, job_id = db_of(request), request.path_params["job"]
    await read(request, _job_or_404, db, job_id)
    subs = await read(request, db.submissions, job_id)
    return ok({"submissions": [{"id": s["id"], "worker": s["worker"], "frame": s["frame"], "frame_id": s["frame_id"],
                                "target": s["target"], "created": s["created"], "rejected": s["rejected"],
                                "not_visible": bool(s["body"].get("not_visible")), "crop": s["body"]["crop"],
                                "lines": s["body"]["lines"]} for s in subs]})


async def api_targets(request: Request) -> Response:
    require_requester(request)
    return ok(await read(request, targets_report, db_of(request), request.path_params["job"]))


def _one_target(db: Database, job_id: str, target_id: str) -> dict[str, Any]:
    return next(t for t in targets_report(db, job_id)["targets"] if t["id"] == target_id)


async def _change_target(request: Request, change: Callable[[Database, dict[str, Any], str], None]) -> Response:
    """``change(db, job, target id)`` on a write thread once the job and target are known; the target as it is then."""
    db, job_id, tid = db_of(request), request.path_params["job"], request.path_params["target"]

    def apply() -> dict[str, Any]:
        job = _job_or_404(db, job_id)
        _target_or_404(db, job_id, tid)
        change(db, job, tid)
        return _one_target(db, job_id, tid)
    return ok(await write(request, apply))


async def api_target_box(request: Request) -> Response:
    """The requester draws (or with ``box: null`` removes) a target's box on a frame; the target is followed again."""
    require_requester(request)
    data = await body_as(request, BoxIn)

    def change(db: Database, job: dict[str, Any], tid: str) -> None:
        _frame_id(db, job["id"], data.frame)
        box = None
        if data.box is not None:
            try:
                box = check_box(data.box, (job["width"], job["height"]), "box")
            except InputError as exc:
                raise ClientError(422, exc.message) from None
        db.set_anchor(job["id"], tid, data.frame, box)
        refollow(db, job["id"], tid)
    return await _change_target(request, change)


async def api_target_hidden(request: Request) -> Response:
    require_requester(request)
    data = await body_as(request, HiddenIn)

    def change(db: Database, job: dict[str, Any], tid: str) -> None:
        db.set_hidden(job["id"], tid, _frame_id(db, job["id"], data.frame), data.hidden)
        if not data.hidden:
            refollow(db, job["id"], tid)
    return await _change_target(request, change)


async def api_target_range(request: Request) -> Response:
    require_requester(request)
    data = await body_as(request, RangeIn)
    if data.first is not None and data.last is not None and data.first > data.last:
        raise ClientError(422, f"first frame {data.first} is after last frame {data.last}")
    return await _change_target(request, lambda db, job, tid: db.set_range(job["id"], tid, data.first, data.last))


async def api_reject(request: Request) -> Response:
    require_requester(request)
    db, sub_id = db_of(request), request.path_params["submission"]
    data = await body_as(request, RejectIn)
    if not TOKEN.fullmatch(sub_id) or not await write(request, db.reject_submission, sub_id, data.reason):
        raise ClientError(404, "no such submission")
    return ok({"id": sub_id, "rejected": data.reason})


async def api_revoke(request: Request) -> Response:
    require_requester(request)
    db, job_id, name = db_of(request), request.path_params["job"], request.path_params["worker"]
    w = await read(request, db.worker_by_name, job_id, name)
    if w is None:
        raise ClientError(404, f"no worker '{name}' in job '{job_id}'")
    await write(request, db.revoke_worker, w["token"])
    return ok({"worker": name, "revoked": True})


async def api_close(request: Request) -> Response:
    require_requester(request)
    db, job_id = db_of(request), request.path_params["job"]
    await read(request, _job_or_404, db, job_id)
    await write(request, db.close_job, job_id)
    return ok({"job": job_id, "closed": True})


# --- worker API --------------------------------------------------------------------------

def _platform(request: Request) -> dict[str, str]:
    """The crowd platform's parameters the task page was opened with (MTurk, Prolific)."""
    out = {}
    for k in PLATFORM_KEYS:
        v = request.query_params.get(k)
        if v is not None and re.fullmatch(r"[A-Za-z0-9_.:/-]{1,200}", v):
            out[k] = v
    return out


def _external_submit(request: Request, platform: dict[str, str]) -> str | None:
    """``turkSubmitTo``'s ``/mturk/externalSubmit`` if it is an allowed origin (else the final post is refused)."""
    to = platform.get("turkSubmitTo")
    if not to:
        return None
    parts = urlsplit(to)
    origin = f"{parts.scheme}://{parts.netloc}"
    if origin not in (*PLATFORM_SUBMIT, *request.app.state.submit_origins) or parts.path.strip("/"):
        raise ClientError(422, f"turkSubmitTo {to} is not a platform this server posts to")
    return origin + "/mturk/externalSubmit"


def _assignments(request: Request, db: Database, w: dict[str, Any]) -> dict[str, Any]:
    job = db.job(w["job_id"])
    assert job is not None
    platform = _platform(request)
    preview = platform.get("assignmentId") == PREVIEW
    ids = {k: v for k, v in platform.items() if k != "turkSubmitTo"} or None
    stale = w["last_seen"] is None or time.time() - w["last_seen"] >= TOUCH_EVERY_S
    if not preview and (stale or (ids and w["platform"] is None)):  # a write only when there is news
        db.touch_worker(w["token"], ids, every_s=TOUCH_EVERY_S)
    targets = {t["id"]: t for t in db.targets(w["job_id"])}
    pres = presence(db, w["job_id"])
    asked = [a for a in db.assignments(w["token"]) if pres[(a["target"], a["frame"])]["state"] not in ABSENT]
    all_done = bool(asked) and all(a["submission"] is not None for a in asked)
    return {
        "worker": w["name"], "job": job["id"], "image_size": [job["width"], job["height"]],
        "closed": job["closed"] is not None, "preview": preview,
        "external_submit": _external_submit(request, platform),
        "completion_code": completion_code(request, w["token"]) if all_done else None,
        "assignments": [{"frame": a["frame"], "index": a["index"], "target": a["target"],
                         "target_label": targets[a["target"]]["label"],
                         "dimensions": targets[a["target"]]["dimensions"],
                         "hint": pres[(a["target"], a["frame"])]["box"],
                         "done": a["submission"] is not None} for a in asked],
    }


async def w_assignments(request: Request) -> Response:
    w = await worker_of(request)
    return ok(await read(request, _assignments, request, db_of(request), w))


async def w_frame(request: Request) -> Response:
    w = await worker_of(request)
    db, frame_id = db_of(request), request.path_params["frame"]
    if not FRAME_ID.fullmatch(frame_id) or not await read(request, db.is_assigned, w["token"], frame_id):
        raise ClientError(404, "no such frame in your task")
    fr = await read(request, db.frame, frame_id)
    assert fr is not None
    return FileResponse(fr["path"], headers=IMAGE_HEADERS)


def _store(db: Database, token: str, data: Any) -> tuple[str, bool]:
    sub = parse_submission(data)
    w = db.worker(token) if TOKEN.fullmatch(token) else None
    if w is None:
        raise ClientError(404, "no such task link")
    if not db.is_assigned(token, sub.frame, sub.target):
        raise ClientError(403, "this frame and vehicle are not in your task")
    if w["revoked"] is not None:
        raise ClientError(410, "this task link was withdrawn by the requester")
    job = db.job(w["job_id"])
    assert job is not None
    if job["closed"] is not None:
        raise ClientError(410, "this job is closed: the requester accepts no more work")
    if state_of(db, w["job_id"], sub.target, sub.frame) in ABSENT:
        raise ClientError(409, "the requester has since marked this vehicle as not in this frame; nothing to do here")
    body = check_submission(sub, job["width"], job["height"])
    try:
        return sub.id, db.add_submission(sub.id, token, sub.frame, sub.target, body)
    except Conflict as exc:
        raise ClientError(409, str(exc)) from None


async def w_submit(request: Request) -> Response:
    await worker_of(request)  # the token before the body: an unknown link costs no parsing
    data = await json_body(request)
    sub_id, new = await write(request, _store, db_of(request), request.path_params["token"], data)
    return ok({"id": sub_id, "stored": new}, status=201 if new else 200)

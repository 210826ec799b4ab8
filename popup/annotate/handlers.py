"""The web app's request handlers: each reads the database from ``request.app.state.db``.

Every handler is a coroutine ``(request) -> Response``; blocking database
work runs in the thread pool.  A refused request raises
:class:`~popup.annotate.validation.ClientError`, which :func:`guarded` turns
into ``{"error": message}`` with its status.
"""

from __future__ import annotations

import hmac
import re
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response

from ..errors import InputError
from .db import Conflict, Database
from .jobs import export_document, job_status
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
TOKEN = re.compile(r"[A-Za-z0-9_-]{8,64}")
FRAME_ID = re.compile(r"[0-9a-f]{1,32}")

Handler = Callable[[Request], Awaitable[Response]]


# --- responses and guards ---------------------------------------------------------------

def ok(data: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(data, status_code=status, headers=SECURITY_HEADERS)


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=SECURITY_HEADERS)


def page(name: str) -> FileResponse:
    return FileResponse(STATIC / name, headers=SECURITY_HEADERS, media_type="text/html")


def guarded(fn: Handler) -> Handler:
    """``fn`` with refusals answered as JSON errors (a missing job is a 404)."""
    async def wrapped(request: Request) -> Response:
        try:
            return await fn(request)
        except ClientError as exc:
            return error(exc.status, exc.message)
        except InputError as exc:
            return error(404 if "no job" in exc.message else 422, exc.message)
    return wrapped


def db_of(request: Request) -> Database:
    return request.app.state.db


def require_requester(request: Request) -> None:
    """Refuse (401) a request without ``Authorization: Bearer <requester token>`` (constant-time compare)."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    want = request.app.state.requester_token.encode()
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), want):
        raise ClientError(401, "missing or wrong requester token (Authorization: Bearer <token>)")


async def worker_of(request: Request) -> dict[str, Any]:
    """The worker whose token is in the path, or a 404."""
    token = request.path_params["token"]
    w = await run_in_threadpool(db_of(request).worker, token) if TOKEN.fullmatch(token) else None
    if w is None:
        raise ClientError(404, "no such task link")
    return w


# --- pages -------------------------------------------------------------------------------

async def healthz(request: Request) -> Response:
    return ok({"ok": True, "schema": await run_in_threadpool(db_of(request).schema_version)})


async def requester_page(request: Request) -> Response:
    return page("requester.html")


async def task_page(request: Request) -> Response:
    await worker_of(request)
    return page("task.html")


# --- requester API -----------------------------------------------------------------------

async def api_jobs(request: Request) -> Response:
    require_requester(request)
    jobs = await run_in_threadpool(db_of(request).jobs)
    return ok({"jobs": [{"id": j["id"], "video": j["video_id"], "source": j["source"]} for j in jobs]})


async def api_job(request: Request) -> Response:
    require_requester(request)
    return ok(await run_in_threadpool(job_status, db_of(request), request.path_params["job"]))


async def api_workers(request: Request) -> Response:
    require_requester(request)
    db, job_id = db_of(request), request.path_params["job"]
    if await run_in_threadpool(db.job, job_id) is None:
        raise ClientError(404, f"no job '{job_id}'")
    base = str(request.base_url).rstrip("/")
    workers = await run_in_threadpool(db.workers, job_id)
    return ok({"workers": [{"name": w["name"], "link": f"{base}/task/{w['token']}"} for w in workers]})


async def api_annotations(request: Request) -> Response:
    require_requester(request)
    job_id = request.path_params["job"]
    doc = await run_in_threadpool(export_document, db_of(request), job_id)
    headers = dict(SECURITY_HEADERS)
    if request.query_params.get("download"):
        headers["Content-Disposition"] = f'attachment; filename="{job_id}-annotations.json"'
    return JSONResponse(doc, headers=headers)


async def api_frame(request: Request) -> Response:
    require_requester(request)
    fr = await run_in_threadpool(db_of(request).frame, request.path_params["frame"])
    if fr is None:
        raise ClientError(404, "no such frame")
    return FileResponse(fr["path"], headers=IMAGE_HEADERS)


# --- worker API --------------------------------------------------------------------------

def _assignments(db: Database, w: dict[str, Any]) -> dict[str, Any]:
    job = db.job(w["job_id"])
    assert job is not None
    targets = {t["id"]: t for t in db.targets(w["job_id"])}
    return {
        "worker": w["name"], "job": job["id"], "image_size": [job["width"], job["height"]],
        "assignments": [{"frame": a["frame"], "index": a["index"], "target": a["target"],
                         "target_label": targets[a["target"]]["label"],
                         "dimensions": targets[a["target"]]["dimensions"],
                         "done": a["submission"] is not None} for a in db.assignments(w["token"])],
    }


async def w_assignments(request: Request) -> Response:
    w = await worker_of(request)
    return ok(await run_in_threadpool(_assignments, db_of(request), w))


async def w_frame(request: Request) -> Response:
    w = await worker_of(request)
    db, frame_id = db_of(request), request.path_params["frame"]
    if not FRAME_ID.fullmatch(frame_id) or not await run_in_threadpool(db.is_assigned, w["token"], frame_id):
        raise ClientError(404, "no such frame in your task")
    fr = await run_in_threadpool(db.frame, frame_id)
    assert fr is not None
    return FileResponse(fr["path"], headers=IMAGE_HEADERS)


def _store(db: Database, token: str, data: Any) -> tuple[str, bool]:
    sub = parse_submission(data)
    w = db.worker(token) if TOKEN.fullmatch(token) else None
    if w is None:
        raise ClientError(404, "no such task link")
    if not db.is_assigned(token, sub.frame, sub.target):
        raise ClientError(403, "this frame and vehicle are not in your task")
    job = db.job(w["job_id"])
    assert job is not None
    body = check_submission(sub, job["width"], job["height"])
    try:
        return sub.id, db.add_submission(sub.id, token, sub.frame, sub.target, body)
    except Conflict as exc:
        raise ClientError(409, str(exc)) from None


async def w_submit(request: Request) -> Response:
    await worker_of(request)  # the token before the body: an unknown link costs no parsing
    data = await json_body(request)
    sub_id, new = await run_in_threadpool(_store, db_of(request), request.path_params["token"], data)
    return ok({"id": sub_id, "stored": new}, status=201 if new else 200)

"""The annotation web service (Starlette).

Routes
------
``GET /healthz``
    ``{"ok": true, "schema": N}`` when the database answers.
``GET /`` and ``GET /requester``
    The requester's page (asks for the requester token; ``#token=...`` in the URL fills it in).
``/api/...`` (``Authorization: Bearer <requester token>``)
    ``GET /api/jobs``, ``GET /api/jobs/{id}`` (status), ``GET /api/jobs/{id}/workers`` (links),
    ``GET /api/jobs/{id}/annotations`` (the ``popup.annotations/1`` document),
    ``GET /api/frames/{frame id}`` (an image).
``/task/{worker token}``
    The worker's page; under it ``GET .../api/assignments``, ``GET .../api/frames/{frame id}``
    (only frames assigned to that worker) and ``POST .../api/submissions``.

Request bodies are limited in size, parsed as strict JSON (no NaN), validated
by pydantic models and then checked against the image (every point and the
crop inside it, no zero-length line, each entry either drawn or skipped).  A
rejected request stores nothing and gets a 4xx with ``{"error": message}``.
A submission carries a client-made ``id``: the same id again is answered
``200`` with ``"stored": false`` and is not stored twice.
"""

from __future__ import annotations

import hmac
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..errors import InputError
from ..geometry import ENTRIES
from .db import Conflict, Database, open_db
from .jobs import export_document, job_status

STATIC = Path(__file__).parent / "static"
MAX_BODY = 64 * 1024
MAX_LINES_PER_ENTRY = 8
MAX_REASON = 500
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; "
                               "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}

Number = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class LineIn(_Strict):
    entry: Literal["length", "width", "height"]
    points: list[list[Number]] | None = None
    closer_end: Literal[0, 1] | None = None
    skipped: bool = False
    reason: Literal["occluded", "instructions", "other"] | None = None
    text: Annotated[str, Field(max_length=MAX_REASON)] | None = None
    seconds: Annotated[float, Field(ge=0, le=86400, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _shape(self) -> LineIn:
        if self.skipped:
            if self.points is not None:
                raise ValueError("a skipped entry has no points")
            if self.reason is None:
                raise ValueError("a skipped entry needs a reason (occluded, instructions or other)")
            if self.reason == "other" and not (self.text or "").strip():
                raise ValueError("reason 'other' needs a text")
        else:
            if self.points is None or len(self.points) != 2 or any(len(p) != 2 for p in self.points):
                raise ValueError("a line needs points [[x0, y0], [x1, y1]]")
        return self


class SubmissionIn(_Strict):
    id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{8,64}$")]
    frame: Annotated[str, Field(pattern=r"^[0-9a-f]{1,32}$")]
    target: Annotated[str, Field(min_length=1, max_length=64)]
    crop: Annotated[list[Number], Field(min_length=4, max_length=4)]
    lines: Annotated[list[LineIn], Field(min_length=1, max_length=3 * MAX_LINES_PER_ENTRY)]


class ClientError(Exception):
    def __init__(self, status: int, message: str):
        self.status, self.message = status, message


def _reject_constant(name: str) -> Any:
    raise ClientError(400, f"malformed JSON: {name} is not a number JSON allows")


async def _json_body(request: Request) -> Any:
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > MAX_BODY:
                raise ClientError(413, f"request body larger than {MAX_BODY} bytes")
        except ValueError:
            raise ClientError(400, "bad Content-Length") from None
    if "json" not in request.headers.get("content-type", ""):
        raise ClientError(415, "expected Content-Type: application/json")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > MAX_BODY:
            raise ClientError(413, f"request body larger than {MAX_BODY} bytes")
        chunks.append(chunk)
    raw = b"".join(chunks)
    try:
        return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClientError(400, f"malformed JSON: {exc}") from None


def _validation_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err["loc"])
        parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
    return "invalid submission: " + "; ".join(parts)


def check_submission(sub: SubmissionIn, width: int, height: int) -> dict[str, Any]:
    """Check a validated submission against the image; return the body to store (popup.annotations/1 lines)."""
    x0, y0, x1, y1 = sub.crop
    if not (x0 < x1 and y0 < y1):
        raise ClientError(422, "crop: expected x0 < x1 and y0 < y1")
    if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
        raise ClientError(422, f"crop: box outside the {width}x{height} image")
    by_entry: dict[str, list[LineIn]] = {e: [] for e in ENTRIES}
    for ln in sub.lines:
        by_entry[ln.entry].append(ln)
    lines: list[dict[str, Any]] = []
    for e in ENTRIES:
        group = by_entry[e]
        if not group:
            raise ClientError(422, f"{e}: draw at least one line or press 'I cannot draw'")
        skipped = [ln for ln in group if ln.skipped]
        if skipped and len(group) > 1:
            raise ClientError(422, f"{e}: an entry is either drawn or skipped, not both")
        if len(group) > MAX_LINES_PER_ENTRY:
            raise ClientError(422, f"{e}: at most {MAX_LINES_PER_ENTRY} lines per entry")
        if skipped:
            ln = skipped[0]
            reason = ln.reason if ln.reason != "other" else (ln.text or "").strip()
            out: dict[str, Any] = {"entry": e, "skipped": True, "reason": reason}
            if ln.seconds is not None:
                out["seconds"] = round(ln.seconds, 3)
            lines.append(out)
            continue
        for ln in group:
            assert ln.points is not None
            (ax, ay), (bx, by) = ln.points
            for x, y in ((ax, ay), (bx, by)):
                if not (0 <= x <= width and 0 <= y <= height):
                    raise ClientError(422, f"{e}: endpoint ({x:g}, {y:g}) outside the {width}x{height} image")
            if math.hypot(bx - ax, by - ay) < 1.0:
                raise ClientError(422, f"{e}: a line shorter than one pixel")
            out = {"entry": e, "points": [[round(ax, 3), round(ay, 3)], [round(bx, 3), round(by, 3)]],
                   "closer_end": ln.closer_end}
            if ln.seconds is not None:
                out["seconds"] = round(ln.seconds, 3)
            lines.append(out)
    return {"crop": [round(v, 3) for v in sub.crop], "lines": lines}


def create_app(db_target: str | Path) -> Starlette:
    """The app over the database at ``db_target`` (SQLite path or PostgreSQL URL)."""
    db: Database = open_db(db_target)
    requester_token = db.requester_token()

    def error(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status, headers=SECURITY_HEADERS)

    def ok(data: Any, status: int = 200) -> JSONResponse:
        return JSONResponse(data, status_code=status, headers=SECURITY_HEADERS)

    def requester(request: Request) -> None:
        auth = request.headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip().encode(), requester_token.encode()):
            raise ClientError(401, "missing or wrong requester token (Authorization: Bearer <token>)")

    async def worker_of(request: Request) -> dict[str, Any]:
        token = request.path_params["token"]
        if not re.fullmatch(r"[A-Za-z0-9_-]{8,64}", token):
            raise ClientError(404, "no such task link")
        w = await run_in_threadpool(db.worker, token)
        if w is None:
            raise ClientError(404, "no such task link")
        return w

    def page(name: str) -> FileResponse:
        return FileResponse(STATIC / name, headers=SECURITY_HEADERS, media_type="text/html")

    def handler(fn: Any) -> Any:
        async def wrapped(request: Request) -> Response:
            try:
                return await fn(request)
            except ClientError as exc:
                return error(exc.status, exc.message)
            except InputError as exc:
                return error(404 if "no job" in exc.message else 422, exc.message)
        return wrapped

    # --- pages ------------------------------------------------------------------------

    async def healthz(request: Request) -> Response:
        version = await run_in_threadpool(db.schema_version)
        return ok({"ok": True, "schema": version})

    async def requester_page(request: Request) -> Response:
        return page("requester.html")

    async def task_page(request: Request) -> Response:
        await worker_of(request)
        return page("task.html")

    # --- requester API ------------------------------------------------------------------

    async def api_jobs(request: Request) -> Response:
        requester(request)
        jobs = await run_in_threadpool(db.jobs)
        return ok({"jobs": [{"id": j["id"], "video": j["video_id"], "source": j["source"]} for j in jobs]})

    async def api_job(request: Request) -> Response:
        requester(request)
        return ok(await run_in_threadpool(job_status, db, request.path_params["job"]))

    async def api_workers(request: Request) -> Response:
        requester(request)
        job_id = request.path_params["job"]
        if await run_in_threadpool(db.job, job_id) is None:
            raise ClientError(404, f"no job '{job_id}'")
        base = str(request.base_url).rstrip("/")
        workers = await run_in_threadpool(db.workers, job_id)
        return ok({"workers": [{"name": w["name"], "link": f"{base}/task/{w['token']}"} for w in workers]})

    async def api_annotations(request: Request) -> Response:
        requester(request)
        doc = await run_in_threadpool(export_document, db, request.path_params["job"])
        headers = dict(SECURITY_HEADERS)
        if request.query_params.get("download"):
            headers["Content-Disposition"] = f'attachment; filename="{request.path_params["job"]}-annotations.json"'
        return JSONResponse(doc, headers=headers)

    async def api_frame(request: Request) -> Response:
        requester(request)
        fr = await run_in_threadpool(db.frame, request.path_params["frame"])
        if fr is None:
            raise ClientError(404, "no such frame")
        return FileResponse(fr["path"], headers={"Cache-Control": "private, max-age=3600"})

    # --- worker API ---------------------------------------------------------------------

    async def w_assignments(request: Request) -> Response:
        w = await worker_of(request)

        def load() -> dict[str, Any]:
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
        return ok(await run_in_threadpool(load))

    async def w_frame(request: Request) -> Response:
        w = await worker_of(request)
        frame_id = request.path_params["frame"]
        if not re.fullmatch(r"[0-9a-f]{1,32}", frame_id) or not await run_in_threadpool(db.is_assigned, w["token"],
                                                                                         frame_id):
            raise ClientError(404, "no such frame in your task")
        fr = await run_in_threadpool(db.frame, frame_id)
        assert fr is not None
        return FileResponse(fr["path"], headers={"Cache-Control": "private, max-age=3600"})

    async def w_submit(request: Request) -> Response:
        token = request.path_params["token"]
        data = await _json_body(request)
        try:
            sub = SubmissionIn.model_validate(data)
        except ValidationError as exc:
            raise ClientError(422, _validation_message(exc)) from None

        def store() -> bool:
            w = db.worker(token) if re.fullmatch(r"[A-Za-z0-9_-]{8,64}", token) else None
            if w is None:
                raise ClientError(404, "no such task link")
            if not db.is_assigned(token, sub.frame, sub.target):
                raise ClientError(403, "this frame and vehicle are not in your task")
            job = db.job(w["job_id"])
            assert job is not None
            body = check_submission(sub, job["width"], job["height"])
            try:
                return db.add_submission(sub.id, token, sub.frame, sub.target, body)
            except Conflict as exc:
                raise ClientError(409, str(exc)) from None

        new = await run_in_threadpool(store)
        return ok({"id": sub.id, "stored": new}, status=201 if new else 200)

    async def not_found(request: Request, exc: HTTPException) -> Response:
        return error(exc.status_code, exc.detail or "not found")

    routes = [
        Route("/healthz", handler(healthz)),
        Route("/", handler(requester_page)),
        Route("/requester", handler(requester_page)),
        Route("/api/jobs", handler(api_jobs)),
        Route("/api/jobs/{job}", handler(api_job)),
        Route("/api/jobs/{job}/workers", handler(api_workers)),
        Route("/api/jobs/{job}/annotations", handler(api_annotations)),
        Route("/api/frames/{frame}", handler(api_frame)),
        Route("/task/{token}", handler(task_page)),
        Route("/task/{token}/api/assignments", handler(w_assignments)),
        Route("/task/{token}/api/frames/{frame}", handler(w_frame)),
        Route("/task/{token}/api/submissions", handler(w_submit), methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, exception_handlers={HTTPException: not_found})
    app.state.db = db
    return app

"""The annotation web service (Starlette): routes over :mod:`popup.annotate.handlers`.

Routes
------
``GET /healthz``
    ``{"ok": true, "schema": N}`` when the database answers.
``GET /`` and ``GET /requester``
    The requester's page (asks for the requester token; ``#token=...`` in the URL fills it in).
``/api/...`` (``Authorization: Bearer <requester token>``)
    ``GET /api/jobs``, ``GET /api/jobs/{id}`` (status), ``GET /api/jobs/{id}/workers`` (links, last
    activity, platform ids, completion codes), ``GET /api/jobs/{id}/annotations`` (the
    ``popup.annotations/1`` document; header ``X-Popup-Left-Out``: how many submissions it leaves out),
    ``GET /api/jobs/{id}/left-out`` (which, and why), ``GET /api/jobs/{id}/submissions`` (everything
    stored: also each length line's ``front_end``, ``not_visible`` and ``rejected``),
    ``GET /api/jobs/{id}/targets`` (per target and sampled frame: hint box or null, and its state),
    ``POST .../targets/{target}/box`` ``{"frame": n, "box": [x0, y0, x1, y1] | null}`` (draw or correct
    a target's box on a frame: the target is followed again), ``POST .../targets/{target}/hidden``
    ``{"frame": n, "hidden": bool}``, ``POST .../targets/{target}/range`` ``{"first": n|null, "last": n|null}``,
    ``POST /api/jobs/{id}/workers/{name}/revoke``, ``POST /api/jobs/{id}/close``,
    ``POST /api/submissions/{id}/reject`` ``{"reason": text}``, ``GET /api/frames/{frame id}`` (an image).
``/task/{worker token}``
    The worker's page (a page for a person when the link is bad or withdrawn); under it
    ``GET .../api/assignments`` (only targets present in each frame, with the hint box; takes the crowd
    platform's ``assignmentId``, ``hitId``, ``workerId``, ``turkSubmitTo``, ``PROLIFIC_PID``), ``GET
    .../api/frames/{frame id}`` (only frames assigned to that worker) and ``POST .../api/submissions``.
    A closed job or a withdrawn link answers 410.

A length line may carry ``front_end`` (0 or 1: which endpoint is at the vehicle's front, the worker's
answer; absent: not sure), exported as is; "not visible in this frame" is exported as the format's
``"visible": false`` with no crop and no lines.

A rejected request stores nothing and gets a 4xx with ``{"error": message}``
(:mod:`popup.annotate.validation` says what is accepted).  When the database
cannot answer in time (another writer holds SQLite's lock past
``--write-timeout``, a PostgreSQL connection was lost mid-write) the answer is
a 503 with ``Retry-After``: nothing was stored, and the same request may be
sent again.  The export streams.  A submission
carries a client-made ``id``: the same id again is answered ``200`` with
``"stored": false`` and is not stored twice.
"""

from __future__ import annotations

import json
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from . import handlers as h
from .db import SQLITE_WRITE_WAIT_S, open_db


class SecurityHeaders:
    """ASGI middleware: every response (static files and frames too) gets the security headers it lacks."""

    HEADERS = [(k.lower().encode(), v.encode()) for k, v in h.SECURITY_HEADERS.items() if k != "Cache-Control"]

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in self.HEADERS if k not in present]
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def _not_found(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    return h.error(exc.status_code, exc.detail or "not found")


ROUTES = [
    Route("/healthz", h.guarded(h.healthz)),
    Route("/", h.guarded(h.requester_page)),
    Route("/requester", h.guarded(h.requester_page)),
    Route("/api/jobs", h.guarded(h.api_jobs)),
    Route("/api/jobs/{job}", h.guarded(h.api_job)),
    Route("/api/jobs/{job}/workers", h.guarded(h.api_workers)),
    Route("/api/jobs/{job}/annotations", h.guarded(h.api_annotations)),
    Route("/api/jobs/{job}/left-out", h.guarded(h.api_left_out)),
    Route("/api/jobs/{job}/submissions", h.guarded(h.api_submissions)),
    Route("/api/jobs/{job}/targets", h.guarded(h.api_targets)),
    Route("/api/jobs/{job}/targets/{target}/box", h.guarded(h.api_target_box), methods=["POST"]),
    Route("/api/jobs/{job}/targets/{target}/hidden", h.guarded(h.api_target_hidden), methods=["POST"]),
    Route("/api/jobs/{job}/targets/{target}/range", h.guarded(h.api_target_range), methods=["POST"]),
    Route("/api/jobs/{job}/workers/{worker}/revoke", h.guarded(h.api_revoke), methods=["POST"]),
    Route("/api/jobs/{job}/close", h.guarded(h.api_close), methods=["POST"]),
    Route("/api/submissions/{submission}/reject", h.guarded(h.api_reject), methods=["POST"]),
    Route("/api/frames/{frame}", h.guarded(h.api_frame)),
    Route("/task/{token}", h.guarded(h.task_page)),
    Route("/task/{token}/api/assignments", h.guarded(h.w_assignments)),
    Route("/task/{token}/api/frames/{frame}", h.guarded(h.w_frame)),
    Route("/task/{token}/api/submissions", h.guarded(h.w_submit), methods=["POST"]),
    Mount("/static", StaticFiles(directory=h.STATIC), name="static"),
]


@asynccontextmanager
async def _lifespan(app: Starlette) -> AsyncIterator[None]:
    yield
    pool = getattr(app.state, "export_pool", None)
    if pool is not None:  # the export process ends with the server
        pool.shutdown(wait=True, cancel_futures=True)
    app.state.db.close()


def create_app(db_target: str | Path, public_url: str | None = None,
               submit_origins: tuple[str, ...] = (), write_wait_s: float = SQLITE_WRITE_WAIT_S) -> Starlette:
    """The app over the database at ``db_target`` (SQLite path or PostgreSQL URL).

    ``public_url`` is where workers reach it (worker links are built from it,
    or from the job's ``--url``, never from a request's Host header);
    ``submit_origins`` are extra crowd-platform origins a task page may post
    its final submit to (besides MTurk's two); ``write_wait_s`` is how long a
    write waits for SQLite's lock before a 503 with ``Retry-After``.
    """
    db = open_db(db_target, write_wait_s)
    app = Starlette(routes=ROUTES, exception_handlers={HTTPException: _not_found},
                    middleware=[Middleware(SecurityHeaders)], lifespan=_lifespan)
    app.state.db = db
    app.state.requester_token = db.requester_token()
    app.state.public_url = public_url.rstrip("/") if public_url else None
    app.state.submit_origins = tuple(o.rstrip("/") for o in submit_origins)
    return app


SERVE_ENV = "POPUP_SERVE"
"""Environment variable carrying ``popup serve``'s settings (JSON) to each of its ``--processes``."""


def app_from_environment() -> Starlette:
    """The app one of several ``popup serve --processes N`` processes runs (settings from :data:`SERVE_ENV`)."""
    cfg = json.loads(os.environ[SERVE_ENV])
    return create_app(cfg["db"], public_url=cfg.get("public_url"), submit_origins=tuple(cfg.get("submit_origins", ())),
                      write_wait_s=cfg.get("write_wait_s", SQLITE_WRITE_WAIT_S))

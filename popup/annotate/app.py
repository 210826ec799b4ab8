"""The annotation web service (Starlette): routes over :mod:`popup.annotate.handlers`.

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

A rejected request stores nothing and gets a 4xx with ``{"error": message}``
(:mod:`popup.annotate.validation` says what is accepted).  A submission
carries a client-made ``id``: the same id again is answered ``200`` with
``"stored": false`` and is not stored twice.
"""

from __future__ import annotations

from pathlib import Path

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from . import handlers as h
from .db import open_db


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
    Route("/api/frames/{frame}", h.guarded(h.api_frame)),
    Route("/task/{token}", h.guarded(h.task_page)),
    Route("/task/{token}/api/assignments", h.guarded(h.w_assignments)),
    Route("/task/{token}/api/frames/{frame}", h.guarded(h.w_frame)),
    Route("/task/{token}/api/submissions", h.guarded(h.w_submit), methods=["POST"]),
    Mount("/static", StaticFiles(directory=h.STATIC), name="static"),
]


def create_app(db_target: str | Path) -> Starlette:
    """The app over the database at ``db_target`` (SQLite path or PostgreSQL URL)."""
    db = open_db(db_target)
    app = Starlette(routes=ROUTES, exception_handlers={HTTPException: _not_found})
    app.state.db = db
    app.state.requester_token = db.requester_token()
    return app

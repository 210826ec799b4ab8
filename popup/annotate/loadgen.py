"""Simulated workers for load tests: many concurrent workers submitting over HTTP.

Each simulated worker reads its assignments and submits one valid
annotation set per assignment with a client-made id, retrying (same id) on a
connection error or a 503 until its deadline.  Acknowledged ids are recorded so a test
can check that every acknowledged submission was stored, and stored once.
"""

from __future__ import annotations

import asyncio
import random
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from ..geometry import ENTRIES
from .db import Database
from .jobs import create_job
from .vehicles import lookup


@dataclass
class LoadResult:
    acknowledged: set[str] = field(default_factory=set)
    sent: set[str] = field(default_factory=set)
    latencies: list[float] = field(default_factory=list)
    errors: int = 0
    rejected: int = 0
    elapsed: float = 0.0

    def summary(self) -> dict[str, float]:
        lat = np.array(self.latencies) * 1000 if self.latencies else np.array([np.nan])
        return {"acknowledged": len(self.acknowledged), "seconds": round(self.elapsed, 3),
                "throughput_per_s": round(len(self.acknowledged) / self.elapsed, 1) if self.elapsed else 0.0,
                "p50_ms": round(float(np.percentile(lat, 50)), 1), "p99_ms": round(float(np.percentile(lat, 99)), 1),
                "errors": self.errors, "rejected": self.rejected}


def make_load_job(db_path: Path, workers: int, frames: int, store: Path, size: tuple[int, int] = (640, 360)
                  ) -> tuple[str, dict[str, str]]:
    """A job of synthetic frames for load tests; every worker gets every frame."""
    import cv2

    store.mkdir(parents=True, exist_ok=True)
    fr = []
    for i in range(frames):
        img = np.full((size[1], size[0], 3), 90, np.uint8)
        cv2.rectangle(img, (200 + 10 * i, 150), (420 + 10 * i, 260), (40, 40, 200), -1)
        path = store / f"{i:06d}.png"
        cv2.imwrite(str(path), img)
        fr.append({"index": i, "time": i / 10.0, "path": str(path.resolve())})
    db = Database(db_path)
    try:
        return create_job(db, frames=fr, size=size, fps=10.0, video_id="load", source="synthetic load frames",
                          targets=[("car-1", lookup("car"))], workers=workers, mode="all", job_id="load")
    finally:
        db.close()


def submission(frame: str, target: str, rng: random.Random, size: tuple[int, int]) -> dict[str, Any]:
    w, h = size
    x0, y0 = rng.uniform(0, w / 2), rng.uniform(0, h / 2)
    lines = []
    for e in ENTRIES:
        if rng.random() < 0.1:
            lines.append({"entry": e, "skipped": True, "reason": "occluded", "seconds": round(rng.uniform(1, 5), 2)})
            continue
        for _ in range(rng.randint(1, 2)):
            lines.append({"entry": e, "points": [[x0 + rng.uniform(0, 50), y0 + rng.uniform(0, 50)],
                                                 [x0 + rng.uniform(60, 150), y0 + rng.uniform(60, 150)]],
                          "closer_end": rng.choice([0, 1, None]), "seconds": round(rng.uniform(2, 20), 2)})
    return {"id": secrets.token_hex(12), "frame": frame, "target": target,
            "crop": [x0, y0, min(x0 + 160, w), min(y0 + 160, h)], "lines": lines}


async def _worker(client: httpx.AsyncClient, url: str, token: str, result: LoadResult, deadline: float,
                  seed: int) -> None:
    rng = random.Random(seed)
    while time.monotonic() < deadline:
        try:
            r = await client.get(f"{url}/task/{token}/api/assignments")
            r.raise_for_status()
            task = r.json()
            break
        except httpx.HTTPError:
            result.errors += 1
            await asyncio.sleep(0.1)
    else:
        return
    size = tuple(task["image_size"])
    for a in task["assignments"]:
        if a["done"]:
            continue
        body = submission(a["frame"], a["target"], rng, size)
        while time.monotonic() < deadline:
            result.sent.add(body["id"])
            t0 = time.perf_counter()
            try:
                r = await client.post(f"{url}/task/{token}/api/submissions", json=body)
            except httpx.HTTPError:
                result.errors += 1
                await asyncio.sleep(0.1)
                continue
            if r.status_code in (200, 201):
                result.latencies.append(time.perf_counter() - t0)
                result.acknowledged.add(body["id"])
                break
            if r.status_code == 503:  # the database is busy or reconnecting: the same id again, shortly
                result.errors += 1
                await asyncio.sleep(0.2)
                continue
            if r.status_code == 409:  # stored before under this id's assignment: already acknowledged elsewhere
                break
            result.rejected += 1
            break


async def run_load(url: str, tokens: list[str], time_limit: float = 60.0, seed: int = 0,
                   result: LoadResult | None = None) -> LoadResult:
    """All ``tokens`` as concurrent workers; returns when all finished or ``time_limit`` passed."""
    result = result or LoadResult()
    limits = httpx.Limits(max_connections=len(tokens), max_keepalive_connections=len(tokens))
    t0 = time.monotonic()
    async with httpx.AsyncClient(timeout=30.0, limits=limits) as client:
        await asyncio.gather(*(_worker(client, url, t, result, t0 + time_limit, seed + i)
                               for i, t in enumerate(tokens)))
    result.elapsed = time.monotonic() - t0
    return result


def load_in_background(url: str, tokens: list[str], time_limit: float = 60.0) -> tuple[LoadResult, threading.Thread]:
    """:func:`run_load` on a thread of its own, started; its result fills in as submissions are acknowledged."""
    result = LoadResult()
    load = threading.Thread(target=lambda: asyncio.run(run_load(url, tokens, time_limit=time_limit, result=result)))
    load.start()
    return result, load


def stored_submission_ids(db: str | Path) -> list[str]:
    """Every submission id in a SQLite file or PostgreSQL database, read directly (no server, no migration)."""
    if str(db).startswith(("postgres://", "postgresql://")):
        import psycopg

        with psycopg.connect(str(db)) as pg:
            return [r[0] for r in pg.execute("SELECT id FROM submissions")]
    import sqlite3

    con = sqlite3.connect(db)
    try:
        return [r[0] for r in con.execute("SELECT id FROM submissions")]
    finally:
        con.close()


def new_postgres_database(server: str, prefix: str) -> str:
    """Create an empty database named ``prefix`` + a random suffix on ``server``; its URL."""
    import psycopg

    name = prefix + secrets.token_hex(4)
    with psycopg.connect(server, autocommit=True) as con:
        con.execute(f"CREATE DATABASE {name}")
    return server.rsplit("/", 1)[0] + "/" + name


# --- a light client for benchmarks: raw HTTP/1.1 over asyncio streams, one keep-alive connection per worker ----

@dataclass
class LightResult:
    """Latencies [s] of task fetches and submissions, acknowledged ids, and retried requests."""

    fetch_s: list[float] = field(default_factory=list)
    submit_s: list[float] = field(default_factory=list)
    acknowledged: list[str] = field(default_factory=list)
    retries: int = 0
    failed: int = 0


class _Connection:
    """One keep-alive HTTP/1.1 connection; reconnects when the server closes it."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, bytes]:
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        data = head.encode() + b"\r\n" + (body or b"")
        for attempt in (0, 1):  # a keep-alive connection the server closed meanwhile: once more on a new one
            try:
                if self.writer is None:
                    self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
                assert self.reader is not None
                self.writer.write(data)
                status_line = await self.reader.readline()
                if not status_line:
                    raise ConnectionError("closed")
                status = int(status_line.split()[1])
                length, close = 0, False
                while (line := await self.reader.readline()) not in (b"\r\n", b""):
                    k, _, v = line.decode("latin-1").partition(":")
                    if k.lower() == "content-length":
                        length = int(v)
                    elif k.lower() == "connection" and v.strip().lower() == "close":
                        close = True
                payload = await self.reader.readexactly(length)
                if close:
                    await self.close()
                return status, payload
            except (ConnectionError, asyncio.IncompleteReadError, OSError):
                await self.close()
                if attempt:
                    raise
        raise AssertionError("unreachable")

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.reader = self.writer = None


async def _light_worker(host: str, port: int, token: str, result: LightResult, deadline: float, seed: int) -> None:
    import json

    rng = random.Random(seed)
    con = _Connection(host, port)

    async def call(method: str, path: str, body: bytes | None, into: list[float]) -> tuple[int, bytes] | None:
        while time.monotonic() < deadline:
            t0 = time.perf_counter()
            try:
                status, payload = await con.request(method, path, body)
            except (ConnectionError, asyncio.IncompleteReadError, OSError):
                result.retries += 1
                await asyncio.sleep(0.05)
                continue
            if status == 503:
                result.retries += 1
                await asyncio.sleep(0.05)
                continue
            into.append(time.perf_counter() - t0)
            return status, payload
        return None

    try:
        got = await call("GET", f"/task/{token}/api/assignments", None, result.fetch_s)
        if got is None or got[0] != 200:
            result.failed += 1
            return
        task = json.loads(got[1])
        size = tuple(task["image_size"])
        for a in task["assignments"]:
            body = submission(a["frame"], a["target"], rng, size)
            got = await call("POST", f"/task/{token}/api/submissions", json.dumps(body).encode(), result.submit_s)
            if got is None or got[0] not in (200, 201):
                result.failed += 1
                return
            result.acknowledged.append(body["id"])
            # the page fetches its task again after each submit
            if await call("GET", f"/task/{token}/api/assignments", None, result.fetch_s) is None:
                result.failed += 1
                return
    finally:
        await con.close()


def run_light_load(url: str, tokens: list[str], time_limit_s: float, seed: int = 0) -> LightResult:
    """All ``tokens`` as concurrent workers on one event loop (run one call per client process)."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    result = LightResult()
    deadline = time.monotonic() + time_limit_s

    async def main() -> None:
        await asyncio.gather(*(_light_worker(parts.hostname or "127.0.0.1", parts.port or 80, t, result, deadline,
                                             seed + i) for i, t in enumerate(tokens)))
    asyncio.run(main())
    return result

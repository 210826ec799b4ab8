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

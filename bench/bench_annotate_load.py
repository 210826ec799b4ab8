"""Load benchmark of the annotation app over loopback.

    python bench/bench_annotate_load.py [--workers 200] [--frames 5] [--time-limit 60]

Starts ``popup serve`` on a fresh SQLite database on 127.0.0.1, makes a job
with N workers who each annotate every frame, runs all workers concurrently
and prints throughput and p50/p99 submission latency, then checks that every
acknowledged submission is in the export exactly once.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from popup.annotate.db import Database  # noqa: E402
from popup.annotate.loadgen import make_load_job, run_load  # noqa: E402
from popup.annotate.server import ServerProcess  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=200)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--time-limit", type=float, default=60.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "load.db"
        _, tokens = make_load_job(db, args.workers, args.frames, Path(tmp) / "frames")
        with ServerProcess(db) as server:
            result = asyncio.run(run_load(server.url, list(tokens.values()), time_limit=args.time_limit))
        stored = {s["id"] for s in Database(db).submissions("load")}
        summary = result.summary()
        summary.update(workers=args.workers, expected=args.workers * args.frames, stored=len(stored),
                       lost=len(result.acknowledged - stored))
        print(json.dumps(summary))
        return 0 if summary["lost"] == 0 and len(stored) == summary["expected"] else 1


if __name__ == "__main__":
    sys.exit(main())

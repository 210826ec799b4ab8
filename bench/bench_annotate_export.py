"""Export of a big annotation job while the server keeps answering health checks.

    python bench/bench_annotate_export.py [--workers 200] [--frames 120]

Makes a SQLite job with workers x frames stored submissions (24,000 by
default), serves it on 127.0.0.1, and while one client calls ``/healthz`` in
a loop, downloads ``GET /api/jobs/load/annotations``. Prints the export's
size and time, the health-check rate before and during the export, the slowest
health check, and the peak memory of the server process and of its export process.
"""

from __future__ import annotations

import argparse
import json
import random
import secrets
import sqlite3
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from popup.annotate.loadgen import make_load_job, submission  # noqa: E402
from popup.annotate.server import ServerProcess  # noqa: E402
from popup.annotate.validation import check_submission, parse_submission  # noqa: E402


def peak_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM")) / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=200)
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "big.db"
        _, tokens = make_load_job(db, args.workers, args.frames, Path(tmp) / "frames")
        con = sqlite3.connect(db)
        frames = [r[0] for r in con.execute("SELECT id FROM frames ORDER BY idx")]
        rng = random.Random(0)
        rows = [(secrets.token_hex(12), tok, f, "car-1",
                 json.dumps(check_submission(parse_submission(submission(f, "car-1", rng, (640, 360))), 640, 360),
                            sort_keys=True), time.time()) for tok in tokens.values() for f in frames]
        con.executemany("INSERT INTO submissions (id, worker_token, frame_id, target_id, body, created) "
                        "VALUES (?, ?, ?, ?, ?, ?)", rows)
        con.commit()
        con.close()
        with ServerProcess(db, log=Path(tmp) / "server.log") as server:
            assert server.proc is not None
            stop = threading.Event()
            times: list[float] = []

            def health() -> None:
                with httpx.Client() as c:
                    while not stop.is_set():
                        t0 = time.perf_counter()
                        c.get(server.url + "/healthz")
                        times.append(time.perf_counter() - t0)

            th = threading.Thread(target=health)
            th.start()
            time.sleep(2.0)
            before = len(times) / 2.0
            times.clear()
            t0 = time.perf_counter()
            r = httpx.get(server.url + "/api/jobs/load/annotations", timeout=300,
                          headers={"Authorization": f"Bearer {server.token}"})
            took = time.perf_counter() - t0
            stop.set()
            th.join()
            with open(f"/proc/{server.proc.pid}/task/{server.proc.pid}/children") as f:
                kids = [int(k) for k in f.read().split()]
            print(json.dumps({
                "submissions": len(r.json()["submissions"]), "export_mb": round(len(r.content) / 1e6, 1),
                "export_s": round(took, 1), "healthz_per_s_before": round(before), "healthz_per_s_during":
                round(len(times) / took), "healthz_slowest_ms": round(max(times) * 1000),
                "server_peak_rss_mb": round(peak_rss_mb(server.proc.pid)),
                "export_process_peak_rss_mb": round(max((peak_rss_mb(k) for k in kids), default=0))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

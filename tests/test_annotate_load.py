"""Load over loopback (slow, bounded): 200 concurrent workers; SIGKILL mid-load and a restart; the bench client."""

from __future__ import annotations

import asyncio
import sqlite3
import time

import pytest

from popup.annotate.loadgen import load_in_background, make_load_job, run_light_load, run_load, stored_submission_ids
from popup.annotate.server import ServerProcess

pytestmark = pytest.mark.slow

WORKERS, FRAMES = 200, 3


def test_200_concurrent_workers(tmp_path):
    db = tmp_path / "load.db"
    _, tokens = make_load_job(db, WORKERS, FRAMES, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log") as server:
        result = asyncio.run(run_load(server.url, list(tokens.values()), time_limit=60.0))
    s = result.summary()
    print(f"\nload: {WORKERS} workers x {FRAMES} frames: {s['acknowledged']} submissions in {s['seconds']} s, "
          f"{s['throughput_per_s']}/s, p50 {s['p50_ms']} ms, p99 {s['p99_ms']} ms, errors {s['errors']}")
    # Connection errors (if the loopback backlog overflows) are retried with the same id and must not matter.
    assert result.rejected == 0, s
    assert len(result.acknowledged) == WORKERS * FRAMES
    ids = stored_submission_ids(db)
    assert len(ids) == len(set(ids)) == WORKERS * FRAMES and set(ids) == result.acknowledged
    assert s["seconds"] < 60


def test_sigkill_mid_load_then_restart(tmp_path):
    db = tmp_path / "kill.db"
    _, tokens = make_load_job(db, WORKERS, FRAMES, tmp_path / "frames")
    server = ServerProcess(db, log=tmp_path / "server.log").start()
    result, load = load_in_background(server.url, list(tokens.values()), time_limit=60.0)
    try:
        deadline = time.monotonic() + 30
        while len(result.acknowledged) < 150 and time.monotonic() < deadline:
            time.sleep(0.005)
        server.kill()
        acked_before_kill = set(result.acknowledged)
        assert 150 <= len(acked_before_kill) < WORKERS * FRAMES
        ids = stored_submission_ids(db)  # the server is dead: this is exactly what survived
        assert len(ids) == len(set(ids))
        missing = acked_before_kill - set(ids)
        assert not missing, f"{len(missing)} acknowledged submissions lost"
        print(f"\nSIGKILL after {len(acked_before_kill)} acknowledged; {len(ids)} stored "
              f"({len(ids) - len(acked_before_kill)} committed but unacknowledged)")
        time.sleep(0.3)
        server.start()  # same database, same port: the workers' retries (same ids) get through
        load.join(90)
        assert not load.is_alive()
    finally:
        server.stop()
    ids = stored_submission_ids(db)
    assert len(ids) == len(set(ids)) == WORKERS * FRAMES  # every assignment once, none twice
    assert set(ids) == result.acknowledged  # everything acknowledged is stored, nothing else
    con = sqlite3.connect(db)
    dup = con.execute("SELECT COUNT(*) FROM (SELECT worker_token, frame_id, target_id, COUNT(*) c FROM submissions "
                      "GROUP BY 1, 2, 3 HAVING c > 1)").fetchone()[0]
    con.close()
    assert dup == 0


def test_light_bench_client_counts_what_is_stored(tmp_path):
    """The bench's raw-HTTP client: every submission it counts as acknowledged is stored, once (two processes)."""
    db = tmp_path / "light.db"
    _, tokens = make_load_job(db, 30, 2, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log", extra=("--processes", "2")) as server:
        result = run_light_load(server.url, list(tokens.values()), time_limit_s=60.0)
    assert result.failed == 0
    assert len(result.fetch_s) == 30 * 3 and len(result.submit_s) == 30 * 2
    ids = stored_submission_ids(db)
    assert sorted(ids) == sorted(result.acknowledged) and len(set(ids)) == 60

"""The annotation service as an operator runs it: reconnects, several processes, locks, limits, a TLS proxy, backups.

Every server runs on 127.0.0.1 and every load loop is bounded in count and time.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import threading
import time
from pathlib import Path

import httpx
import pytest

from popup.annotate.loadgen import LoadResult, make_load_job, run_load
from popup.annotate.server import ServerProcess


def fresh_postgres_database() -> str:
    """A new, empty database on the server named by POPUP_TEST_POSTGRES (set by `make test`)."""
    psycopg = pytest.importorskip("psycopg")
    server = os.environ.get("POPUP_TEST_POSTGRES")
    if not server:
        pytest.skip("no PostgreSQL server: set POPUP_TEST_POSTGRES=postgresql://user:pass@host/db")
    name = "popup_test_" + secrets.token_hex(4)
    with psycopg.connect(server, autocommit=True) as con:
        con.execute(f"CREATE DATABASE {name}")
    return server.rsplit("/", 1)[0] + "/" + name


def terminate_backends(url: str) -> int:
    """Kill every server backend connected to ``url``'s database (what a restart or failover does to a client)."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as con:
        return con.execute("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                           "WHERE datname = current_database() AND pid <> pg_backend_pid()").fetchone()[0]


def stored_ids(db: str | Path) -> list[str]:
    if str(db).startswith("postgresql://"):
        import psycopg

        with psycopg.connect(str(db)) as con:
            return [r[0] for r in con.execute("SELECT id FROM submissions")]
    import sqlite3

    con = sqlite3.connect(db)
    try:
        return [r[0] for r in con.execute("SELECT id FROM submissions")]
    finally:
        con.close()


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.mark.slow
def test_postgres_backends_terminated_mid_load(tmp_path):
    """Three times mid-load the server's own connections are killed: it recovers without a restart, loses nothing."""
    url = fresh_postgres_database()
    workers, frames = 60, 3
    _, tokens = make_load_job(url, workers, frames, tmp_path / "frames")
    server = ServerProcess(url, log=tmp_path / "server.log").start()
    result = LoadResult()
    load = threading.Thread(target=lambda: asyncio.run(run_load(server.url, list(tokens.values()), time_limit=90.0,
                                                                result=result)))
    load.start()
    killed = []
    try:
        for threshold in (30, 70, 110):
            assert wait_for(lambda t=threshold: len(result.acknowledged) >= t, 30.0)
            killed.append(terminate_backends(url))
            # the very next health check is answered: broken connections are found and replaced
            r = httpx.get(server.url + "/healthz", timeout=10.0)
            assert r.status_code == 200, r.text
        load.join(120)
        assert not load.is_alive()
        assert server.proc is not None and server.proc.poll() is None  # the same process throughout
    finally:
        server.stop()
    print(f"\nbackends terminated {killed}; {len(result.acknowledged)} acknowledged, {result.errors} retried")
    assert all(k >= 1 for k in killed)
    ids = stored_ids(url)
    assert len(ids) == len(set(ids)) == workers * frames
    assert set(ids) == result.acknowledged  # every acknowledged submission is stored, once

"""The annotation service as an operator runs it: reconnects, several processes, locks, limits, a TLS proxy, backups.

Every server runs on 127.0.0.1 and every load loop is bounded in count and time.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from pathlib import Path

import httpx
import pytest
from conftest import fresh_postgres_database

from popup.annotate.loadgen import load_in_background, make_load_job, run_load, stored_submission_ids
from popup.annotate.server import ServerProcess


def terminate_backends(url: str) -> int:
    """Kill every server backend connected to ``url``'s database (what a restart or failover does to a client)."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as con:
        return con.execute("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                           "WHERE datname = current_database() AND pid <> pg_backend_pid()").fetchone()[0]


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
    result, load = load_in_background(server.url, list(tokens.values()), time_limit=90.0)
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
    ids = stored_submission_ids(url)
    assert len(ids) == len(set(ids)) == workers * frames
    assert set(ids) == result.acknowledged  # every acknowledged submission is stored, once


def _children(pid: int) -> list[int]:
    """The server processes under a ``popup serve --processes N`` (not multiprocessing's resource tracker)."""
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        kids = [int(x) for x in f.read().split()]
    out = []
    for k in kids:
        with contextlib.suppress(OSError), open(f"/proc/{k}/cmdline", "rb") as f:
            if b"spawn_main" in f.read():
                out.append(k)
    return out


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


async def _race(url: str, posts: list[tuple[str, dict]]) -> list[int]:
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=0)  # new connections: both processes
    async with httpx.AsyncClient(timeout=60.0, limits=limits) as client:
        async def one(token: str, body: dict) -> int:
            return (await client.post(f"{url}/task/{token}/api/submissions", json=body)).status_code
        return await asyncio.gather(*(one(t, b) for t, b in posts))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_two_processes_racing_submissions(tmp_path, backend):
    """Two server processes on one port: eight racing posts per assignment store one row; 409s, never a 500."""
    import random

    from popup.annotate.loadgen import submission

    db = tmp_path / "race.db" if backend == "sqlite" else fresh_postgres_database()
    workers, frames = 12, 2
    _, tokens = make_load_job(db, workers, frames, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log", extra=("--processes", "2")) as server:
        assert server.proc is not None
        assert wait_for(lambda: len(_children(server.proc.pid)) == 2, 20.0)
        procs = _children(server.proc.pid)
        # both processes answer before the race (each has built its app)
        assert wait_for(lambda: all(httpx.get(server.url + "/healthz").status_code == 200 for _ in range(4)), 20.0)
        before = {p: _cpu_ticks(p) for p in procs}
        rng = random.Random(7)
        posts, keys = [], []
        for token in tokens.values():
            task = httpx.get(f"{server.url}/task/{token}/api/assignments").json()
            for a in task["assignments"]:
                same = submission(a["frame"], a["target"], rng, (640, 360))
                others = [submission(a["frame"], a["target"], rng, (640, 360)) for _ in range(4)]
                group = [(token, same)] * 4 + [(token, o) for o in others]
                rng.shuffle(group)
                posts += group
                keys += [(token, a["frame"], b["id"], b is same) for _, b in group]
        codes = asyncio.run(_race(server.url, posts))
        used = [p for p in procs if _cpu_ticks(p) > before[p]]
    assert sorted(set(codes)) <= [200, 201, 409], sorted(set(codes))
    assert len(used) == 2  # both processes served the race
    ids = stored_submission_ids(db)
    assert len(ids) == len(set(ids)) == workers * frames  # one row per assignment
    by_assignment: dict[tuple[str, str], list[tuple[str, int]]] = {}
    for (token, frame, sid, _), code in zip(keys, codes, strict=True):
        by_assignment.setdefault((token, frame), []).append((sid, code))
    for answers in by_assignment.values():
        assert sum(c == 201 for _, c in answers) == 1
        winner = next(s for s, c in answers if c == 201)
        assert winner in ids
        # the winner's own retries are acknowledged (200), every other id is a conflict (409)
        assert all((c in (200, 201)) == (s == winner) for s, c in answers)
    print(f"\n{backend}: {len(codes)} racing posts over 2 processes: "
          + ", ".join(f"{c}: {codes.count(c)}" for c in sorted(set(codes))))


async def _post_all(url: str, posts: list[tuple[str, dict]]) -> list[httpx.Response]:
    limits = httpx.Limits(max_connections=len(posts) + 4)
    async with httpx.AsyncClient(timeout=60.0, limits=limits) as client:
        return await asyncio.gather(*(client.post(f"{url}/task/{t}/api/submissions", json=b) for t, b in posts))


def _one_post_per_worker(url: str, tokens: dict[str, str], seed: int = 3) -> list[tuple[str, dict]]:
    import random

    from popup.annotate.loadgen import submission

    rng = random.Random(seed)
    posts = []
    for token in tokens.values():
        a = httpx.get(f"{url}/task/{token}/api/assignments").json()["assignments"][0]
        posts.append((token, submission(a["frame"], a["target"], rng, (640, 360))))
    return posts


@pytest.mark.slow
def test_a_writer_holding_the_lock_starves_no_read(tmp_path):
    """Another program holds SQLite's write lock for 4 s: /healthz and task fetches answer at once, writes are 503."""
    import sqlite3

    db = tmp_path / "locked.db"
    _, tokens = make_load_job(db, 30, 1, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log", extra=("--write-timeout", "1")) as server:
        posts = _one_post_per_worker(server.url, tokens)
        other = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
        other.execute("BEGIN IMMEDIATE")  # an operator's sqlite3 shell, a backup tool, a stuck script...
        other.execute("UPDATE meta SET value = value WHERE key = 'requester_token'")
        health: list[float] = []
        fetched: list[int] = []

        def probe() -> None:
            time.sleep(0.3)  # the writes are queued on the lock by now
            with httpx.Client(timeout=10.0) as c:
                for _ in range(10):
                    t0 = time.perf_counter()
                    assert c.get(server.url + "/healthz").status_code == 200
                    health.append(time.perf_counter() - t0)
                    fetched.append(c.get(f"{server.url}/task/{posts[0][0]}/api/assignments").status_code)
                    time.sleep(0.1)

        prober = threading.Thread(target=probe)
        prober.start()
        release = threading.Timer(4.0, other.commit)
        release.start()
        answers = asyncio.run(_post_all(server.url, posts))
        prober.join(30)
        release.join()
        other.close()
        codes = [r.status_code for r in answers]
        print(f"\nwhile locked: /healthz slowest {max(health) * 1000:.0f} ms; posts "
              + ", ".join(f"{c}: {codes.count(c)}" for c in sorted(set(codes))))
        assert len(health) == 10 and max(health) < 1.0  # the lock is held 4 s: no read waited for it
        assert fetched == [200] * 10
        assert set(codes) <= {201, 503} and 503 in codes
        assert all(r.headers.get("retry-after", "").isdigit() for r in answers if r.status_code == 503)
        # the refused ones are sent again with the same ids once the lock is gone: all stored, once
        again = [p for p, r in zip(posts, answers, strict=True) if r.status_code == 503]
        assert {r.status_code for r in asyncio.run(_post_all(server.url, again))} == {201}
    ids = stored_submission_ids(db)
    assert len(ids) == len(set(ids)) == 30


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_export_streams_and_bodies_have_depth_and_number_limits(tmp_path, backend):
    from popup.annotations import parse_annotations

    db = tmp_path / "s.db" if backend == "sqlite" else fresh_postgres_database()
    _, tokens = make_load_job(db, 20, 2, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log") as server:
        posts = _one_post_per_worker(server.url, tokens)
        assert {r.status_code for r in asyncio.run(_post_all(server.url, posts))} == {201}
        auth = {"Authorization": f"Bearer {server.token}"}
        r = httpx.get(server.url + "/api/jobs/load/annotations", headers=auth)
        assert r.status_code == 200 and r.headers.get("transfer-encoding") == "chunked"
        assert "content-length" not in r.headers and r.headers["x-popup-left-out"] == "0"
        assert len(parse_annotations(r.json(), None).submissions) == 20
        assert r.headers["x-content-type-options"] == "nosniff"

        token, good = posts[0]
        url = f"{server.url}/task/{token}/api/submissions"
        json_headers = {"Content-Type": "application/json"}
        deep = b"[" * 20000 + b"]" * 20000
        huge = b'{"id": "abcdefgh12", "frame": "00", "target": "car-1", "seconds": 1' + b"7" * 5000 + b"}"
        wide = b'{"id": "abcdefgh12", "frame": "00", "target": "car-1", "seconds": 1e400}'
        for content in (deep, huge, wide, b'{"a":' * 17 + b"1" + b"}" * 17):
            r = httpx.post(url, content=content, headers=json_headers)
            assert r.status_code == 400 and "malformed JSON" in r.json()["error"], (content[:30], r.text)
        # a requester body too, after the token; without the token nothing is parsed (401)
        reject = f"{server.url}/api/submissions/{good['id']}/reject"
        assert httpx.post(reject, content=deep, headers={**json_headers, **auth}).status_code == 400
        assert httpx.post(reject, content=deep, headers=json_headers).status_code == 401
        assert httpx.post(f"{server.url}/task/nosuchtoken123/api/submissions", content=deep,
                          headers=json_headers).status_code == 404
        assert httpx.get(server.url + "/healthz").status_code == 200
    assert len(stored_submission_ids(db)) == 20


def _open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


@pytest.mark.slow
def test_300_half_open_connections_do_not_exhaust_the_server(tmp_path):
    """300 connections that never finish a request: /healthz still answers, and they are closed after the timeout."""
    import socket

    db = tmp_path / "slow.db"
    make_load_job(db, 2, 1, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log", extra=("--header-timeout", "1.5")) as server:
        assert server.proc is not None
        base_fds = _open_fds(server.proc.pid)
        socks = []
        try:
            for i in range(300):
                s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
                if i % 2:  # half of them send part of a request head and stall (slowloris)
                    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                socks.append(s)
            assert wait_for(lambda: _open_fds(server.proc.pid) >= base_fds + 250, 5.0)  # the server holds them
            with httpx.Client(timeout=5.0) as c:
                for _ in range(5):
                    assert c.get(server.url + "/healthz").status_code == 200
            # past the header timeout every stalled connection is closed by the server
            assert wait_for(lambda: _open_fds(server.proc.pid) <= base_fds + 5, 6.0), _open_fds(server.proc.pid)
            closed = 0
            for s in socks:
                s.settimeout(2.0)
                try:
                    closed += s.recv(1) == b""
                except OSError:
                    closed += 1
            assert closed == 300
        finally:
            for s in socks:
                s.close()
        assert httpx.get(server.url + "/healthz").status_code == 200


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_tokens_and_passwords_are_not_printed_and_files_are_private(tmp_path, backend):
    import stat

    db = tmp_path / "private.db" if backend == "sqlite" else fresh_postgres_database()
    if backend == "sqlite":
        make_load_job(db, 2, 1, tmp_path / "frames")
    with ServerProcess(db, log=tmp_path / "server.log") as server:
        banner = "".join(server.banner)
        assert server.token and len(server.token) >= 32
        assert server.token not in banner and server.token[:6] + "..." in banner
        r = httpx.get(server.url + "/api/jobs", headers={"Authorization": f"Bearer {server.token}"})
        assert r.status_code == 200  # the file holds the real token
        if backend == "postgresql":
            password = str(db).split("://", 1)[1].split("@", 1)[0].split(":", 1)[1]
            assert f":{password}@" not in banner and ":***@" in banner
            files = [next(tmp_path.glob("requester-*.token"))]
        else:
            files = [Path(str(db) + ".token"), Path(db), Path(str(db) + "-wal")]
        for f in files:
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    log = (tmp_path / "server.log").read_text()
    assert server.token not in log


REPO = Path(__file__).resolve().parents[1]


def _nginx_config(tmp: Path, https_port: int, http_port: int, upstream_port: int) -> Path:
    """docs/deploy/nginx-popup.conf on loopback ports with a self-signed certificate, under a test-made nginx.conf."""
    site = (REPO / "docs" / "deploy" / "nginx-popup.conf").read_text()
    for old, new in (("listen 443 ssl;", f"listen 127.0.0.1:{https_port} ssl;"),
                     ("listen 80;", f"listen 127.0.0.1:{http_port};"),
                     ("server 127.0.0.1:8000;", f"server 127.0.0.1:{upstream_port};"),
                     ("/etc/letsencrypt/live/annotate.example.org/fullchain.pem", str(tmp / "cert.pem")),
                     ("/etc/letsencrypt/live/annotate.example.org/privkey.pem", str(tmp / "key.pem")),
                     ("annotate.example.org", "127.0.0.1")):
        assert old in site, old
        site = site.replace(old, new)
    (tmp / "site.conf").write_text(site)
    user = "user root root;\n" if os.geteuid() == 0 else ""
    main = (f"{user}daemon off;\nworker_processes 1;\npid {tmp}/nginx.pid;\nerror_log {tmp}/error.log warn;\n"
            f"events {{ worker_connections 512; }}\nhttp {{\n  access_log {tmp}/access.log;\n"
            + "".join(f"  {k}_temp_path {tmp}/{k};\n" for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
            + f"  include {tmp}/site.conf;\n}}\n")
    (tmp / "nginx.conf").write_text(main)
    return tmp / "nginx.conf"


@pytest.mark.slow
def test_worker_flow_over_https_through_the_documented_nginx(tmp_path):
    import shutil
    import ssl
    import subprocess

    from popup.annotate.server import free_port
    from popup.annotations import parse_annotations

    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        pytest.skip("nginx is not installed (apt-get install nginx-light)")
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(tmp_path / "key.pem"),
                    "-out", str(tmp_path / "cert.pem")], check=True, capture_output=True)
    db = tmp_path / "tls.db"
    _, tokens = make_load_job(db, 2, 2, tmp_path / "frames")
    https_port, http_port = free_port(), free_port()
    public = f"https://127.0.0.1:{https_port}"
    with ServerProcess(db, log=tmp_path / "server.log", extra=("--public-url", public)) as server:
        conf = _nginx_config(tmp_path, https_port, http_port, server.port)
        check = subprocess.run([nginx, "-t", "-c", str(conf), "-p", str(tmp_path)], capture_output=True, text=True)
        assert check.returncode == 0, check.stderr
        proxy = subprocess.Popen([nginx, "-c", str(conf), "-p", str(tmp_path)], stderr=subprocess.PIPE)
        try:
            with httpx.Client(verify=ssl.create_default_context(cafile=tmp_path / "cert.pem"), timeout=10.0) as c:
                assert wait_for(lambda: _up(c, public + "/healthz"), 10.0)
                auth = {"Authorization": f"Bearer {server.token}"}
                links = c.get(public + "/api/jobs/load/workers", headers=auth).json()["workers"]
                link = links[0]["link"]
                assert link.startswith(public + "/task/")  # the configured public URL, through the proxy
                page = c.get(link)
                assert page.status_code == 200 and "frame-ancestors 'none'" in page.headers["content-security-policy"]
                assert page.headers["strict-transport-security"].startswith("max-age=")
                task = c.get(link + "/api/assignments").json()
                a = task["assignments"][0]
                img = c.get(f"{link}/api/frames/{a['frame']}")
                assert img.status_code == 200 and img.content[:4] == b"\x89PNG"
                import random

                from popup.annotate.loadgen import submission

                body = submission(a["frame"], a["target"], random.Random(1), tuple(task["image_size"]))
                assert c.post(link + "/api/submissions", json=body).status_code == 201
                assert c.post(link + "/api/submissions", json=body).json() == {"id": body["id"], "stored": False}
                # nginx refuses an oversized body before popup sees it
                assert c.post(link + "/api/submissions", content=b"x" * 100_000,
                              headers={"Content-Type": "application/json"}).status_code == 413
                doc = c.get(public + "/api/jobs/load/annotations", headers=auth).json()
                assert [s.worker for s in parse_annotations(doc, None).submissions] == [links[0]["name"]]
            # plain HTTP is only a redirect to HTTPS
            r = httpx.get(f"http://127.0.0.1:{http_port}/task/x")
            assert r.status_code == 301 and r.headers["location"].startswith("https://127.0.0.1")
        finally:
            proxy.terminate()
            proxy.wait(10)
    assert stored_submission_ids(db) == [body["id"]]


def _up(client: httpx.Client, url: str) -> bool:
    try:
        return client.get(url).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.slow
def test_sqlite_backup_while_serving_and_restore(tmp_path, capsys):
    """``popup job backup`` copies a live database under load; the copy, served, holds what was stored by then."""
    import sqlite3

    from popup.cli import main

    db = tmp_path / "live.db"
    _, tokens = make_load_job(db, 40, 2, tmp_path / "frames")
    backup = tmp_path / "backup.db"
    with ServerProcess(db, log=tmp_path / "server.log") as server:
        result, load = load_in_background(server.url, list(tokens.values()), time_limit=60.0)
        assert wait_for(lambda: len(result.acknowledged) >= 20, 30.0)
        acked_before = set(result.acknowledged)
        assert main(["job", "backup", "--db", str(db), "--out", str(backup)]) == 0
        load.join(90)
        assert not load.is_alive()
        assert main(["job", "backup", "--db", str(db), "--out", str(backup)]) == 2  # no silent overwrite
    out = capsys.readouterr()
    assert "already exists" in out.err
    assert oct(backup.stat().st_mode & 0o777) == "0o600"
    con = sqlite3.connect(backup)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    at_backup = set(stored_submission_ids(backup))
    assert acked_before <= at_backup <= result.acknowledged  # a consistent moment of the live database
    assert len(result.acknowledged) == 80 and len(at_backup) < 80
    # restore: the copy put in place of a database, served: the export holds what the copy holds
    restored = tmp_path / "restored.db"
    restored.write_bytes(backup.read_bytes())
    with ServerProcess(restored, log=tmp_path / "restored.log") as server:
        auth = {"Authorization": f"Bearer {server.token}"}
        subs = httpx.get(server.url + "/api/jobs/load/submissions", headers=auth).json()["submissions"]
        assert {s["id"] for s in subs} == at_backup
        # and it takes the rest of the work: the workers' retries land in the restored database
        rest = asyncio.run(run_load(server.url, list(tokens.values()), time_limit=60.0))
        assert rest.rejected == 0
    assert set(stored_submission_ids(restored)) >= at_backup and len(stored_submission_ids(restored)) == 80


@pytest.mark.slow
def test_postgres_pg_dump_and_restore(tmp_path):
    """The documented pg_dump -Fc / pg_restore round trip, served afterwards."""
    import shutil
    import subprocess

    if shutil.which("pg_dump") is None:
        pytest.skip("pg_dump is not installed")
    url = fresh_postgres_database()
    _, tokens = make_load_job(url, 10, 2, tmp_path / "frames")
    with ServerProcess(url, log=tmp_path / "server.log") as server:
        asyncio.run(run_load(server.url, list(tokens.values()), time_limit=60.0))
    before = sorted(stored_submission_ids(url))
    assert len(before) == 20
    dump = tmp_path / "popup.dump"
    subprocess.run(["pg_dump", "-Fc", "--no-owner", "-f", str(dump), url], check=True, capture_output=True)
    target = fresh_postgres_database()
    subprocess.run(["pg_restore", "--no-owner", "--exit-on-error", "-d", target, str(dump)], check=True,
                   capture_output=True)
    with ServerProcess(target, log=tmp_path / "restored.log") as server:
        auth = {"Authorization": f"Bearer {server.token}"}
        subs = httpx.get(server.url + "/api/jobs/load/submissions", headers=auth).json()["submissions"]
    assert sorted(s["id"] for s in subs) == before


@pytest.mark.parametrize("how", ["terminate", "sigkill"])
def test_the_export_process_ends_with_the_server(tmp_path, how):
    import signal

    db = tmp_path / "e.db"
    make_load_job(db, 2, 2, tmp_path / "frames")
    server = ServerProcess(db, log=tmp_path / "server.log").start()
    assert server.proc is not None
    try:
        r = httpx.get(server.url + "/api/jobs/load/annotations", headers={"Authorization": f"Bearer {server.token}"})
        assert r.status_code == 200
        kids = _children(server.proc.pid)
        assert len(kids) == 1  # the export process
        if how == "terminate":
            server.stop()
        else:
            os.kill(server.proc.pid, signal.SIGKILL)  # the server alone, not its process group
            server.proc.wait()
        assert wait_for(lambda: not any(os.path.exists(f"/proc/{k}") and _running(k) for k in kids), 10.0)
    finally:
        server.kill()


def _running(pid: int) -> bool:
    """Alive and not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_an_unreachable_postgres_is_one_line_without_the_password(tmp_path):
    import subprocess
    import sys

    pytest.importorskip("psycopg_pool")
    r = subprocess.run([sys.executable, "-m", "popup.cli", "serve", "--db",
                        "postgresql://popup:s3cret-pw@127.0.0.1:1/popup", "--token-file", str(tmp_path / "t")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "cannot connect to PostgreSQL" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "s3cret-pw" not in r.stdout + r.stderr


def test_sqlite_writes_waiting_together_share_one_commit(tmp_path, monkeypatch):
    """16 threads submitting at once: fewer commits than submissions; a conflicting write is undone alone."""
    import random

    from popup.annotate import db as dbm
    from popup.annotate.loadgen import submission
    from popup.annotate.validation import check_submission, parse_submission

    _, tokens = make_load_job(tmp_path / "g.db", 16, 12, tmp_path / "frames")
    db = dbm.Database(tmp_path / "g.db")
    frames = [r[0] for r in db.query("SELECT id FROM frames ORDER BY idx")]
    commits = []
    real = dbm.Database.transaction

    def counted(self, wait_s=None):
        commits.append(1)
        return real(self, wait_s)
    monkeypatch.setattr(dbm.Database, "transaction", counted)
    conflicts, stored = [], []
    start = threading.Barrier(16)

    def work(token: str, seed: int) -> None:
        rng = random.Random(seed)
        start.wait()
        for f in frames:
            for attempt in range(2):  # the second, with another id, is refused; the first is kept
                body = check_submission(parse_submission(submission(f, "car-1", rng, (640, 360))), 640, 360)
                sid = f"s{seed:02d}{attempt}{f}"
                try:
                    assert db.add_submission(sid, token, f, "car-1", body)
                    stored.append(sid)
                except dbm.Conflict:
                    conflicts.append(sid)

    threads = [threading.Thread(target=work, args=(t, i)) for i, t in enumerate(tokens.values())]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    writes = 16 * 12 * 2
    print(f"\n{writes} writes in {len(commits)} commits")
    assert len(stored) == len(conflicts) == 16 * 12 and all(s[3] == "0" for s in stored)
    assert sorted(stored_submission_ids(tmp_path / "g.db")) == sorted(stored)
    assert len(commits) < writes * 0.8  # grouped (one commit per write before)


@pytest.mark.parametrize("option,value,message", [
    ("--processes", "0", "expected 1 to 64 processes"), ("--processes", "65", "expected 1 to 64 processes"),
    ("--write-timeout", "0", "expected 0.05 to 3600 seconds"), ("--header-timeout", "1e9", "expected 0.1 to 600"),
    ("--max-connections", "5", "expected 10 to 100000"),
])
def test_bad_serve_limits_are_one_line_errors(tmp_path, capsys, option, value, message):
    from popup.cli import main

    assert main(["serve", "--db", str(tmp_path / "x.db"), option, value]) == 2
    err = capsys.readouterr().err
    assert message in err and option in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.db").exists()  # refused before anything is made


def test_backup_refuses_bad_outputs(tmp_path, capsys):
    from popup.cli import main

    db = tmp_path / "b.db"
    make_load_job(db, 2, 1, tmp_path / "frames")
    for out, message in ((tmp_path / "no" / "such" / "x.db", "its folder does not exist"),
                         (db, "already exists"), (tmp_path, "already exists")):
        assert main(["job", "backup", "--db", str(db), "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
    assert main(["job", "backup", "--db", str(db), "--out", str(db), "--force"]) == 2
    assert "is the database itself" in capsys.readouterr().err
    assert main(["job", "backup", "--db", str(tmp_path / "missing.db"), "--out", str(tmp_path / "c.db")]) == 2
    assert "database not found" in capsys.readouterr().err

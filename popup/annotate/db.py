"""Storage for the annotation app: SQLite (WAL) or PostgreSQL behind one small layer.

:func:`open_db` takes a SQLite file path or a ``postgresql://`` URL.  The
schema is created by the app from :data:`MIGRATIONS`, a versioned list applied
in order and recorded in ``schema_migrations``; a database written by a newer
Popup (a version this code does not know) is refused.

Every write is one transaction committed before the function returns, so a
caller that replies after it returns has made the work durable.  SQLite runs
in WAL mode with ``synchronous=FULL``: a committed transaction survives a
SIGKILL of the server (and a power cut).  ``psycopg`` is imported only when a
PostgreSQL URL is opened.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, TypeVar

from ..errors import InputError

MIGRATIONS: list[tuple[int, str, list[str]]] = [
    (1, "jobs, frames, targets, workers, assignments, submissions", [
        """CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)""",
        """CREATE TABLE jobs (
            id TEXT PRIMARY KEY, video_id TEXT NOT NULL, fps DOUBLE PRECISION NOT NULL,
            width INTEGER NOT NULL, height INTEGER NOT NULL,
            f DOUBLE PRECISION, cx DOUBLE PRECISION, cy DOUBLE PRECISION,
            source TEXT NOT NULL, created DOUBLE PRECISION NOT NULL)""",
        """CREATE TABLE frames (
            id TEXT PRIMARY KEY, job_id TEXT NOT NULL REFERENCES jobs(id), idx INTEGER NOT NULL,
            time DOUBLE PRECISION NOT NULL, path TEXT NOT NULL, UNIQUE (job_id, idx))""",
        """CREATE TABLE targets (
            job_id TEXT NOT NULL REFERENCES jobs(id), id TEXT NOT NULL, label TEXT NOT NULL,
            length DOUBLE PRECISION NOT NULL, width DOUBLE PRECISION NOT NULL, height DOUBLE PRECISION NOT NULL,
            source TEXT NOT NULL, PRIMARY KEY (job_id, id))""",
        """CREATE TABLE workers (
            token TEXT PRIMARY KEY, job_id TEXT NOT NULL REFERENCES jobs(id), name TEXT NOT NULL,
            UNIQUE (job_id, name))""",
        """CREATE TABLE assignments (
            worker_token TEXT NOT NULL REFERENCES workers(token), frame_id TEXT NOT NULL REFERENCES frames(id),
            target_id TEXT NOT NULL, position INTEGER NOT NULL, PRIMARY KEY (worker_token, frame_id, target_id))""",
        """CREATE TABLE submissions (
            id TEXT PRIMARY KEY, worker_token TEXT NOT NULL REFERENCES workers(token),
            frame_id TEXT NOT NULL REFERENCES frames(id), target_id TEXT NOT NULL,
            body TEXT NOT NULL, created DOUBLE PRECISION NOT NULL,
            UNIQUE (worker_token, frame_id, target_id))""",
        """CREATE INDEX submissions_by_frame ON submissions (frame_id)""",
    ]),
    (2, "target boxes and ranges, closing jobs, revoking links, rejecting work, worker activity", [
        """CREATE TABLE target_boxes (
            job_id TEXT NOT NULL REFERENCES jobs(id), target_id TEXT NOT NULL,
            frame_id TEXT NOT NULL REFERENCES frames(id), state TEXT NOT NULL,
            x0 DOUBLE PRECISION, y0 DOUBLE PRECISION, x1 DOUBLE PRECISION, y1 DOUBLE PRECISION,
            PRIMARY KEY (job_id, target_id, frame_id))""",
        """CREATE TABLE target_anchors (
            job_id TEXT NOT NULL REFERENCES jobs(id), target_id TEXT NOT NULL, idx INTEGER NOT NULL,
            x0 DOUBLE PRECISION NOT NULL, y0 DOUBLE PRECISION NOT NULL,
            x1 DOUBLE PRECISION NOT NULL, y1 DOUBLE PRECISION NOT NULL, PRIMARY KEY (job_id, target_id, idx))""",
        """ALTER TABLE targets ADD COLUMN first_idx INTEGER""",
        """ALTER TABLE targets ADD COLUMN last_idx INTEGER""",
        """ALTER TABLE jobs ADD COLUMN closed DOUBLE PRECISION""",
        """ALTER TABLE jobs ADD COLUMN follow_source TEXT""",
        """ALTER TABLE jobs ADD COLUMN public_url TEXT""",
        """ALTER TABLE workers ADD COLUMN revoked DOUBLE PRECISION""",
        """ALTER TABLE workers ADD COLUMN last_seen DOUBLE PRECISION""",
        """ALTER TABLE workers ADD COLUMN platform TEXT""",
        """ALTER TABLE submissions ADD COLUMN rejected TEXT""",
    ]),
    (3, "the camera's lens, attitude, height and motion (popup job create --camera)", [
        """ALTER TABLE jobs ADD COLUMN distortion TEXT""",
        """ALTER TABLE jobs ADD COLUMN camera_pitch DOUBLE PRECISION""",
        """ALTER TABLE jobs ADD COLUMN camera_roll DOUBLE PRECISION""",
        """ALTER TABLE jobs ADD COLUMN camera_height DOUBLE PRECISION""",
        """ALTER TABLE jobs ADD COLUMN camera_moving INTEGER""",
    ]),
]
BOX_STATES = ("marked", "followed", "hidden", "out")
"""A target's state on a sampled frame: drawn by the requester, followed from a drawn box, hidden there by
the requester's word, or out of the picture (the follower lost it or it left)."""
SCHEMA_VERSION = MIGRATIONS[-1][0]


_JOB_COLUMNS = ("id, video_id, fps, width, height, f, cx, cy, source, created, closed, follow_source, public_url, "
                "distortion, camera_pitch, camera_roll, camera_height, camera_moving")


class Conflict(Exception):
    """The assignment already has a submission under another id."""


class Unavailable(Exception):
    """The database cannot answer now (locked by another writer, connection lost, pool exhausted): try again.

    ``retry_after_s`` is a hint for the client's ``Retry-After``.
    """

    def __init__(self, message: str, retry_after_s: int = 2):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class ConnectionLost(Unavailable):
    """A PostgreSQL connection broke under a statement (the pool replaces it)."""


PG_POOL_MAX = 16
"""Most PostgreSQL connections one server process holds (its pool's ``max_size``)."""
PG_POOL_WAIT_S = 10.0
"""How long a request waits for a free (or re-made) PostgreSQL connection before a 503."""
SQLITE_READ_WAIT_S = 2.0
"""How long a read waits on SQLite's lock (in WAL mode reads rarely need it) before a 503."""
SQLITE_WRITE_WAIT_S = 10.0
"""How long a write waits for another writer (this process or another) before a 503 with Retry-After."""


def _redacted(target: str) -> str:
    """A database target fit for printing: a PostgreSQL URL's password replaced by ``***``."""
    return re.sub(r"^(postgres(?:ql)?://[^:/@]*:)[^@]*@", r"\1***@", target)


T = TypeVar("T")
GROUP_MAX = 64
"""Most writes one SQLite commit makes durable together."""


class _GroupJob:
    """A write waiting for (or written by) a group commit."""

    def __init__(self, fn: Callable[[Any], Any]):
        self.fn = fn
        self.state = "queued"
        self.value: Any = None
        self.error: Exception | None = None

    def outcome(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value


class Database:
    """A connection factory plus the queries the app needs (thread-safe).

    SQLite: one connection per thread.  PostgreSQL: a ``psycopg_pool`` pool; a
    write first tests the connection it borrows, a read that meets a broken one
    is repeated on another, and a broken connection is replaced (and the pool's
    idle ones tested at once), so a database restart, a failover or a dropped
    connection costs at most the writes in flight (a 503 their clients retry),
    never a restart of the server.
    """

    def __init__(self, target: str | Path, write_wait_s: float = SQLITE_WRITE_WAIT_S):
        self.target = str(target)
        self.write_wait_s = write_wait_s
        self.shown = _redacted(self.target)
        self.postgres = self.target.startswith(("postgres://", "postgresql://"))
        self._local = threading.local()
        self._write_lock = threading.Lock()
        self._group = threading.Condition()
        self._group_queue: list[_GroupJob] = []
        self._group_leading = False
        self._pool: Any = None
        if self.postgres:
            self._open_pool()
        else:
            path = Path(self.target)
            if path.is_dir():
                raise InputError(path, "", "expected a database file, found a folder")
            path.parent.mkdir(parents=True, exist_ok=True)
            if not path.exists():  # created 0600: it holds every token (its -wal/-shm files copy the mode)
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        self._migrate()

    # --- connections ---------------------------------------------------------------

    def _open_pool(self) -> None:
        try:
            import psycopg
            from psycopg_pool import ConnectionPool
        except ImportError:
            raise InputError(None, "--db", "a PostgreSQL URL needs the 'postgresql' extra "
                                           "(pip install psycopg psycopg-pool)") from None
        try:
            psycopg.connect(self.target, connect_timeout=10).close()  # a clear error now, not a pool timeout
        except psycopg.Error as exc:
            raise InputError(None, "--db", f"cannot connect to PostgreSQL: {exc}".splitlines()[0]
                             .replace(self.target, self.shown)) from None
        # autocommit: a read is one round trip (no BEGIN/COMMIT around it); writes open their own transaction
        self._pool = ConnectionPool(self.target, min_size=1, max_size=PG_POOL_MAX, open=True, timeout=PG_POOL_WAIT_S,
                                    kwargs={"autocommit": True},
                                    reconnect_timeout=24 * 3600.0, num_workers=2, name="popup")

    def _connect(self) -> Any:
        try:
            con = sqlite3.connect(self.target, timeout=SQLITE_READ_WAIT_S, isolation_level=None,
                                  check_same_thread=False)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=FULL")
            con.execute("PRAGMA foreign_keys=ON")
            con.execute(f"PRAGMA busy_timeout={int(SQLITE_READ_WAIT_S * 1000)}")
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                raise Unavailable("the database is busy (another writer holds its lock); try again") from None
            raise InputError(self.target, "", f"not a usable SQLite database: {exc}") from None
        except sqlite3.DatabaseError as exc:
            raise InputError(self.target, "", f"not a usable SQLite database: {exc}") from None
        return con

    def _con(self) -> Any:
        con = getattr(self._local, "con", None)
        if con is None:
            con = self._local.con = self._connect()
        return con

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        con = getattr(self._local, "con", None)
        if con is not None:
            con.close()
            self._local.con = None

    def __del__(self) -> None:
        # Close the pool from the thread dropping the last reference: left to itself it is collected in one of
        # its own worker threads, which cannot join themselves.
        pool, self._pool = getattr(self, "_pool", None), None
        if pool is not None:
            pool.close(timeout=2.0)

    def _sql(self, sql: str) -> str:
        return sql.replace("?", "%s") if self.postgres else sql

    def _pg_borrow(self, checked: bool) -> Any:
        """A connection from the pool; ``checked``: one that has just answered (else a broken one may come)."""
        import psycopg
        from psycopg_pool import ConnectionPool, PoolTimeout

        for _ in range(PG_POOL_MAX + 2):  # at most every pooled connection is broken
            try:
                con = self._pool.getconn()
            except PoolTimeout:
                raise Unavailable("no database connection free or the database is unreachable; try again",
                                  retry_after_s=5) from None
            if not checked:
                return con
            try:
                ConnectionPool.check_connection(con)
                return con
            except psycopg.Error:
                self._lost(con)
        raise Unavailable("the database connections keep failing; try again", retry_after_s=5)

    def _lost(self, con: Any) -> None:
        """Give a broken connection back (the pool replaces it) and have the pool test its idle ones now."""
        self._pool.putconn(con)
        self._pool.check()

    @contextmanager
    def _pg_connection(self, checked: bool = False) -> Iterator[Any]:
        """A pooled (autocommit) connection; a lost connection is :class:`ConnectionLost`."""
        import psycopg

        con = self._pg_borrow(checked)
        try:
            yield con
        except psycopg.OperationalError as exc:
            self._lost(con)
            con = None
            raise ConnectionLost(f"the database connection was lost ({str(exc).splitlines()[0]}); try again") \
                from None
        finally:
            if con is not None:
                self._pool.putconn(con)

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        if self.postgres:
            for attempt in range(PG_POOL_MAX + 2):  # a read is safe to repeat on another connection
                try:
                    with self._pg_connection() as con:
                        cur = con.execute(self._sql(sql), tuple(params))
                        return cur.fetchall() if cur.description else []
                except ConnectionLost:
                    if attempt == PG_POOL_MAX + 1:
                        raise
            raise AssertionError("unreachable")
        try:
            cur = self._con().execute(sql, tuple(params))
            return cur.fetchall() if cur.description else []
        except sqlite3.OperationalError as exc:
            if "locked" in str(exc) or "busy" in str(exc):
                raise Unavailable("the database is busy (another writer holds its lock); try again") from None
            raise

    @contextmanager
    def transaction(self, wait_s: float | None = None) -> Iterator[Any]:
        """One committed write transaction; yields ``execute(sql, params)``.

        Waits at most ``wait_s`` (default: the database's ``write_wait_s``) for another writer (SQLite),
        then raises :class:`Unavailable`.
        """
        if self.postgres:
            with self._pg_connection(checked=True) as con, con.transaction():

                def pg_execute(sql: str, params: Sequence[Any] = ()) -> list[tuple]:
                    cur = con.execute(self._sql(sql), tuple(params))
                    return cur.fetchall() if cur.description else []

                yield pg_execute
            return
        wait_s = self.write_wait_s if wait_s is None else wait_s
        con = self._con()
        busy = Unavailable("the database is busy (another writer holds its lock); try again",
                           retry_after_s=max(1, round(wait_s)))
        t0 = time.monotonic()
        if not self._write_lock.acquire(timeout=wait_s):
            raise busy
        try:
            left_ms = max(int((wait_s - (time.monotonic() - t0)) * 1000), 1)
            try:
                con.execute(f"PRAGMA busy_timeout={left_ms}")
                con.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                if "locked" in str(exc) or "busy" in str(exc):
                    raise busy from None
                raise
            finally:
                con.execute(f"PRAGMA busy_timeout={int(SQLITE_READ_WAIT_S * 1000)}")

            def execute(sql: str, params: Sequence[Any] = ()) -> list[tuple]:
                cur = con.execute(sql, tuple(params))
                return cur.fetchall() if cur.description else []

            try:
                yield execute
            except BaseException:
                con.execute("ROLLBACK")
                raise
            try:
                con.execute("COMMIT")
            except sqlite3.OperationalError as exc:  # nothing was committed: leave the connection usable
                with suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                if "locked" in str(exc) or "busy" in str(exc):
                    raise busy from None
                raise
        finally:
            self._write_lock.release()

    def _migrate(self) -> None:
        """Apply the missing :data:`MIGRATIONS` in one transaction (serialised between processes)."""
        try:
            with self.transaction(wait_s=60.0) as ex:
                if self.postgres:
                    ex("SELECT pg_advisory_xact_lock(7204261)")  # two servers starting at once migrate once
                ex("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, "
                   "applied DOUBLE PRECISION NOT NULL)")
                done = {r[0] for r in ex("SELECT version FROM schema_migrations")}
                newer = [v for v in done if v > SCHEMA_VERSION]
                if newer:
                    raise InputError(self.target, "", f"database schema version {max(newer)} is newer than this "
                                                      f"Popup ({SCHEMA_VERSION}); upgrade Popup")
                for version, name, statements in MIGRATIONS:
                    if version in done:
                        continue
                    for stmt in statements:
                        ex(stmt)
                    ex("INSERT INTO schema_migrations (version, name, applied) VALUES (?, ?, ?)",
                       (version, name, time.time()))
                    if version == 1:
                        ex("INSERT INTO meta (key, value) VALUES (?, ?)",
                           ("requester_token", secrets.token_urlsafe(24)))
        except sqlite3.DatabaseError as exc:
            raise InputError(self.target, "", f"not a usable SQLite database: {exc}") from None

    # --- queries ---------------------------------------------------------------------

    def schema_version(self) -> int:
        return max(r[0] for r in self.query("SELECT version FROM schema_migrations"))

    def requester_token(self) -> str:
        return self.query("SELECT value FROM meta WHERE key = ?", ("requester_token",))[0][0]

    def jobs(self) -> list[dict[str, Any]]:
        rows = self.query("SELECT " + _JOB_COLUMNS + " FROM jobs ORDER BY created")
        return [_job(r) for r in rows]

    def job(self, job_id: str) -> dict[str, Any] | None:
        rows = self.query("SELECT " + _JOB_COLUMNS + " FROM jobs WHERE id = ?",
                          (job_id,))
        return _job(rows[0]) if rows else None

    def frames(self, job_id: str) -> list[dict[str, Any]]:
        rows = self.query("SELECT id, idx, time, path FROM frames WHERE job_id = ? ORDER BY idx", (job_id,))
        return [{"id": r[0], "index": r[1], "time": r[2], "path": r[3]} for r in rows]

    def frame(self, frame_id: str) -> dict[str, Any] | None:
        rows = self.query("SELECT id, job_id, idx, time, path FROM frames WHERE id = ?", (frame_id,))
        if not rows:
            return None
        r = rows[0]
        return {"id": r[0], "job_id": r[1], "index": r[2], "time": r[3], "path": r[4]}

    def targets(self, job_id: str) -> list[dict[str, Any]]:
        rows = self.query("SELECT id, label, length, width, height, source, first_idx, last_idx FROM targets "
                          "WHERE job_id = ? ORDER BY id", (job_id,))
        return [{"id": r[0], "label": r[1], "dimensions": {"length": r[2], "width": r[3], "height": r[4]},
                 "source": r[5], "first": r[6], "last": r[7]} for r in rows]

    def workers(self, job_id: str) -> list[dict[str, Any]]:
        rows = self.query("SELECT token, name FROM workers WHERE job_id = ? ORDER BY name", (job_id,))
        return [{"token": r[0], "name": r[1]} for r in rows]

    def worker(self, token: str) -> dict[str, Any] | None:
        rows = self.query("SELECT token, job_id, name, revoked, last_seen, platform FROM workers WHERE token = ?",
                          (token,))
        return _worker(rows[0]) if rows else None

    def workers_detail(self, job_id: str) -> list[dict[str, Any]]:
        rows = self.query("SELECT token, job_id, name, revoked, last_seen, platform FROM workers WHERE job_id = ? "
                          "ORDER BY name", (job_id,))
        return [_worker(r) for r in rows]

    def worker_by_name(self, job_id: str, name: str) -> dict[str, Any] | None:
        rows = self.query("SELECT token, job_id, name, revoked, last_seen, platform FROM workers "
                          "WHERE job_id = ? AND name = ?", (job_id, name))
        return _worker(rows[0]) if rows else None

    def touch_worker(self, token: str, platform: dict[str, str] | None = None, every_s: float = 20.0) -> None:
        """Record the worker's last activity (at most once per ``every_s``) and, once, their platform ids.

        Best effort: when another writer holds the lock this is skipped rather than keep a read waiting
        (the platform ids are then recorded on a later call).
        """
        now = time.time()
        try:
            with self.transaction(wait_s=0.25) as ex:
                if platform:
                    ex("UPDATE workers SET platform = ? WHERE token = ? AND platform IS NULL",
                       (json.dumps(platform, sort_keys=True), token))
                ex("UPDATE workers SET last_seen = ? WHERE token = ? AND (last_seen IS NULL OR last_seen < ?)",
                   (now, token, now - every_s))
        except Unavailable:
            pass

    def revoke_worker(self, token: str) -> None:
        with self.transaction() as ex:
            ex("UPDATE workers SET revoked = ? WHERE token = ? AND revoked IS NULL", (time.time(), token))

    def close_job(self, job_id: str) -> None:
        with self.transaction() as ex:
            ex("UPDATE jobs SET closed = ? WHERE id = ? AND closed IS NULL", (time.time(), job_id))

    def set_follow_source(self, job_id: str, source: dict[str, Any]) -> None:
        with self.transaction() as ex:
            ex("UPDATE jobs SET follow_source = ? WHERE id = ?", (json.dumps(source), job_id))

    def set_public_url(self, job_id: str, url: str) -> None:
        """The address workers reach the server at (used for the links; never the request's Host header)."""
        with self.transaction() as ex:
            ex("UPDATE jobs SET public_url = ? WHERE id = ?", (url, job_id))

    # --- target boxes --------------------------------------------------------------------

    def anchors(self, job_id: str, target_id: str) -> dict[int, tuple[float, float, float, float]]:
        """The requester's boxes of a target: source frame number -> ``(x0, y0, x1, y1)`` [px]."""
        rows = self.query("SELECT idx, x0, y0, x1, y1 FROM target_anchors WHERE job_id = ? AND target_id = ? "
                          "ORDER BY idx", (job_id, target_id))
        return {r[0]: (r[1], r[2], r[3], r[4]) for r in rows}

    def set_anchor(self, job_id: str, target_id: str, idx: int,
                   box: tuple[float, float, float, float] | None) -> None:
        """Add, replace or (``box`` None) remove a requester's box on source frame ``idx``."""
        with self.transaction() as ex:
            ex("DELETE FROM target_anchors WHERE job_id = ? AND target_id = ? AND idx = ?", (job_id, target_id, idx))
            if box is not None:
                ex("INSERT INTO target_anchors (job_id, target_id, idx, x0, y0, x1, y1) VALUES (?, ?, ?, ?, ?, ?, ?)",
                   (job_id, target_id, idx, *box))

    def target_boxes(self, job_id: str) -> dict[tuple[str, str], dict[str, Any]]:
        """``(target id, frame id) -> {"state", "box"}`` of every sampled frame with a known state."""
        rows = self.query("SELECT target_id, frame_id, state, x0, y0, x1, y1 FROM target_boxes WHERE job_id = ?",
                          (job_id,))
        return {(r[0], r[1]): {"state": r[2], "box": None if r[3] is None else [r[3], r[4], r[5], r[6]]}
                for r in rows}

    def set_target_boxes(self, job_id: str, target_id: str, states: dict[str, tuple[str, Any]],
                         keep_hidden: bool = True) -> None:
        """Replace a target's states per frame id: ``{frame id: (state, box or None)}``.

        With ``keep_hidden``, frames the requester marked hidden stay hidden.
        """
        with self.transaction() as ex:
            hidden = {r[0] for r in ex("SELECT frame_id FROM target_boxes WHERE job_id = ? AND target_id = ? "
                                       "AND state = 'hidden'", (job_id, target_id))} if keep_hidden else set()
            ex("DELETE FROM target_boxes WHERE job_id = ? AND target_id = ?", (job_id, target_id))
            for fid, (state, box) in states.items():
                if state not in BOX_STATES:
                    raise ValueError(f"unknown box state {state!r}")
                if fid in hidden:
                    state = "hidden"
                b = box if box is not None else (None, None, None, None)
                ex("INSERT INTO target_boxes (job_id, target_id, frame_id, state, x0, y0, x1, y1) "
                   "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (job_id, target_id, fid, state, *b))

    def set_hidden(self, job_id: str, target_id: str, frame_id: str, hidden: bool) -> None:
        """Mark a target hidden on a frame (or undo it: the frame's state is then found by following again)."""
        with self.transaction() as ex:
            ex("DELETE FROM target_boxes WHERE job_id = ? AND target_id = ? AND frame_id = ? AND state = 'hidden'",
               (job_id, target_id, frame_id))
            if hidden:
                ex("DELETE FROM target_boxes WHERE job_id = ? AND target_id = ? AND frame_id = ?",
                   (job_id, target_id, frame_id))
                ex("INSERT INTO target_boxes (job_id, target_id, frame_id, state) VALUES (?, ?, ?, 'hidden')",
                   (job_id, target_id, frame_id))

    def set_range(self, job_id: str, target_id: str, first: int | None, last: int | None) -> None:
        """The first and last source frame number of a target (None: from the start / to the end)."""
        with self.transaction() as ex:
            ex("UPDATE targets SET first_idx = ?, last_idx = ? WHERE job_id = ? AND id = ?",
               (first, last, job_id, target_id))

    # --- rejecting ---------------------------------------------------------------------------

    def reject_submission(self, sub_id: str, reason: str) -> bool:
        """Reject a stored submission (left out of the export); False when there is no such submission."""
        with self.transaction() as ex:
            if not ex("SELECT 1 FROM submissions WHERE id = ?", (sub_id,)):
                return False
            ex("UPDATE submissions SET rejected = ? WHERE id = ?", (reason, sub_id))
        return True

    def assignments(self, token: str) -> list[dict[str, Any]]:
        rows = self.query(
            "SELECT a.frame_id, f.idx, a.target_id, a.position, s.id FROM assignments a "
            "JOIN frames f ON f.id = a.frame_id "
            "LEFT JOIN submissions s ON s.worker_token = a.worker_token AND s.frame_id = a.frame_id "
            "AND s.target_id = a.target_id WHERE a.worker_token = ? ORDER BY a.position", (token,))
        return [{"frame": r[0], "index": r[1], "target": r[2], "position": r[3], "submission": r[4]} for r in rows]

    def is_assigned(self, token: str, frame_id: str, target_id: str | None = None) -> bool:
        if target_id is None:
            rows = self.query("SELECT 1 FROM assignments WHERE worker_token = ? AND frame_id = ?", (token, frame_id))
        else:
            rows = self.query("SELECT 1 FROM assignments WHERE worker_token = ? AND frame_id = ? AND target_id = ?",
                              (token, frame_id, target_id))
        return bool(rows)

    def all_assignments(self, job_id: str) -> list[tuple[str, str, str]]:
        """``(worker name, frame id, target id)`` of every assignment in a job."""
        rows = self.query("SELECT w.name, a.frame_id, a.target_id FROM assignments a "
                          "JOIN workers w ON w.token = a.worker_token WHERE w.job_id = ?", (job_id,))
        return [(r[0], r[1], r[2]) for r in rows]

    def submissions(self, job_id: str) -> list[dict[str, Any]]:
        """Every stored submission of a job, rejected ones included (``rejected``: the reason, else None)."""
        rows = self.query(
            "SELECT s.id, w.name, f.idx, s.target_id, s.body, s.created, s.frame_id, s.rejected FROM submissions s "
            "JOIN workers w ON w.token = s.worker_token JOIN frames f ON f.id = s.frame_id "
            "WHERE w.job_id = ? ORDER BY f.idx, w.name, s.target_id", (job_id,))
        return [{"id": r[0], "worker": r[1], "frame": r[2], "target": r[3], "body": json.loads(r[4]),
                 "created": r[5], "frame_id": r[6], "rejected": r[7]} for r in rows]

    def submission_job(self, sub_id: str) -> str | None:
        rows = self.query("SELECT w.job_id FROM submissions s JOIN workers w ON w.token = s.worker_token "
                          "WHERE s.id = ?", (sub_id,))
        return rows[0][0] if rows else None

    def add_submission(self, sub_id: str, token: str, frame_id: str, target_id: str, body: dict[str, Any]) -> bool:
        """Store a submission (and the worker's activity); True if new, False if this id was stored before.

        Raises :class:`Conflict` when the assignment already holds a different submission, or this id
        was stored with a different body.  Two servers racing to insert the same row end the same way:
        the loser's unique-key violation is looked at again and answered as the retry or conflict it is.
        """
        text = json.dumps(body, sort_keys=True, allow_nan=False)

        def store(ex: Any) -> bool:
            if self._prior(ex, sub_id, token, frame_id, target_id, text):
                return False
            now = time.time()
            ex("INSERT INTO submissions (id, worker_token, frame_id, target_id, body, created) "
               "VALUES (?, ?, ?, ?, ?, ?)", (sub_id, token, frame_id, target_id, text, now))
            ex("UPDATE workers SET last_seen = ? WHERE token = ?", (now, token))
            return True

        try:
            return self.grouped_write(store)
        except Exception as exc:
            if not _is_unique_violation(exc):
                raise
            with self.transaction() as ex:
                if self._prior(ex, sub_id, token, frame_id, target_id, text):
                    return False
            raise Conflict("this frame was already submitted for this vehicle") from None

    def grouped_write(self, fn: Callable[[Any], T]) -> T:
        """``fn(execute)`` in a write transaction, on SQLite shared with the other threads' waiting writes.

        One commit (an fsync: 0.9-2 ms on the test machine, and 84% of the time a submission held the
        lock under load) then makes a whole group durable; each write runs in its own savepoint, so one
        that raises is undone alone and gets its exception, the others are committed.  It returns only
        after the commit.
        """
        if self.postgres:
            with self.transaction() as ex:
                return fn(ex)
        job = _GroupJob(fn)
        deadline = time.monotonic() + self.write_wait_s
        with self._group:
            self._group_queue.append(job)
            while job.state != "done":
                if not self._group_leading and job.state == "queued":
                    self._group_leading = True
                    break
                left = deadline - time.monotonic()
                if left <= 0 and job.state == "queued":
                    self._group_queue.remove(job)
                    raise Unavailable("the database is busy (another writer holds its lock); try again")
                self._group.wait(timeout=max(left, 0.05))
            else:
                return job.outcome()
        try:  # this thread leads: it writes groups until its own job is written
            while job.state != "done":
                with self._group:
                    batch, self._group_queue = self._group_queue[:GROUP_MAX], self._group_queue[GROUP_MAX:]
                    for j in batch:
                        j.state = "running"
                self._write_group(batch, max(deadline - time.monotonic(), 0.05))
                with self._group:
                    self._group.notify_all()
        finally:
            with self._group:
                self._group_leading = False
                self._group.notify_all()
        return job.outcome()

    def _write_group(self, batch: list[_GroupJob], wait_s: float) -> None:
        try:
            with self.transaction(wait_s=wait_s) as ex:
                for j in batch:
                    ex("SAVEPOINT one_write")
                    try:
                        j.value = j.fn(ex)
                    except Exception as exc:
                        ex("ROLLBACK TO one_write")
                        j.error = exc
                    ex("RELEASE one_write")
        except Exception as exc:  # nothing of the group was committed
            for j in batch:
                j.error, j.value = exc, None
        for j in batch:
            j.state = "done"

    @staticmethod
    def _prior(ex: Any, sub_id: str, token: str, frame_id: str, target_id: str, text: str) -> bool:
        """True if exactly this submission is stored; :class:`Conflict` if another holds its id or assignment."""
        prior = ex("SELECT id, worker_token, frame_id, target_id, body FROM submissions WHERE id = ? OR "
                   "(worker_token = ? AND frame_id = ? AND target_id = ?)", (sub_id, token, frame_id, target_id))
        for pid, ptoken, pframe, ptarget, pbody in prior:
            if pid == sub_id and (ptoken, pframe, ptarget) == (token, frame_id, target_id):
                if pbody != text:
                    raise Conflict("this submission was already stored with different lines (from another "
                                   "tab or device?); the stored one is kept")
                return True
            if pid == sub_id:
                raise Conflict("this submission id is already used for another assignment")
            raise Conflict("this frame was already submitted for this vehicle")
        return False

    def create_job(self, job: dict[str, Any], frames: list[dict[str, Any]], targets: list[dict[str, Any]],
                   workers: list[str], assignments: list[tuple[int, int, str]]) -> dict[str, str]:
        """Insert a whole job in one transaction; returns worker name -> token.

        ``assignments`` holds ``(worker number, frame number, target id)`` with numbers indexing the lists.
        ``job`` may hold the lens ``distortion`` (its JSON object), ``camera_pitch``, ``camera_roll`` [rad],
        ``camera_height`` [m] and ``camera_moving`` (missing: unknown).
        """
        tokens = {name: secrets.token_urlsafe(18) for name in workers}
        with self.transaction() as ex:
            lens, moving = job.get("distortion"), job.get("camera_moving")
            ex("INSERT INTO jobs (id, video_id, fps, width, height, f, cx, cy, source, created, distortion, "
               "camera_pitch, camera_roll, camera_height, camera_moving) "
               "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
               (job["id"], job["video_id"], job["fps"], job["width"], job["height"], job["f"], job["cx"], job["cy"],
                job["source"], time.time(), None if lens is None else json.dumps(lens, allow_nan=False),
                job.get("camera_pitch"), job.get("camera_roll"), job.get("camera_height"),
                None if moving is None else int(moving)))
            for fr in frames:
                ex("INSERT INTO frames (id, job_id, idx, time, path) VALUES (?, ?, ?, ?, ?)",
                   (fr["id"], job["id"], fr["index"], fr["time"], fr["path"]))
            for t in targets:
                d = t["dimensions"]
                ex("INSERT INTO targets (job_id, id, label, length, width, height, source) "
                   "VALUES (?, ?, ?, ?, ?, ?, ?)",
                   (job["id"], t["id"], t["label"], d["length"], d["width"], d["height"], t["source"]))
            for name in workers:
                ex("INSERT INTO workers (token, job_id, name) VALUES (?, ?, ?)", (tokens[name], job["id"], name))
            for pos, (w, f, tid) in enumerate(assignments):
                ex("INSERT INTO assignments (worker_token, frame_id, target_id, position) VALUES (?, ?, ?, ?)",
                   (tokens[workers[w]], frames[f]["id"], tid, pos))
        return tokens


def _is_unique_violation(exc: Exception) -> bool:
    """A duplicate primary or unique key, from SQLite or PostgreSQL."""
    if isinstance(exc, sqlite3.IntegrityError):
        return "UNIQUE" in str(exc) or "PRIMARY KEY" in str(exc)
    return getattr(exc, "sqlstate", None) == "23505"


def _job(r: tuple) -> dict[str, Any]:
    return {"id": r[0], "video_id": r[1], "fps": r[2], "width": r[3], "height": r[4], "f": r[5], "cx": r[6],
            "cy": r[7], "source": r[8], "created": r[9], "closed": r[10],
            "follow_source": json.loads(r[11]) if r[11] else None, "public_url": r[12],
            "distortion": json.loads(r[13]) if r[13] else None, "camera_pitch": r[14], "camera_roll": r[15],
            "camera_height": r[16], "camera_moving": None if r[17] is None else bool(r[17])}


def _worker(r: tuple) -> dict[str, Any]:
    return {"token": r[0], "job_id": r[1], "name": r[2], "revoked": r[3], "last_seen": r[4],
            "platform": json.loads(r[5]) if r[5] else None}


def open_db(target: str | Path, write_wait_s: float = SQLITE_WRITE_WAIT_S) -> Database:
    """Open (and create or migrate) the database at a SQLite path or PostgreSQL URL."""
    return Database(target, write_wait_s)

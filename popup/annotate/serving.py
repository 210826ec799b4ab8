"""How ``popup serve`` faces the network: connection limits, slow clients, the requester token's file.

uvicorn's own limits (:data:`UVICORN_LIMITS`) cap connections, idle keep-alive
time and header size; :class:`SlowClientGuard` adds what uvicorn lacks: a
connection that has not sent a whole request head within the header timeout
(a half-open or trickling client) is closed, so such clients cannot hold the
process's file descriptors.
"""

from __future__ import annotations

import asyncio
import os
import resource
from pathlib import Path
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

HEADER_TIMEOUT_ENV = "POPUP_HEADER_TIMEOUT_S"
"""Environment variable carrying ``--header-timeout`` to every server process."""
HEADER_TIMEOUT_S = 10.0
MAX_CONNECTIONS = 1000
"""Default ``--max-connections``: open connections (and running requests) above it are answered 503."""
UVICORN_LIMITS: dict[str, Any] = {
    "timeout_keep_alive": 5,  # [s] an idle keep-alive connection is closed
    "h11_max_incomplete_event_size": 16 * 1024,  # [bytes] request line and headers
    "backlog": 2048,
}


class SlowClientGuard(H11Protocol):
    """uvicorn's h11 protocol, closing a connection whose first request head is not complete in time."""

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        timeout = float(os.environ.get(HEADER_TIMEOUT_ENV, HEADER_TIMEOUT_S))
        self._head_timer = self.loop.call_later(timeout, self._head_deadline)

    def _head_deadline(self) -> None:
        if self.cycle is None and not self.transport.is_closing():  # not one whole request head yet
            self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self._head_timer.cancel()
        super().connection_lost(exc)


def raise_file_limit(want: int = 65536) -> int:
    """Raise this process's open-file limit towards ``want`` (within the hard limit); returns the new soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    new = want if hard == resource.RLIM_INFINITY else min(want, hard)
    if new > soft:
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        return new
    return soft


def token_file(db_target: str, given: Path | None) -> Path:
    """Where the requester token is written: ``given``, ``<db>.token`` beside a SQLite file, else the cwd."""
    if given is not None:
        return given
    if db_target.startswith(("postgres://", "postgresql://")):
        return Path("popup-requester.token")
    return Path(db_target + ".token")


def write_token(path: Path, token: str) -> None:
    """Write the token readable by its owner only (0600), replacing any older file atomically."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (token + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def shown_token(token: str) -> str:
    """The first characters of a token: enough to tell tokens apart, too few to use one."""
    return token[:6] + "..."

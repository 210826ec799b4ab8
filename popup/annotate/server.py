"""Run ``popup serve`` as a child process (for tests, benchmarks and scripts).

:class:`ServerProcess` starts the server on a free loopback port, waits until
``/healthz`` answers, and can be killed hard (SIGKILL) and restarted on the
same database and port.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    def __init__(self, db: str | Path, port: int | None = None, log: Path | None = None,
                 extra: tuple[str, ...] = ()):
        self.db, self.port = str(db), port or free_port()
        self.extra = tuple(extra)
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        self.proc: subprocess.Popen | None = None
        self.token: str | None = None
        self.banner: list[str] = []

    def start(self, timeout: float = 20.0) -> ServerProcess:
        out = open(self.log, "ab") if self.log else subprocess.DEVNULL  # noqa: SIM115 (the child keeps it)
        extra = self.extra
        if self.db.startswith(("postgres://", "postgresql://")) and "--token-file" not in extra:
            # not ./popup-requester.token: beside the log, or in a folder of its own
            folder = self.log.parent if self.log else Path(tempfile.mkdtemp(prefix="popup-serve-"))
            extra = (*extra, "--token-file", str(folder / f"requester-{self.port}.token"))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "popup.cli", "serve", "--db", self.db, "--host", "127.0.0.1",
             "--port", str(self.port), *extra], stdout=subprocess.PIPE, stderr=out,
            env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        self.banner = [self.proc.stdout.readline().decode() for _ in range(3)]
        for line in self.banner:
            m = re.match(r"requester token: \S+ \(in full in (.+), readable by you only\)$", line.strip())
            if m:
                self.token = Path(m.group(1)).read_text().strip()
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"popup serve exited with code {self.proc.returncode}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError("popup serve did not come up")

    def kill(self) -> None:
        """SIGKILL to the server and its processes: no shutdown handlers, no flushing; what is committed survives."""
        if self.proc and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)  # its own session: this group is only the server's
            self.proc.wait()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> ServerProcess:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

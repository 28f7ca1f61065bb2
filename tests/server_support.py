"""``tpq serve`` as a real subprocess on a free loopback port, for the fault tests and the load
script (``scripts/load_test.py``): start, wait until healthy, SIGKILL, restart on the same
database; and ``tpq worker`` processes beside it. Output goes to log files (a full pipe would
stall the process)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

__all__ = ["Server", "free_port", "start_worker", "stop_processes"]


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``python -m app.cli serve`` (the ``tpq`` entry point) over the SQLite file ``db_path``, or
    over the database ``database`` (any SQLAlchemy URL) when it is given."""

    def __init__(self, db_path: Path, log_path: Path, *, workers: int = 0,
                 port: int | None = None, env: dict[str, str] | None = None,
                 database: str | None = None, args: tuple[str, ...] = ()) -> None:
        """``args``: more ``tpq serve`` flags (e.g. ``("--no-workers",)``)."""
        self.db_path, self.log_path, self.workers = Path(db_path), Path(log_path), workers
        self.args = tuple(args)
        self.database = database or f"sqlite:///{self.db_path}"
        self.port = port if port is not None else free_port()
        self.env = env or {}
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        # no --host: the default (loopback) is what is served
        return [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port),
                "--db", self.database, "--workers", str(self.workers),
                "--log-level", "warning", *self.args]

    def spawn(self) -> subprocess.Popen[bytes]:
        """Start the process without waiting for it (see :meth:`start`)."""
        assert self.proc is None or self.proc.poll() is not None, "already running"
        log = self.log_path.open("ab")
        env = os.environ | {"PYTHONUNBUFFERED": "1"} | self.env
        root = Path(__file__).resolve().parents[1]
        self.proc = subprocess.Popen(self.command(), stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env, cwd=root)
        log.close()
        self.starts += 1
        return self.proc

    def start(self, timeout: float = 90.0) -> None:
        """Start and return once ``GET /api/v1/health`` answers 200."""
        proc = self.spawn()
        deadline = time.monotonic() + timeout
        with httpx.Client(base_url=self.url, timeout=2.0) as c:
            while True:
                if proc.poll() is not None:
                    raise RuntimeError(f"tpq serve exited with {proc.returncode}:\n{self.log()[-3000:]}")
                try:
                    if c.get("/api/v1/health").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    self.kill()
                    raise RuntimeError(f"tpq serve not healthy after {timeout} s:\n{self.log()[-3000:]}")
                time.sleep(0.05)

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs, as in a power cut of the process."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait()

    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM (a clean shutdown), SIGKILL if it takes longer than ``timeout``."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


def start_worker(url: str, log_path: Path, stalled_after: float, *args: str,
                 env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """``tpq worker --db url --stalled-after S [args]`` writing to ``log_path``, with ``env``
    added to the environment."""
    root = Path(__file__).resolve().parents[1]
    with Path(log_path).open("wb") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker", "--db", url, "--stalled-after",
             str(stalled_after), *args], stdout=log, stderr=subprocess.STDOUT, cwd=root,
            env=os.environ | (env or {}))


def stop_processes(procs: list[subprocess.Popen[bytes]], timeout: float = 30.0) -> None:
    """SIGTERM every process still running, then wait; SIGKILL one that takes longer."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()


def long_poll_query(c: httpx.Client, sid: str, headers: dict[str, str],
                    deadline_s: float = 120.0) -> dict[str, Any]:
    """The session's current query from a real server, long-polling (5 s at a time) until it
    is posed; fails after ``deadline_s`` seconds."""
    deadline = time.monotonic() + deadline_s
    while True:
        r = c.get(f"/api/v1/sessions/{sid}/query", headers=headers, params={"wait": 5})
        if r.status_code == 200:
            return r.json()
        assert r.status_code == 202, r.text
        assert time.monotonic() < deadline, "no query came"

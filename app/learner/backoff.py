"""When the embedded learner tries a session's advance again after a passing fault (the storage
refused a write, the database went away, a worker was lost): after :func:`app.sessions.storage.retry_delay`
of the faults it met in a row (0.5 s, doubling up to 30 s, with jitter), from a thread of its own.
(The job backend leaves this to procrastinate's retry of the job and to the re-derivation.)"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable

from app.sessions.storage import retry_delay

__all__ = ["Backoff"]


class Backoff:
    """Calls ``due(session_id)`` once a session's backoff has passed (one pending retry per
    session at a time)."""

    def __init__(self, due: Callable[[str], None]) -> None:
        self._due = due
        #: session id -> passing faults its advance met in a row (the backoff's attempt)
        self._attempts: dict[str, int] = {}
        #: (when, session id) of the advances to try again, and when each session's is due
        self._heap: list[tuple[float, str]] = []
        self._at: dict[str, float] = {}
        self._wake = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="tpq-retry", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def later(self, session_id: str) -> float:
        """Try the session again after its backoff; returns the delay."""
        with self._wake:
            if session_id in self._at:  # one retry per session at a time
                return max(0.0, self._at[session_id] - time.monotonic())
            attempt = self._attempts.get(session_id, 0)
            self._attempts[session_id] = attempt + 1
            delay = retry_delay(attempt, session_id)
            self._at[session_id] = due = time.monotonic() + delay
            heapq.heappush(self._heap, (due, session_id))
            self._wake.notify()
        return delay

    def succeeded(self, session_id: str) -> None:
        """The session's advance went through: its next fault starts the backoff afresh."""
        self._attempts.pop(session_id, None)

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and (
                        not self._heap or self._heap[0][0] > time.monotonic()):
                    self._wake.wait(self._heap[0][0] - time.monotonic() if self._heap else None)
                if self._stopping:
                    return
                _, session_id = heapq.heappop(self._heap)
                del self._at[session_id]
            self._due(session_id)

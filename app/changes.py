"""Who is told when the learner wrote something for a session: a counter per session, and the
threads and event-loop waiters (long polls) that wait for it to move.

The learner calls :meth:`SessionChanges.notify` after each write; a waiter reads
:meth:`~SessionChanges.generation` *before* it reads the database, then waits for the counter to
move on from it, so no write between the read and the wait is missed. A long poll waits on the
event loop (woken with ``call_soon_threadsafe``), holding no thread; ``tpq run`` and the tests
wait in a thread (:meth:`~SessionChanges.block`).
"""

from __future__ import annotations

import asyncio
import threading
import time

__all__ = ["SessionChanges"]

_Waiter = tuple[asyncio.AbstractEventLoop, "asyncio.Future[None]"]


def _wake(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


class SessionChanges:
    """Per-session change counters with thread and event-loop waiters. Thread-safe."""

    def __init__(self) -> None:
        self._changed = threading.Condition()
        self._generations: dict[str, int] = {}
        self._waiters: dict[str, set[_Waiter]] = {}

    def generation(self, session_id: str) -> int:
        """Bumped after every write of the learner for ``session_id``."""
        return self._generations.get(session_id, 0)

    def notify(self, session_id: str) -> None:
        """The learner wrote for ``session_id``: wake whoever waits for it."""
        with self._changed:
            self._generations[session_id] = self._generations.get(session_id, 0) + 1
            self._changed.notify_all()
            waiting = self._waiters.pop(session_id, set())
        for loop, waiter in waiting:
            try:
                loop.call_soon_threadsafe(_wake, waiter)
            except RuntimeError:  # its event loop is closed: nobody waits any more
                pass

    def forget(self, session_id: str) -> None:
        """The session is gone (a waiter still waiting wakes at its next timeout)."""
        with self._changed:
            self._generations.pop(session_id, None)

    def block(self, session_id: str, seen: int, deadline: float) -> bool:
        """In a thread: wait until the generation moves on from ``seen`` or the monotonic clock
        passes ``deadline``; returns whether it moved."""
        with self._changed:
            while self.generation(session_id) == seen:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
        return True

    async def wait(self, session_id: str, seen: int, timeout: float) -> None:
        """On the event loop: return once the generation moved on from ``seen``, or after
        ``timeout`` seconds."""
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        entry = (loop, waiter)
        with self._changed:
            if self.generation(session_id) != seen:
                return
            self._waiters.setdefault(session_id, set()).add(entry)
        try:
            await asyncio.wait_for(waiter, timeout)
        except TimeoutError:
            pass
        finally:
            with self._changed:
                waiting = self._waiters.get(session_id)
                if waiting is not None:
                    waiting.discard(entry)
                    if not waiting:
                        del self._waiters[session_id]

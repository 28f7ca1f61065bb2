"""Who is told when the learner wrote something for a session: a counter per session, and the
threads and event-loop waiters (long polls) that wait for it to move.

The learner calls :meth:`SessionChanges.notify` after each write; a waiter reads
:meth:`~SessionChanges.generation` *before* it reads the database, then waits for the counter to
move on from it, so no write between the read and the wait is missed. A long poll waits on the
event loop (woken with ``call_soon_threadsafe``), holding no thread; ``tpq run`` and the tests
wait in a thread (:meth:`~SessionChanges.block`). :meth:`~SessionChanges.poll` is the one long
poll of the web app: read, and while the result is not ready, wait for the next write.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

__all__ = ["SessionChanges"]

T = TypeVar("T")
#: seconds between two reads of a long poll that hears of no write (another process may write
#: to the same database without telling this one)
POLL_EVERY_S = 1.0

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

    async def poll(self, session_id: str, read: Callable[[], Awaitable[T]], ready: Callable[[T], bool],
                   wait: float, disconnected: Callable[[], Awaitable[bool]] | None = None,
                   every: float = POLL_EVERY_S) -> T:
        """A long poll: ``await read()`` until ``ready`` of what it read, ``wait`` seconds
        passed or the client is ``disconnected``; returns the last read. Reads again after each
        write for the session, or every ``every`` seconds (``read`` raising ends it too)."""
        deadline = time.monotonic() + wait
        while True:
            seen = self.generation(session_id)  # before the read: no write is missed
            value = await read()
            left = deadline - time.monotonic()
            if ready(value) or left <= 0 or (disconnected is not None and await disconnected()):
                return value
            await self.wait(session_id, seen, min(every, left))

"""When the server cannot store: which errors mean that, what a client is told, what the process
remembers of it, and how long the learner waits before it tries again.

A full disk (SQLite's "database or disk is full", PostgreSQL's "could not extend file …: No
space left on device", SQLSTATE 53100), an I/O error, a database that is locked past its busy
timeout or a lost database connection are faults of the storage, not of the request: the
request is answered 503 with ``Retry-After`` (:data:`RETRY_AFTER_S`) and :data:`CANNOT_STORE`
(``app.api.errors``), and the learner tries its writes again later, ever less often
(:func:`retry_delay`), until the storage takes them. :class:`StorageHealth` remembers, per
session, that the learner could not store its next step, so that a long poll says so instead
of "being prepared".
"""

from __future__ import annotations

import errno
import random
import sqlite3
import threading
import time

from sqlalchemy.exc import DBAPIError, OperationalError

__all__ = ["RETRY_AFTER_S", "CANNOT_STORE", "RETRY_FIRST_S", "RETRY_MAX_S", "is_storage_error",
           "retry_delay", "StorageHealth"]

#: seconds a client is told to wait (``Retry-After``) when the server cannot store
RETRY_AFTER_S = 5
#: the message of every answer given because the server cannot store
CANNOT_STORE = ("the server cannot store right now (its database is full or unreachable); "
                "nothing it acknowledged is lost")
#: the learner's first retry of a write that the storage refused comes after about this many
#: seconds; each retry after another failure waits twice as long, up to :data:`RETRY_MAX_S`
RETRY_FIRST_S = 0.5
RETRY_MAX_S = 30.0

#: primary SQLite result codes of the storage (not of the statement): BUSY, LOCKED, NOMEM,
#: READONLY, IOERR, FULL, CANTOPEN, PROTOCOL
_SQLITE_STORAGE_CODES = {5, 6, 7, 8, 10, 13, 14, 15}
#: errno values of a file system that cannot take a write
_OS_STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS}


def is_storage_error(exc: BaseException) -> bool:
    """Whether ``exc`` says the storage cannot take (or give) data right now, rather than that
    the request or the code is wrong.

    SQLAlchemy's ``OperationalError`` and a connection it invalidated; for SQLite only the
    result codes of the storage (a syntax error is an ``OperationalError`` there too, and a bug,
    not a full disk); an ``OSError`` of a full, failing or read-only file system.
    """
    if isinstance(exc, DBAPIError):
        if exc.connection_invalidated:
            return True
        code = getattr(exc.orig, "sqlite_errorcode", None)
        if isinstance(exc.orig, sqlite3.Error) and code is not None:
            return code & 0xFF in _SQLITE_STORAGE_CODES
        return isinstance(exc, OperationalError)
    return isinstance(exc, OSError) and exc.errno in _OS_STORAGE_ERRNOS


def retry_delay(attempt: int, key: str) -> float:
    """Seconds before retry ``attempt`` (0, 1, …) of the work ``key``: :data:`RETRY_FIRST_S`
    doubled per attempt up to :data:`RETRY_MAX_S`, times a jitter in [0.5, 1) drawn from a
    generator seeded by ``key`` and ``attempt`` (sessions that failed together do not all try
    again at the same moment; the same session and attempt always wait the same)."""
    ceiling = min(RETRY_MAX_S, RETRY_FIRST_S * 2.0 ** min(attempt, 32))
    return ceiling * random.Random(f"{key}:{attempt}").uniform(0.5, 1.0)


class StorageHealth:
    """Which sessions' learner work the storage refused, and what it said; thread-safe.

    A failure is remembered until a write for that session succeeds, or for ``remember_s``
    seconds after it (the learner tries again well within that, renewing it while the storage
    still refuses; a session that is gone is forgotten so).
    """

    def __init__(self, remember_s: float = 2 * RETRY_MAX_S) -> None:
        self.remember_s = remember_s
        self._lock = threading.Lock()
        self._failed: dict[str, tuple[float, str]] = {}

    def failed(self, session_id: str, exc: BaseException) -> None:
        """The storage refused ``session_id``'s work with ``exc``."""
        now = time.monotonic()
        with self._lock:
            self._failed[session_id] = (now, f"{type(exc).__name__}: {exc}".splitlines()[0])
            for sid in [s for s, (t, _) in self._failed.items() if now - t > self.remember_s]:
                del self._failed[sid]

    def stored(self, session_id: str) -> None:
        """A write of ``session_id``'s work succeeded."""
        with self._lock:
            self._failed.pop(session_id, None)

    def failure(self, session_id: str) -> str | None:
        """What the storage last said when it refused ``session_id``'s work, while that holds;
        else ``None``."""
        with self._lock:
            found = self._failed.get(session_id)
        if found is None or time.monotonic() - found[0] > self.remember_s:
            return None
        return found[1]

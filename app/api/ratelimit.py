"""Limits on creating sessions: a token bucket per client address, and a cap on the sessions
that are active at once. Both answer 429 with a ``Retry-After`` header (seconds) and a message
naming the limit; a refused request writes nothing.

- per client (``request.client.host``; behind a reverse proxy that is the proxy's address
  unless uvicorn is told to trust its ``X-Forwarded-For``): a bucket of ``session_burst``
  tokens refilled at ``session_rate`` tokens a minute; each ``POST /api/v1/sessions`` takes one,
  valid or not, and is refused while the bucket is empty.
- in total: no new session while ``max_active_sessions`` sessions have status ``active``
  (finished, failed and deleted sessions do not count). The count is read before the session is
  written, so creations in flight at the same moment can each pass it: the cap can be exceeded
  by at most the number of concurrent requests.

``0`` turns either limit off (see :mod:`app.settings`).

A study's join link (``GET /studies/{id}/join``) has limits of its own (:class:`JoinLimits`),
answered as a 429 page with ``Retry-After``: a bucket per client address that every request of
a join link takes from, and a bucket per study that every new participant takes from (from all
addresses together). A join that would enrol someone also meets the server's cap of active
sessions (:meth:`CreationLimits.check_active`), though it makes no session itself.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from fastapi import Depends, HTTPException, Request, status

from app.api.deps import ServiceDep
from app.sessions.service import Service
from db import crud

__all__ = ["TokenBuckets", "CreationLimits", "JoinLimits", "limit_creation", "LimitCreation",
           "active_counter", "ACTIVE_RETRY_S", "TOO_MANY"]

#: Retry-After of a creation refused by the active-sessions cap (when a session will finish is
#: not known: it is as long as its expert takes)
ACTIVE_RETRY_S = 60
#: the OpenAPI description of the 429 answer
TOO_MANY: dict[int | str, dict[str, Any]] = {429: {"description": "a creation limit is reached; `Retry-After` says when to retry"}}


class TokenBuckets:
    """One token bucket per key: ``burst`` tokens, refilled at ``per_minute`` a minute.

    At most ``max_keys`` buckets are kept; beyond that the least recently used is forgotten
    (that key starts again from a full bucket). ``clock`` returns seconds (monotonic).
    """

    def __init__(self, per_minute: float, burst: int, *, max_keys: int = 10_000,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if per_minute <= 0 or burst < 1:
            raise ValueError(f"a token bucket needs per_minute > 0 and burst >= 1, "
                             f"got {per_minute} and {burst}")
        self.rate, self.burst = per_minute / 60.0, float(burst)  # tokens per second
        self.max_keys, self.clock = max_keys, clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # key: (tokens, t)
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """Take a token for ``key``: 0.0 if there was one, else the seconds until there is."""
        with self._lock:
            now = self.clock()
            tokens, then = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - then) * self.rate)
            wait = 0.0
            if tokens >= 1.0:
                tokens -= 1.0
            else:
                wait = (1.0 - tokens) / self.rate
            self._buckets[key] = (tokens, now)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
            return wait


class CreationLimits:
    """The two limits of :mod:`app.api.ratelimit`, as configured (``0``: that limit is off)."""

    def __init__(self, *, session_rate: float, session_burst: int, max_active_sessions: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.session_rate, self.session_burst = session_rate, session_burst
        self.max_active = max_active_sessions
        self.buckets = (TokenBuckets(session_rate, session_burst, clock=clock)
                        if session_rate > 0 else None)

    def check(self, client: str, count_active: Callable[[], int]) -> None:
        """Raise 429 if ``client`` may not create a session now (``count_active()``: how many
        sessions are active; only called when the cap is on)."""
        if self.buckets is not None:
            wait = self.buckets.take(client)
            if wait > 0:
                retry = max(1, math.ceil(wait))
                raise _too_many(
                    f"too many new sessions from this address: at most {self.session_burst} at "
                    f"once and {self.session_rate:g} a minute (TPQ_SESSION_BURST, "
                    f"TPQ_SESSION_RATE); try again in {retry} s", retry)
        self.check_active(count_active)

    def check_active(self, count_active: Callable[[], int]) -> None:
        """Raise 429 while the server has its cap of active sessions (a study's join link
        checks only this: a lab's participants may all come from one address)."""
        if self.max_active > 0:
            active = count_active()
            if active >= self.max_active:
                raise _too_many(
                    f"this server has {active} active sessions, its limit "
                    f"(TPQ_MAX_ACTIVE_SESSIONS) is {self.max_active}: try again when a "
                    f"session has finished or been deleted", ACTIVE_RETRY_S)


class JoinLimits:
    """The join link's two token buckets, as configured (a rate of ``0``: that one is off)."""

    def __init__(self, *, address_rate: float, address_burst: int, study_rate: float,
                 study_burst: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.address = (address_rate, address_burst,
                        TokenBuckets(address_rate, address_burst, clock=clock)
                        if address_rate > 0 else None)
        self.study = (study_rate, study_burst,
                      TokenBuckets(study_rate, study_burst, clock=clock)
                      if study_rate > 0 else None)

    def check_address(self, client: str) -> None:
        """Raise 429 if ``client`` has opened join links too often."""
        rate, burst, buckets = self.address
        if buckets is not None and (wait := buckets.take(client)) > 0:
            retry = max(1, math.ceil(wait))
            raise _too_many(
                f"too many joins from this address: at most {burst} at once and {rate:g} a "
                f"minute (TPQ_JOIN_BURST, TPQ_JOIN_RATE); try again in {retry} s", retry)

    def check_study(self, study_id: str) -> None:
        """Raise 429 if the study has taken its share of new participants for now."""
        rate, burst, buckets = self.study
        if buckets is not None and (wait := buckets.take(study_id)) > 0:
            retry = max(1, math.ceil(wait))
            raise _too_many(
                f"this study takes at most {burst} new participants at once and {rate:g} a "
                f"minute (TPQ_STUDY_JOIN_BURST, TPQ_STUDY_JOIN_RATE); try again in {retry} s",
                retry)


def _too_many(detail: str, retry_after_s: int) -> HTTPException:
    """A 429 with ``detail`` and a ``Retry-After`` of ``retry_after_s`` seconds."""
    return HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, detail,
                         headers={"Retry-After": str(retry_after_s)})


def active_counter(service: Service) -> Callable[[], int]:
    """How many sessions are active, read in a transaction of its own."""
    def count_active() -> int:
        with service.reader() as db:
            return crud.count_sessions(db, status="active")
    return count_active


def limit_creation(request: Request, service: ServiceDep) -> None:
    """The dependency of ``POST /api/v1/sessions``: 429 when a creation limit is reached."""
    limits: CreationLimits = request.app.state.creation_limits
    client = request.client.host if request.client is not None else "unknown"
    limits.check(client, active_counter(service))


LimitCreation = Depends(limit_creation)

"""What the embedded learner keeps in memory of its sessions' next steps: the resamples as
futures (a speculation of an answer, or the resample after it), the provisional queries
prepared with the speculations, the log-likelihoods of answers under a posterior's draws, and
the queries of finished speculations a page may still replay.

A resample is named by its session, its n answers and its last answer (:func:`step_key`):
answers, once given, do not change, so that is its whole path. Every cache is bounded by
:data:`MAX_SPECULATED` (entries of abandoned sessions go first: a session in use forgets its own
entries as it moves on).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import CancelledError, Future
from typing import Any, TypeGuard

import numpy as np

from app.learner import compute
from app.learner.advance import Failure
from app.learner.compute import WorkerLost
from app.learner.decide import StepState
from app.learner.store import SessionSpec, SessionState, last_choice, query_of
from core.learner import Posterior, Query
from db.models import QueryRow

__all__ = ["MAX_SPECULATED", "PreparedSteps", "StepKey", "step_key", "step_error"]

#: speculative steps kept in memory (2 per session waiting for a person)
MAX_SPECULATED = 512
#: (session id, n answers, last choice)
StepKey = tuple[str, int, str]


def step_key(session_id: str, n: int, choices: Sequence[str]) -> StepKey:
    """Key of the resample after n answers whose last one is ``choices[n - 1]``."""
    return session_id, n, last_choice(choices, n)


def step_error(future: Future[Any]) -> BaseException | None:
    """What a finished resample raised (a cancelled one: ``CancelledError``), else ``None``."""
    return CancelledError() if future.cancelled() else future.exception()


def _step_state(future: Future[Any]) -> StepState:
    if not future.done():
        return "running"
    return "failed" if step_error(future) is not None else "done"


def _bounded_put(cache: dict[Any, Any], key: Any, value: Any) -> None:
    """``cache[key] = value``, first dropping the oldest entries beyond ``MAX_SPECULATED``."""
    while len(cache) >= MAX_SPECULATED:
        del cache[next(iter(cache))]
    cache[key] = value


def _prepared_from(cached: tuple[Posterior, Query] | None,
                   m: int) -> TypeGuard[tuple[Posterior, Query]]:
    """Whether a prepared provisional step exists and was reweighted from posterior m, the
    newest one (a step prepared from an older posterior is stale)."""
    return cached is not None and cached[0].provenance == "reweighted" and \
        cached[0].based_on == m


class PreparedSteps:
    """The embedded learner's memory of its sessions' next steps (module doc)."""

    def __init__(self) -> None:
        #: key -> future (posterior n, query n | None)
        self.futures: dict[StepKey, Future[tuple[Posterior, Query | None]]] = {}
        # the same key -> (posterior m reweighted by the answers since, provisional query n)
        self._provisional: dict[StepKey, tuple[Posterior, Query]] = {}
        # (session id, m) -> log-likelihood (M,) of answers m, m+1, ... under posterior m's draws
        self._log_liks: dict[tuple[str, int], list[np.ndarray]] = {}
        # key -> query n of a finished speculation, kept after its step was written
        self._branches: dict[StepKey, Query | None] = {}
        #: key -> how often that step's computation raised, and how often its worker died
        self._errors: dict[StepKey, list[int]] = {}

    def put(self, key: StepKey, future: Future[tuple[Posterior, Query | None]]) -> None:
        _bounded_put(self.futures, key, future)

    def states(self, state: SessionState) -> dict[int, StepState]:
        """The resamples k in (m, n] on the path of the session's answers, and their states."""
        return {k: _step_state(f) for k in range(state.m + 1, state.n + 1)
                if (f := self.futures.get(step_key(state.row.id, k, state.choices)))
                is not None}

    def count_failure(self, key: StepKey) -> Failure:
        """Drop the failed resample ``key`` and count its failure."""
        exc = step_error(self.futures.pop(key))
        assert exc is not None
        counts = self._errors.setdefault(key, [0, 0])
        counts[isinstance(exc, WorkerLost | CancelledError)] += 1
        return Failure(f"{type(exc).__name__}: {exc}", counts[0], counts[1])

    def forget_errors(self, session_id: str) -> None:
        for key in [k for k in self._errors if k[0] == session_id]:
            del self._errors[key]

    def provisional(self, key: StepKey, m: int, pop: bool) -> tuple[Posterior, Query] | None:
        """The provisional step ``key`` if one was prepared from posterior m."""
        cached = self._provisional.pop(key, None) if pop else self._provisional.get(key)
        return cached if _prepared_from(cached, m) else None

    def put_provisional(self, key: StepKey, step: tuple[Posterior, Query]) -> None:
        _bounded_put(self._provisional, key, step)

    def provisional_query(
        self, spec: SessionSpec, session_id: str, base: Posterior, queries: Sequence[QueryRow],
        choices: Sequence[str], given: int,
    ) -> tuple[Posterior, Query]:
        """``base`` reweighted by the answers ``choices`` to ``queries`` since it, and the
        query selected from it. Computed in the calling thread (the learner's): milliseconds,
        and the compute workers are busy. The first ``given`` choices are the person's (the
        rest are speculative); their log-likelihoods under ``base``'s draws are kept, so each
        answer is weighed once."""
        key = (session_id, base.n_answers)
        known = self._log_liks.get(key, [])
        reweighted, query, log_liks = compute.provisional(
            spec.domain, spec.config, spec.selector, spec.seed, base,
            [query_of(q) for q in queries], choices, known[:given])
        if given > len(known):
            _bounded_put(self._log_liks, key, log_liks[:given])
        return reweighted, query

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        """Query n+1 as prepared for the answer ``choice`` to query n, once that speculation
        has finished; ``None`` before, or for the last query."""
        key = (session_id, n + 1, choice)
        future = self.futures.get(key)
        if future is None or not future.done() or future.cancelled() or future.exception():
            return self._branches.get(key)
        return future.result()[1]

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        """The (n answers, last choice) steps of a session prepared ahead of the answer."""
        return {(n, c) for (sid, n, c), f in list(self.futures.items())
                if sid == session_id and f.done() and f.exception() is None}

    def forget(self, session_id: str, n: int) -> None:
        """Drop what was prepared for steps up to n, and weights of draws older than posterior n.

        The queries of finished speculations stay a while: a page's hidden client may fetch a
        branch's recording after the answer (:meth:`branch_query`)."""
        for key in [k for k in self.futures if k[0] == session_id and k[1] <= n]:
            future = self.futures[key]
            if future.done() and not future.cancelled() and future.exception() is None:
                _bounded_put(self._branches, key, future.result()[1])
        for cache in (self.futures, self._provisional, self._errors):
            for stale in [k for k in cache if k[0] == session_id and k[1] <= n]:
                del cache[stale]
        for old in [k for k in self._log_liks if k[0] == session_id and k[1] < n]:
            del self._log_liks[old]

"""The one interpreter of :func:`app.learner.decide.next_actions`, for both backends.

:func:`advance` reads where a session stands, asks the table what to do and carries every
action out: the writes (posterior and query, a provisional query, the automated expert's
answer, a failed session) are the same code for both backends; what differs, where resamples
run and how the session is moved on afterwards, is the backend's :class:`Runner`:
:class:`app.learner.embedded.EmbeddedLearner` (futures in this process and its worker
processes) and ``app.learner.job_tasks`` (procrastinate jobs of ``tpq worker`` processes,
resamples recorded in the database).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Protocol

from sqlalchemy.orm import Session

from app.learner import compute
from app.learner.decide import (
    ExpertAnswers,
    Prioritise,
    Speculate,
    Standing,
    StartStep,
    StepFailed,
    StepPriority,
    StepState,
    WriteProvisional,
    WriteStep,
    after_failure,
    failure_message,
    next_actions,
    step_priority,
)
from app.learner.store import (
    SessionSpec,
    SessionState,
    fail_session,
    query_of,
    write_expert_answer,
    write_posterior,
    write_query,
)
from core.learner import Posterior, Query

__all__ = ["Failure", "Runner", "advance"]


@dataclass(frozen=True)
class Failure:
    """A resample that failed: what it raised last (``"Type: message"``), how many times its
    computation raised and how many times in a row its worker died, this failure included."""

    error: str
    raised: int
    lost: int


class Runner(Protocol):
    """What a backend does for :func:`advance`."""

    def store(self, session_id: str) -> AbstractContextManager[Session]:
        """A transaction of the learner's writes for the session, committed at the end (and
        told to whoever waits for them)."""
        ...

    def steps(self, state: SessionState) -> Mapping[int, StepState]:
        """The resamples k in (m, n] on the path of the given answers this backend knows of."""
        ...

    def result(self, state: SessionState, k: int) -> tuple[Posterior, Query | None]:
        """Posterior k and query k of the done resample k."""
        ...

    def failure(self, state: SessionState, k: int) -> Failure:
        """The failed resample k, counted."""
        ...

    def retry(self, state: SessionState, k: int, priority: StepPriority) -> None:
        """Compute the failed resample k again."""
        ...

    def start_step(self, state: SessionState, spec: SessionSpec, priority: StepPriority) -> bool:
        """Start posterior n and query n from the newest posterior; returns whether it was
        computed at once (then the rest of the table is moot: the next advance writes it)."""
        ...

    def prioritise(self, state: SessionState, ks: tuple[int, ...],
                   priority: StepPriority) -> None:
        """The running resamples ``ks`` are needed now, at ``priority``."""
        ...

    def speculate(self, state: SessionState, spec: SessionSpec) -> None:
        """Prepare the answers "A" and "B" to the shown query n, as far as this backend does."""
        ...

    def provisional(self, state: SessionState, spec: SessionSpec,
                    base: Posterior) -> tuple[Posterior, Query]:
        """Posterior m reweighted by the answers since, and query n selected from it."""
        ...

    def written(self, state: SessionState, k: int) -> None:
        """Posterior k is written: drop what was kept for steps up to k, evaluate it."""
        ...

    def again(self, state: SessionState, soon: bool) -> None:
        """Advance the session once more: ``soon`` after a write of this step (the next action
        is cheap), else queued among the other sessions (after an automated answer)."""
        ...


def expert_answer(spec: SessionSpec, pending: Query, index: int) -> tuple[str, int]:
    """The automated expert's answer to query ``index`` and the milliseconds it took."""
    assert spec.expert_noise is not None
    t0 = time.perf_counter()
    choice = compute.answer(spec.domain, spec.config, spec.expert_noise, pending, spec.seed, index)
    return choice, int(round(1000 * (time.perf_counter() - t0)))


def advance(runner: Runner, state: SessionState, spec: SessionSpec) -> None:
    """Move the session one step on from ``state`` (as the database says it stands)."""
    sid, n, m = state.row.id, state.n, state.m
    standing = Standing(n=n, m=m, pending=state.pending is not None,
                        automated=spec.expert_noise is not None, max_queries=spec.max_queries,
                        steps=dict(runner.steps(state)))
    base = state.posterior()
    for action in next_actions(standing):
        match action:
            case WriteStep(k):
                posterior, query = runner.result(state, k)
                with runner.store(sid) as db:
                    write_posterior(db, sid, k, posterior)
                    if k == n:
                        write_query(db, sid, n, query)
                runner.written(state, k)
                runner.again(state, soon=True)
            case StepFailed(k):
                failure = runner.failure(state, k)
                if after_failure(failure.raised, failure.lost) == "fail":
                    with runner.store(sid) as db:
                        fail_session(db, sid, failure_message(k, failure.raised, failure.lost,
                                                              failure.error))
                    return
                runner.retry(state, k, step_priority(standing))
            case Prioritise(ks, priority):
                runner.prioritise(state, ks, priority)
            case StartStep(priority):
                if runner.start_step(state, spec, priority):
                    return
            case Speculate():
                runner.speculate(state, spec)
            case ExpertAnswers():
                assert state.pending is not None
                choice, ms = expert_answer(spec, query_of(state.pending), state.pending.index)
                with runner.store(sid) as db:
                    if not write_expert_answer(db, sid, state.pending.id, choice, ms):
                        return
                runner.again(state, soon=False)
            case WriteProvisional():
                assert base is not None
                reweighted, query = runner.provisional(state, spec, base)
                with runner.store(sid) as db:
                    write_query(db, sid, n, query, provisional={
                        "base_answers": m, "weight_ess": reweighted.diagnostics["weight_ess"]})
                runner.again(state, soon=True)

"""What the learner does next for a session, as a pure function of where the session stands.

:func:`next_actions` maps a :class:`Standing` (read from the database, plus which resamples are
running or done in memory) to the actions that move the session on; :class:`app.sessions.service.Service`
and the backends only carry them out (one interpreter, :func:`app.learner.advance.advance`).
No I/O, no clock, no randomness: the table in ``tests/app/test_decide.py`` is the whole
behaviour of both backends. Here too: the one vocabulary of priorities, and the one policy for
a resample that raises.

Conventions (as in :mod:`core.protocol`): n answers have been given; posterior m is the newest
one written (m = -1 before the first); query n is *pending* while it waits for its answer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

__all__ = [
    "Standing",
    "StepState",
    "Action",
    "WriteStep",
    "StepFailed",
    "Prioritise",
    "StartStep",
    "Speculate",
    "ExpertAnswers",
    "WriteProvisional",
    "next_actions",
    "step_priority",
    "Priority",
    "PRIORITY_ORDER",
    "MAX_ERRORS",
    "MAX_WORKER_LOSSES",
    "WORKER_DIED",
    "after_failure",
    "failure_message",
]

StepState = Literal["running", "done", "failed"]
#: what the learner's work is for, which is also how urgent it is: a person (or a fresh session)
#: waits for it; the posterior behind a provisional query shown; a speculation of a person's
#: next answer; an automated session; an evaluation of a MAP policy for the plots
Priority = Literal["waiting", "behind", "speculate", "automated", "evaluate"]
#: most urgent first; each backend ranks its queue by this order (``app.learner.compute``'s
#: fair share of the worker processes, procrastinate's priorities of ``app.learner.jobs``)
PRIORITY_ORDER: tuple[Priority, ...] = ("waiting", "behind", "speculate", "automated", "evaluate")
#: the classes of a resample the table starts or prioritises
StepPriority = Literal["waiting", "behind", "automated"]
#: a resample that raised is computed once more before its session fails; one whose worker
#: died (killed, out of memory) fails the session only if this happens this many times in a row
MAX_ERRORS, MAX_WORKER_LOSSES = 2, 3
#: what a resample whose worker died fails with, on either backend
WORKER_DIED = "the compute worker running this job died or was stopped"


@dataclass(frozen=True)
class Standing:
    """Where a session stands."""

    #: answers given (skips included)
    n: int
    #: answers the newest written posterior has seen; -1 before posterior 0
    m: int
    #: query n is posed and waits for its answer
    pending: bool
    #: answered by the automated expert (which waits for every resample)
    automated: bool
    max_queries: int
    #: resamples k in (m, n] on the path of the given answers that are in memory
    steps: Mapping[int, StepState] = field(default_factory=dict)


@dataclass(frozen=True)
class WriteStep:
    """Write posterior k (and query n, or the session's end, when k == n); evaluate its MAP
    policy; advance again."""

    k: int


@dataclass(frozen=True)
class StepFailed:
    """Resample k raised: compute it again, or fail the session if it keeps raising."""

    k: int


@dataclass(frozen=True)
class Prioritise:
    """The running resamples ``ks`` are needed now, at ``priority``."""

    ks: tuple[int, ...]
    priority: StepPriority


@dataclass(frozen=True)
class StartStep:
    """Start posterior n (and query n) from posterior m. If it is computed at once (in this
    thread), the actions after it are moot: the next advance writes it."""

    priority: StepPriority


@dataclass(frozen=True)
class Speculate:
    """Prepare the answers "A" and "B" to query n ahead of the person's answer."""


@dataclass(frozen=True)
class ExpertAnswers:
    """The automated expert answers query n."""


@dataclass(frozen=True)
class WriteProvisional:
    """Pose query n at once from posterior m reweighted by the answers since; advance again."""


Action = WriteStep | StepFailed | Prioritise | StartStep | Speculate | ExpertAnswers | WriteProvisional


def step_priority(s: Standing) -> StepPriority:
    """Who waits for posterior n: the automated expert; the person, for the first query; or
    nobody yet, once a provisional query n is shown."""
    return "automated" if s.automated else "waiting" if s.n == 0 else "behind"


def next_actions(s: Standing) -> list[Action]:
    """The actions that move the session on, in the order to carry them out."""
    if s.m >= s.n:  # posterior n is written
        if not s.pending:
            return []  # finished, or query n is being written by whoever wrote posterior n
        return [ExpertAnswers()] if s.automated else [Speculate()]
    finished = [k for k in sorted(s.steps, reverse=True) if s.steps[k] != "running"]
    if finished:  # the newest finished resample first: it makes the older ones moot
        k = finished[0]
        return [StepFailed(k) if s.steps[k] == "failed" else WriteStep(k)]
    priority = step_priority(s)
    running = tuple(sorted(s.steps))
    actions: list[Action] = [Prioritise(running, priority) if running else StartStep(priority)]
    if s.automated:
        return actions
    if s.pending:  # a provisional query n is shown: prepare the answers to it
        actions.append(Speculate())
    elif 0 < s.n < s.max_queries:  # the person answered before the resample: pose query n now
        actions.append(WriteProvisional())
    return actions


def after_failure(raised: int, lost: int) -> Literal["again", "fail"]:
    """What follows a resample that failed, given how often it raised and how often its worker
    died so far (this failure included). The computation is pure, so an error that comes back
    is the session's own; a lost worker says nothing about the job unless it keeps happening."""
    return "fail" if raised >= MAX_ERRORS or lost >= MAX_WORKER_LOSSES else "again"


def failure_message(k: int, raised: int, lost: int, error: str) -> str:
    """The failed session's error once :func:`after_failure` says "fail" (``error``: what the
    last attempt raised, as ``"Type: message"``)."""
    if lost >= MAX_WORKER_LOSSES:
        return (f"the learner process computing the resample after {k} answers died {lost} "
                f"times in a row (out of memory, or killed): {error}")
    return f"resampling after {k} answers failed {raised} times: {error}"

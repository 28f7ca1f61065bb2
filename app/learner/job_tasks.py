"""The job backend, worker side: the learner's tasks as ``tpq worker`` processes run them
(:mod:`app.learner.jobs` says what each job is).

``tpq.advance`` carries out :func:`app.learner.advance.advance` with a :class:`_JobRunner`:
resamples are rows of ``speculations`` (:func:`app.learner.store.resample_states`) computed by
``tpq.resample`` jobs, except where the step is computed at once in the advance itself: a
person's first query, an automated session, and any session whose last resample took less than
:data:`AT_ONCE_BELOW_S` (it poses the real query about as soon as a provisional one; a
resample job and a provisional query would only take a second worker from someone else).

Speculation takes idle workers only: it is not queued while a step waits, and a queued one
ends at once if one does (:func:`_real_work_waits`); under load both branches would spend two
resamples of the shared workers for the one a person needs. ``tpq worker --no-speculation``
turns it off. Every write is idempotent (:mod:`app.learner.store`), so a job redone after its
worker was SIGKILLed (``app.jobs``' stalled-job recovery) writes nothing twice.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import procrastinate
import procrastinate.jobs
import procrastinate.utils
from procrastinate.exceptions import AlreadyEnqueued
from sqlalchemy import Engine, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.jobs import job_heartbeat
from app.learner import compute
from app.learner.advance import Failure, advance
from app.learner.decide import MAX_WORKER_LOSSES, Priority, StepPriority, StepState
from app.learner.jobs import (
    ADVANCE_TASK,
    EVALUATE_TASK,
    PRIORITIES,
    REDERIVE_EVERY_S,
    REDERIVE_TASK,
    RESAMPLE_TASK,
    advance_priority,
    defer_advance,
    notify_on_commit,
)
from app.learner.store import (
    SessionSpec,
    SessionState,
    begin_computation,
    last_choice,
    load_state,
    prepared_step,
    query_of,
    resample_done,
    resample_failure,
    resample_states,
    spec_of,
    start_resample,
    unevaluated_posterior,
    write_evaluation,
    write_resample,
    write_resample_failure,
    write_resample_lost,
)
from app.queues import LEARNER_QUEUE
from core.learner import Posterior, Query
from db import crud

__all__ = ["register_tasks", "AT_ONCE_BELOW_S"]

log = logging.getLogger("tpq.learner_jobs")

#: a session whose last resample took less than this many seconds computes its next one in
#: its advance (see the module doc)
AT_ONCE_BELOW_S = 0.5
#: an advance goes on by itself after a write at most this many times before it queues itself
MAX_ADVANCES_IN_A_ROW = 8
#: an advance that meets a passing fault (the database went away) is tried once more by
#: procrastinate, then left to the re-derivation
ADVANCE_ATTEMPTS = 2
#: hours a succeeded learner job stays in procrastinate's table (failed ones stay for the operator)
KEEP_JOBS_HOURS = 1


def register_tasks(app: procrastinate.App) -> None:
    """Add the learner's tasks and the periodic re-derivation to ``app``."""
    app.task(name=ADVANCE_TASK, queue=LEARNER_QUEUE, pass_context=True,
             retry=procrastinate.RetryStrategy(max_attempts=ADVANCE_ATTEMPTS, wait=1))(advance_job)
    app.task(name=RESAMPLE_TASK, queue=LEARNER_QUEUE, pass_context=True)(resample)
    app.task(name=EVALUATE_TASK, queue=LEARNER_QUEUE, pass_context=True)(evaluate)
    rederive_task = app.task(name=REDERIVE_TASK, queue=LEARNER_QUEUE, pass_context=True,
                             priority=PRIORITIES["automated"])(rederive)
    app.periodic(cron=f"* * * * * */{REDERIVE_EVERY_S}", periodic_id="learner")(rederive_task)


def _engine(context: procrastinate.JobContext) -> Engine:
    engine = context.additional_context.get("engine")
    if engine is None:
        raise RuntimeError("the worker was started without a database engine")
    return engine


@contextmanager
def _writes(engine: Engine, session_id: str) -> Iterator[Session]:
    """A transaction for the learner's writes that tells the replicas about them on commit."""
    with Session(engine) as db, db.begin():
        yield db
        notify_on_commit(db, engine, session_id)


@contextmanager
def _heartbeat_of(context: procrastinate.JobContext) -> Iterator[None]:
    with job_heartbeat(_engine(context), context.job.worker_id,
                       context.additional_context["heartbeat_s"]):
        yield


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class _JobRunner:
    """:class:`app.learner.advance.Runner` of one ``tpq.advance`` job."""

    def __init__(self, context: procrastinate.JobContext) -> None:
        self.context, self.engine = context, _engine(context)
        #: resamples computed at once in this job, (k, last choice) -> posterior k, query k
        self._at_once: dict[tuple[int, str], tuple[Posterior, Query | None]] = {}
        #: the advance goes on in this job (a write of this step was made)
        self.rerun = False

    def store(self, session_id: str):  # noqa: ANN201 (a context manager of a Session)
        return _writes(self.engine, session_id)

    def steps(self, state: SessionState) -> Mapping[int, StepState]:
        with Session(self.engine) as db:
            found = resample_states(db, state.row.id, state.m, state.choices)
        for (k, choice) in self._at_once:
            if state.m < k <= state.n and choice == last_choice(state.choices, k):
                found[k] = "done"
        return found

    def result(self, state: SessionState, k: int) -> tuple[Posterior, Query | None]:
        key = (k, last_choice(state.choices, k))
        if key in self._at_once:
            return self._at_once[key]
        with Session(self.engine) as db:
            found = prepared_step(db, state.row.id, *key)
        assert found is not None
        log.info("step %d of session %s was prepared by a resample job", k, state.row.id)
        return found

    def failure(self, state: SessionState, k: int) -> Failure:
        with Session(self.engine) as db:
            error, raised, lost = resample_failure(db, state.row.id, k,
                                                   last_choice(state.choices, k))
        return Failure(error, raised, lost)

    def retry(self, state: SessionState, k: int, priority: StepPriority) -> None:
        """Computed again by a resample job (its count of failures kept)."""
        log.warning("the resample after %d answers of session %s failed; computing it again",
                    k, state.row.id)
        self._start_job(state.row.id, k, last_choice(state.choices, k), priority)

    def start_step(self, state: SessionState, spec: SessionSpec, priority: StepPriority) -> bool:
        sid, n, choice = state.row.id, state.n, last_choice(state.choices, state.n)
        if priority == "behind":
            with Session(self.engine) as db:
                took = crud.latest_resample_seconds(db, sid)
            if took is not None and took >= AT_ONCE_BELOW_S:  # slow: pose a provisional query
                self._start_job(sid, n, choice, priority)
                return False
        if not _begin(self.engine, sid, n, choice):  # it took down too many workers
            self.rerun = True
            return True
        try:
            self._at_once[(n, choice)] = compute.session_step(
                spec, [query_of(q) for q in state.answered], state.choices, state.posterior())
        except Exception as exc:
            log.warning("the resample after %d answers of session %s raised %r", n, sid, exc)
            with _writes(self.engine, sid) as db:
                write_resample_failure(db, sid, n, choice, _error_text(exc))
        self.rerun = True
        return True

    def prioritise(self, state: SessionState, ks: tuple[int, ...],
                   priority: StepPriority) -> None:
        """Raise the queued resample jobs of ``ks`` to ``priority``; queue one again where none
        is queued (a job lost with the database, or a speculation that gave way)."""
        for k in ks:
            choice = last_choice(state.choices, k)
            if not self._defer_resample(state.row.id, k, choice, priority):
                with Session(self.engine) as db, db.begin():
                    db.execute(text(
                        "UPDATE procrastinate_jobs SET priority = :p WHERE queueing_lock = :l "
                        "AND status = 'todo' AND priority < :p"),
                        {"p": PRIORITIES[priority], "l": _resample_lock(state.row.id, k, choice)})

    def speculate(self, state: SessionState, spec: SessionSpec) -> None:
        """Both answers to query n as resample jobs, once posterior n is written, if this
        worker speculates and the workers are idle."""
        if state.m != state.n or not self.context.additional_context.get("speculate", True):
            return
        if state.n + 1 > spec.max_queries or _real_work_waits(self.context.app):
            return
        for choice in ("A", "B"):
            self._start_job(state.row.id, state.n + 1, choice, "speculate")

    def provisional(self, state: SessionState, spec: SessionSpec,
                    base: Posterior) -> tuple[Posterior, Query]:
        m = state.m
        reweighted, query, _ = compute.provisional(
            spec.domain, spec.config, spec.selector, spec.seed, base,
            [query_of(q) for q in state.answered[m:]], state.choices[m:])
        return reweighted, query

    def written(self, state: SessionState, k: int) -> None:
        with _writes(self.engine, state.row.id) as db:
            crud.delete_speculations(db, state.row.id, k)
        self._at_once = {key: v for key, v in self._at_once.items() if key[0] > k}
        try:
            self.context.app.configure_task(
                EVALUATE_TASK, queueing_lock=f"evaluate:{state.row.id}:{k}",
                priority=PRIORITIES["evaluate"], queue=LEARNER_QUEUE,
            ).defer(session_id=state.row.id, n=k)
        except AlreadyEnqueued:
            pass

    def again(self, state: SessionState, soon: bool) -> None:
        if soon:
            self.rerun = True
        else:
            defer_advance(self.context.app, state.row.id, advance_priority(state.row.expert))

    def _start_job(self, session_id: str, k: int, choice: str, priority: Priority) -> None:
        with _writes(self.engine, session_id) as db:
            start_resample(db, session_id, k, choice)
        self._defer_resample(session_id, k, choice, priority)

    def _defer_resample(self, session_id: str, k: int, choice: str, priority: Priority) -> bool:
        lock = _resample_lock(session_id, k, choice)
        try:
            self.context.app.configure_task(
                RESAMPLE_TASK, lock=lock, queueing_lock=lock, priority=PRIORITIES[priority],
                queue=LEARNER_QUEUE).defer(session_id=session_id, k=k, choice=choice)
        except AlreadyEnqueued:
            return False
        return True


def _begin(engine: Engine, session_id: str, k: int, choice: str) -> bool:
    """Record that this worker begins computing resample (k, ``choice``); ``False`` (and the
    resample failed) if the computations before it took down as many workers as the embedded
    backend allows (:data:`app.learner.decide.MAX_WORKER_LOSSES`): a poison job, which would
    otherwise kill every worker that takes it."""
    with _writes(engine, session_id) as db:
        if begin_computation(db, session_id, k, choice) < MAX_WORKER_LOSSES:
            return True
        write_resample_lost(db, session_id, k, choice)
    log.error("the resample after %d answers of session %s took down %d workers; failed", k,
              session_id, MAX_WORKER_LOSSES)
    return False


def _resample_lock(session_id: str, k: int, choice: str) -> str:
    return f"resample:{session_id}:{k}:{choice}"


def _waited_for(job: procrastinate.jobs.Job) -> bool:
    """Whether someone waits for the learner job: a step, or a resample that is no speculation
    (evaluations and the re-derivation wait for nobody)."""
    return job.task_name == ADVANCE_TASK or (
        job.task_name == RESAMPLE_TASK and job.priority > PRIORITIES["speculate"])


def _real_work_waits(app: procrastinate.App) -> bool:
    """Whether a step, or a resample someone waits for, waits in the learner's queue."""
    return any(_waited_for(j) for j in app.job_manager.list_jobs(queue=LEARNER_QUEUE,
                                                                  status="todo"))


# ---- the tasks -----------------------------------------------------------------------------


def advance_job(context: procrastinate.JobContext, session_id: str) -> None:
    """Move the session on (:func:`app.learner.advance.advance`), as long as it goes on by
    itself; a session that goes on longer queues its next advance."""
    runner = _JobRunner(context)
    with _heartbeat_of(context):
        for _ in range(MAX_ADVANCES_IN_A_ROW):
            runner.rerun = False
            with Session(runner.engine) as db:
                state = load_state(db, session_id)
            if state is None:
                return
            advance(runner, state, spec_of(state.row))
            if not runner.rerun:
                return
    if state is not None:
        defer_advance(context.app, session_id, advance_priority(state.row.expert))


def resample(context: procrastinate.JobContext, session_id: str, k: int, choice: str) -> None:
    """Posterior k and query k for the given answers up to k − 1 and ``choice`` (the answer to
    query k − 1, given or speculated), from the newest posterior, stored for the step that
    reaches them; then the session advances. Ends at once if the session has passed it, or if
    it is a speculation and a step waits for the worker."""
    engine = _engine(context)
    with Session(engine) as db:
        state = load_state(db, session_id)
        done = resample_done(db, session_id, k, choice)
    if state is None or state.m >= k:
        return
    if done:  # by a twin of this job (queued again while it ran)
        if k <= state.n:
            defer_advance(context.app, session_id, advance_priority(state.row.expert))
        return
    if k <= state.n and last_choice(state.choices, k) == choice:
        queries, choices = [query_of(q) for q in state.answered[:k]], state.choices[:k]
    elif k == state.n + 1 and state.pending is not None and state.m == state.n:
        if _real_work_waits(context.app):  # a speculation gives way; a step re-queues it
            return
        queries = [query_of(q) for q in [*state.answered, state.pending]]
        choices = [*state.choices, choice]
    else:
        return  # another answer was given: not on the session's path
    spec = spec_of(state.row)
    if not _begin(engine, session_id, k, choice):  # it took down too many workers
        defer_advance(context.app, session_id, advance_priority(state.row.expert))
        return
    with _heartbeat_of(context):
        try:
            posterior, query = compute.session_step(spec, queries, choices, state.posterior())
        except Exception as exc:
            log.warning("the resample after %d answers of session %s raised %r", k, session_id,
                        exc)
            with _writes(engine, session_id) as db:
                write_resample_failure(db, session_id, k, choice, _error_text(exc))
            defer_advance(context.app, session_id, advance_priority(state.row.expert))
            return
    try:
        with _writes(engine, session_id) as db:
            latest = crud.latest_snapshot(db, session_id)
            if latest is None or latest.n_answers < k:  # not passed meanwhile
                write_resample(db, session_id, k, choice, posterior, query)
    except IntegrityError:  # a twin wrote it a moment ago
        pass
    if k <= state.n:  # an answer waits for it
        defer_advance(context.app, session_id, advance_priority(state.row.expert))


def evaluate(context: procrastinate.JobContext, session_id: str, n: int) -> None:
    """Estimate the return of posterior n's MAP policy, once."""
    engine = _engine(context)
    with Session(engine) as db:
        due = unevaluated_posterior(db, session_id, n)
    if due is None:
        return
    spec, posterior = spec_of(due[0]), due[1]
    returns = compute.evaluate(spec.domain, spec.config, posterior, spec.seed, n)
    with _writes(engine, session_id) as db:
        write_evaluation(db, session_id, n, returns)


async def rederive(context: procrastinate.JobContext, timestamp: int) -> None:
    """Queue a step for every session the learner owes something and no advance serves; then
    delete the learner's jobs that succeeded over :data:`KEEP_JOBS_HOURS` ago (their results
    are tpq's rows; this task alone adds one job every few seconds)."""
    await procrastinate.utils.sync_to_async(_rederive, context)
    await context.app.job_manager.delete_old_jobs(nb_hours=KEEP_JOBS_HOURS, queue=LEARNER_QUEUE)


def _rederive(context: procrastinate.JobContext) -> None:
    with Session(_engine(context)) as db:
        due = crud.learner_due(db)
    if not due:
        return
    # a session is served by its step, or by a resample an answer waits for (whose end
    # queues the step; a speculation may give way instead); a resample recorded as running
    # without a job gets a step, which queues it again
    served = {_session_of(j.lock) for status in ("todo", "doing")
              for j in context.app.job_manager.list_jobs(queue=LEARNER_QUEUE, status=status)
              if j.lock is not None and _waited_for(j)}
    for sid, expert in due:
        if sid not in served and defer_advance(context.app, sid, advance_priority(expert)):
            log.info("re-derived a step of session %s from the database", sid)


def _session_of(lock: str) -> str:
    """The session of a step's lock (:func:`app.learner.jobs.session_lock`) or of a resample's."""
    return lock.split(":")[1] if lock.startswith(("session:", "resample:")) else ""

"""The learner of one process: a learner thread and an evaluator thread over the database, and
the runner (:class:`app.learner.advance.Runner`) of the one interpreter of the learner's table.

The learner thread takes tasks from a priority queue and never waits for a resample: each runs
as a future (in a worker process with ``compute_workers``; a person's first query in the
thread itself) whose completion queues the session's next ``advance``. While query n is shown
it speculates: both answers' provisional query n+1 at once, and posterior n+1 with query n+1 in
the workers; every random stream comes from (seed, step, purpose)
(:func:`core.seeding.session_rng`), so a speculation is bit-identical to computing after the
answer. A person who answers before the resample gets a provisional query at once. Automated
sessions never get provisional queries, so they match ``tpq experiment`` exactly. The
evaluator estimates each MAP policy's return, never between an answer and the next query;
worker processes run at a lower CPU priority than the server process.

The database alone defines where a session stands, so :meth:`EmbeddedLearner.start` re-queues
every active session and the learner recomputes exactly what is missing; no transaction stays
open during a computation. A passing fault is tried again after a backoff
(:mod:`app.learner.backoff`). A stop cancels what waits for the workers and ends what runs in
them, so it takes one task of the learner thread however many sessions are active.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError, Future
from contextlib import contextmanager
from typing import Any, Literal

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.learner import compute
from app.learner.advance import Failure, advance
from app.learner.backoff import Backoff
from app.learner.compute import PRIORITIES, Compute, FairShare, WorkerLost
from app.learner.decide import Priority, StepPriority, StepState
from app.learner.prepared import PreparedSteps, step_key
from app.learner.store import (
    SessionSpec,
    SessionState,
    fail_session,
    load_state,
    query_of,
    unevaluated_posterior,
    write_evaluation,
)
from app.sessions.changes import SessionChanges
from app.sessions.storage import StorageHealth, is_storage_error
from core.learner import Posterior, Query
from db import crud
from db.models import SessionRow

__all__ = ["EmbeddedLearner"]

log = logging.getLogger(__name__)

_STOP = ("stop",)
#: (priority, the task's start tag in the fair queue, sequence number, task)
_TaskQueue = queue.PriorityQueue[tuple[int, float, int, tuple[Any, ...]]]
#: faults of the machinery, not of a session's computation: never a reason to fail a session
_PASSING = (WorkerLost, CancelledError, OperationalError)


class EmbeddedLearner:
    """The :class:`app.learner.base.Learner` of a process that runs its own (``tpq serve``
    without ``--no-workers``, ``tpq run``): scheduling, speculation, resamples and evaluations;
    also the :class:`app.learner.advance.Runner` of its advances."""

    where: Literal["embedded"] = "embedded"

    def __init__(
        self, reader: sessionmaker[Session], writes: sessionmaker[Session], changes: SessionChanges,
        spec: Callable[[SessionRow], SessionSpec], compute_workers: int = 0, storage: StorageHealth | None = None,
    ) -> None:
        """``reader``/``writes``: sessions that only read, and the learner's writes (only what
        it can compute again from the answers, :mod:`db.engine`); ``changes``: told after
        every write; ``spec``: a session's specification (cached by the service); ``storage``: told when the storage refuses or takes a session's
        writes."""
        self.reader, self._writes, self.changes = reader, writes, changes
        self.storage = storage if storage is not None else StorageHealth()
        self._spec = spec
        #: domain -> mean returns of its target and of uniform random, filled by the evaluator
        self._references: dict[str, dict[str, float] | None] = {}
        self._compute_workers = compute_workers
        self._compute: Compute | None = None
        self._learner_tasks: _TaskQueue = queue.PriorityQueue()
        self._evaluator_tasks: _TaskQueue = queue.PriorityQueue()
        self._seq = itertools.count()
        #: fair queuing of the learner thread's time over sessions: among tasks of one priority,
        #: the lowest start tag goes first (a fresh session's first query overtakes every busy
        #: session; app.learner.compute.FairShare)
        self._shares = {"learner": FairShare(), "evaluator": FairShare()}
        self._lock = threading.Lock()
        self._queued: set[tuple[Any, ...]] = set()
        self._prepared = PreparedSteps()
        self._threads: list[threading.Thread] = []
        #: set first thing in :meth:`stop`: a task that dies from then on is not a failure
        self._stopping = False
        #: advances tried again after a passing fault
        self._backoff = Backoff(self._retry_now)

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self, resume: bool = True) -> None:
        """Start both threads; with ``resume``, continue every active session where it stood."""
        if self._threads:
            return
        self._stopping = False
        self._compute = Compute(self._compute_workers)
        if resume:
            with self.reader() as db:
                rows = [(sid, crud.get_session(db, sid)) for sid in crud.unfinished_session_ids(db)]
            for sid, row in rows:
                assert row is not None
                self.schedule_advance(sid, row.expert)
        self._threads = [
            threading.Thread(target=self._work, args=(tasks, self._shares[name]), name=f"tpq-{name}",
                             daemon=True)
            for name, tasks in (("learner", self._learner_tasks),
                                ("evaluator", self._evaluator_tasks))
        ]
        for thread in self._threads:
            thread.start()
        self._backoff.start()

    def stop(self, timeout: float | None = 60.0) -> None:
        """End the running task, drop the rest (they are recomputed on the next start).

        Nothing that fails from here on marks a session failed: a stop of any kind leaves every
        session as the database says it stands, to be resumed by the next start. The jobs that
        wait for a worker are cancelled, and the ones running in worker processes are ended
        with their processes, before the threads are joined: nobody would write their results
        (a job is pure: only a start would use it), and a thread waiting for one then ends its
        task at once. So a stop takes what the learner's own threads compute in-process, not a
        resample or an evaluation in a worker (one of which kept a stop waiting past 25 s on a
        busy machine).
        """
        self._stopping = True
        for tasks in (self._learner_tasks, self._evaluator_tasks):
            tasks.put((-1, 0.0, next(self._seq), _STOP))
        self._backoff.stop(timeout)
        if self._compute is not None:
            self._compute.shutdown(finish=False)
        for thread in self._threads:
            thread.join(timeout)
        self._threads = []
        self._compute = None

    def running(self) -> bool:
        """Whether the learner thread is alive (started and not stopped or dead)."""
        return any(t.name == "tpq-learner" and t.is_alive() for t in self._threads)

    def alive(self) -> int:
        return int(self.running())

    def reference_returns(self, domain: str) -> dict[str, float] | None:
        """The plot's scale, once the evaluator has computed it for the domain."""
        return self._references.get(domain)

    # ---- what the service asks -------------------------------------------------------------
    def schedule_advance(self, session_id: str, expert: str) -> None:
        """Queue a move of the session on from where the database says it stands."""
        self._put(PRIORITIES["waiting" if expert == "human" else "automated"], ("advance", session_id))

    def forget_errors(self, session_id: str) -> None:
        """Start the session's count of failed computations afresh (a retry)."""
        self._prepared.forget_errors(session_id)

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        return self._prepared.branch_query(session_id, n, choice)

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        return self._prepared.speculated(session_id)

    # ---- scheduling ------------------------------------------------------------------------
    def _put(self, priority: int, task: tuple[Any, ...]) -> None:
        with self._lock:
            if task in self._queued:
                return
            self._queued.add(task)
        thread = "evaluator" if task[0] == "evaluate" else "learner"
        tasks = self._evaluator_tasks if thread == "evaluator" else self._learner_tasks
        tasks.put((priority, self._shares[thread].start_tag(task[1]), next(self._seq), task))

    # ---- the worker ------------------------------------------------------------------------
    def _work(self, tasks: _TaskQueue, share: FairShare) -> None:
        while True:
            _, tag, _, task = tasks.get()
            if task == _STOP:
                return
            share.serve(tag)
            t0 = time.monotonic()
            with self._lock:
                self._queued.discard(task)
            kind, session_id, *args = task
            try:
                if kind == "advance":
                    self._advance(session_id)
                    self._backoff.succeeded(session_id)
                elif kind == "speculate":
                    self._speculate(session_id, *args)
                elif kind == "evaluate":
                    self._evaluate(session_id, *args)
            except (Exception, CancelledError) as exc:
                self._task_failed(task, exc)
            share.charge(session_id, time.monotonic() - t0)
            self.changes.notify(session_id)

    def _task_failed(self, task: tuple[Any, ...], exc: BaseException) -> None:
        """A task raised. Only a session's own computation failing again fails the session
        (:func:`app.learner.advance.advance` fails it then); a stop, a lost worker or a busy database never does:
        the task is tried again (the database says what is missing), or left to the next start.
        """
        kind, session_id, *_ = task
        if kind == "advance" and is_storage_error(exc):
            self.storage.failed(session_id, exc)
        if self._stopping:
            log.info("task %s ended by the stop (%s); resumed at the next start", task, exc)
        elif isinstance(exc, _PASSING):
            if kind == "advance":
                delay = self._backoff.later(session_id)
                log.warning("task %s met a passing fault, tried again in %.1f s: %r",
                            task, delay, exc)
            else:
                log.warning("task %s met a passing fault: %r", task, exc)
        elif kind == "advance":  # the learner failed: record it on the session, go on
            log.exception("task %s failed", task)
            try:
                self._fail(session_id, f"{type(exc).__name__}: {exc}")
            except OperationalError as fault:  # not stored: the step is tried again later
                delay = self._backoff.later(session_id)
                log.warning("the failure of session %s could not be stored, tried again in "
                            "%.1f s: %r", session_id, delay, fault)
        else:  # a speculation is redone after the answer; an evaluation is only an estimate
            log.exception("task %s failed", task)

    def _retry_now(self, session_id: str) -> None:
        """The backoff of the session's advance has passed: queue it."""
        try:
            with self.reader() as db:
                row = crud.get_session(db, session_id)
                expert = row.expert if row is not None else None
        except OperationalError as exc:  # the database is away: try again later
            self._task_failed(("advance", session_id), exc)
            return
        if expert is not None:
            self.schedule_advance(session_id, expert)

    @contextmanager
    def store(self, session_id: str) -> Iterator[Session]:
        """A transaction of the learner's writes for ``session_id``, committed at the end;
        :attr:`storage` hears whether the storage took it, :attr:`changes` that it did."""
        try:
            with self._writes.begin() as db:
                yield db
        except Exception as exc:
            if is_storage_error(exc):
                self.storage.failed(session_id, exc)
            raise
        self.storage.stored(session_id)
        self.changes.notify(session_id)

    def _fail(self, session_id: str, message: str) -> None:
        with self.store(session_id) as db:
            fail_session(db, session_id, message)

    def _load(self, session_id: str) -> SessionState | None:
        with self.reader() as db:
            return load_state(db, session_id)

    def _advance(self, session_id: str) -> None:
        """Move the session one step on from where the database says it stands
        (:func:`app.learner.advance.advance`, with this learner as its runner).

        The learner thread never waits for a resample: each runs as a future whose completion
        queues another ``advance``. A person who answers before it finishes gets a provisional
        query at once (:func:`core.protocol.provisional_query`); posterior n, and the queries
        after it, follow from the sampler as usual.
        """
        state = self._load(session_id)
        if state is not None:
            advance(self, state, self._spec(state.row))

    # ---- the runner of app.learner.advance ---------------------------------------------------
    def steps(self, state: SessionState) -> dict[int, StepState]:
        return self._prepared.states(state)

    def result(self, state: SessionState, k: int) -> tuple[Posterior, Query | None]:
        return self._prepared.futures[step_key(state.row.id, k, state.choices)].result()

    def failure(self, state: SessionState, k: int) -> Failure:
        """Counts the failure of resample k: a lost worker or a raised error. During a stop
        nothing is counted: the stop ends the task."""
        if self._stopping:
            raise CancelledError()
        return self._prepared.count_failure(step_key(state.row.id, k, state.choices))

    def retry(self, state: SessionState, k: int, priority: StepPriority) -> None:
        log.warning("the resample after %d answers of session %s failed; computing it again",
                    k, state.row.id)
        self.schedule_advance(state.row.id, state.row.expert)

    def start_step(self, state: SessionState, spec: SessionSpec, priority: StepPriority) -> bool:
        return self._submit_step(state.row, spec, [query_of(q) for q in state.answered],
                                 state.choices, state.posterior(), priority).done()

    def prioritise(self, state: SessionState, ks: tuple[int, ...],
                   priority: StepPriority) -> None:
        assert self._compute is not None
        for k in ks:
            self._compute.prioritise(
                self._prepared.futures[step_key(state.row.id, k, state.choices)], priority)

    def speculate(self, state: SessionState, spec: SessionSpec) -> None:
        for choice in ("A", "B"):
            self._put(PRIORITIES["speculate"], ("speculate", state.row.id, state.n, choice))

    def provisional(self, state: SessionState, spec: SessionSpec,
                    base: Posterior) -> tuple[Posterior, Query]:
        """As a speculation prepared it, if it matched the answer; else computed here."""
        sid, n, m, choices = state.row.id, state.n, state.m, state.choices
        cached = self._prepared.provisional(step_key(sid, n, choices), m, pop=True)
        if cached is not None:
            return cached
        return self._prepared.provisional_query(spec, sid, base, state.answered[m:],
                                                choices[m:], given=n - m)

    def written(self, state: SessionState, k: int) -> None:
        self._prepared.forget(state.row.id, k)
        self._put(PRIORITIES["evaluate"], ("evaluate", state.row.id, k))

    def again(self, state: SessionState, soon: bool) -> None:
        self.schedule_advance(state.row.id, state.row.expert)

    def _submit_step(
        self, row: SessionRow, spec: SessionSpec, queries: list[Query], choices: list[str],
        previous: Posterior | None, priority: Priority,
    ) -> Future[tuple[Posterior, Query | None]]:
        """Start posterior n (n = ``len(choices)``) and query n; when it is done, ``advance``.

        ``priority``: the job's class in the fair share of the workers (``compute.PRIORITIES``).
        A person's first query is computed here in the learner thread: prior draws and one
        selection, the work of a provisional query (milliseconds), which must not wait for a
        worker to finish someone else's resample.
        """
        key = step_key(row.id, len(choices), choices)
        if key in self._prepared.futures:
            return self._prepared.futures[key]
        assert self._compute is not None
        args = (compute.session_step, spec, queries, choices, previous)
        future = (self._compute.run_here(*args) if priority == "waiting" else
                  self._compute.submit(*args, owner=row.id, priority=priority))
        self._prepared.put(key, future)
        sid, expert = row.id, row.expert
        future.add_done_callback(lambda _: self.schedule_advance(sid, expert))
        return future

    def _speculate(self, session_id: str, n: int, choice: str) -> None:
        """Prepare step n+1 as if query n were answered ``choice``: a provisional query n+1 at
        once, and (once posterior n exists) posterior n+1 and query n+1 in a compute worker."""
        state = self._load(session_id)
        if state is None:
            return
        row, pending, base = state.row, state.pending, state.posterior()
        if pending is None or pending.index != n or base is None:
            return  # answered meanwhile: the advance computes it
        spec = self._spec(row)
        queries, after = [*state.answered, pending], [*state.choices, choice]
        m = state.m
        if m == n:
            self._submit_step(row, spec, [query_of(q) for q in queries], after, base, "speculate")
        key = step_key(session_id, n + 1, after)
        if n + 1 < spec.max_queries and self._prepared.provisional(key, m, pop=False) is None:
            self._prepared.put_provisional(key, self._prepared.provisional_query(
                spec, session_id, base, queries[m:], after[m:], given=n - m))

    def _evaluate(self, session_id: str, n: int) -> None:
        with self.reader() as db:
            due = unevaluated_posterior(db, session_id, n)
            if due is None:
                return
            spec, posterior = self._spec(due[0]), due[1]
        assert self._compute is not None
        returns = self._compute.submit(
            compute.evaluate, spec.domain, spec.config, posterior, spec.seed, n,
            owner=session_id, priority="evaluate",
        ).result()
        with self.store(session_id) as db:
            write_evaluation(db, session_id, n, returns)
        if spec.domain not in self._references:  # once per domain: the scale of the plot
            self._references[spec.domain] = self._compute.submit(
                compute.references, spec.domain, priority="evaluate").result()

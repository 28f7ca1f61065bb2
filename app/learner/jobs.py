"""The job backend, replica side: an API replica without a learner (``tpq serve --no-workers``)
stores answers and defers the learner's work to ``tpq worker`` processes as procrastinate jobs
(:mod:`app.learner.job_tasks` runs them), then hears their writes through PostgreSQL.

Jobs, on queue :data:`LEARNER_QUEUE`:

- ``tpq.advance(session_id)``: :func:`app.learner.advance.advance` for the session as the
  database says it stands; its lock is the session, so one session's steps run one at a time,
  in order, on whichever worker, while another session's run beside it.
- ``tpq.resample(session_id, k, choice)``: posterior k and query k for the answers whose last
  one is ``choice``, recorded in ``speculations`` (running, done or failed) for the step that
  reaches it: a speculation of "A" and "B" before a person answers, or, after an answer, a
  resample known to be slow (its provisional query is shown meanwhile). No session lock: it
  must not hold up its own session's advance.
- ``tpq.evaluate(session_id, n)``: the return of posterior n's MAP policy, for the plots.
- ``tpq.rederive`` (periodic, every :data:`REDERIVE_EVERY_S` s): defers ``advance`` for every
  active session the learner owes something that has no advance waiting or running. An answer
  is committed before its job is deferred; an API process that dies between the two, a job lost
  with the database, or a job failed by a passing fault are all re-derived this way, so no
  acknowledged answer stays without its next query.

Priorities: :data:`app.learner.decide.PRIORITY_ORDER`, as procrastinate's (higher runs first,
:data:`PRIORITIES`). After each write a worker sends ``NOTIFY tpq_session, '<id>'`` in the same
transaction; replicas LISTEN (:class:`ChangeListener`) and wake their long polls at once.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Literal

import procrastinate
import psycopg
from procrastinate.exceptions import AlreadyEnqueued
from sqlalchemy import Engine, text
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.learner import compute
from app.learner.decide import PRIORITY_ORDER, Priority
from app.learner.store import done_resamples, forget_failures, prepared_query
from app.queues import LEARNER_QUEUE, STALLED_AFTER_S
from app.sessions.changes import SessionChanges
from core.learner import Query

__all__ = ["LEARNER_QUEUE", "PRIORITIES", "REDERIVE_EVERY_S", "NOTIFY_CHANNEL", "JobLearner",
           "ChangeListener", "session_lock", "defer_advance", "live_workers"]

log = logging.getLogger("tpq.learner_jobs")

ADVANCE_TASK, RESAMPLE_TASK, EVALUATE_TASK, REDERIVE_TASK = (
    "tpq.advance", "tpq.resample", "tpq.evaluate", "tpq.rederive")
#: procrastinate priorities of the learner's jobs (higher runs first; equal ones in the order
#: they were queued), in the order of :data:`app.learner.decide.PRIORITY_ORDER`
PRIORITIES: dict[Priority, int] = {
    name: 10 * (len(PRIORITY_ORDER) - 1 - rank) for rank, name in enumerate(PRIORITY_ORDER)}
#: seconds between two re-derivations of the learner's work from the database
REDERIVE_EVERY_S = 5
NOTIFY_CHANNEL = "tpq_session"


def session_lock(session_id: str) -> str:
    """The procrastinate lock of a session's steps (one runs at a time)."""
    return f"session:{session_id}"


def advance_priority(expert: str) -> int:
    """The priority of a session's ``advance``: a person waits for it, or an automated one."""
    return PRIORITIES["automated" if expert == "automated" else "waiting"]


def defer_advance(app: procrastinate.App, session_id: str, priority: int) -> bool:
    """Queue a step of the session unless one is already waiting; returns whether queued."""
    try:
        app.configure_task(ADVANCE_TASK, lock=session_lock(session_id),
                           queueing_lock=f"advance:{session_id}", priority=priority,
                           queue=LEARNER_QUEUE).defer(session_id=session_id)
    except AlreadyEnqueued:
        return False
    return True


class JobLearner:
    """The :class:`app.learner.base.Learner` of a replica whose learner runs in ``tpq worker``
    processes: it defers jobs, reads what the workers prepared from the database, and hears
    their writes on the PostgreSQL connection ``listen`` (a libpq conninfo).

    ``app``: the procrastinate app (:func:`app.jobs.job_app`), opened synchronously for the
    replica's lifetime; its calls are thread-safe."""

    where: Literal["workers"] = "workers"

    def __init__(self, app: procrastinate.App, reader: sessionmaker[Session],
                 writes: sessionmaker[Session], changes: SessionChanges,
                 listen: str | None = None) -> None:
        self.app, self.reader, self._writes = app, reader, writes
        self._listener = ChangeListener(listen, changes) if listen else None
        self._open = False
        #: domain -> mean returns of its target and of uniform random, computed once per
        #: process in a thread of its own (a cache any replica rebuilds)
        self._references: dict[str, dict[str, float] | None] = {}
        self._filling: set[str] = set()
        self._lock = threading.Lock()

    def start(self, resume: bool = True) -> None:
        """Open the queue and listen; the workers resume the sessions (their re-derivation)."""
        if not self._open:
            self.app.open()
            self._open = True
        if self._listener is not None:
            self._listener.start()

    def stop(self, timeout: float | None = 60.0) -> None:
        if self._listener is not None:
            self._listener.stop()
        if self._open:
            self.app.close()
            self._open = False

    def alive(self) -> int:
        """The ``tpq worker`` processes with a heartbeat in the last
        :data:`app.queues.STALLED_AFTER_S` seconds (raises SQLAlchemy's errors when the
        database cannot be read)."""
        with self.reader() as db:
            return live_workers(db, STALLED_AFTER_S)

    def schedule_advance(self, session_id: str, expert: str) -> None:
        """The session's next step, as a job. A failure to queue is logged, not raised: the
        answer is stored, and the workers' re-derivation queues its step within
        :data:`REDERIVE_EVERY_S` seconds."""
        try:
            defer_advance(self.app, session_id, advance_priority(expert))
        except Exception:
            log.exception("queueing the step of session %s failed; the workers re-derive it",
                          session_id)

    def forget_errors(self, session_id: str) -> None:
        """Count the session's failed resamples afresh (a retry): their rows go."""
        with self._writes.begin() as db:
            forget_failures(db, session_id)

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        """Query n+1 as a worker prepared it for the answer ``choice`` to query n (read from
        the database: call it from a thread, not the event loop)."""
        with self.reader() as db:
            return prepared_query(db, session_id, n + 1, choice)

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        """The (n answers, last choice) resamples of the session the workers have done."""
        with self.reader() as db:
            return done_resamples(db, session_id)

    def reference_returns(self, domain: str) -> dict[str, float] | None:
        """The plot's scale for ``domain``; ``None`` until a thread of this process has
        computed it."""
        if domain in self._references:
            return self._references[domain]
        with self._lock:
            if domain in self._filling:
                return None
            self._filling.add(domain)

        def fill() -> None:
            self._references[domain] = compute.references(domain)

        threading.Thread(target=fill, name=f"tpq-references-{domain}", daemon=True).start()
        return None


def live_workers(db: Session, within_s: float) -> int:
    """How many ``tpq worker`` processes sent a heartbeat in the last ``within_s`` seconds
    (procrastinate's table of workers; a stopped worker removes its row)."""
    return int(db.scalar(text(
        "SELECT count(*) FROM procrastinate_workers "
        "WHERE last_heartbeat > now() - make_interval(secs => :s)"), {"s": within_s}) or 0)


def notify_on_commit(db: Session, engine: Engine, session_id: str) -> None:
    """Tell the replicas about this transaction's writes to the session when it commits."""
    if engine.dialect.name == "postgresql":
        db.execute(text("SELECT pg_notify(:c, :p)"), {"c": NOTIFY_CHANNEL, "p": session_id})


class ChangeListener:
    """LISTENs on :data:`NOTIFY_CHANNEL` in a thread and tells ``changes`` about every session
    a worker wrote to, so long polls answer at once. Reconnects after a lost connection (the
    polls read the database once a second meanwhile)."""

    def __init__(self, conninfo: str, changes: SessionChanges,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self.conninfo, self.changes = conninfo, changes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tpq-listen", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with psycopg.connect(self.conninfo, autocommit=True) as conn:
                    conn.execute(f"LISTEN {NOTIFY_CHANNEL}")
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=1.0):
                            self.changes.notify(note.payload)
            except (psycopg.Error, OperationalError) as exc:
                log.warning("listening for the workers' writes failed (%s); again in 1 s", exc)
                self._stop.wait(1.0)

"""The learning loop behind the REST API and ``tpq run``.

Requests only read and write rows; every posterior resample and query selection runs in the
background, never inside a request. One learner thread takes tasks from a priority queue and
never waits for a resample: each runs as a future (in a worker process with ``compute_workers``)
whose completion queues the session's next ``advance``.

0. ``advance`` a human's session: after an answer, write posterior n and query n once the
   resample is done, or, if it is not, a provisional query n at once
   (:func:`core.protocol.provisional_query`: the newest posterior's draws reweighted by the
   answers since; milliseconds, computed in this thread). Posterior n follows when its resample
   finishes; a speculation (below) that matches the answer is that resample, started early.
1. ``speculate``: while query n is shown, prepare both answers "A" and "B": the provisional
   query n+1 for each, and posterior n+1 with query n+1 in the workers. Every random stream is
   derived from (seed, step, purpose) by :func:`core.seeding.session_rng`, so a speculation is
   bit-identical to computing after the answer. "equal" and "skip" are computed after the answer.
2. ``advance`` an automated session: the automated expert answers, then the next step runs;
   automated sessions never get provisional queries, so they match ``tpq experiment`` exactly.

A second thread, the evaluator, estimates the MAP policy's return after each step, so that this
never stands between an answer and the next query. Worker processes run at a lower CPU priority
than the server process, which serves requests and poses provisional queries.

The database alone defines where a session stands (n answers, the posteriors written so far, the
queries posed), so at start-up :meth:`Service.start` re-queues every active session and the worker
recomputes exactly what is missing. Transactions are owned here: the :mod:`db.crud` helpers never
commit, and no transaction stays open during a computation.

With ``jobs`` (``tpq serve --no-workers``) none of the above runs here: an answer is committed and
its work deferred to ``tpq worker`` processes (:mod:`app.learner_jobs`), whose writes come back
through the database, so any number of such processes serve the same sessions.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import logging
import queue
import secrets
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import CancelledError, Future
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app import compute
from app.changes import SessionChanges
from app.compute import Compute, FairShare, WorkerLost
from app.decide import (
    ExpertAnswers,
    Prioritise,
    Speculate,
    Standing,
    StartStep,
    StepFailed,
    StepState,
    WriteProvisional,
    WriteStep,
    next_actions,
)
from app.schemas import (
    AnswerPublic,
    Diagnostics,
    ExportPublic,
    PolicyPublic,
    QueryExport,
    QueryPublic,
    SessionCreate,
    SessionPublic,
)
from app.session_store import (
    SessionSpec,
    SessionState,
    fail_session,
    load_state,
    query_of,
    spec_of,
    speculated_step,
    unevaluated_posterior,
    write_evaluation,
    write_expert_answer,
    write_posterior,
    write_query,
)
from app.views import answer_public, inferred_noise, query_public, session_public, snapshot_public
from core.learner import Posterior, Query
from db import crud
from db.engine import derived, make_sessionmaker, read_only
from db.models import QueryRow, ResponseRow, SessionRow

if TYPE_CHECKING:  # without the [postgres] extra the job engine is not installed
    from app.learner_jobs import JobScheduler

__all__ = [
    "Service",
    "ServiceError",
    "NotFound",
    "Conflict",
    "hash_token",
    "token_matches",
]

log = logging.getLogger(__name__)

# task priorities (lower runs first)
P_HUMAN, P_SPECULATE, P_AUTOMATED = 0, 1, 2
P_EVALUATE = 0  # on the evaluator's own queue
_STOP = ("stop",)
#: (priority, the task's start tag in the fair queue, sequence number, task)
_TaskQueue = queue.PriorityQueue[tuple[int, float, int, tuple[Any, ...]]]
#: speculative steps kept in memory (2 per session waiting for a person)
MAX_SPECULATED = 512
#: a step whose computation raised is computed once more before the session is failed; one whose
#: worker process died (killed, out of memory) this many times in a row fails the session
MAX_ERRORS, MAX_WORKER_LOSSES = 2, 3
#: seconds before a task that met a passing fault (database busy, worker lost) is tried again
RETRY_DELAY_S = 1.0
#: faults of the machinery, not of a session's computation: never a reason to fail a session
_PASSING = (WorkerLost, CancelledError, OperationalError)


class ServiceError(Exception):
    """A request the service refuses; ``str(exc)`` is the message for the client."""


class NotFound(ServiceError):
    pass


class Conflict(ServiceError):
    pass


def hash_token(token: str) -> str:
    """sha256 hex digest of a bearer token (only the digest is stored)."""
    return hashlib.sha256(token.encode()).hexdigest()


def token_matches(token: str, digest: str) -> bool:
    """Whether ``token`` hashes to the stored ``digest`` (a constant-time comparison)."""
    return hmac.compare_digest(hash_token(token), digest)


def _bounded_put(cache: dict[Any, Any], key: Any, value: Any) -> None:
    """``cache[key] = value``, first dropping the oldest entries beyond ``MAX_SPECULATED`` (those
    of abandoned sessions: a session in use forgets its own entries as it moves on)."""
    while len(cache) >= MAX_SPECULATED:
        del cache[next(iter(cache))]
    cache[key] = value


def _prepared_from(cached: tuple[Posterior, Query] | None, m: int) -> bool:
    """Whether a prepared provisional step exists and was reweighted from posterior m, the
    newest one (a step prepared from an older posterior is stale)."""
    return cached is not None and cached[0].diagnostics["reweighted_from"] == m


def _step_error(future: Future[Any]) -> BaseException | None:
    """What a finished resample raised (a cancelled one: ``CancelledError``), else ``None``."""
    return CancelledError() if future.cancelled() else future.exception()


def _step_state(future: Future[Any]) -> StepState:
    if not future.done():
        return "running"
    return "failed" if _step_error(future) is not None else "done"


# ---- the service ---------------------------------------------------------------------------


class Service:
    """Sessions, answers and the background learning worker over one database."""

    def __init__(
        self, engine: Engine, compute_workers: int = 0, admin_token: str | None = None,
        jobs: JobScheduler | None = None, listen: str | None = None,
    ) -> None:
        """``jobs``: run no learner here; defer its work to ``tpq worker`` processes instead
        (:mod:`app.learner_jobs`), whose writes are heard on the PostgreSQL connection
        ``listen`` (a libpq conninfo) and reported to :attr:`changes`."""
        self.engine = engine
        self._jobs = jobs
        #: sha256 of the admin token (``None``: no admin); compared like session tokens
        self._admin_hash = hash_token(admin_token) if admin_token else None
        self._compute_workers = compute_workers
        self._compute: Compute | None = None
        self.sessionmaker = make_sessionmaker(engine)
        #: the learner's writes: only what it can compute again from the answers (db.engine)
        self._learner_writes = make_sessionmaker(derived(engine))
        #: sessions for transactions that only read: they never block the worker's writes
        self.reader = make_sessionmaker(read_only(engine))
        self._learner_tasks: _TaskQueue = queue.PriorityQueue()
        self._evaluator_tasks: _TaskQueue = queue.PriorityQueue()
        self._seq = itertools.count()
        #: fair queuing of the learner thread's time over sessions: among tasks of one priority,
        #: the lowest start tag goes first (a fresh session's first query overtakes every busy
        #: session; app.compute.FairShare)
        self._shares = {"learner": FairShare(), "evaluator": FairShare()}
        self._lock = threading.Lock()
        self._queued: set[tuple[Any, ...]] = set()
        # (session id, n answers, last choice) -> future (posterior n, query n | None)
        self._speculated: dict[tuple[str, int, str], Future[tuple[Posterior, Query | None]]] = {}
        # the same key -> (posterior m reweighted by the answers since, provisional query n)
        self._provisional: dict[tuple[str, int, str], tuple[Posterior, Query]] = {}
        # (session id, m) -> log-likelihood (M,) of answers m, m+1, ... under posterior m's draws
        self._log_liks: dict[tuple[str, int], list[np.ndarray]] = {}
        self._specs: dict[str, SessionSpec] = {}
        # the same key -> query n of a finished speculation, kept after its step was written
        self._branches: dict[tuple[str, int, str], Query | None] = {}
        #: domain -> mean returns of its target and of uniform random, filled by the evaluator
        self._references: dict[str, dict[str, float] | None] = {}
        #: domains whose references a thread computes (without a learner here)
        self._references_filling: set[str] = set()
        #: told after every write of the learner, per session (long polls, :meth:`wait`)
        self.changes = SessionChanges()
        self._listener = None
        if listen:  # PostgreSQL only: the job engine's modules are imported only here
            from app.learner_jobs import ChangeListener

            self._listener = ChangeListener(listen, self.changes)
        self._threads: list[threading.Thread] = []
        #: set first thing in :meth:`stop`: a task that dies from then on is not a failure
        self._stopping = False
        #: (session id, n answers, last choice) -> how often that step's computation raised, and
        #: how often its worker died
        self._errors: dict[tuple[str, int, str], list[int]] = {}

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self, resume: bool = True) -> None:
        """Start the worker; with ``resume``, continue every active session where it stood."""
        if self._threads:
            return
        self._stopping = False
        if self._jobs is not None:  # the workers resume the sessions (their re-derivation)
            self._jobs.open()
            if self._listener is not None:
                self._listener.start()
            return
        self._compute = Compute(self._compute_workers)
        if resume:
            with self.reader() as db:
                rows = [(sid, crud.get_session(db, sid)) for sid in crud.unfinished_session_ids(db)]
            for sid, row in rows:
                assert row is not None
                self._schedule_advance(sid, row.expert)
        self._threads = [
            threading.Thread(target=self._work, args=(tasks, self._shares[name]), name=f"tpq-{name}",
                             daemon=True)
            for name, tasks in (("learner", self._learner_tasks),
                                ("evaluator", self._evaluator_tasks))
        ]
        for thread in self._threads:
            thread.start()

    def stop(self, timeout: float | None = 60.0) -> None:
        """Finish the running task, drop the rest (they are recomputed on the next start).

        Nothing that fails from here on marks a session failed: a stop of any kind leaves every
        session as the database says it stands, to be resumed by the next start.
        """
        self._stopping = True
        if self._jobs is not None:
            if self._listener is not None:
                self._listener.stop()
            self._jobs.close()
            return
        for tasks in (self._learner_tasks, self._evaluator_tasks):
            tasks.put((-1, 0.0, next(self._seq), _STOP))
        for thread in self._threads:
            thread.join(timeout)
        self._threads = []
        if self._compute is not None:
            self._compute.shutdown()
            self._compute = None

    # ---- requests (each one transaction, committed here) -----------------------------------
    def create_session(
        self, db: Session, body: SessionCreate, link: Callable[[SessionRow], None] | None = None,
    ) -> tuple[SessionPublic, str]:
        """Store a new session; returns its public view and the bearer token (shown once).

        ``link``: called with the new row before the commit, to add rows that belong with it
        (a study's participant) in the same transaction.
        """
        config = body.learner_config()
        token = secrets.token_urlsafe(32)
        row = SessionRow(
            id=uuid.uuid4().hex,
            domain=body.domain,
            selector=body.selector,
            settings={"learner": config.to_dict(), "expert_noise": body.expert_noise},
            seed=body.seed if body.seed is not None else secrets.randbelow(2**63),
            expert=body.expert,
            status="active",
            token_hash=hash_token(token),
            max_queries=body.max_queries,
        )
        db.add(row)
        db.flush()
        if link is not None:
            link(row)
            db.flush()
        view = session_public(db, row)
        db.commit()
        self._schedule_advance(row.id, row.expert, 0)
        return view, token

    def authenticate(self, db: Session, session_id: str, token: str) -> SessionRow:
        """The session if ``token`` is its bearer token; :class:`NotFound` or ``PermissionError``."""
        row = crud.get_session(db, session_id)
        if row is None:
            raise NotFound(f"no session {session_id!r}")
        if not token_matches(token, row.token_hash):
            raise PermissionError(f"the token is not valid for session {session_id!r}")
        return row

    def is_admin(self, token: str) -> bool:
        """Whether ``token`` is the admin token (constant-time comparison of the digests)."""
        return self._admin_hash is not None and token_matches(token, self._admin_hash)

    @property
    def has_admin(self) -> bool:
        return self._admin_hash is not None

    def get_session(self, db: Session, session_id: str) -> SessionRow:
        """The session ``session_id``, as ``db`` sees it; :class:`NotFound` if there is none."""
        row = crud.get_session(db, session_id)
        if row is None:
            raise NotFound(f"no session {session_id!r}")
        return row

    def list_sessions(self, db: Session, limit: int, offset: int) -> list[SessionPublic]:
        """Sessions, newest first, ``offset`` skipped and at most ``limit`` of them."""
        views = [session_public(db, row) for row in crud.list_sessions(db, limit, offset)]
        db.commit()
        return views

    def delete_session(self, db: Session, row: SessionRow) -> None:
        """Delete the session with its queries, answers and snapshots (one transaction).

        A learner task still running for it finds no session to write to and does nothing;
        its speculations are left to the learner thread, which alone iterates over them (they
        are never used again and age out at ``MAX_SPECULATED``).
        """
        crud.delete_session(db, row.id)
        db.commit()
        self._specs.pop(row.id, None)
        self.changes.forget(row.id)

    def retry(self, db: Session, row: SessionRow) -> SessionPublic:
        """Make a failed session active again and let the learner take it up where it stood;
        :class:`Conflict` unless it failed."""
        row = self.get_session(db, row.id)  # as this transaction sees it
        if row.status != "failed":
            raise Conflict(f"session {row.id!r} is {row.status}; only a failed session is retried")
        row.status, row.error = "active", None
        db.flush()
        view = session_public(db, row)
        db.commit()
        for key in [k for k in self._errors if k[0] == row.id]:
            del self._errors[key]
        self._schedule_advance(row.id, row.expert)
        return view

    # Read-only requests end their transaction as soon as the view is built, so that the
    # database's write lock (SQLite) is never held while a response is sent.
    def session(self, db: Session, row: SessionRow) -> SessionPublic:
        view = session_public(db, row)
        db.commit()
        return view

    def current_query(self, db: Session, row: SessionRow) -> QueryPublic | None:
        """The query waiting for an answer, ``None`` while the next one is prepared.

        Raises :class:`Conflict` once the session is finished or failed.
        """
        if row.status != "active":
            raise Conflict(
                f"session {row.id!r} is {row.status}; it asks no more queries"
                + (f" ({row.error})" if row.error else "")
            )
        head = crud.latest_query_head(db, row.id)
        view = None
        if head is not None and not head[2]:  # posed and unanswered: load it
            latest = crud.get_query(db, row.id, head[0])
            view = query_public(latest) if latest is not None else None
        db.commit()
        return view

    async def wait_for_query(self, row: SessionRow, wait: float,
                             disconnected: Callable[[], Any]) -> QueryPublic | None:
        """:meth:`current_query`, waiting up to ``wait`` seconds for it to exist (a long poll).

        Holds no thread and no transaction while it waits: the database is read again in a
        worker thread only after the learner wrote something (or once a second, should another
        process write to the same database). ``disconnected``: an awaitable check that the
        client went away (the wait then ends).
        """
        deadline = time.monotonic() + wait

        def read() -> QueryPublic | None:
            with self.reader() as db:
                return self.current_query(db, self.get_session(db, row.id))

        while True:
            seen = self.changes.generation(row.id)  # before the read: no write is missed
            view = await run_in_threadpool(read)
            left = deadline - time.monotonic()
            if view is not None or left <= 0 or await disconnected():
                return view
            await self.changes.wait(row.id, seen, min(1.0, left))

    def answer(
        self, db: Session, row: SessionRow, query_id: int, choice: str, response_ms: int
    ) -> AnswerPublic:
        """Store the answer to the current query and wake the worker.

        Answering an answered query again with the same choice returns the stored answer;
        another choice, or a query that is not the current one, raises :class:`Conflict`.
        """
        row = self.get_session(db, row.id)  # as this transaction sees it (read before it began)
        query = crud.get_query(db, row.id, query_id)
        if query is None:
            raise NotFound(f"session {row.id!r} has no query {query_id}")
        if query.response is not None:
            return self._repeat(query, query.response, choice)
        if row.expert == "automated":
            raise Conflict(f"session {row.id!r} is answered by the automated expert")
        if row.status != "active":
            raise Conflict(f"session {row.id!r} is {row.status}; it takes no more answers")
        latest = crud.latest_query_head(db, row.id)
        if latest is None or latest[0] != query.id:
            raise Conflict(f"query {query_id} is not the current query of session {row.id!r}")
        try:
            response = crud.add_response(db, query, choice, response_ms)
            db.commit()
        except IntegrityError:  # answered concurrently: one answer wins, the other sees it
            db.rollback()
            db.refresh(query)
            if query.response is None:
                raise
            return self._repeat(query, query.response, choice)
        self._schedule_advance(row.id, row.expert, query.index + 1)
        return answer_public(query, response)

    @staticmethod
    def _repeat(query: QueryRow, response: ResponseRow, choice: str) -> AnswerPublic:
        if response.choice != choice:
            raise Conflict(
                f"query {query.id} was already answered {response.choice!r}; "
                f"an answer cannot be changed to {choice!r}"
            )
        return answer_public(query, response)

    def policy(self, db: Session, row: SessionRow) -> PolicyPublic | None:
        """The MAP policy of the newest posterior, ``None`` before the first one exists."""
        snap = crud.latest_snapshot(db, row.id)
        db.commit()
        if snap is None:
            return None
        spec = self._spec(row)
        return PolicyPublic(
            session_id=row.id,
            domain=row.domain,
            n_answers=snap.n_answers,
            theta=snap.map_theta,
            action_names=list(spec.action_names),
            estimated_return=snap.estimated_return,
            return_std=snap.return_std,
            eval_episodes=spec.config.eval_episodes,
            reference_returns=self.reference_returns(row.domain),
            diagnostics=Diagnostics(
                engine="smc" if spec.config.smc else "hmc", acceptance=snap.acceptance, ess=snap.ess, seconds=snap.seconds,
                n_answers=snap.n_answers, noise=inferred_noise(snap),
            ),
        )

    def reference_returns(self, domain: str) -> dict[str, float] | None:
        """The plot's scale for ``domain``; without a learner here it is computed once per
        process in a thread of its own (a cache any replica rebuilds), ``None`` until then."""
        if domain in self._references:  # None for a domain without a target
            return self._references[domain]
        known = None
        if self._jobs is not None:
            with self._lock:
                if domain in self._references_filling:
                    return None
                self._references_filling.add(domain)

            def fill() -> None:
                self._references[domain] = compute.references(domain)

            threading.Thread(target=fill, name=f"tpq-references-{domain}", daemon=True).start()
        return known

    def export(self, db: Session, row: SessionRow, with_posterior: bool = False) -> ExportPublic:
        """The whole session: queries with their answers, and every posterior snapshot."""
        queries = [
            QueryExport(
                **query_public(q).model_dump(),
                thetas=q.thetas,
                provisional=q.provisional,
                answer=answer_public(q, q.response) if q.response is not None else None,
            )
            for q in crud.list_queries(db, row.id)
        ]
        snapshots = [snapshot_public(s, with_posterior) for s in crud.list_snapshots(db, row.id)]
        view = ExportPublic(session=session_public(db, row), queries=queries, snapshots=snapshots)
        db.commit()
        return view

    def wait(
        self,
        session_id: str,
        predicate: Callable[[Session, SessionRow], bool],
        timeout: float,
    ) -> bool:
        """Block until ``predicate(db, session)`` holds after some worker write, or timeout.

        Returns whether it holds. For ``tpq run`` and tests; requests never wait.
        """
        deadline = time.monotonic() + timeout
        while True:
            seen = self.changes.generation(session_id)
            with self.reader() as db:
                if predicate(db, self.get_session(db, session_id)):
                    return True
            if not self.changes.block(session_id, seen, deadline):
                return False

    async def query_index(self, row: SessionRow, query_id: int) -> int:
        """The index of query ``query_id`` of the session; :class:`NotFound` if it has none."""
        def read() -> int:
            with self.reader() as db:
                q = crud.get_query(db, row.id, query_id)
                if q is None:
                    raise NotFound(f"session {row.id!r} has no query {query_id}")
                return q.index
        return await run_in_threadpool(read)

    @property
    def learner_here(self) -> bool:
        """Whether this process runs the learner (else ``tpq worker`` processes do)."""
        return self._jobs is None

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        """Query n+1 as prepared for the answer ``choice`` to query n, once that speculation
        has finished (then it is the query that answer stores: bit for bit the same); ``None``
        before, or for the last query. Without a learner here it reads the workers'
        speculations from the database (call it from a thread, not the event loop)."""
        if not self.learner_here:
            with self.reader() as db:
                found = speculated_step(db, session_id, n + 1, choice)
            return None if found is None else found[1]
        key = (session_id, n + 1, choice)
        future = self._speculated.get(key)
        if future is None or not future.done() or future.cancelled() or future.exception():
            return self._branches.get(key)
        return future.result()[1]

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        """The (n answers, last choice) steps of a session prepared ahead of the answer."""
        return {
            (n, c)
            for (sid, n, c), f in list(self._speculated.items())
            if sid == session_id and f.done() and f.exception() is None
        }

    # ---- scheduling ------------------------------------------------------------------------
    def _put(self, priority: int, task: tuple[Any, ...]) -> None:
        with self._lock:
            if task in self._queued:
                return
            self._queued.add(task)
        thread = "evaluator" if task[0] == "evaluate" else "learner"
        tasks = self._evaluator_tasks if thread == "evaluator" else self._learner_tasks
        tasks.put((priority, self._shares[thread].start_tag(task[1]), next(self._seq), task))

    def _schedule_advance(self, session_id: str, expert: str, n: int | None = None) -> None:
        """Move the session on: here, or in a worker (``n``: the answers given, when known)."""
        if self._jobs is not None:
            with self.reader() as db:
                if n is None:
                    n = crud.count_answers(db, session_id)
                resample_s = crud.latest_resample_seconds(db, session_id)
            self._jobs.advance(session_id, expert, n, resample_s)
            return
        self._put(P_HUMAN if expert == "human" else P_AUTOMATED, ("advance", session_id))

    def _spec(self, row: SessionRow) -> SessionSpec:
        spec = self._specs.get(row.id)
        if spec is None:
            spec = self._specs[row.id] = spec_of(row)
        return spec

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
        (:meth:`_step_failed` raises then); a stop, a lost worker or a busy database never does:
        the task is tried again (the database says what is missing), or left to the next start.
        """
        kind, session_id, *_ = task
        if self._stopping:
            log.info("task %s ended by the stop (%s); resumed at the next start", task, exc)
        elif isinstance(exc, _PASSING):
            log.warning("task %s met a passing fault, tried again: %r", task, exc)
            if kind == "advance":
                timer = threading.Timer(RETRY_DELAY_S, self._retry_advance, args=(session_id,))
                timer.daemon = True
                timer.start()
        elif kind == "advance":  # the learner failed: record it on the session, go on
            log.exception("task %s failed", task)
            self._fail(session_id, f"{type(exc).__name__}: {exc}")
        else:  # a speculation is redone after the answer; an evaluation is only an estimate
            log.exception("task %s failed", task)

    def _retry_advance(self, session_id: str) -> None:
        if self._stopping:
            return
        with self.reader() as db:
            row = crud.get_session(db, session_id)
            expert = row.expert if row is not None else None
        if expert is not None:
            self._schedule_advance(session_id, expert)

    def _fail(self, session_id: str, message: str) -> None:
        with self._learner_writes.begin() as db:
            fail_session(db, session_id, message)

    def _load(self, session_id: str) -> SessionState | None:
        with self.reader() as db:
            return load_state(db, session_id)

    def _advance(self, session_id: str) -> None:
        """Move the session one step on from where the database says it stands: what to do is
        :func:`app.decide.next_actions`'s; this carries it out.

        The learner thread never waits for a resample: each runs as a future whose completion
        queues another ``advance``. A person who answers before it finishes gets a provisional
        query at once (:func:`core.protocol.provisional_query`); posterior n, and the queries
        after it, follow from the sampler as usual.
        """
        state = self._load(session_id)
        if state is None:
            return
        row, answered, choices, pending = state.row, state.answered, state.choices, state.pending
        spec = self._spec(row)
        sid, n, m = row.id, state.n, state.m
        futures = {k: f for k in range(m + 1, n + 1)
                   if (f := self._speculated.get(self._step_key(sid, k, choices))) is not None}
        standing = Standing(n=n, m=m, pending=pending is not None,
                            automated=spec.expert_noise is not None,
                            max_queries=spec.max_queries,
                            steps={k: _step_state(f) for k, f in futures.items()})
        base = state.posterior()
        for action in next_actions(standing):
            match action:
                case WriteStep(k):
                    posterior, query = futures[k].result()
                    with self._learner_writes.begin() as db:
                        write_posterior(db, sid, k, posterior)
                        if k == n:
                            write_query(db, sid, n, query)
                    self._forget(sid, k)
                    self.changes.notify(sid)
                    self._put(P_EVALUATE, ("evaluate", sid, k))
                    self._schedule_advance(sid, row.expert)
                case StepFailed(k):
                    exc = _step_error(futures[k])
                    assert exc is not None
                    self._step_failed(row, self._step_key(sid, k, choices), exc)
                case Prioritise(ks, priority):
                    assert self._compute is not None
                    for k in ks:
                        self._compute.prioritise(futures[k], priority)
                case StartStep(priority):
                    if self._submit_step(row, spec, [query_of(q) for q in answered], choices,
                                         base, priority).done():
                        return  # computed in this thread: the next advance writes it
                case Speculate():
                    for choice in ("A", "B"):
                        self._put(P_SPECULATE, ("speculate", sid, n, choice))
                case ExpertAnswers():
                    assert pending is not None
                    self._expert_answers(row, spec, pending)
                case WriteProvisional():
                    assert base is not None
                    self._write_provisional(row, spec, base, answered, choices, m)

    def _write_provisional(
        self, row: SessionRow, spec: SessionSpec, base: Posterior, answered: list[QueryRow],
        choices: list[str], m: int,
    ) -> None:
        """Pose query n at once from posterior m reweighted by answers m..n-1 (prepared by a
        speculation if it matched the answer), then advance again."""
        sid, n = row.id, len(choices)
        cached = self._provisional.pop(self._step_key(sid, n, choices), None)
        if not _prepared_from(cached, m):
            cached = self._provisional_query(spec, sid, base, answered[m:], choices[m:],
                                             given=n - m)
        reweighted, query = cached
        with self._learner_writes.begin() as db:
            write_query(db, sid, n, query, provisional={
                "base_answers": m, "weight_ess": reweighted.diagnostics["weight_ess"],
            })
        self.changes.notify(sid)
        self._schedule_advance(sid, row.expert)

    def _step_failed(self, row: SessionRow, key: tuple[str, int, str], exc: BaseException) -> None:
        """The resample ``key`` raised ``exc``: compute it again (a lost worker up to
        ``MAX_WORKER_LOSSES`` times, a raised error once more); raise if that was the last try.

        The computation is pure, so an error that comes back is the session's own, and the
        session fails with it (its owner may retry it); a lost worker says nothing about the job
        unless it keeps happening to this one.
        """
        del self._speculated[key]
        counts = self._errors.setdefault(key, [0, 0])
        lost = isinstance(exc, WorkerLost | CancelledError)
        counts[lost] += 1
        if self._stopping:
            return
        if lost and counts[1] >= MAX_WORKER_LOSSES:
            raise RuntimeError(
                f"the learner process computing the resample after {key[1]} answers died "
                f"{counts[1]} times in a row (out of memory, or killed): {exc}"
            ) from exc
        if not lost and counts[0] >= MAX_ERRORS:
            raise RuntimeError(
                f"resampling after {key[1]} answers failed {counts[0]} times: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        log.warning("the resample after %d answers of session %s raised %r; computing it again",
                    key[1], key[0], exc)
        self._schedule_advance(row.id, row.expert)

    @staticmethod
    def _step_key(session_id: str, n: int, choices: list[str]) -> tuple[str, int, str]:
        """Key of the resample after n answers whose last one is ``choices[n - 1]``."""
        return session_id, n, choices[n - 1] if n else ""

    def _submit_step(
        self, row: SessionRow, spec: SessionSpec, queries: list[Query], choices: list[str],
        previous: Posterior | None, priority: str,
    ) -> Future[tuple[Posterior, Query | None]]:
        """Start posterior n (n = ``len(choices)``) and query n; when it is done, ``advance``.

        ``priority``: the job's class in the fair share of the workers (``compute.PRIORITIES``).
        A person's first query is computed here in the learner thread: prior draws and one
        selection, the work of a provisional query (milliseconds), which must not wait for a
        worker to finish someone else's resample.
        """
        key = self._step_key(row.id, len(choices), choices)
        if key in self._speculated:
            return self._speculated[key]
        assert self._compute is not None
        args = (compute.step, spec.domain, spec.config, spec.selector, spec.seed, queries, choices,
                previous, spec.max_queries)
        future = (self._compute.run_here(*args) if priority == "waiting" else
                  self._compute.submit(*args, owner=row.id, priority=priority))
        _bounded_put(self._speculated, key, future)
        sid, expert = row.id, row.expert
        future.add_done_callback(lambda _: self._schedule_advance(sid, expert))
        return future

    def _provisional_query(
        self, spec: SessionSpec, session_id: str, base: Posterior, queries: list[QueryRow],
        choices: list[str], given: int,
    ) -> tuple[Posterior, Query]:
        """Computed here in the learner thread: milliseconds, and the compute workers are busy.

        The first ``given`` choices are the person's (the rest are speculative); their
        log-likelihoods under ``base``'s draws are kept, so each answer is weighed once.
        """
        key = (session_id, int(base.diagnostics.get("n_answers", 0)))
        known = self._log_liks.get(key, [])
        reweighted, query, log_liks = compute.provisional(
            spec.domain, spec.config, spec.selector, spec.seed, base,
            [query_of(q) for q in queries], choices, known[:given],
        )
        if given > len(known):
            _bounded_put(self._log_liks, key, log_liks[:given])
        return reweighted, query

    def _forget(self, session_id: str, n: int) -> None:
        """Drop what was prepared for steps up to n, and weights of draws older than posterior n.

        The queries of finished speculations stay a while in :attr:`_branches`: a page's hidden
        client may fetch a branch's recording after the answer (:meth:`branch_query`)."""
        for key in [k for k in self._speculated if k[0] == session_id and k[1] <= n]:
            future = self._speculated[key]
            if future.done() and not future.cancelled() and future.exception() is None:
                _bounded_put(self._branches, key, future.result()[1])
        for cache in (self._speculated, self._provisional, self._errors):
            for stale in [k for k in cache if k[0] == session_id and k[1] <= n]:
                del cache[stale]
        for stale in [k for k in self._log_liks if k[0] == session_id and k[1] < n]:
            del self._log_liks[stale]

    def _expert_answers(self, row: SessionRow, spec: SessionSpec, pending: QueryRow) -> None:
        """The automated expert's answer, computed here: a few rollouts, never queued behind a
        resample in the compute workers."""
        assert spec.expert_noise is not None
        t0 = time.perf_counter()
        choice = compute.answer(
            spec.domain, spec.config, spec.expert_noise, query_of(pending), spec.seed, pending.index
        )
        ms = int(round(1000 * (time.perf_counter() - t0)))
        with self._learner_writes.begin() as db:
            if not write_expert_answer(db, row.id, pending.id, choice, ms):
                return
        self._schedule_advance(row.id, row.expert)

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
        key = self._step_key(session_id, n + 1, after)
        cached = self._provisional.get(key)
        if n + 1 < spec.max_queries and not _prepared_from(cached, m):
            _bounded_put(self._provisional, key, self._provisional_query(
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
        with self._learner_writes.begin() as db:
            write_evaluation(db, session_id, n, returns)
        if spec.domain not in self._references:  # once per domain: the scale of the plot
            self._references[spec.domain] = self._compute.submit(
                compute.references, spec.domain, priority="evaluate").result()

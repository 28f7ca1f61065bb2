"""The service behind the REST API and ``tpq run``: sessions, answers, views.

Requests only read and write rows; every posterior resample and query selection runs in the
background, never inside a request, in the service's :class:`app.learner.base.Learner`: this
process's :class:`app.learner.embedded.EmbeddedLearner` (a learner thread and an evaluator), or
(``tpq serve --no-workers``) a :class:`app.learner.jobs.JobLearner`, whose ``tpq worker``
processes take the work and write back through the database, so any number of such processes
serve the same sessions.

Transactions are owned here and in the learner: the :mod:`db.crud` helpers never commit, and
no transaction stays open during a computation.

While the storage refuses the learner's writes for a session (a full disk, a lost database), a
long poll for its next query ends with :class:`CannotStore` (503 with ``Retry-After``) instead of
"being prepared" (:mod:`app.sessions.storage`).
"""

from __future__ import annotations

import logging
import secrets
import time
import uuid
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.learner.base import Learner
from app.learner.embedded import EmbeddedLearner
from app.learner.store import SessionSpec, spec_of
from app.sessions.changes import SessionChanges
from app.sessions.errors import CannotStore, Conflict, NotFound, hash_token, token_matches
from app.sessions.policy_file import PolicyFiles
from app.sessions.predictive import session_predictive
from app.sessions.schemas import (
    AnswerPublic,
    ExportPublic,
    PolicyPublic,
    QueryPublic,
    SessionCreate,
    SessionPublic,
)
from app.sessions.storage import CANNOT_STORE, StorageHealth
from app.sessions.views import (
    answer_public,
    export_public,
    policy_public,
    query_public,
    session_public,
)
from core.learner import Query
from db import crud
from db.engine import derived, make_sessionmaker, read_only
from db.models import QueryRow, ResponseRow, SessionRow

if TYPE_CHECKING:
    from app.replay.signing import LinkKeys

__all__ = ["Service"]

log = logging.getLogger(__name__)
T = TypeVar("T")


# ---- the service ---------------------------------------------------------------------------


class Service(PolicyFiles):
    """Sessions, answers and the background learning worker over one database."""

    def __init__(
        self, engine: Engine, compute_workers: int = 0, admin_token: str | None = None,
        learner: Callable[[Service], Learner] | None = None, links: LinkKeys | None = None,
    ) -> None:
        """``learner``: makes the service's learner from the service (its ``reader``,
        ``sessionmaker`` and ``changes``); by default an :class:`EmbeddedLearner` with
        ``compute_workers`` worker processes (``tpq serve --no-workers`` passes a
        :class:`app.learner.jobs.JobLearner`). ``links``: the keys of the replays' signed links
        (``None``: this service hands out no links, as in ``tpq run``)."""
        self.engine = engine
        self.links = links
        #: sha256 of the admin token (``None``: no admin); compared like session tokens
        self._admin_hash = hash_token(admin_token) if admin_token else None
        self.sessionmaker = make_sessionmaker(engine)
        #: sessions for transactions that only read: they never block the worker's writes
        self.reader = make_sessionmaker(read_only(engine))
        self._specs: dict[str, SessionSpec] = {}
        #: told after every write of the learner, per session (long polls, :meth:`wait`)
        self.changes = SessionChanges()
        #: sessions whose learner writes the storage refused (the long polls read it)
        self.storage = StorageHealth()
        self.learner: Learner = learner(self) if learner is not None else EmbeddedLearner(
            self.reader, make_sessionmaker(derived(engine)), self.changes, self._spec,
            compute_workers, self.storage)

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self, resume: bool = True) -> None:
        """Start the learner; with ``resume``, continue every active session where it stood."""
        self.learner.start(resume)

    def stop(self, timeout: float | None = 60.0) -> None:
        """Stop the learner: its running work ends, the rest waits for the next start.

        Nothing that fails from here on marks a session failed: a stop of any kind leaves every
        session as the database says it stands, to be resumed by the next start.
        """
        self.learner.stop(timeout)

    def learners_seen(self) -> tuple[Literal["embedded", "workers"], int]:
        """Who computes this server's sessions and how many of them are alive: ``("embedded",
        1 or 0)`` for the learner thread of this process, ``("workers", n)`` for the
        ``tpq worker`` processes with a recent heartbeat (raises SQLAlchemy's errors when the
        database cannot be read)."""
        return self.learner.where, self.learner.alive()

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
        self.learner.schedule_advance(row.id, row.expert)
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

    @property
    def link_keys(self) -> LinkKeys:
        """:attr:`links`, for the web app's routes, whose service always has them."""
        if self.links is None:
            raise RuntimeError("this service hands out no signed replay links")
        return self.links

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
        are never used again and age out at ``app.learner.prepared.MAX_SPECULATED``).
        """
        crud.delete_session(db, row.id)
        db.commit()
        self._specs.pop(row.id, None)
        self.changes.forget(row.id)
        self.storage.stored(row.id)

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
        self.learner.forget_errors(row.id)
        self.learner.schedule_advance(row.id, row.expert)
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
        client went away (the wait then ends). :class:`CannotStore` while the storage refuses
        the learner's writes for the session (:meth:`check_storage`).
        """
        def read() -> QueryPublic | None:
            with self.reader() as db:
                return self.current_query(db, self.get_session(db, row.id))

        return await self.long_poll(row.id, read, wait, disconnected)

    def check_storage(self, session_id: str) -> None:
        """:class:`CannotStore` while the storage refuses the learner's writes for the session
        (what a long poll for its next query says instead of "being prepared")."""
        if self.storage.failure(session_id) is not None:
            raise CannotStore(f"{CANNOT_STORE}; the next query comes as soon as it can be "
                              "stored: ask again in a few seconds")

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
        # the storage took this session's answer: an earlier refusal of its learner work no
        # longer holds (its long poll waits for the query again instead of answering 503)
        self.storage.stored(row.id)
        self.learner.schedule_advance(row.id, row.expert)
        return answer_public(query, response)

    @staticmethod
    def _repeat(query: QueryRow, response: ResponseRow, choice: str) -> AnswerPublic:
        if response.choice != choice:
            raise Conflict(f"query {query.id} was already answered {response.choice!r}; "
                           f"an answer cannot be changed to {choice!r}")
        return answer_public(query, response)

    def policy(self, db: Session, row: SessionRow) -> PolicyPublic | None:
        """The MAP policy of the newest posterior, ``None`` before the first one exists."""
        snap = crud.latest_snapshot(db, row.id)
        db.commit()
        if snap is None:
            return None
        return policy_public(row, snap, self._spec(row), self.reference_returns(row.domain),
                             session_predictive(self.transaction, db, row.id))

    def reference_returns(self, domain: str) -> dict[str, float] | None:
        """The plot's scale for ``domain`` (:meth:`app.learner.base.Learner.reference_returns`)."""
        return self.learner.reference_returns(domain)

    def export(self, db: Session, row: SessionRow, with_posterior: bool = False) -> ExportPublic:
        """The whole session: queries with their answers, and every posterior snapshot."""
        view = export_public(db, row, with_posterior)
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
        return self.learner.where == "embedded"

    def branch_query(self, session_id: str, n: int, choice: str) -> Query | None:
        """Query n+1 as prepared for the answer ``choice`` to query n, once that speculation
        has finished (then it is the query that answer stores: bit for bit the same); ``None``
        before, or for the last query (call it from a thread, not the event loop)."""
        return self.learner.branch_query(session_id, n, choice)

    def speculated(self, session_id: str) -> set[tuple[int, str]]:
        """The (n answers, last choice) steps of a session prepared ahead of the answer."""
        return self.learner.speculated(session_id)

    def _spec(self, row: SessionRow) -> SessionSpec:
        spec = self._specs.get(row.id)
        if spec is None:
            spec = self._specs[row.id] = spec_of(row)
        return spec

    # ---- for studies ----
    # The studies (app.studies) and the replays (app.replay.service) keep rows of their own
    # beside the sessions' and wait for the learner's writes as the service's long polls do.
    def transaction(self, read_only: bool = False) -> Session:
        """A new database session over the service's engine, for ``with ... as db:``;
        ``read_only``: one that only reads, and so never blocks the learner's writes (SQLite).
        The caller commits."""
        return (self.reader if read_only else self.sessionmaker)()

    async def long_poll(self, session_id: str, read: Callable[[], T | None], wait: float,
                        disconnected: Callable[[], Any], check_storage: bool = True) -> T | None:
        """``read()`` (in a worker thread) until it returns something other than ``None``, for
        up to ``wait`` seconds (then its last ``None``): read again only after the learner wrote
        for ``session_id`` (or once a second, should another process write to the same
        database), holding no thread meanwhile (:meth:`SessionChanges.poll`); ``disconnected``:
        the client went away, and the wait ends. With ``check_storage``, :class:`CannotStore`
        while the storage refuses the learner's writes for the session (:meth:`check_storage`)."""
        async def look() -> T | None:
            found = await run_in_threadpool(read)
            if found is None and check_storage:
                self.check_storage(session_id)
            return found

        return await self.changes.poll(session_id, look, lambda found: found is not None, wait,
                                       disconnected)

"""What the replay routes serve: the recordings of queries, of the next query, of a query
prepared ahead of an answer (a branch), of the MAP policy and of a study participant's trials,
and the waits for the ones not stored yet.

A recording is read from the database in a transaction that ends before the recording is made
(:mod:`app.replay.record`, cached on disk), and a wait holds no transaction at all. Errors are the
service's (:class:`~app.sessions.service.NotFound`, :class:`~app.sessions.service.Conflict`), which the HTTP layer
turns into 404 and 409; a link that does not open its path is a ``PermissionError`` (403).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.domains import get_domain
from app.replay.links import branch_replay_url, link_holder
from app.replay.record import Replays, policy_episode, record_episode, record_pair
from app.sessions.errors import Conflict, NotFound
from app.sessions.schemas import BranchesPublic, BranchPublic
from app.sessions.service import Service
from app.sessions.views import pair_digest
from core.seeding import session_rng
from db import crud
from db import studies as store
from db.models import SessionRow

__all__ = ["ReplayService", "wait_branches"]

#: how often a wait for the branches looks at the learner's speculations: in memory, or in
#: the database where workers prepare them
_BRANCH_POLL_S, _BRANCH_POLL_DB_S = 0.05, 0.25


async def wait_branches(service: Service, session: SessionRow, query_id: int, index: int,
                        wait: float, disconnected: Callable[[], Any],
                        holder: str) -> BranchesPublic:
    """The next query prepared for "A" and for "B" to query ``query_id`` (number ``index``),
    waiting up to ``wait`` seconds until both are (or the client goes away); their links are
    for ``holder`` (:func:`~app.replay.links.link_holder`); one still missing then while the
    storage refuses the session's learner writes is :class:`~app.sessions.service.CannotStore` (503)."""
    def look() -> dict[str, Any]:  # choice -> the prepared core Query, or None
        return {c: service.branch_query(session.id, index, c) for c in ("A", "B")}

    async def read() -> dict[str, Any]:
        return look() if service.learner_here else await run_in_threadpool(look)

    found = await service.changes.poll(
        session.id, read, lambda found: all(q is not None for q in found.values()), wait,
        disconnected, every=_BRANCH_POLL_S if service.learner_here else _BRANCH_POLL_DB_S)
    if any(q is None for q in found.values()):
        service.check_storage(session.id)
    return BranchesPublic(**{
        c: BranchPublic(replay_url=branch_replay_url(service.link_keys, session, query_id, c,
                                                     holder),
                        digest=pair_digest(q.states))
        for c, q in found.items() if q is not None})


class ReplayService:
    """The replays of one service's sessions, recorded and cached by ``replays``."""

    def __init__(self, service: Service, replays: Replays) -> None:
        self.service = service
        self.replays = replays

    def close(self) -> None:
        self.replays.close()

    def forget(self, session_id: str) -> None:
        """Remove the session's cached recordings (the session is deleted)."""
        self.replays.cache.remove(session_id)

    def open_by_link(self, db: Session, session_id: str, path: str, exp: int, kid: str | None,
                     sig: str) -> SessionRow:
        """The session whose replay at ``path`` a signed link opens: :class:`NotFound` for an
        unknown session, ``PermissionError`` for a link that does not open it (another path,
        session or holder, a key not accepted, expired or too long)."""
        row = self.service.get_session(db, session_id)
        self.service.link_keys.verify(path, link_holder(db, row), exp, kid, sig)
        return row

    def _pair(self, session_id: str, name: str, domain_name: str, states: Any) -> bytes:
        """Both runs of ``states`` side by side, recorded once as ``name`` of the session."""
        path = self.replays.cache.path(session_id, name)
        return self.replays.cache.get_or_build(
            path, lambda: record_pair(self.replays.recorder, domain_name,
                                      get_domain(domain_name).dt, states[0], states[1]))

    def query(self, db: Session, session: SessionRow, query_id: int) -> bytes:
        """Both runs of query ``query_id``, A left and B right, at real-time speed."""
        path = self.replays.cache.path(session.id, f"q{query_id}")
        if path.exists():  # no database read needed
            db.commit()
            return path.read_bytes()
        row = crud.get_query(db, session.id, query_id)
        if row is None:
            raise NotFound(f"session {session.id!r} has no query {query_id}")
        domain_name, states = session.domain, np.asarray(row.states, dtype=np.float64)
        db.commit()  # end the read before recording
        return self._pair(session.id, f"q{query_id}", domain_name, states)

    def branch(self, db: Session, session: SessionRow, query_id: int, choice: str) -> bytes:
        """The query the answer ``choice`` to ``query_id`` will store, as prepared ahead of
        it; once that answer is given, the query it stored; :class:`NotFound` when it is
        neither prepared in this process nor stored."""
        row = crud.get_query(db, session.id, query_id)
        if row is None:
            raise NotFound(f"session {session.id!r} has no query {query_id}")
        index, sid, domain_name = row.index, session.id, session.domain
        query = self.service.branch_query(sid, index, choice)
        after = None
        if query is None and row.response is not None and row.response.choice == choice:
            after = crud.query_at(db, sid, index + 1)  # the answer was given: what it stored
        db.commit()
        if query is not None:
            states = query.states
        elif after is not None:
            states = np.asarray(after.states, dtype=np.float64)
        else:
            raise NotFound(f"the query after answering {choice!r} to query {query_id} is not "
                           "prepared (yet, or in this process)")
        return self._pair(sid, f"b{pair_digest(states)}", domain_name, states)

    def _query_after(self, session_id: str, query_id: int) -> tuple[int, list] | None:
        """``(id, states)`` of the query after ``query_id`` once stored, else ``None``;
        :class:`NotFound` for no query ``query_id``, :class:`Conflict` once the session ended."""
        with self.service.transaction(read_only=True) as db:
            q = crud.get_query(db, session_id, query_id)
            if q is None:
                raise NotFound(f"session {session_id!r} has no query {query_id}")
            nxt = crud.query_at(db, session_id, q.index + 1)
            if nxt is not None:
                return nxt.id, nxt.states
            row = crud.get_session(db, session_id)
            if row is None or row.status != "active":
                raise Conflict(f"session {session_id!r} asks no query after {query_id}")
            return None

    async def next_query(self, db: Session, session: SessionRow, query_id: int, wait: float,
                         disconnected: Callable[[], Any]) -> tuple[int, bytes] | None:
        """``(id, recording)`` of the query after ``query_id``, as soon as it is stored, within
        ``wait`` seconds (else ``None``); :class:`Conflict` if the session ends instead."""
        sid, domain_name = session.id, session.domain
        db.commit()  # hold no transaction while waiting
        found = await self.service.long_poll(sid, lambda: self._query_after(sid, query_id),
                                             wait, disconnected, check_storage=False)
        if found is None:
            return None
        next_id, states_list = found
        states = np.asarray(states_list, dtype=np.float64)
        data = await run_in_threadpool(self._pair, sid, f"q{next_id}", domain_name, states)
        return next_id, data

    def policy(self, db: Session, session: SessionRow) -> bytes | None:
        """One episode of the newest MAP policy from P0 (at most a minute of simulated time),
        drawn from the session's "replay" stream; ``None`` before the first posterior."""
        snap = crud.latest_snapshot(db, session.id)
        if snap is None:
            db.commit()
            return None
        n, theta = snap.n_answers, np.asarray(snap.map_theta, dtype=np.float64)
        domain_name, seed, sid = session.domain, session.seed, session.id
        db.commit()
        recorder = self.replays.recorder

        def build() -> bytes:
            domain = get_domain(domain_name)
            frames, frame_dt, seconds = policy_episode(domain, theta,
                                                       session_rng(seed, n, "replay"))
            caption = f"MAP policy after {n} answers: {seconds:.1f} s"
            return record_episode(recorder, domain_name, frame_dt, frames, caption=caption)

        return self.replays.cache.get_or_build(self.replays.cache.path(sid, f"policy-n{n}"),
                                               build)

    def trial(self, db: Session, participant_id: str, number: int, path: str, exp: int,
              kid: str | None, sig: str) -> bytes:
        """Both runs of a study participant's trial ``number``, opened by its signed link to
        ``path`` only (``PermissionError`` otherwise); :class:`NotFound` for no such trial."""
        p = store.get_participant(db, participant_id)
        if p is None:
            raise NotFound(f"no participant {participant_id!r}")
        self.service.link_keys.verify(path, p.token_hash, exp, kid, sig)
        trial = next((t for t in store.list_trials(db, p.id) if t.number == number), None)
        if trial is None:
            raise NotFound(f"participant has no trial {number}")
        assert p.session_id is not None  # a participant's trials are made with their session
        domain_name = self.service.get_session(db, p.session_id).domain
        states = np.asarray(trial.states, dtype=np.float64)
        sid = p.session_id
        db.commit()
        return self._pair(sid, f"t{number}", domain_name, states)

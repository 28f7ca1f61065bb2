"""Replays and the page: ``.viser`` recordings of queries and of the MAP policy, the viser client,
and the HTML page of a session.

- ``GET /api/v1/sessions/{id}/queries/{query_id}/replay.viser``: both runs of a query side by
  side (A left, B right), recorded once from the stored states and cached on disk.
- ``GET /api/v1/sessions/{id}/queries/{query_id}/next/replay.viser``: the replay of the query
  that follows ``query_id``, held open until that query exists. The page loads it into a spare,
  already started viser client while the person watches ``query_id``, so the next replay plays
  the moment the next query is stored (no client start-up after the answer).
- ``GET /api/v1/sessions/{id}/policy/replay.viser``: one full episode of the newest MAP policy
  from a start state of P0 (drawn from the session's "replay" random stream, so it is the same
  episode every time for the same posterior).
- ``/viser-client/``: the client page shipped in the viser wheel, which plays a recording given
  as ``?playbackPath=<url>``.
- ``GET /`` and ``GET /sessions/{id}``: the page (``static/index.html``); the token travels in
  the URL fragment ``#token=...``, which browsers never send to the server.

Authentication is that of the session routes (``Authorization: Bearer <token>``) with one
addition: the viser client fetches ``playbackPath`` itself and cannot send headers, so replay URLs
ALSO accept ``?token=<token>``. Such a token does reach access logs; it only opens that session.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import viser
from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from app.api.deps import DbDep, QueryId, ServiceDep, open_session
from app.replay.record import Recorder, ReplayCache, policy_episode, record_episode, record_pair
from app.service import Service
from core.domains import get_domain
from core.seeding import session_rng
from db import crud
from db.models import QueryRow, SessionRow

__all__ = ["router", "VISER_CLIENT_DIR", "replays_of"]

API = "/api/v1/sessions"
VISER_CLIENT_DIR = Path(viser.__file__).resolve().parent / "client" / "build"
STATIC_DIR = Path(__file__).resolve().parents[3] / "static"
_VISER_MEDIA = "application/octet-stream"

router = APIRouter()
router.mount("/viser-client", StaticFiles(directory=VISER_CLIENT_DIR, html=True),
             name="viser-client")

_bearer = HTTPBearer(auto_error=False)
_state_lock = threading.Lock()


class _Replays:
    """The app's recorder and replay cache, made on first use."""

    def __init__(self, data_dir: Path) -> None:
        self.recorder = Recorder()
        self.cache = ReplayCache(data_dir)


def replays_of(request: Request) -> _Replays:
    """The recorder and cache of this app (``app.state.replays``), created on first use."""
    state = request.app.state
    with _state_lock:
        if getattr(state, "replays", None) is None:
            state.replays = _Replays(Path(state.settings.data_dir))
    return state.replays


def replay_session(
    session_id: str,
    db: DbDep,
    service: ServiceDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    token: Annotated[str | None, Query(description="the bearer token, for clients that cannot "
                                              "send headers (the viser client's playbackPath)")] = None,
) -> SessionRow:
    """The session ``session_id`` opened by a bearer header or ``?token=``; 401 / 403 / 404."""
    given = credentials.credentials if credentials is not None else token
    if not given:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing token: send 'Authorization: Bearer <token>' or add '?token=<token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return open_session(service, db, session_id, given)


ReplaySession = Annotated[SessionRow, Depends(replay_session)]


def _viser(data: bytes) -> Response:
    # private: the URL may carry the token; a recording never changes once made
    return Response(data, media_type=_VISER_MEDIA,
                    headers={"Cache-Control": "private, max-age=86400"})


@router.get(API + "/{session_id}/queries/{query_id}/replay.viser", tags=["replays"],
            response_class=Response,
            responses={200: {"content": {_VISER_MEDIA: {}}, "description": "a .viser recording"}})
def query_replay(session: ReplaySession, query_id: QueryId, db: DbDep,
                 request: Request) -> Response:
    """Both runs of query ``query_id`` side by side, A left and B right, at real-time speed."""
    replays = replays_of(request)
    path = replays.cache.path(session.id, f"q{query_id}")
    if path.exists():  # no database read needed
        db.commit()
        return _viser(path.read_bytes())
    row = crud.get_query(db, session.id, query_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"session {session.id!r} has no query {query_id}")
    domain_name, states = session.domain, np.asarray(row.states, dtype=np.float64)
    db.commit()  # end the read before recording
    dt = get_domain(domain_name).dt
    data = replays.cache.get_or_build(
        path, lambda: record_pair(replays.recorder, domain_name, dt, states[0], states[1]))
    return _viser(data)


def _query_after(service: Service, session_id: str, query_id: int) -> tuple[int, list] | None:
    """``(id, states)`` of the query after ``query_id`` once stored, else ``None``; 404 / 409."""
    with service.sessionmaker() as db:
        q = crud.get_query(db, session_id, query_id)
        if q is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND,
                                f"session {session_id!r} has no query {query_id}")
        nxt = db.scalars(select(QueryRow).where(QueryRow.session_id == session_id,
                                                QueryRow.index == q.index + 1)).first()
        if nxt is not None:
            return nxt.id, nxt.states
        row = crud.get_session(db, session_id)
        if row is None or row.status != "active":
            raise HTTPException(status.HTTP_409_CONFLICT,
                                f"session {session_id!r} asks no query after {query_id}")
        return None


@router.get(API + "/{session_id}/queries/{query_id}/next/replay.viser", tags=["replays"],
            response_class=Response,
            responses={200: {"content": {_VISER_MEDIA: {}}, "description": "a .viser recording"},
                       408: {"description": "no next query within max_wait seconds"}})
async def next_query_replay(
    session: ReplaySession,
    query_id: QueryId,
    db: DbDep,
    service: ServiceDep,
    request: Request,
    max_wait: Annotated[float, Query(ge=0, le=3600, description="seconds to wait")] = 1800,
) -> Response:
    """The replay of the query after ``query_id``, sent as soon as that query is stored.

    The ``X-Query-Id`` header names it. 409 if the session ends instead.
    """
    sid, domain_name = session.id, session.domain
    db.commit()  # hold no transaction while waiting
    deadline = time.monotonic() + max_wait
    # the database is read again only after the learner wrote something (or once a second,
    # should another process write to the same database), not on every tick
    seen, read_at = service.generation, time.monotonic()
    while (found := await run_in_threadpool(_query_after, service, sid, query_id)) is None:
        while True:
            if time.monotonic() > deadline or await request.is_disconnected():
                raise HTTPException(status.HTTP_408_REQUEST_TIMEOUT,
                                    f"no query after {query_id} within {max_wait:g} s")
            if service.generation != seen or time.monotonic() - read_at >= 1.0:
                break
            await asyncio.sleep(0.01)
        seen, read_at = service.generation, time.monotonic()  # before the read: no write missed
    next_id, states_list = found
    replays = replays_of(request)
    states = np.asarray(states_list, dtype=np.float64)
    dt = get_domain(domain_name).dt
    data = await run_in_threadpool(
        replays.cache.get_or_build, replays.cache.path(sid, f"q{next_id}"),
        lambda: record_pair(replays.recorder, domain_name, dt, states[0], states[1]))
    resp = _viser(data)
    resp.headers["X-Query-Id"] = str(next_id)
    return resp


@router.get(API + "/{session_id}/policy/replay.viser", tags=["replays"],
            response_class=Response,
            responses={200: {"content": {_VISER_MEDIA: {}}, "description": "a .viser recording"},
                       202: {"description": "no posterior yet; poll again"}})
def policy_replay(session: ReplaySession, db: DbDep, request: Request) -> Response:
    """One episode of the newest MAP policy from P0 (at most a minute of simulated time)."""
    snap = crud.latest_snapshot(db, session.id)
    if snap is None:
        db.commit()
        return Response('{"detail": "the first posterior is being sampled"}',
                        status_code=status.HTTP_202_ACCEPTED, media_type="application/json")
    n, theta = snap.n_answers, np.asarray(snap.map_theta, dtype=np.float64)
    domain_name, seed, sid = session.domain, session.seed, session.id
    db.commit()
    replays = replays_of(request)
    path = replays.cache.path(sid, f"policy-n{n}")

    def build() -> bytes:
        domain = get_domain(domain_name)
        frames, frame_dt, seconds = policy_episode(domain, theta, session_rng(seed, n, "replay"))
        caption = f"MAP policy after {n} answers: {seconds:.1f} s"
        return record_episode(replays.recorder, domain_name, frame_dt, frames, caption=caption)

    return _viser(replays.cache.get_or_build(path, build))


@router.get("/", include_in_schema=False)
def page_root() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html")


@router.get("/sessions/{session_id}", include_in_schema=False)
def page_session(session_id: str) -> FileResponse:
    """The same page; it reads the token from the URL fragment and the id from the path."""
    return FileResponse(STATIC_DIR / "index.html")

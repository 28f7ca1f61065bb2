"""Replays: ``.viser`` recordings of queries and of the MAP policy, and the viser client.

- ``GET /api/v1/sessions/{id}/queries/{query_id}/replay.viser``: both runs of a query side by
  side (A left, B right), recorded once from the stored states and cached on disk.
- ``GET /api/v1/sessions/{id}/queries/{query_id}/next/replay.viser``: the replay of the query
  that follows ``query_id``, held open until that query exists. The page loads it into a spare,
  already started viser client while the person watches ``query_id``, so the next replay plays
  the moment the next query is stored (no client start-up after the answer).
- ``GET /api/v1/sessions/{id}/queries/{query_id}/branches/{choice}/replay.viser``: the replay of
  the query that the answer ``choice`` ("A" or "B") to ``query_id`` will store, as the learner
  prepared it ahead of the answer (its speculation). The page plays it the moment the person
  answers, before the answer has even reached the server, and checks the query then stored by
  its ``digest`` (:func:`app.replay.service.wait_branches` hands out the links and digests).
- ``GET /api/v1/sessions/{id}/policy/replay.viser``: one full episode of the newest MAP policy
  from a start state of P0 (drawn from the session's "replay" random stream, so it is the same
  episode every time for the same posterior).
- ``/viser-client/``: the client page shipped in the viser wheel, which plays a recording given
  as ``?playbackPath=<url>``.

The routes are thin: :class:`app.replay.service.ReplayService` (built in the app's lifespan and
injected, :data:`app.api.deps.ReplaysDep`) reads, records and waits. The page itself is
:mod:`app.api.routes.pages`'.

Authentication: either the session routes' ``Authorization: Bearer <token>`` (API clients), or
a signed link ``?exp=<unix s>&kid=<key id>&sig=<hex>`` (:mod:`app.replay.signing`), because the
viser client fetches ``playbackPath`` itself and cannot send headers. A link opens exactly one of these
paths for :data:`~app.replay.signing.LINK_SECONDS`; the JSON the page already reads with its
header hands them out (:mod:`app.replay.links`). A link is bound to its holder's credential
(:func:`app.replay.links.link_holder`). No token is ever accepted in a URL
(``?token=`` was: it reached the access log).
"""

from __future__ import annotations

from importlib.util import find_spec
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles

from app.api.deps import (
    VISER_MEDIA,
    DbDep,
    QueryId,
    ReplaysDep,
    ServiceDep,
    open_session,
    viser_response,
)
from app.replay.links import BRANCH_REPLAY, NEXT_REPLAY, POLICY_REPLAY, QUERY_REPLAY
from db.models import SessionRow

__all__ = ["router", "VISER_CLIENT_DIR"]


def _viser_dir() -> Path:
    """viser's package folder, found without importing viser (the app imports it on its first
    recording, so a server that records none does not pay for it)."""
    spec = find_spec("viser")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError("viser is not installed")
    return Path(spec.origin).resolve().parent


VISER_CLIENT_DIR = _viser_dir() / "client" / "build"
_RECORDING: dict[int | str, dict[str, Any]] = {200: {"content": {VISER_MEDIA: {}}, "description": "a .viser recording"}}

router = APIRouter()
router.mount("/viser-client", StaticFiles(directory=VISER_CLIENT_DIR, html=True),
             name="viser-client")

_bearer = HTTPBearer(auto_error=False)


def replay_session(
    session_id: str,
    request: Request,
    db: DbDep,
    service: ServiceDep,
    replays: ReplaysDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    exp: Annotated[int | None, Query(ge=0, le=2**62, description="a signed link's expiry (Unix "
                                     "seconds), from replay_url")] = None,
    sig: Annotated[str | None, Query(max_length=128, description="a signed link's HMAC "
                                     "(hex), from replay_url")] = None,
    kid: Annotated[str | None, Query(max_length=64, description="the id of the key that "
                                     "signed the link, from replay_url")] = None,
) -> SessionRow:
    """The session ``session_id``, opened by a bearer header or a signed link to this very path.

    401 without either, 404 for an unknown session, 403 for a wrong token, a signature made
    for another path, session or holder, by a key the server does not accept, or a link that
    expired or claims to last longer than links do.
    """
    if credentials is not None:
        return open_session(service, db, session_id, credentials.credentials)
    if exp is None or sig is None:
        hint = (" (?token= is no longer accepted: a token in a URL reaches access logs)"
                if "token" in request.query_params else "")
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing credentials: send 'Authorization: Bearer <token>', or use the signed "
            "replay_url (…?exp=…&sig=…) that GET /sessions/{id}/query or /policy returns"
            + hint,
            headers={"WWW-Authenticate": "Bearer"},
        )
    try:
        return replays.open_by_link(db, session_id, request.url.path, exp, kid, sig)
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


ReplaySession = Annotated[SessionRow, Depends(replay_session)]


@router.get(QUERY_REPLAY, tags=["replays"], response_class=Response, responses=_RECORDING)
def query_replay(session: ReplaySession, query_id: QueryId, db: DbDep,
                 replays: ReplaysDep) -> Response:
    """Both runs of query ``query_id`` side by side, A left and B right, at real-time speed."""
    return viser_response(replays.query(db, session, query_id))


@router.get(BRANCH_REPLAY, tags=["replays"], response_class=Response, responses=_RECORDING)
def branch_replay(session: ReplaySession, query_id: QueryId, choice: Literal["A", "B"],
                  db: DbDep, replays: ReplaysDep) -> Response:
    """The replay of the query the answer ``choice`` to ``query_id`` will store, as prepared
    ahead of it; once that answer is given, the query it stored (the prepared one is then
    forgotten, and a hidden viser client may fetch its recording only later); 404 when it is
    neither prepared in this process nor stored."""
    return viser_response(replays.branch(db, session, query_id, choice))


@router.get(NEXT_REPLAY, tags=["replays"], response_class=Response,
            responses={**_RECORDING,
                       408: {"description": "no next query within max_wait seconds"}})
async def next_query_replay(
    session: ReplaySession,
    query_id: QueryId,
    db: DbDep,
    replays: ReplaysDep,
    request: Request,
    max_wait: Annotated[float, Query(ge=0, le=3600, description="seconds to wait")] = 1800,
) -> Response:
    """The replay of the query after ``query_id``, sent as soon as that query is stored.

    The ``X-Query-Id`` header names it. 409 if the session ends instead.
    """
    found = await replays.next_query(db, session, query_id, max_wait, request.is_disconnected)
    if found is None:
        raise HTTPException(status.HTTP_408_REQUEST_TIMEOUT,
                            f"no query after {query_id} within {max_wait:g} s")
    next_id, data = found
    resp = viser_response(data)
    resp.headers["X-Query-Id"] = str(next_id)
    return resp


@router.get(POLICY_REPLAY, tags=["replays"], response_class=Response,
            responses={**_RECORDING, 202: {"description": "no posterior yet; poll again"}})
def policy_replay(session: ReplaySession, db: DbDep, replays: ReplaysDep) -> Response:
    """One episode of the newest MAP policy from P0 (at most a minute of simulated time)."""
    data = replays.policy(db, session)
    if data is None:
        return Response('{"detail": "the first posterior is being sampled"}',
                        status_code=status.HTTP_202_ACCEPTED, media_type="application/json")
    return viser_response(data)

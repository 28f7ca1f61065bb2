"""``/api/v1/sessions``: create a learning session, fetch its queries, answer them, read the policy.

Routes are thin: validate (schemas), call :class:`app.sessions.service.Service`, return a public schema.
Each session opens with its own token; the admin token (``TPQ_ADMIN_TOKEN``) lists every
session and exports or deletes any (see :mod:`app.api.deps`).
The service's :class:`~app.sessions.service.NotFound` and :class:`~app.sessions.service.Conflict` become 404 and
409 (handlers in :mod:`app.api.errors`). Creating a session is limited per client and in total
(429, :mod:`app.api.ratelimit`).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response, status
from fastapi.responses import JSONResponse

from app.api.deps import (
    MAX_WAIT_S,
    Admin,
    AuthedSession,
    DbDep,
    OwnerOrAdminSession,
    QueryId,
    ReplaysDep,
    ServiceDep,
)
from app.api.ratelimit import TOO_MANY, LimitCreation
from app.replay.links import next_replay_url, policy_replay_url, query_replay_url
from app.replay.service import wait_branches
from app.sessions.schemas import (
    AnswerCreate,
    AnswerPublic,
    BranchesPublic,
    ExportPublic,
    PolicyPublic,
    Preparing,
    QueryPublic,
    SessionCreate,
    SessionCreated,
    SessionPublic,
)

router = APIRouter(prefix="/sessions", tags=["sessions"])

_PREPARING: dict[int | str, dict[str, Any]] = {202: {"model": Preparing, "description": "being computed; poll again"}}


def _preparing(detail: str) -> JSONResponse:
    return JSONResponse(Preparing(detail=detail).model_dump(), status_code=status.HTTP_202_ACCEPTED)


@router.get("", dependencies=[Admin])
def list_sessions(
    db: DbDep,
    service: ServiceDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
) -> list[SessionPublic]:
    """Every session, newest first (admin token only)."""
    return service.list_sessions(db, limit, offset)


@router.post("", status_code=status.HTTP_201_CREATED, dependencies=[LimitCreation],
             responses=TOO_MANY)
def create_session(body: SessionCreate, db: DbDep, service: ServiceDep) -> SessionCreated:
    """Start a session; the first query is prepared in the background (poll ``/query``)."""
    view, token = service.create_session(db, body)
    return SessionCreated(**view.model_dump(), token=token)


@router.get("/{session_id}")
def read_session(session: AuthedSession, db: DbDep, service: ServiceDep) -> SessionPublic:
    return service.session(db, session)


@router.get("/{session_id}/query", response_model=QueryPublic, responses=_PREPARING)
async def read_current_query(
    session: AuthedSession,
    service: ServiceDep,
    request: Request,
    wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S, description=(
        "seconds to wait for the query if it is still being prepared (a long poll: the "
        "answer comes the moment it is stored); 0: answer at once"))] = 0,
) -> QueryPublic | JSONResponse:
    """The query waiting for an answer; 202 while it is prepared (after ``wait`` seconds);
    409 once the session ended.

    ``replay_url`` and ``next_replay_url`` are signed links to its replays, made afresh on
    every read (they expire after minutes; see :mod:`app.replay.signing`).
    """
    query = await service.wait_for_query(session, wait, request.is_disconnected)
    if query is None:
        return _preparing("the next query is being prepared")
    # links for the session's own token (a study participant's session opens with the
    # participant's token instead, and gets its links from the participant routes)
    links, holder = service.link_keys, session.token_hash
    return query.model_copy(update={
        "replay_url": query_replay_url(links, session, query.id, holder),
        "next_replay_url": next_replay_url(links, session, query.id, holder)})


@router.get("/{session_id}/queries/{query_id}/branches")
async def read_branches(
    session: AuthedSession,
    query_id: QueryId,
    service: ServiceDep,
    request: Request,
    wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S, description=(
        "seconds to wait until the next query is prepared for both answers"))] = 0,
) -> BranchesPublic:
    """The query that each answer "A" and "B" to ``query_id`` will bring, as the learner
    prepared it ahead of the answer: a signed ``replay_url`` and the ``digest`` of each (``null``
    until prepared; always ``null`` on an API replica without a learner). A page plays the
    answer's branch at once and checks it by ``digest`` against the query then stored."""
    index = await service.query_index(session, query_id)
    return await wait_branches(service, session, query_id, index, wait, request.is_disconnected,
                               session.token_hash)


@router.post("/{session_id}/queries/{query_id}/answer")
def answer_query(
    session: AuthedSession,
    # bounded like the database's 64-bit ids (a larger int overflows the driver: a 500)
    query_id: QueryId,
    body: AnswerCreate,
    db: DbDep,
    service: ServiceDep,
) -> AnswerPublic:
    """Store the answer (200 once committed); the same answer again returns the same body."""
    return service.answer(db, session, query_id, body.choice, body.response_ms)


@router.get("/{session_id}/policy", response_model=PolicyPublic, responses=_PREPARING)
def read_policy(
    session: AuthedSession, db: DbDep, service: ServiceDep
) -> PolicyPublic | JSONResponse:
    """The MAP policy of the newest posterior; 202 before the first posterior exists.

    ``replay_url`` is a signed link to an episode of it (minutes long).
    """
    policy = service.policy(db, session)
    if policy is None:
        return _preparing("the first posterior is being sampled")
    return policy.model_copy(update={"replay_url": policy_replay_url(
        service.link_keys, session, policy.n_answers, session.token_hash)})


@router.get("/{session_id}/policy/file", responses=_PREPARING)
def read_policy_file(session: OwnerOrAdminSession, db: DbDep, service: ServiceDep) -> JSONResponse:
    """The MAP policy of the newest posterior as one file that acts without tpq (its token or
    the admin's): the domain and its version, the feature map and its parameters, θ (the MAP
    and a few posterior draws), the actions, provenance; load it with ``tpq_policy.load``
    (``docs/domains.md``, "Policy files"). 202 before the first posterior exists."""
    data = service.policy_file(db, session)
    if data is None:
        return _preparing("the first posterior is being sampled")
    return JSONResponse(data, headers={
        "Content-Disposition": f'attachment; filename="tpq-policy-{session.id}.json"'})


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_session(
    session: OwnerOrAdminSession, db: DbDep, service: ServiceDep, replays: ReplaysDep
) -> Response:
    """Delete the session with its queries, answers, posteriors and cached replays (its token
    or the admin's)."""
    sid = session.id
    service.delete_session(db, session)
    replays.forget(sid)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{session_id}/export")
def export_session(
    session: OwnerOrAdminSession,
    db: DbDep,
    service: ServiceDep,
    posterior: Annotated[bool, Query(description="include every Posterior.to_dict()")] = False,
) -> ExportPublic:
    return service.export(db, session, with_posterior=posterior)


@router.post("/{session_id}/retry")
def retry_session(session: OwnerOrAdminSession, db: DbDep, service: ServiceDep) -> SessionPublic:
    """Take a failed session up again where it stood (its token or the admin's); 409 unless it
    failed. A session fails only when its own computation raised twice (``error`` says how)."""
    return service.retry(db, session)

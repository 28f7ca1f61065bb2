"""FastAPI dependencies: the service, the replays, a database session, the session a bearer
token opens; and what several route files share (the static files, the longest long poll, a
recording's response).

Two kinds of bearer token: a session's own (opens that session only) and the admin token
(``TPQ_ADMIN_TOKEN``), which lists every session and exports or deletes any of them. Both are
compared as sha256 digests in constant time (:meth:`app.sessions.service.Service.is_admin`,
:meth:`~app.sessions.service.Service.authenticate`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request, status
from fastapi.responses import Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from app.replay.service import ReplayService
from app.sessions.errors import NotFound
from app.sessions.service import Service
from db.models import SessionRow

__all__ = ["ServiceDep", "ReplaysDep", "DbDep", "AuthedSession", "OwnerOrAdminSession", "Admin",
           "QueryId", "STATIC_DIR", "MAX_WAIT_S", "VISER_MEDIA", "viser_response"]

#: the pages' files (the expert's page, a participant's, the admin's), served from the checkout
STATIC_DIR = FilePath(__file__).resolve().parents[2] / "static"
#: the longest long poll of ``GET /sessions/{id}/query?wait=`` and of a participant's step
#: (seconds)
MAX_WAIT_S = 60.0
VISER_MEDIA = "application/octet-stream"


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


def get_db(request: Request, service: ServiceDep) -> Iterator[Session]:
    """One database session per request; the service commits, closing rolls back the rest.

    GET requests only read, so they get a read-only session that never blocks the worker.
    """
    factory = service.reader if request.method in ("GET", "HEAD") else service.sessionmaker
    with factory() as db:
        yield db


DbDep = Annotated[Session, Depends(get_db)]


def get_replays(request: Request) -> ReplayService:
    """The app's replays (``app.state.replays``, built in the lifespan)."""
    return request.app.state.replays


ReplaysDep = Annotated[ReplayService, Depends(get_replays)]

_bearer = HTTPBearer(auto_error=False, description="the token returned by POST /sessions")


CredentialsDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
SessionIdPath = Annotated[str, Path(description="the id returned by POST /sessions")]


def _token(credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return credentials.credentials


def authenticated_session(
    session_id: SessionIdPath, service: ServiceDep, credentials: CredentialsDep
) -> SessionRow:
    """The session ``session_id``: 401 without a bearer token, 404 unknown, 403 wrong token.

    Read in a transaction of its own, ended before the route runs: a route's write transaction
    (SQLite's write lock) then begins and ends within the route's one worker thread. Were it
    begun here, it would be held while the route waited for a free thread, and with every
    thread waiting for that lock the server stood still (50 answers at once: 30 s, then 500s).
    """
    token = _token(credentials)
    with service.reader() as db:
        row = open_session(service, db, session_id, token)
        db.commit()
    return row


def open_session(service: Service, db: Session, session_id: str, token: str) -> SessionRow:
    """The session ``session_id`` if ``token`` is its own: 404 unknown, 403 wrong token."""
    try:
        return service.authenticate(db, session_id, token)
    except NotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


def owner_or_admin_session(
    session_id: SessionIdPath, service: ServiceDep, credentials: CredentialsDep
) -> SessionRow:
    """As :func:`authenticated_session`, but the admin token opens every session too."""
    if service.is_admin(_token(credentials)):
        with service.reader() as db:
            try:
                return service.get_session(db, session_id)
            except NotFound as exc:
                raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
            finally:
                db.commit()
    return authenticated_session(session_id, service, credentials)


def admin(service: ServiceDep, credentials: CredentialsDep) -> None:
    """Only the admin token passes: 401 without a token, 403 with any other."""
    token = _token(credentials)
    if not service.has_admin:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "this needs the admin token, and this server has none (set TPQ_ADMIN_TOKEN)",
        )
    if not service.is_admin(token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin token")


AuthedSession = Annotated[SessionRow, Depends(authenticated_session)]
OwnerOrAdminSession = Annotated[SessionRow, Depends(owner_or_admin_session)]
Admin = Depends(admin)


#: a query's id in a path: a positive 64-bit integer (larger ones would overflow the database driver)
QueryId = Annotated[int, Path(ge=1, le=2**63 - 1, description="the query's id")]


def viser_response(data: bytes) -> Response:
    """A ``.viser`` recording; private (a session's own replay), and cached by the browser for a
    day, since a recording never changes once made."""
    return Response(data, media_type=VISER_MEDIA,
                    headers={"Cache-Control": "private, max-age=86400"})

"""FastAPI dependencies: the service, a database session, the session a bearer token opens."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from app.service import NotFound, Service
from db.models import SessionRow

__all__ = ["ServiceDep", "DbDep", "AuthedSession"]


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

_bearer = HTTPBearer(auto_error=False, description="the token returned by POST /sessions")


def authenticated_session(
    session_id: Annotated[str, Path(description="the id returned by POST /sessions")],
    db: DbDep,
    service: ServiceDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> SessionRow:
    """The session ``session_id``: 401 without a bearer token, 404 unknown, 403 wrong token."""
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    try:
        return service.authenticate(db, session_id, credentials.credentials)
    except NotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    except PermissionError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


AuthedSession = Annotated[SessionRow, Depends(authenticated_session)]

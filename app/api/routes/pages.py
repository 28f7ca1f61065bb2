"""The expert's page: ``GET /sessions/{id}`` serves ``static/index.html``, which reads the id from
the path and the token from the URL fragment ``#token=...`` (browsers never send a fragment to
the server). ``GET /`` is the same file, served by the static mount of :mod:`app.main`."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from app.api.deps import STATIC_DIR

__all__ = ["router"]

router = APIRouter()


@router.get("/sessions/{session_id}", include_in_schema=False)
def page_session(session_id: str) -> FileResponse:
    """The page of one session (the same file as ``/``)."""
    return FileResponse(STATIC_DIR / "index.html")

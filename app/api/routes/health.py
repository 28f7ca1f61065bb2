"""``GET /api/v1/health``: whether this server can store answers and whether anything computes
its sessions' next queries.

- ``status``: ``"ok"``, or ``"degraded"`` when no learner is alive (no ``tpq worker`` has sent
  a heartbeat in the last 30 s, for an API process without a learner; the learner thread has
  died, for one with its own): answers are still stored, but no session gets its next query
  until a learner runs again. ``detail`` says so in words.
- ``learner``: ``"embedded"`` (this process's learner thread) or ``"workers"`` (``tpq worker``
  processes on the same PostgreSQL database); ``workers``: how many of them are alive.

Always 200 while the database answers, so that a load balancer keeps a replica that stores
answers; with ``?strict=true`` a degraded server answers 503, for a monitor that only reads
the status code. 503 with a message when the database cannot be reached (the Docker image's
HEALTHCHECK).
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import ServiceDep
from app.queues import STALLED_AFTER_S

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field(
        description="degraded: no learner alive, so no session gets its next query")
    learner: Literal["embedded", "workers"] = Field(
        description="this process's learner thread, or tpq worker processes")
    workers: int = Field(description="learners alive: the thread (0 or 1), or the tpq workers "
                                     "with a heartbeat in the last 30 s")
    detail: str | None = None


@router.get("/health", response_model=Health, responses={503: {"description": "the database cannot be reached, or "
                                                       "(with strict) the server is degraded"}})
def health(
    service: ServiceDep,
    strict: Annotated[bool, Query(description="answer 503 when degraded")] = False,
) -> Health | JSONResponse:
    try:
        with service.reader() as db:
            db.execute(text("SELECT 1"))
        learner, alive = service.learners_seen()
    except SQLAlchemyError as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, f"the database cannot be reached: {exc}"
        ) from None
    if alive:
        return Health(status="ok", learner=learner, workers=alive)
    detail = (f"no tpq worker has sent a heartbeat in the last {STALLED_AFTER_S:g} s: answers are stored, but no "
              "session gets its next query until a worker runs (tpq worker --db URL)"
              if learner == "workers" else
              "this server's learner is not running: answers are stored, but no session gets "
              "its next query until the server is restarted")
    body = Health(status="degraded", learner=learner, workers=0, detail=detail)
    if strict:
        return JSONResponse(body.model_dump(), status_code=status.HTTP_503_SERVICE_UNAVAILABLE)
    return body

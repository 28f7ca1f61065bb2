"""``GET /api/v1/health``: ``{"status": "ok"}`` while the app can reach its database (the
Docker image's HEALTHCHECK); 503 with a message when it cannot."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import ServiceDep

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: Literal["ok"] = "ok"


@router.get("/health")
def health(service: ServiceDep) -> Health:
    try:
        with service.reader() as db:
            db.execute(text("SELECT 1"))
    except SQLAlchemyError as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, f"the database cannot be reached: {exc}"
        ) from None
    return Health()

"""Query helpers over :class:`~db.models.PredictionRow` (the learner's predictive probability of
each answered learning query). As in :mod:`db.crud`: every helper takes an open session and
never commits."""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import PredictionRow

__all__ = ["stored_predictions", "add_prediction"]


def stored_predictions(db: Session, session_ids: Iterable[str]) -> dict[str, dict[int, float]]:
    """``{session id: {query index: P(A)}}`` of the predictions kept for ``session_ids``."""
    ids = list(session_ids)
    out: dict[str, dict[int, float]] = {sid: {} for sid in ids}
    if not ids:
        return out
    stmt = select(PredictionRow.session_id, PredictionRow.query_index, PredictionRow.p_a).where(
        PredictionRow.session_id.in_(ids))
    for sid, index, p_a in db.execute(stmt):
        out[str(sid)][int(index)] = float(p_a)
    return out


def add_prediction(db: Session, session_id: str, query_index: int, p_a: float) -> None:
    db.add(PredictionRow(session_id=session_id, query_index=query_index, p_a=p_a))

"""How a participant answered each step, as their page measured it (sent with the answer, each
field optional): whether each run was played to its end, how often the replay looped back to
its start while the pair was shown, and how long the tab was hidden meanwhile (the Page
Visibility API). Stored beside the answer (:class:`~db.models.AnswerViewRow`), one row per step;
the first one sent for a step is kept (an answer sent again does not change it).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.sessions.schemas import ResponseMs
from db.models import AnswerViewRow, ParticipantRow

__all__ = ["Viewing", "record", "study_views", "Replays", "MAX_MIN_VIEW_S"]

#: the longest ``min_view_s`` a study may ask for (seconds)
MAX_MIN_VIEW_S = 600.0
Replays = Annotated[int, Field(ge=0, le=100_000)]


class Viewing(BaseModel):
    """The page's measurements of one step (every field ``None`` where not sent)."""

    #: run A (B) was in front, with the tab visible, for at least as long as it plays
    played_a: bool | None = None
    played_b: bool | None = None
    #: times the replay looped back to its start while the pair was shown and visible
    replays: Replays | None = None
    #: milliseconds the tab was hidden while the pair was shown
    hidden_ms: ResponseMs | None = None

    def given(self) -> bool:
        return any(v is not None for v in self.model_dump().values())


def record(db: Session, participant_id: str, step: int, viewing: Viewing) -> None:
    """Keep ``viewing`` of ``step`` unless one is kept already, in ``db``'s transaction, which
    is the caller's own for this and is committed here."""
    if not viewing.given():
        return
    if db.scalar(select(AnswerViewRow.id).where(AnswerViewRow.participant_id == participant_id,
                                                AnswerViewRow.step == step)) is not None:
        db.commit()
        return
    db.add(AnswerViewRow(participant_id=participant_id, step=step, **viewing.model_dump()))
    try:
        db.commit()
    except IntegrityError:  # sent twice at once: the first is kept
        db.rollback()


def study_views(db: Session, study_id: str) -> dict[tuple[str, int], AnswerViewRow]:
    """``{(participant id, step): viewing}`` of every participant of the study."""
    stmt = (select(AnswerViewRow)
            .join(ParticipantRow, ParticipantRow.id == AnswerViewRow.participant_id)
            .where(ParticipantRow.study_id == study_id))
    return {(v.participant_id, v.step): v for v in db.scalars(stmt)}

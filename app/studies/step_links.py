"""Where a participant's steps lead: the replay of the pair after the current one, the
learning query whose next pair depends on the answer (the branches prepared ahead), and the
participant's last step forward (for a study's inactivity limit)."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import update
from sqlalchemy.orm import Session

from app.replay.links import next_replay_url, query_replay_url, trial_replay_url
from app.replay.signing import LinkKeys
from app.studies.plan import Step, now
from db import crud
from db.models import ParticipantRow, SessionRow, StudyRow

__all__ = ["next_step_link", "branching_query", "moved_on"]


def next_step_link(links: LinkKeys, db: Session, session: SessionRow, steps: Sequence[Step],
                   done: int, p: ParticipantRow) -> tuple[str | None, bool]:
    """The replay link of the step after step ``done`` for the participant's token, and whether
    it is known already (a trial, or a query posed before this step's answer); ``(None,
    False)`` at the last step or while nothing can be linked yet."""
    if done + 1 >= len(steps):
        return None, False
    following = steps[done + 1]
    if following.trial_number is not None:
        return trial_replay_url(links, p.id, following.trial_number, p.token_hash), True
    assert following.query_index is not None
    posed = crud.query_at(db, session.id, following.query_index)
    before = (crud.query_at(db, session.id, following.query_index - 1)
              if following.query_index > 0 else None)
    known = posed is not None and steps[done].query_index is None
    if posed is not None:
        return query_replay_url(links, session, posed.id, p.token_hash), known
    if before is not None:
        return next_replay_url(links, session, before.id, p.token_hash), known
    return None, known


def branching_query(db: Session, session: SessionRow, steps: Sequence[Step],
                    number: int) -> tuple[SessionRow, int, int] | None:
    """``(session, query id, index)`` when step ``number`` is learning query n and the step
    after it learning query n+1 (which then depends on the answer); else ``None``."""
    if not 0 <= number < len(steps) - 1:
        return None
    here, after = steps[number].query_index, steps[number + 1].query_index
    if here is None or after is None:
        return None
    q = crud.query_at(db, session.id, here)
    return (session, q.id, here) if q is not None else None


def moved_on(db: Session, study: StudyRow, participant_id: str) -> None:
    """An answer was stored: the participant's last step forward, where the study has an
    inactivity limit that counts from it."""
    if study.inactivity_limit_s:
        db.execute(update(ParticipantRow).where(ParticipantRow.id == participant_id)
                   .values(last_active_at=now()))

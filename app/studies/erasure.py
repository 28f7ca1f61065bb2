"""A participant's data deleted at their request (what an ethics board asks for): their row,
their trials, their learning session with its queries, answers and posterior snapshots, all in
one transaction with the log's row that says which participant (tpq's id and enrolment number,
nothing they gave) was deleted, when, and at whose word.

Their place in the condition goes with them (a replacement takes it), and the enrolment
numbers stay unique: the next participant's number counts the deleted ones too.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.sessions.errors import NotFound
from app.studies.plan import now
from app.studies.service import Studies
from db import studies as store
from db.models import DeletionRow

__all__ = ["delete_participant", "deletions"]


def delete_participant(studies: Studies, db: Session, study_id: str, participant_id: str,
                       requested_by: str) -> None:
    """Delete everything of the participant and log it; :class:`NotFound` for an unknown
    study or a participant not of it (a second request for the same one: already gone)."""
    if store.lock_study(db, study_id) is None:
        raise NotFound(f"no study {study_id!r}")
    p = store.get_participant(db, participant_id)
    if p is None or p.study_id != study_id:
        raise NotFound(f"study {study_id!r} has no participant {participant_id!r}")
    db.add(DeletionRow(study_id=study_id, participant_id=p.id, number=p.number,
                       requested_by=requested_by, deleted_at=now()))
    session_id = p.session_id
    db.delete(p)  # its trials with it
    if session_id is None:
        db.commit()
        return
    studies.service.delete_session(db, studies.service.get_session(db, session_id))  # commits


def deletions(db: Session, study_id: str) -> list[dict[str, object]]:
    """The study's deletion log for its export: ``participant``, ``number``, ``requested_by``,
    ``deleted_at`` (ISO 8601, UTC)."""
    return [{"participant": d.participant_id, "number": d.number,
             "requested_by": d.requested_by, "deleted_at": d.deleted_at.isoformat()}
            for d in store.list_deletions(db, study_id)]

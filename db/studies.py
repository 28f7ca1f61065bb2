"""Query helpers over the study tables (:class:`~db.models.StudyRow`, participants, trials).

As in :mod:`db.crud`: every helper takes an open session and never commits. The per-study
reads return plain tuples for all of a study's participants at once (a dashboard of a few
hundred participants is three queries, not three per participant).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any, cast

from sqlalchemy import CursorResult, func, or_, select, update
from sqlalchemy.orm import Session

from db.models import (
    DeletionRow,
    ParticipantRow,
    QueryRow,
    ResponseRow,
    SessionRow,
    SnapshotRow,
    StudyRow,
    TrialRow,
)

__all__ = [
    "get_study",
    "lock_study",
    "list_studies",
    "condition_counts",
    "count_participants",
    "list_deletions",
    "count_begun",
    "expire_unbegun",
    "time_out",
    "end_participant",
    "UNBEGUN",
    "UNFINISHED",
    "PLACELESS",
    "get_participant",
    "participant_by_external_id",
    "participant_token_hash",
    "list_participants",
    "list_trials",
    "study_trials",
    "learning_answers",
    "estimated_returns",
    "judges",
    "session_statuses",
    "stop_sessions",
    "frame_origins",
    "study_of_participant",
    "study_of_session",
]


#: the stages of a participant who has not begun the tasks (no session, no trials yet)
UNBEGUN = ("consent", "instructions")
#: the stages of a participant whose path goes on
UNFINISHED = ("consent", "instructions", "tasks")
#: the stages that hold no place in a condition: condition assignment counts the completed
#: participants and those whose path goes on, so that a replacement takes these places
PLACELESS = ("declined", "expired", "timed_out", "returned", "screened_out")


def get_study(db: Session, study_id: str) -> StudyRow | None:
    return db.get(StudyRow, study_id)


def lock_study(db: Session, study_id: str) -> StudyRow | None:
    """The study, locked for this transaction (PostgreSQL: ``FOR UPDATE``; SQLite's write
    transactions are serialised anyway), so that two enrolments never see the same counts."""
    return db.get(StudyRow, study_id, with_for_update=True, populate_existing=True)


def list_studies(db: Session) -> Sequence[StudyRow]:
    """Every study, newest first."""
    return db.scalars(select(StudyRow).order_by(StudyRow.created_at.desc(), StudyRow.id)).all()


def condition_counts(db: Session, study_id: str) -> dict[int, tuple[int, int]]:
    """``{condition: (enrolled, completed)}``; a declined, expired or screened-out participant
    counts as neither."""
    stmt = (
        select(ParticipantRow.condition, ParticipantRow.stage, func.count())
        .where(ParticipantRow.study_id == study_id)
        .group_by(ParticipantRow.condition, ParticipantRow.stage)
    )
    counts: dict[int, list[int]] = {}
    for condition, stage, n in db.execute(stmt):
        if stage in PLACELESS:
            continue
        c = counts.setdefault(int(condition), [0, 0])
        c[0] += int(n)
        if stage == "complete":
            c[1] += int(n)
    return {k: (v[0], v[1]) for k, v in counts.items()}


def count_participants(db: Session, study_id: str) -> int:
    """Participants ever enrolled in the study (declined ones too, and those whose data was
    deleted since): the next one's number."""
    stmt = select(func.count()).select_from(ParticipantRow).where(
        ParticipantRow.study_id == study_id)
    gone = select(func.count()).select_from(DeletionRow).where(DeletionRow.study_id == study_id)
    return int(db.scalar(stmt) or 0) + int(db.scalar(gone) or 0)


def list_deletions(db: Session, study_id: str) -> Sequence[DeletionRow]:
    """The study's log of participants' data deleted at their request, oldest first."""
    stmt = (select(DeletionRow).where(DeletionRow.study_id == study_id)
            .order_by(DeletionRow.id))
    return db.scalars(stmt).all()


def count_begun(db: Session, study_id: str) -> int:
    """The study's participants who have begun the tasks and not finished them."""
    stmt = select(func.count()).select_from(ParticipantRow).where(
        ParticipantRow.study_id == study_id, ParticipantRow.stage == "tasks")
    return int(db.scalar(stmt) or 0)


def expire_unbegun(db: Session, study_id: str, joined_before: datetime) -> int:
    """Mark ``expired`` the study's participants who joined before ``joined_before`` and have
    not begun the tasks; returns how many."""
    stmt = (update(ParticipantRow)
            .where(ParticipantRow.study_id == study_id, ParticipantRow.stage.in_(UNBEGUN),
                   ParticipantRow.created_at < joined_before)
            .values(stage="expired"))
    # an UPDATE's result is a CursorResult, which Session.execute's types do not promise
    return int(cast(CursorResult[Any], db.execute(stmt)).rowcount or 0)


def time_out(db: Session, study_id: str, enrolled_before: datetime | None,
             idle_before: datetime | None, at: datetime) -> list[str]:
    """Mark ``timed_out`` (ended ``at``) the study's unfinished participants who joined before
    ``enrolled_before`` or whose last step forward is before ``idle_before`` (``None``: no such
    limit), and stop their learning sessions; returns the stopped sessions' ids."""
    late = []
    if enrolled_before is not None:
        late.append(ParticipantRow.created_at < enrolled_before)
    if idle_before is not None:
        late.append(func.coalesce(ParticipantRow.last_active_at, ParticipantRow.created_at)
                    < idle_before)
    if not late:
        return []
    stmt = select(ParticipantRow.id, ParticipantRow.session_id).where(
        ParticipantRow.study_id == study_id, ParticipantRow.stage.in_(UNFINISHED), or_(*late))
    found = [(str(pid), sid) for pid, sid in db.execute(stmt)]
    for pid, _ in found:
        end_participant(db, pid, "timed_out", at)
    return stop_sessions(db, [sid for _, sid in found if sid is not None])


def end_participant(db: Session, participant_id: str, stage: str, at: datetime) -> None:
    """Set the participant's final ``stage`` (ended ``at``)."""
    db.execute(update(ParticipantRow).where(ParticipantRow.id == participant_id)
               .values(stage=stage, ended_at=at))


def stop_sessions(db: Session, session_ids: Sequence[str]) -> list[str]:
    """Stop those of the sessions that are active (their learner asks nothing more and they
    count towards no cap of active sessions); returns the ones stopped."""
    if not session_ids:
        return []
    stmt = select(SessionRow.id).where(SessionRow.id.in_(session_ids),
                                       SessionRow.status == "active")
    active = [str(i) for i in db.scalars(stmt)]
    if active:
        db.execute(update(SessionRow).where(SessionRow.id.in_(active)).values(status="stopped"))
    return active


def frame_origins(db: Session, study_id: str) -> list[Any] | None:
    """The study's ``frame_origins`` (``None``: no such study)."""
    return db.scalar(select(StudyRow.frame_origins).where(StudyRow.id == study_id))


def study_of_participant(db: Session, participant_id: str) -> str | None:
    return db.scalar(select(ParticipantRow.study_id).where(ParticipantRow.id == participant_id))


def study_of_session(db: Session, session_id: str) -> str | None:
    """The study whose participant's learning session ``session_id`` is (``None``: none's)."""
    return db.scalar(select(ParticipantRow.study_id)
                     .where(ParticipantRow.session_id == session_id))


def get_participant(db: Session, participant_id: str) -> ParticipantRow | None:
    return db.get(ParticipantRow, participant_id)


def participant_by_external_id(db: Session, study_id: str, external_id: str) -> ParticipantRow | None:
    stmt = select(ParticipantRow).where(ParticipantRow.study_id == study_id,
                                        ParticipantRow.external_id == external_id)
    return db.scalars(stmt).first()


def participant_token_hash(db: Session, session_id: str) -> str | None:
    """The token hash of the participant whose session ``session_id`` is (``None``: nobody's)."""
    stmt = select(ParticipantRow.token_hash).where(ParticipantRow.session_id == session_id)
    return db.scalar(stmt)


def list_participants(db: Session, study_id: str) -> Sequence[ParticipantRow]:
    """The study's participants in enrolment order."""
    stmt = (select(ParticipantRow).where(ParticipantRow.study_id == study_id)
            .order_by(ParticipantRow.number))
    return db.scalars(stmt).all()


def list_trials(db: Session, participant_id: str) -> Sequence[TrialRow]:
    stmt = select(TrialRow).where(TrialRow.participant_id == participant_id).order_by(TrialRow.number)
    return db.scalars(stmt).all()


def study_trials(db: Session, study_id: str) -> list[tuple[str, int, str, int | None, str | None,
                                                          str | None, int | None, datetime,
                                                          datetime | None]]:
    """``(participant id, number, kind, after_answers, expected, choice, response_ms,
    created_at, answered_at)`` of every trial of the study, without their trajectories."""
    stmt = (
        select(TrialRow.participant_id, TrialRow.number, TrialRow.kind, TrialRow.after_answers,
               TrialRow.expected, TrialRow.choice, TrialRow.response_ms, TrialRow.created_at,
               TrialRow.answered_at)
        .join(ParticipantRow, ParticipantRow.id == TrialRow.participant_id)
        .where(ParticipantRow.study_id == study_id)
        .order_by(TrialRow.participant_id, TrialRow.number)
    )
    return [(*r,) for r in db.execute(stmt)]  # plain tuples, typed column by column


def learning_answers(db: Session, study_id: str) -> list[tuple[str, int, str, int, datetime,
                                                                datetime]]:
    """``(session id, query index, choice, response_ms, posed at, answered at)`` of every
    answered learning query of the study's participants, in query order."""
    stmt = (
        select(QueryRow.session_id, QueryRow.index, ResponseRow.choice, ResponseRow.response_ms,
               QueryRow.created_at, ResponseRow.created_at)
        .join(ResponseRow, ResponseRow.query_id == QueryRow.id)
        .join(ParticipantRow, ParticipantRow.session_id == QueryRow.session_id)
        .where(ParticipantRow.study_id == study_id)
        .order_by(QueryRow.session_id, QueryRow.index)
    )
    return [(*r,) for r in db.execute(stmt)]  # plain tuples, typed column by column


def judges(db: Session, study_id: str) -> dict[str, float]:
    """Session id -> the ``outcome_log_odds`` its newest posterior stores (the learner's log odds
    that the participant judges by outcomes), for the study's participants whose learner keeps
    both models of a person (read from the stored posterior without loading it)."""
    odds = SnapshotRow.posterior["outcome_log_odds"].as_float()
    stmt = (
        select(SnapshotRow.session_id, odds)
        .join(ParticipantRow, ParticipantRow.session_id == SnapshotRow.session_id)
        .where(ParticipantRow.study_id == study_id, odds.is_not(None))
        .order_by(SnapshotRow.session_id, SnapshotRow.n_answers)
    )
    return {str(sid): float(v) for sid, v in db.execute(stmt)}  # the newest last, kept


def estimated_returns(db: Session, study_id: str) -> list[tuple[str, int, float]]:
    """``(session id, n answers, estimated return)`` of every evaluated posterior of the study's
    participants (the posterior itself is not loaded)."""
    stmt = (
        select(SnapshotRow.session_id, SnapshotRow.n_answers, SnapshotRow.estimated_return)
        .join(ParticipantRow, ParticipantRow.session_id == SnapshotRow.session_id)
        .where(ParticipantRow.study_id == study_id, SnapshotRow.estimated_return.is_not(None))
        .order_by(SnapshotRow.session_id, SnapshotRow.n_answers)
    )
    return [(str(s), int(n), float(r)) for s, n, r in db.execute(stmt)
            if r is not None]  # none is: the query keeps the evaluated ones


def session_statuses(db: Session, study_id: str) -> dict[str, str]:
    """``{session id: status}`` of the study's participants' sessions."""
    stmt = (select(SessionRow.id, SessionRow.status)
            .join(ParticipantRow, ParticipantRow.session_id == SessionRow.id)
            .where(ParticipantRow.study_id == study_id))
    return {str(i): str(s) for i, s in db.execute(stmt)}

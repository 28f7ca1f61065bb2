"""Small query helpers over :mod:`db.models`.

Every helper takes an open :class:`~sqlalchemy.orm.Session` and never commits: the caller (the
service) owns the transaction, so a failure anywhere leaves nothing half-written.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import delete, func, or_, select
from sqlalchemy.orm import Session

from db.models import QueryRow, ResponseRow, SessionRow, SnapshotRow, SpeculationRow, SweepRunRow

__all__ = [
    "get_session",
    "list_sessions",
    "count_sessions",
    "delete_session",
    "unfinished_session_ids",
    "learner_due",
    "list_queries",
    "get_query",
    "latest_query",
    "latest_query_head",
    "query_at",
    "answered_history",
    "count_answers",
    "latest_snapshot",
    "get_snapshot",
    "latest_resample_seconds",
    "list_snapshots",
    "add_query",
    "add_response",
    "add_snapshot",
    "get_speculation",
    "add_speculation",
    "delete_speculations",
    "speculations_after",
    "delete_failed_speculations",
    "sweep_runs",
    "sweep_run_recorded",
    "add_sweep_run",
]


def get_session(db: Session, session_id: str) -> SessionRow | None:
    return db.get(SessionRow, session_id)


def list_sessions(db: Session, limit: int, offset: int = 0) -> Sequence[SessionRow]:
    """Sessions, newest first: ``limit`` of them after skipping ``offset``."""
    stmt = (
        select(SessionRow)
        .order_by(SessionRow.created_at.desc(), SessionRow.id)
        .limit(limit)
        .offset(offset)
    )
    return db.scalars(stmt).all()


def count_sessions(db: Session, status: str | None = None) -> int:
    """How many sessions there are (with status ``status``, if given)."""
    stmt = select(func.count()).select_from(SessionRow)
    if status is not None:
        stmt = stmt.where(SessionRow.status == status)
    return int(db.scalar(stmt) or 0)


def delete_session(db: Session, session_id: str) -> None:
    """Delete a session; its queries, answers and snapshots go with it (``ON DELETE CASCADE``)."""
    db.execute(delete(SessionRow).where(SessionRow.id == session_id))


def unfinished_session_ids(db: Session) -> list[str]:
    """Ids of the active sessions, oldest first."""
    stmt = select(SessionRow.id).where(SessionRow.status == "active").order_by(SessionRow.created_at)
    return list(db.scalars(stmt))


def learner_due(db: Session) -> list[tuple[str, str]]:
    """(id, expert) of the active sessions the learner owes something, oldest first: every
    automated session (it waits only on the learner), and a person's session whose newest
    posterior has not seen every answer or whose next query is not posed."""
    of_session = QueryRow.session_id == SessionRow.id
    answers = (select(func.count(ResponseRow.id)).join(QueryRow, ResponseRow.query_id == QueryRow.id)
               .where(of_session).scalar_subquery())
    posed = select(func.count(QueryRow.id)).where(of_session).scalar_subquery()
    newest = (select(func.coalesce(func.max(SnapshotRow.n_answers), -1))
              .where(SnapshotRow.session_id == SessionRow.id).scalar_subquery())
    stmt = (select(SessionRow.id, SessionRow.expert)
            .where(SessionRow.status == "active",
                   or_(SessionRow.expert == "automated", newest < answers, posed <= answers))
            .order_by(SessionRow.created_at))
    return [(sid, expert) for sid, expert in db.execute(stmt)]


def list_queries(db: Session, session_id: str) -> Sequence[QueryRow]:
    stmt = select(QueryRow).where(QueryRow.session_id == session_id).order_by(QueryRow.index)
    return db.scalars(stmt).all()


def get_query(db: Session, session_id: str, query_id: int) -> QueryRow | None:
    """The query ``query_id`` if it belongs to session ``session_id``."""
    row = db.get(QueryRow, query_id)
    return row if row is not None and row.session_id == session_id else None


def query_at(db: Session, session_id: str, index: int) -> QueryRow | None:
    """Query number ``index`` (0-based) of session ``session_id``, if it was posed."""
    stmt = select(QueryRow).where(QueryRow.session_id == session_id, QueryRow.index == index)
    return db.scalars(stmt).first()


def latest_query_head(db: Session, session_id: str) -> tuple[int, int, bool] | None:
    """(id, index, answered) of the session's newest query, without loading its trajectories
    (the long polls ask this every second; most of a query row is its JSON)."""
    stmt = (
        select(QueryRow.id, QueryRow.index, ResponseRow.id.is_not(None))
        .outerjoin(ResponseRow, ResponseRow.query_id == QueryRow.id)
        .where(QueryRow.session_id == session_id)
        .order_by(QueryRow.index.desc())
        .limit(1)
    )
    row = db.execute(stmt).first()
    return (int(row[0]), int(row[1]), bool(row[2])) if row is not None else None


def latest_query(db: Session, session_id: str) -> QueryRow | None:
    stmt = (
        select(QueryRow)
        .where(QueryRow.session_id == session_id)
        .order_by(QueryRow.index.desc())
        .limit(1)
    )
    return db.scalars(stmt).first()


def answered_history(db: Session, session_id: str) -> list[tuple[QueryRow, ResponseRow]]:
    """Every answered query of the session with its answer, in query order."""
    stmt = (
        select(QueryRow, ResponseRow)
        .join(ResponseRow, ResponseRow.query_id == QueryRow.id)
        .where(QueryRow.session_id == session_id)
        .order_by(QueryRow.index)
    )
    return [(q, r) for q, r in db.execute(stmt)]


def count_answers(db: Session, session_id: str) -> int:
    stmt = (
        select(func.count(ResponseRow.id))
        .join(QueryRow, ResponseRow.query_id == QueryRow.id)
        .where(QueryRow.session_id == session_id)
    )
    return int(db.scalar(stmt) or 0)


def latest_snapshot(db: Session, session_id: str) -> SnapshotRow | None:
    stmt = (
        select(SnapshotRow)
        .where(SnapshotRow.session_id == session_id)
        .order_by(SnapshotRow.n_answers.desc())
        .limit(1)
    )
    return db.scalars(stmt).first()


def latest_resample_seconds(db: Session, session_id: str) -> float | None:
    """How long the newest posterior's resample took (without loading the posterior)."""
    stmt = (select(SnapshotRow.seconds).where(SnapshotRow.session_id == session_id)
            .order_by(SnapshotRow.n_answers.desc()).limit(1))
    value = db.scalar(stmt)
    return float(value) if value is not None else None


def get_snapshot(db: Session, session_id: str, n_answers: int) -> SnapshotRow | None:
    stmt = select(SnapshotRow).where(
        SnapshotRow.session_id == session_id, SnapshotRow.n_answers == n_answers
    )
    return db.scalars(stmt).first()


def list_snapshots(db: Session, session_id: str) -> Sequence[SnapshotRow]:
    stmt = (
        select(SnapshotRow)
        .where(SnapshotRow.session_id == session_id)
        .order_by(SnapshotRow.n_answers)
    )
    return db.scalars(stmt).all()


def add_query(db: Session, session_id: str, index: int, **arrays: Any) -> QueryRow:
    """Add query ``index``; ``arrays``: start_state, states, actions, thetas as JSON lists."""
    row = QueryRow(session_id=session_id, index=index, **arrays)
    db.add(row)
    db.flush()  # assigns the id
    return row


def add_response(db: Session, query: QueryRow, choice: str, response_ms: int) -> ResponseRow:
    row = ResponseRow(query_id=query.id, choice=choice, response_ms=response_ms)
    db.add(row)
    db.flush()  # raises IntegrityError here if the query was answered concurrently
    return row


def add_snapshot(db: Session, session_id: str, n_answers: int, **fields: Any) -> SnapshotRow:
    row = SnapshotRow(session_id=session_id, n_answers=n_answers, **fields)
    db.add(row)
    db.flush()
    return row


def get_speculation(db: Session, session_id: str, n_answers: int,
                    choice: str) -> SpeculationRow | None:
    stmt = select(SpeculationRow).where(
        SpeculationRow.session_id == session_id, SpeculationRow.n_answers == n_answers,
        SpeculationRow.choice == choice)
    return db.scalars(stmt).first()


def add_speculation(db: Session, session_id: str, n_answers: int, choice: str,
                    **fields: Any) -> SpeculationRow:
    row = SpeculationRow(session_id=session_id, n_answers=n_answers, choice=choice, **fields)
    db.add(row)
    db.flush()
    return row


def speculations_after(db: Session, session_id: str, after: int) -> Sequence[SpeculationRow]:
    """The session's speculations of posteriors ``n_answers`` > ``after``."""
    return db.scalars(select(SpeculationRow).where(
        SpeculationRow.session_id == session_id, SpeculationRow.n_answers > after)).all()


def delete_failed_speculations(db: Session, session_id: str) -> None:
    db.execute(delete(SpeculationRow).where(SpeculationRow.session_id == session_id,
                                            SpeculationRow.error.is_not(None)))


def delete_speculations(db: Session, session_id: str, up_to: int) -> None:
    """Delete the session's speculations of posteriors ``n_answers`` <= ``up_to``."""
    db.execute(delete(SpeculationRow).where(SpeculationRow.session_id == session_id,
                                            SpeculationRow.n_answers <= up_to))


def sweep_runs(db: Session, sweep: str) -> dict[tuple[str, str, int], list[Any]]:
    """The finished runs of ``sweep``: ``{(domain, selector, run): curve}``."""
    rows = db.scalars(select(SweepRunRow).where(SweepRunRow.sweep == sweep)).all()
    return {(r.domain, r.selector, r.run): r.curve for r in rows}


def sweep_run_recorded(db: Session, sweep: str, domain: str, selector: str, run: int) -> bool:
    """Whether ``sweep`` has recorded this run."""
    return db.scalar(select(SweepRunRow.id).where(
        SweepRunRow.sweep == sweep, SweepRunRow.domain == domain,
        SweepRunRow.selector == selector, SweepRunRow.run == run)) is not None


def add_sweep_run(db: Session, sweep: str, domain: str, selector: str, run: int,
                  curve: list[Any], worker: str, seconds: float) -> bool:
    """Record one finished run unless it is recorded already (a redone job of a worker that
    died after writing): returns whether this call added it. Between two workers writing at
    once the unique constraint decides: the second one's flush raises IntegrityError."""
    if sweep_run_recorded(db, sweep, domain, selector, run):
        return False
    db.add(SweepRunRow(sweep=sweep, domain=domain, selector=selector, run=run, curve=curve,
                       worker=worker, seconds=seconds))
    db.flush()
    return True

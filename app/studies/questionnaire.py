"""A study's questionnaires: the items (``questions``, each shown before the tasks, after the
consent, or after the last pair), their validation, and a participant's answers.

A questionnaire is a stage of its own on the participant's page: ``questionnaire`` with
``questionnaire: "before"`` (the participant has consented; "Begin" waits for it) or
``"after"`` (every pair is answered; the completion code waits for it). Its answers are one
:class:`~db.models.QuestionnaireRow` per participant and part, checked against the study's
items: an unknown id, a missing required answer, or a value of the wrong kind is refused (422,
naming the id and the value) and nothing is stored.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.sessions.errors import Conflict, ServiceError
from app.studies.plan import now, participant_steps
from app.studies.questions import Part, Question
from db import crud
from db import studies as store
from db.models import ParticipantRow, QuestionnaireRow, StudyRow

if TYPE_CHECKING:
    from app.studies.service import Studies

__all__ = ["Invalid", "items", "answered_parts", "due", "validate", "answer",
           "study_questionnaires"]

class Invalid(ServiceError):
    """A questionnaire answer that does not fit the study's items (422)."""


def items(study: StudyRow, part: Part | None = None) -> list[Question]:
    """The study's items (of ``part``, if given), in the order the researcher gave them."""
    return [q for q in (Question.model_validate(d) for d in study.questions or [])
            if part is None or q.when == part]


def answered_parts(db: Session, participant_id: str) -> dict[str, dict[str, Any]]:
    """``{part: answers}`` the participant has given."""
    stmt = select(QuestionnaireRow.part, QuestionnaireRow.answers).where(
        QuestionnaireRow.participant_id == participant_id)
    return {str(part): dict(answers) for part, answers in db.execute(stmt)}


def due(study: StudyRow, p: ParticipantRow, done: int, total: int,
        answered: dict[str, dict[str, Any]]) -> Part | None:
    """The questionnaire the participant is to answer now, if any: "before" once they have
    consented (stage ``instructions``), "after" once every one of their ``total`` steps is
    answered (``done``)."""
    if p.stage == "instructions" and "before" not in answered and items(study, "before"):
        return "before"
    if (p.stage == "tasks" and done >= total and "after" not in answered
            and items(study, "after")):
        return "after"
    return None


def validate(questions: list[Question], answers: dict[str, str | int]) -> dict[str, str | int]:
    """``answers`` checked against ``questions``: :class:`Invalid` naming the first bad id or
    value. An empty text answer is no answer."""
    by_id = {q.id: q for q in questions}
    for qid in answers:
        if qid not in by_id:
            raise Invalid(f"there is no question {qid!r} to answer now")
    out: dict[str, str | int] = {}
    for q in questions:
        value = answers.get(q.id)
        if isinstance(value, str) and q.kind == "text":
            value = value.strip() or None
        if value is None:
            if q.required:
                raise Invalid(f"question {q.id!r} needs an answer")
            continue
        if q.kind == "likert":
            assert q.scale is not None
            if not isinstance(value, int) or isinstance(value, bool) or \
                    not 1 <= value <= q.scale:
                raise Invalid(f"question {q.id!r}: {value!r} is not a point of its scale "
                              f"1 … {q.scale}")
        elif q.kind == "choice":
            assert q.options is not None
            if value not in q.options:
                raise Invalid(f"question {q.id!r}: {value!r} is not one of its options")
        elif not isinstance(value, str):
            raise Invalid(f"question {q.id!r}: {value!r} is not a text")
        out[q.id] = value
    return out


def _progress(db: Session, study: StudyRow, p: ParticipantRow) -> tuple[int, int]:
    """Steps answered and steps in all (as :class:`app.studies.participants.Participants`
    counts them)."""
    steps = participant_steps(study, p, store.list_trials(db, p.id))
    if p.session_id is None:
        return 0, len(steps)
    answers = crud.count_answers(db, p.session_id)
    return sum(1 for s in steps if (s.trial is not None and s.trial.choice is not None)
               or (s.query_index is not None and s.query_index < answers)), len(steps)


def answer(studies: Studies, db: Session, p: ParticipantRow,
           answers: dict[str, str | int]) -> None:
    """Store the answers to the questionnaire due now (:func:`due`) and move on (after the
    tasks: complete), in one transaction. The same answers again change nothing; none due is a
    :class:`Conflict`; answers that do not fit its items are :class:`Invalid` and nothing is
    stored."""
    p = studies.participant_row(db, p.id)
    study = studies.get(db, p.study_id)
    done, total = _progress(db, study, p)
    given = answered_parts(db, p.id)
    part = due(study, p, done, total, given)
    if part is None:
        for k, stored in given.items():
            try:
                if validate(items(study, cast(Part, k)), answers) == stored:
                    db.commit()
                    return  # the same answers again
            except Invalid:
                pass
        raise Conflict(f"participant {p.id!r} has no questionnaire to answer now")
    clean = validate(items(study, part), answers)
    db.add(QuestionnaireRow(participant_id=p.id, part=part, answers=clean))
    if part == "after":
        db.execute(update(ParticipantRow).where(ParticipantRow.id == p.id)
                   .values(stage="complete", completed_at=now()))
    try:
        db.commit()
    except IntegrityError:  # answered concurrently: one answer wins
        db.rollback()
        answer(studies, db, p, answers)


def study_questionnaires(db: Session, study_id: str) -> dict[str, list[QuestionnaireRow]]:
    """Participant id -> their questionnaire rows, for every participant of the study."""
    stmt = (select(QuestionnaireRow).join(ParticipantRow,
                                          ParticipantRow.id == QuestionnaireRow.participant_id)
            .where(ParticipantRow.study_id == study_id)
            .order_by(QuestionnaireRow.participant_id, QuestionnaireRow.part))
    out: dict[str, list[QuestionnaireRow]] = {}
    for row in db.scalars(stmt):
        out.setdefault(row.participant_id, []).append(row)
    return out

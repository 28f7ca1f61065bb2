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

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, ConfigDict, Field, model_validator
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.sessions.errors import ServiceError
from app.sessions.schemas import RequestBody
from db.models import ParticipantRow, QuestionnaireRow, StudyRow

__all__ = ["Question", "Questions", "QuestionnaireAnswers", "Invalid", "Part", "items",
           "answered_parts", "due", "validate", "study_questionnaires",
           "MAX_QUESTIONS", "MAX_ANSWER_TEXT"]

#: items of one study, at most
MAX_QUESTIONS = 50
#: characters of a text answer, at most
MAX_ANSWER_TEXT = 4000
Part = Literal["before", "after"]


class Invalid(ServiceError):
    """A questionnaire answer that does not fit the study's items (422)."""


class Question(RequestBody):
    """One item: ``text`` (a free answer), ``likert`` (a point 1 … ``scale``, the ends named by
    ``anchors`` if given) or ``choice`` (one of ``options``); ``required``: it must be answered;
    ``when``: before the tasks or after them."""

    model_config = ConfigDict(extra="forbid", strict=True)

    id: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
    kind: Literal["text", "likert", "choice"]
    text: Annotated[str, Field(min_length=1, max_length=2000)]
    options: Annotated[list[Annotated[str, Field(min_length=1, max_length=200)]],
                       Field(min_length=2, max_length=20)] | None = None
    #: the Likert scale's points (e.g. 5 or 7)
    scale: Annotated[int, Field(ge=2, le=11)] | None = None
    #: the names of a Likert scale's two ends, e.g. ``["very easy", "very hard"]``
    anchors: Annotated[list[Annotated[str, Field(min_length=1, max_length=100)]],
                       Field(min_length=2, max_length=2)] | None = None
    required: bool = False
    when: Part = "after"

    @model_validator(mode="after")
    def _fits_its_kind(self) -> Question:
        if self.kind == "choice":
            if self.options is None:
                raise ValueError(f"question {self.id!r}: a choice needs its options")
            if len(set(self.options)) != len(self.options):
                raise ValueError(f"question {self.id!r}: the options repeat one")
        elif self.options is not None:
            raise ValueError(f"question {self.id!r}: only a choice has options")
        if self.kind == "likert" and self.scale is None:
            raise ValueError(f"question {self.id!r}: a likert item states its scale "
                             "(points, e.g. 5 or 7)")
        if self.kind != "likert" and (self.scale is not None or self.anchors is not None):
            raise ValueError(f"question {self.id!r}: only a likert item has a scale and anchors")
        return self


def _unique_ids(questions: list[Question]) -> list[Question]:
    seen: set[str] = set()
    for q in questions:
        if q.id in seen:
            raise ValueError(f"question id {q.id!r} is used twice")
        seen.add(q.id)
    return questions


Questions = Annotated[list[Question], Field(max_length=MAX_QUESTIONS), AfterValidator(_unique_ids)]

AnswerValue = Annotated[str, Field(max_length=MAX_ANSWER_TEXT)] | int


class QuestionnaireAnswers(RequestBody):
    """``POST /api/v1/participants/{id}/questionnaire``: ``{question id: value}`` (a string for
    text and choice items, an integer for likert items)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    answers: Annotated[dict[Annotated[str, Field(max_length=64)], AnswerValue],
                       Field(max_length=MAX_QUESTIONS)]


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

"""The items of a study's questionnaire (``questions``) and the body of a participant's
answers, as the API takes them; what is done with them is :mod:`app.studies.questionnaire`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, ConfigDict, Field, model_validator

from app.sessions.schemas import RequestBody

__all__ = ["Question", "Questions", "QuestionnaireAnswers", "Part", "MAX_QUESTIONS",
           "MAX_ANSWER_TEXT"]

#: items of one study, at most
MAX_QUESTIONS = 50
#: characters of a text answer, at most
MAX_ANSWER_TEXT = 4000
Part = Literal["before", "after"]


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



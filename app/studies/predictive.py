"""A study's predictive learning curves (``GET /api/v1/studies/{id}/results``, key
``predictive``): each participant's running predictive accuracy and mean log predictive
against their answers (:mod:`app.sessions.predictive`), and each condition's mean ± one
standard error over its participants in the analysis, at every number of answers some of them
have reached. Needs no target policy, so it is there on every domain."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
from pydantic import BaseModel
from sqlalchemy.orm import Session

from app.sessions.predictive import DEFAULT_BUDGET_S, fill, predicted, public
from app.sessions.predictive_public import PredictivePublic

__all__ = ["PredictiveCurvePoint", "ConditionPredictive", "StudyPredictive", "study_predictive"]


class PredictiveCurvePoint(BaseModel):
    """A condition's participants after ``n_answers`` answers: the mean of their running
    accuracy and of their running mean log predictive, each with its standard error
    (``None`` for fewer than two), over ``count`` participants."""

    n_answers: int
    accuracy: float
    accuracy_se: float | None
    mean_log: float
    mean_log_se: float | None
    count: int


class ConditionPredictive(BaseModel):
    index: int
    selector: str
    participants: int
    curve: list[PredictiveCurvePoint]


class StudyPredictive(BaseModel):
    """``participants``: participant id -> their curve (those who have begun);
    ``conditions``: over the participants in the analysis; ``pending``: answers whose
    prediction is not computed yet (the next read goes on)."""

    participants: dict[str, PredictivePublic]
    conditions: list[ConditionPredictive]
    pending: int


def _mean_se(values: list[float]) -> tuple[float, float | None]:
    mean = float(np.mean(values))
    return mean, (float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1
                  else None)


def study_predictive(transaction: Callable[..., Session], db: Session,
                     people: Sequence[tuple[str, str | None, int, bool]],
                     selectors: Sequence[str],
                     budget_s: float = DEFAULT_BUDGET_S) -> StudyPredictive:
    """The curves of ``people`` ``(participant id, session id, condition, excluded)`` of a
    study whose conditions' selectors are ``selectors``, their missing predictions computed
    first for up to ``budget_s`` seconds."""
    sessions = [sid for _, sid, _, _ in people if sid is not None]
    fill(transaction, sessions, time.monotonic() + budget_s)
    answers = predicted(db, sessions)
    curves = {pid: public(answers[sid]) for pid, sid, _, _ in people if sid is not None}
    conditions = []
    for i, selector in enumerate(selectors):
        kept = [curves[pid] for pid, sid, c, excluded in people
                if c == i and not excluded and sid is not None]
        at: dict[int, list[tuple[float, float]]] = {}
        for curve in kept:
            for point in curve.curve:
                at.setdefault(point.n_answers, []).append((point.accuracy, point.mean_log))
        points = []
        for n, values in sorted(at.items()):
            acc, acc_se = _mean_se([v[0] for v in values])
            ml, ml_se = _mean_se([v[1] for v in values])
            points.append(PredictiveCurvePoint(n_answers=n, accuracy=acc, accuracy_se=acc_se,
                                               mean_log=ml, mean_log_se=ml_se,
                                               count=len(values)))
        conditions.append(ConditionPredictive(index=i, selector=selector,
                                              participants=len(kept), curve=points))
    return StudyPredictive(participants=curves, conditions=conditions,
                           pending=sum(c.pending for c in curves.values()))

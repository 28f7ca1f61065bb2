"""A study's calibration pairs (``calibration_pairs``): the same N pairs for every participant,
made from the study's seed alone and shown before the first question, outside the likelihood
(:class:`~db.models.TrialRow` s of kind ``calibration``, as practice pairs and checks), and the
agreement between participants on them: Krippendorff's α (:mod:`core.agreement`), the answers
coded A = 1, "Can't tell" = ½, B = 0 ("skip": missing), with the interval metric (a tie halfway
between the two preferences) and the nominal one (three unordered answers), over all the
participants in the analysis and per condition."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel

from core.agreement import ANSWER_CODES, krippendorff_alpha
from db.models import ParticipantRow, StudyRow

__all__ = ["Agreement", "ConditionAgreement", "CalibrationPublic", "agreement",
           "MAX_CALIBRATION_PAIRS"]

#: calibration pairs of one study, at most
MAX_CALIBRATION_PAIRS = 20


class Agreement(BaseModel):
    """α over ``raters`` participants who answered a calibration pair (``None``: undefined,
    fewer than two answers to one pair or no variation)."""

    raters: int
    alpha: float | None
    alpha_nominal: float | None


class ConditionAgreement(Agreement):
    index: int
    selector: str


class CalibrationPublic(BaseModel):
    pairs: int
    overall: Agreement
    conditions: list[ConditionAgreement]


def _agreement(rows: list[np.ndarray]) -> tuple[int, float | None, float | None]:
    if not rows:
        return 0, None, None
    values = np.vstack(rows)
    return (len(rows), krippendorff_alpha(values, "interval"),
            krippendorff_alpha(values, "nominal"))


def agreement(study: StudyRow, people: Sequence[tuple[ParticipantRow, bool]],
              trials: dict[str, list[tuple]]) -> CalibrationPublic | None:
    """α of the participants ``people`` ``(row, excluded)`` not excluded, from their trials
    (``db.studies.study_trials`` rows by participant id); ``None`` without calibration pairs."""
    n = study.calibration_pairs
    if not n:
        return None
    by_condition: dict[int, list[np.ndarray]] = {}
    for p, excluded in people:
        first = study.practice_queries + len(p.check_after)
        row = np.full(n, np.nan)
        for t in trials.get(p.id, []):
            if t[2] == "calibration" and t[5] in ANSWER_CODES:
                row[t[1] - first] = ANSWER_CODES[t[5]]
        if not excluded and not np.isnan(row).all():
            by_condition.setdefault(p.condition, []).append(row)
    raters, alpha, nominal = _agreement([r for rows in by_condition.values() for r in rows])
    conditions = []
    for i, c in enumerate(study.conditions):
        k, a, nom = _agreement(by_condition.get(i, []))
        conditions.append(ConditionAgreement(index=i, selector=c["selector"], raters=k,
                                             alpha=a, alpha_nominal=nom))
    return CalibrationPublic(pairs=n, overall=Agreement(raters=raters, alpha=alpha,
                                                        alpha_nominal=nominal),
                             conditions=conditions)

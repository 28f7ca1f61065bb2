"""What a study's participants gave, for the researcher: the dashboard's results, the answers
as CSV and the whole study as JSON (``GET /api/v1/studies/{id}/results``, ``/answers.csv``,
``/export``). Read only; the participants' path is :mod:`app.studies.participants`."""

from __future__ import annotations

import io
import statistics
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.experiments.spreadsheet import csv_writer
from app.sessions.predictive import fill, predicted
from app.studies.calibration import agreement
from app.studies.erasure import deletions
from app.studies.plan import planned_trials, step_order
from app.studies.predictive import study_predictive
from app.studies.questionnaire import items, study_questionnaires
from app.studies.schemas import ConditionCurve, CurvePoint, ParticipantSummary, StudyResults
from app.studies.service import Studies
from app.studies.viewing import study_views
from core.predictive import answer_probability
from db import studies as store
from db.models import AnswerViewRow, ParticipantRow, StudyRow

__all__ = ["results", "answers_csv", "questionnaire_csv", "export", "CSV_COLUMNS",
           "QUESTIONNAIRE_COLUMNS", "CSV_BUDGET_S"]

#: the columns of ``GET /studies/{id}/questionnaire.csv``, one row per answered item (a file
#: of its own: a participant answers it once, not once per pair, and free texts repeated on
#: every answer's row would swell the answers' file; join the two on ``participant``)
QUESTIONNAIRE_COLUMNS = ("study", "study_name", "condition", "selector", "participant",
                         "external_id", "part", "question", "kind", "value", "answered_at")

#: seconds of predictive work a CSV download may do first (the rest of its cells are empty
#: until a later read has computed them)
CSV_BUDGET_S = 60.0
#: the trial kinds that are not attention checks
NOT_CHECKS = ("practice", "calibration")

#: the columns of ``GET /studies/{id}/answers.csv``: ``step`` counts from 0 over everything the
#: participant answered; ``query_index`` is the learning query's (empty for practice and
#: checks); ``passed`` only for checks; ``estimated_return_after``: the MAP policy's estimated
#: return after this answer (empty until evaluated, and for practice and checks);
#: ``predictive_p_answer``: the learner's probability of this answer before it saw it
#: (:mod:`app.sessions.predictive`; empty for practice, checks, "equal" and "skip");
#: ``played_a`` … ``hidden_ms``: how the pair was watched, as the page measured it
#: (:mod:`app.studies.viewing`; empty where it sent nothing); ``calibration``: 1 for a
#: calibration pair (:mod:`app.studies.calibration`)
CSV_COLUMNS = ("study", "study_name", "condition", "selector", "participant", "external_id",
               "session", "step", "query_index", "practice", "check", "check_kind", "expected",
               "passed", "choice", "response_ms", "posed_at", "answered_at",
               "estimated_return_after", "predictive_p_answer", "played_a", "played_b",
               "replays", "hidden_ms", "calibration")


@dataclass(frozen=True)
class _Given:
    """Everything the study's participants gave, read at once (three queries for all of them),
    grouped: learning answers ``(index, choice, ms, posed, answered)`` and estimated returns
    ``(n answers, return)`` by session, trials (``db.studies.study_trials`` rows) by participant."""

    study: StudyRow
    participants: list[ParticipantRow]
    answers: dict[str, list[tuple[int, str, int, datetime, datetime]]]
    returns: dict[str, list[tuple[int, float]]]
    trials: dict[str, list[tuple]]


def _given(studies: Studies, db: Session, study_id: str) -> _Given:
    study = studies.get(db, study_id)
    answers: dict[str, list[tuple[int, str, int, datetime, datetime]]] = {}
    for sid, index, choice, ms, posed, answered in store.learning_answers(db, study_id):
        answers.setdefault(sid, []).append((index, choice, ms, posed, answered))
    returns: dict[str, list[tuple[int, float]]] = {}
    for sid, n, ret in store.estimated_returns(db, study_id):
        returns.setdefault(sid, []).append((n, ret))
    trials: dict[str, list[tuple]] = {}
    for row in store.study_trials(db, study_id):
        trials.setdefault(row[0], []).append(row)
    return _Given(study, list(store.list_participants(db, study_id)), answers, returns, trials)


def results(studies: Studies, db: Session, study_id: str) -> StudyResults:
    """Every participant's summary and curve, and each condition's mean ± s.e. curve over the
    participants not excluded by their check pass rate."""
    studies.expire(study_id)
    given = _given(studies, db, study_id)
    study = given.study
    statuses = store.session_statuses(db, study_id)
    judges = store.judges(db, study_id)
    summaries = []
    for p in given.participants:
        answers = given.answers.get(p.session_id or "", [])  # none before the tasks
        mine = given.trials.get(p.id, [])
        checks = [t for t in mine if t[2] not in NOT_CHECKS and t[5] is not None]
        passed = sum(1 for t in checks if t[5] == t[4])
        rate = passed / len(checks) if checks else None
        times = [a[2] for a in answers] + [t[6] for t in checks]
        summaries.append(ParticipantSummary(
            id=p.id, number=p.number, external_id=p.external_id, condition=p.condition,
            selector=study.conditions[p.condition]["selector"], session_id=p.session_id,
            stage=p.stage,
            session_status=statuses.get(p.session_id, "active") if p.session_id else None,
            answers=len(answers),
            practice_answered=sum(1 for t in mine if t[2] == "practice" and t[5] is not None),
            checks_answered=len(checks), checks_passed=passed, check_pass_rate=rate,
            median_response_ms=float(statistics.median(times)) if times else None,
            excluded=rate is not None and rate < study.min_check_pass,
            curve=given.returns.get(p.session_id or "", []), created_at=p.created_at,
            completed_at=p.completed_at,
            outcome_probability=_probability(judges.get(p.session_id or "")),
        ))
    conditions = []
    for i, c in enumerate(study.conditions):
        kept = [s for s in summaries if s.condition == i and not s.excluded]
        at: dict[int, list[float]] = {}
        for s in kept:
            for n, ret in s.curve:
                at.setdefault(n, []).append(ret)
        points = [CurvePoint(n_answers=n, mean=float(np.mean(v)),
                             se=float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None,
                             count=len(v)) for n, v in sorted(at.items())]
        conditions.append(ConditionCurve(index=i, selector=c["selector"],
                                         participants=len(kept), curve=points))
    view = studies.view(db, study)
    db.commit()
    predictive = study_predictive(
        studies.service.transaction, db,
        [(s.id, s.session_id, s.condition, s.excluded) for s in summaries],
        [c["selector"] for c in study.conditions])
    return StudyResults(study=view, participants=summaries, conditions=conditions,
                        reference_returns=studies.service.reference_returns(study.domain),
                        predictive=predictive, calibration=agreement(
                            study, [(p, s.excluded) for p, s in zip(given.participants,
                                                                    summaries, strict=True)],
                            given.trials))


def _probability(log_odds: float | None) -> float | None:
    return None if log_odds is None else float(1.0 / (1.0 + np.exp(-log_odds)))


def answers_csv(studies: Studies, db: Session, study_id: str) -> str:
    """One row per answer of every participant, in enrolment and step order (see
    :data:`CSV_COLUMNS`); times in UTC (ISO 8601); a text cell that a spreadsheet would read as
    a formula (an external id or a study name such as ``=HYPERLINK(…)``) begins with ``'``
    (:mod:`app.experiments.spreadsheet`)."""
    given = _given(studies, db, study_id)
    study = given.study
    sessions = [p.session_id for p in given.participants if p.session_id is not None]
    db.commit()
    fill(studies.service.transaction, sessions, time.monotonic() + CSV_BUDGET_S)
    predictions = {sid: {a.index: a for a in answers}
                   for sid, answers in predicted(db, sessions).items()}
    views = study_views(db, study_id)
    out = io.StringIO()
    writer = csv_writer(out, lineterminator="\n")  # no cell a spreadsheet runs
    writer.writerow(CSV_COLUMNS)
    for p in given.participants:
        mine = {t[1]: t for t in given.trials.get(p.id, [])}
        answers = {a[0]: a for a in given.answers.get(p.session_id or "", [])}
        returns = dict(given.returns.get(p.session_id or "", []))
        mine_predicted = predictions.get(p.session_id or "", {})
        base = [study.id, study.name, p.condition, study.conditions[p.condition]["selector"],
                p.id, p.external_id or "", p.session_id]
        order = step_order(planned_trials(study.practice_queries, p.check_after,
                                          study.calibration_pairs),
                           study.max_queries)
        for step, (number, q) in enumerate(order):
            if number is not None:
                t = mine.get(number)  # made when reached
                if t is None or t[5] is None:
                    continue
                is_check = t[2] not in NOT_CHECKS
                writer.writerow(base + [
                    step, "", int(t[2] == "practice"), int(is_check), t[2] if is_check else "",
                    t[4] or "", (int(t[5] == t[4]) if is_check else ""), t[5], t[6],
                    _iso(t[7]), _iso(t[8]), "", ""] + _viewing(views.get((p.id, step)))
                    + [int(t[2] == "calibration")])
            elif q is not None and (a := answers.get(q)) is not None:
                ret = returns.get(q + 1)
                pa = mine_predicted.get(q)
                pred = (answer_probability(pa.p_a, a[1])
                        if pa is not None and pa.p_a is not None else None)
                writer.writerow(base + [step, q, 0, 0, "", "", "", a[1], a[2], _iso(a[3]),
                                        _iso(a[4]), "" if ret is None else repr(ret),
                                        "" if pred is None else repr(pred)]
                                + _viewing(views.get((p.id, step))) + [0])
    db.commit()
    return out.getvalue()


def questionnaire_csv(studies: Studies, db: Session, study_id: str) -> str:
    """One row per answered questionnaire item of every participant, in enrolment order and
    then the study's order of the items (see :data:`QUESTIONNAIRE_COLUMNS`); cells a
    spreadsheet would run begin with ``'`` as in :func:`answers_csv`."""
    study = studies.get(db, study_id)
    given = study_questionnaires(db, study_id)
    order = {q.id: (i, q.kind) for i, q in enumerate(items(study))}
    out = io.StringIO()
    writer = csv_writer(out, lineterminator="\n")
    writer.writerow(QUESTIONNAIRE_COLUMNS)
    for p in store.list_participants(db, study_id):
        for row in given.get(p.id, []):
            for qid, value in sorted(row.answers.items(), key=lambda kv: order[kv[0]][0]):
                writer.writerow([study.id, study.name, p.condition,
                                 study.conditions[p.condition]["selector"], p.id,
                                 p.external_id or "", row.part, qid, order[qid][1], value,
                                 _iso(row.created_at)])
    db.commit()
    return out.getvalue()


def export(studies: Studies, db: Session, study_id: str) -> dict[str, Any]:
    """The whole study: its settings, every participant with their trials (with the runs)
    and their session's full export (queries, answers, posterior snapshots)."""
    service = studies.service
    study = studies.view(db, studies.get(db, study_id))
    people = []
    questionnaires = study_questionnaires(db, study_id)
    views = study_views(db, study_id)
    participants = store.list_participants(db, study_id)
    kept = predicted(db, [p.session_id for p in participants if p.session_id is not None])
    for p in participants:
        session = service.get_session(db, p.session_id) if p.session_id is not None else None
        people.append({
            "id": p.id, "number": p.number, "external_id": p.external_id, "panel": p.panel,
            "condition": p.condition, "stage": p.stage, "check_after": p.check_after,
            "completion_code": p.completion_code, "created_at": _iso(p.created_at),
            "consented_at": _iso(p.consented_at), "completed_at": _iso(p.completed_at),
            "ended_at": _iso(p.ended_at),
            "trials": [{
                "number": t.number, "kind": t.kind, "after_answers": t.after_answers,
                "expected": t.expected, "choice": t.choice, "response_ms": t.response_ms,
                "start_state": t.start_state, "states": t.states, "actions": t.actions,
                "thetas": t.thetas, "created_at": _iso(t.created_at),
                "answered_at": _iso(t.answered_at)} for t in store.list_trials(db, p.id)],
            "session": (service.export(db, session).model_dump(mode="json")
                        if session is not None else None),
            "viewing": {str(step): {"played_a": v.played_a, "played_b": v.played_b,
                                    "replays": v.replays, "hidden_ms": v.hidden_ms}
                        for (pid, step), v in views.items() if pid == p.id},
            "questionnaires": [{"part": q.part, "answers": q.answers,
                                "answered_at": _iso(q.created_at)}
                               for q in questionnaires.get(p.id, [])],
            "predictions": [{"query_index": a.index, "choice": a.choice, "p_a": a.p_a}
                            for a in kept.get(p.session_id or "", [])],
        })
    db.commit()
    # the agreement needs the results' exclusions; without calibration pairs there is none
    summary = results(studies, db, study_id).calibration if study.calibration_pairs else None
    return {"study": study.model_dump(mode="json"), "participants": people,
            "calibration": summary.model_dump(mode="json") if summary is not None else None,
            "deletions": deletions(db, study_id)}


def _viewing(v: AnswerViewRow | None) -> list[Any]:
    """The viewing cells of a row: 1/0 flags and counts, empty where not sent."""
    if v is None:
        return ["", "", "", ""]
    flag = lambda b: "" if b is None else int(b)  # noqa: E731
    return [flag(v.played_a), flag(v.played_b), "" if v.replays is None else v.replays,
            "" if v.hidden_ms is None else v.hidden_ms]


def _iso(value: datetime | None) -> str:
    if value is None:
        return ""
    return (value if value.tzinfo is not None else value.replace(tzinfo=UTC)).isoformat()

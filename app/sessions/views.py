"""The public views (``app.sessions.schemas``) of stored rows, as the API returns them."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.domains import get_domain
from app.learner.store import SessionSpec
from app.sessions.predictive_public import PredictivePublic
from app.sessions.schemas import (
    AnswerPublic,
    Diagnostics,
    ExportPublic,
    InferredNoise,
    JudgePublic,
    PolicyPublic,
    Provisional,
    QueryExport,
    QueryPublic,
    ReferenceReturns,
    SessionPublic,
    SnapshotPublic,
    TrajectoryPublic,
)
from core.model import Posterior
from db import crud
from db.models import QueryRow, ResponseRow, SessionRow, SnapshotRow

__all__ = ["session_public", "session_segment_length", "query_public", "answer_public",
           "snapshot_public", "pair_digest", "judge_public"]


def pair_digest(states: Any) -> str:
    """A short hash of a pair's states ``(2, K+1, S)`` (stored JSON lists and the learner's
    arrays give the same: JSON keeps every float bit for bit)."""
    data = np.ascontiguousarray(np.asarray(states, dtype=np.float64)).tobytes()
    return hashlib.sha256(data).hexdigest()[:20]


def session_segment_length(row: SessionRow) -> int | None:
    """The steps of each run session ``row``'s queries show: its learner's ``segment_length``,
    else its domain's own K (``None`` if that domain cannot be loaded here)."""
    k = int(row.settings["learner"].get("segment_length", 0))
    if k:
        return k
    try:
        return int(get_domain(row.domain).K)
    except ValueError:  # a plugin no longer installed: the session is still listed
        return None


def session_public(db: Session, row: SessionRow) -> SessionPublic:
    answers = crud.count_answers(db, row.id)
    latest = crud.latest_query_head(db, row.id)
    waiting = (
        row.status == "active" and latest is not None and latest[1] == answers
    )  # the newest query is unanswered
    return SessionPublic(
        id=row.id,
        domain=row.domain,
        selector=row.selector,
        expert=row.expert,
        expert_noise=row.settings["expert_noise"],
        seed=row.seed,
        max_queries=row.max_queries,
        status=row.status,
        answers=answers,
        current_query_id=latest[0] if waiting and latest is not None else None,
        settings=row.settings["learner"],
        segment_length=session_segment_length(row),
        error=row.error,
        created_at=row.created_at,
        finished_at=row.finished_at,
    )


def query_public(row: QueryRow) -> QueryPublic:
    return QueryPublic(
        id=row.id,
        index=row.index,
        start_state=row.start_state,
        trajectories=[
            TrajectoryPublic(states=row.states[i], actions=row.actions[i]) for i in range(2)
        ],
        created_at=row.created_at,
        digest=pair_digest(row.states),
    )


def answer_public(query: QueryRow, response: ResponseRow) -> AnswerPublic:
    return AnswerPublic(
        query_id=query.id,
        index=query.index,
        choice=response.choice,
        response_ms=response.response_ms,
        answered_at=response.created_at,
    )


def inferred_noise(row: SnapshotRow) -> InferredNoise | None:
    """The response noise the snapshot's learner inferred (``core.smc``'s diagnostics), if any."""
    d = row.posterior.get("diagnostics", {})
    if "noise_median" not in d:
        return None
    return InferredNoise(median=d["noise_median"], q10=d["noise_q10"], q90=d["noise_q90"])


def judge_public(row: SnapshotRow, reward_names: tuple[str, ...]) -> JudgePublic | None:
    """Which kind of person the snapshot's answers point to (``core.mixture``), if its learner
    keeps the outcome model; ``reward_names``: the domain's reward basis and ``absorbed``."""
    posterior = Posterior.from_dict(row.posterior)
    if posterior.outcome is None:
        return None
    w = posterior.outcome.mean_weights
    return JudgePublic(
        outcome_probability=posterior.outcome_probability,
        reported="outcome" if posterior.judges_by_outcomes else "target",
        looks_ahead=posterior.outcome.ahead_probability,
        reward={name: float(v) for name, v in zip(reward_names, w, strict=True)})


def _outcome_probability(row: SnapshotRow) -> float | None:
    odds = row.posterior.get("outcome_log_odds")
    return None if odds is None else float(1.0 / (1.0 + np.exp(-float(odds))))


def snapshot_public(row: SnapshotRow, with_posterior: bool = False) -> SnapshotPublic:
    return SnapshotPublic(
        n_answers=row.n_answers,
        map_theta=row.map_theta,
        acceptance=row.acceptance,
        ess=row.ess,
        seconds=row.seconds,
        estimated_return=row.estimated_return,
        return_std=row.return_std,
        created_at=row.created_at,
        noise=inferred_noise(row),
        outcome_probability=_outcome_probability(row),
        posterior=row.posterior if with_posterior else None,
    )


def policy_public(row: SessionRow, snap: SnapshotRow, spec: SessionSpec,
                  refs: dict[str, float] | None,
                  predictive: PredictivePublic | None = None) -> PolicyPublic:
    """The MAP policy of posterior ``snap``, with the plot's scale ``refs`` if known and the
    session's predictive curve."""
    return PolicyPublic(
        session_id=row.id,
        domain=row.domain,
        n_answers=snap.n_answers,
        theta=snap.map_theta,
        policy="gaussian" if spec.continuous else "softmax",
        action_names=list(spec.action_names),
        estimated_return=snap.estimated_return,
        return_std=snap.return_std,
        eval_episodes=spec.config.eval_episodes,
        reference_returns=None if refs is None else ReferenceReturns.model_validate(refs),
        diagnostics=Diagnostics(
            engine="smc" if spec.config.smc else "hmc", acceptance=snap.acceptance,
            ess=snap.ess, seconds=snap.seconds, n_answers=snap.n_answers,
            noise=inferred_noise(snap),
        ),
        judge=judge_public(snap, spec.reward_names) if spec.config.outcome_prior > 0 else None,
        predictive=predictive,
    )


def export_public(db: Session, row: SessionRow, with_posterior: bool = False) -> ExportPublic:
    """The whole session: queries with their answers, and every posterior snapshot."""
    queries = [
        QueryExport(
            **query_public(q).model_dump(),
            thetas=q.thetas,
            provisional=(None if q.provisional is None
                         else Provisional.model_validate(q.provisional)),
            answer=answer_public(q, q.response) if q.response is not None else None,
        )
        for q in crud.list_queries(db, row.id)
    ]
    snapshots = [snapshot_public(s, with_posterior) for s in crud.list_snapshots(db, row.id)]
    return ExportPublic(session=session_public(db, row), queries=queries, snapshots=snapshots)

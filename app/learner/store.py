"""What the learner reads and writes of one session, for whoever carries its work out: the
embedded learner (:mod:`app.learner.embedded`) and the jobs of ``tpq worker`` processes
(:mod:`app.learner.job_tasks`).

Every write here is something the learner can compute again from the answers, and each one
is idempotent: a posterior or a query that exists already (written by another worker, or
provisionally before its resample finished) is left as it is, so a job redone after its
worker died, or two workers racing on one step, cannot duplicate or change a row. The
callers own the transactions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.domains import get_domain
from app.learner.decide import WORKER_DIED, StepState
from core.learner import LearnerConfig, Posterior, Query
from core.model import actions_to_json
from core.outcome import basis_names
from db import crud
from db.models import QueryRow, SessionRow, SnapshotRow, SpeculationRow

__all__ = ["SessionSpec", "SessionState", "spec_of", "query_of", "load_state", "write_posterior",
           "write_query", "write_expert_answer", "fail_session", "unevaluated_posterior",
           "write_evaluation", "last_choice", "resample_states", "start_resample",
           "begin_computation", "write_resample_lost", "write_resample", "write_resample_failure",
           "resample_failure", "forget_failures",
           "resample_done", "done_resamples", "prepared_query", "prepared_step"]


@dataclass(frozen=True)
class SessionSpec:
    """The immutable parts of a session the learner needs."""

    domain: str
    config: LearnerConfig
    selector: str
    seed: int
    max_queries: int
    #: the automated expert's answer noise; ``None`` for a human
    expert_noise: str | None
    action_names: tuple[str, ...]
    #: the outcome model's reward terms (``core.outcome.basis_names``); ``()`` if the domain
    #: declares no reward basis
    reward_names: tuple[str, ...] = ()
    #: whether the domain's actions are a Box (Gaussian policies)
    continuous: bool = False


def spec_of(row: SessionRow) -> SessionSpec:
    noise = row.settings["expert_noise"] if row.expert == "automated" else None
    domain = get_domain(row.domain)
    return SessionSpec(row.domain, LearnerConfig.from_dict(row.settings["learner"]), row.selector,
                       row.seed, row.max_queries, noise, domain.action_names,
                       basis_names(domain) if domain.reward_basis_names else (),
                       domain.continuous)


def query_of(row: QueryRow) -> Query:
    return Query.from_dict(
        {"start": row.start_state, "states": row.states, "actions": row.actions, "thetas": row.thetas}
    )


@dataclass(frozen=True)
class SessionState:
    """Where an active session stands, as the database says."""

    row: SessionRow
    #: the answered queries, in order, and their choices
    answered: list[QueryRow]
    choices: list[str]
    #: the posed query waiting for its answer
    pending: QueryRow | None
    #: the newest posterior
    snapshot: SnapshotRow | None

    @property
    def n(self) -> int:
        """Answers given (skips included)."""
        return len(self.choices)

    @property
    def m(self) -> int:
        """Answers the newest posterior has seen; -1 before posterior 0."""
        return self.snapshot.n_answers if self.snapshot is not None else -1

    def posterior(self) -> Posterior | None:
        return Posterior.from_dict(self.snapshot.posterior) if self.snapshot is not None else None


def load_state(db: Session, session_id: str) -> SessionState | None:
    """The session's :class:`SessionState`; ``None`` if it is gone or not active."""
    row = crud.get_session(db, session_id)
    if row is None or row.status != "active":
        return None
    history = crud.answered_history(db, session_id)
    latest = crud.latest_query(db, session_id)
    pending = latest if latest is not None and latest.response is None else None
    return SessionState(row, [q for q, _ in history], [r.choice for _, r in history], pending,
                        crud.latest_snapshot(db, session_id))


def _float(x: Any) -> float:
    return float(np.asarray(x, dtype=np.float64))


def write_posterior(db: Session, session_id: str, n: int, posterior: Posterior) -> bool:
    """Posterior n, unless it exists already; returns whether it was written."""
    if crud.get_snapshot(db, session_id, n) is not None:
        return False
    diag = posterior.diagnostics
    crud.add_snapshot(
        db, session_id, n,
        map_theta=posterior.map_theta.tolist(),
        acceptance=_float(diag.get("acceptance", np.nan)),
        ess=_float(diag.get("ess", np.nan)),
        seconds=_float(diag.get("seconds", 0.0)),
        posterior=posterior.to_dict(),
    )
    return True


def write_query(db: Session, session_id: str, n: int, query: Query | None,
                provisional: dict[str, Any] | None = None) -> None:
    """Query n, unless it exists already; ``None`` ends the session."""
    if query is None:
        row = crud.get_session(db, session_id)
        assert row is not None
        if row.status == "active":
            row.status, row.finished_at = "finished", datetime.now(UTC)
        return
    latest = crud.latest_query_head(db, session_id)
    if latest is not None and latest[1] >= n:  # posed provisionally before the resample
        return
    crud.add_query(
        db, session_id, n,
        start_state=query.start.tolist(), states=query.states.tolist(),
        actions=actions_to_json(query.actions), thetas=query.thetas.tolist(), provisional=provisional,
    )


def write_expert_answer(db: Session, session_id: str, query_id: int, choice: str,
                        response_ms: int) -> bool:
    """The automated expert's answer to query ``query_id``, unless it is answered; returns
    whether it was written."""
    query = crud.get_query(db, session_id, query_id)
    if query is None or query.response is not None:
        return False
    crud.add_response(db, query, choice, response_ms)
    return True


def fail_session(db: Session, session_id: str, message: str) -> None:
    """Mark an active session failed with ``message`` (its owner may retry it)."""
    row = crud.get_session(db, session_id)
    if row is not None and row.status == "active":
        row.status, row.error = "failed", message[:2000]


def unevaluated_posterior(db: Session, session_id: str,
                          n: int) -> tuple[SessionRow, Posterior] | None:
    """The session and its posterior n, if that posterior exists and has no estimated return
    yet (an evaluation is done once)."""
    row = crud.get_session(db, session_id)
    snap = crud.get_snapshot(db, session_id, n)
    if row is None or snap is None or snap.estimated_return is not None:
        return None
    return row, Posterior.from_dict(snap.posterior)


def write_evaluation(db: Session, session_id: str, n: int, returns: np.ndarray) -> None:
    """The estimated return of posterior n's MAP policy from its episodes' ``returns (E,)``."""
    snap = crud.get_snapshot(db, session_id, n)
    if snap is not None:
        snap.estimated_return = float(np.mean(returns))
        snap.return_std = float(np.std(returns))


def last_choice(choices: Sequence[str], k: int) -> str:
    """The last answer on the path to posterior k (``""`` for posterior 0): with the answers
    before it, which are fixed once given, it names the resample."""
    return choices[k - 1] if k else ""


def resample_states(db: Session, session_id: str, m: int,
                    choices: Sequence[str]) -> dict[int, StepState]:
    """The stored resamples k in (m, n] on the path of the given ``choices`` (n of them):
    running, done or failed (:class:`db.models.SpeculationRow`)."""
    rows = crud.speculations_after(db, session_id, m)
    return {r.n_answers: _resample_state(r) for r in rows
            if r.n_answers <= len(choices) and r.choice == last_choice(choices, r.n_answers)}


def _resample_state(row: SpeculationRow) -> StepState:
    if row.error is not None:
        return "failed"
    return "running" if row.posterior is None else "done"


def start_resample(db: Session, session_id: str, k: int, choice: str) -> bool:
    """Record resample (k, ``choice``) as running: a new row, or a failed one tried again (its
    count of failures kept); returns whether it was recorded (not running or done already)."""
    row = crud.get_speculation(db, session_id, k, choice)
    if row is None:
        crud.add_speculation(db, session_id, k, choice, posterior=None, query=None)
        return True
    if row.error is None:
        return False
    row.error = None
    return True


def begin_computation(db: Session, session_id: str, k: int, choice: str) -> int:
    """A worker begins computing resample (k, ``choice``); returns how many of its computations
    never ended (their worker died: the row still said it was being computed), counting the
    one before this."""
    row = crud.get_speculation(db, session_id, k, choice)
    if row is None:
        row = crud.add_speculation(db, session_id, k, choice, posterior=None, query=None)
    if row.computing:
        row.lost = (row.lost or 0) + 1
    row.computing = True
    return row.lost or 0


def write_resample_lost(db: Session, session_id: str, k: int, choice: str) -> None:
    """Resample (k, ``choice``) took down too many workers: failed with the embedded backend's
    error for a lost worker, its counts kept."""
    row = crud.get_speculation(db, session_id, k, choice)
    assert row is not None
    row.error, row.computing = f"WorkerLost: {WORKER_DIED}", False


def write_resample(db: Session, session_id: str, k: int, choice: str, posterior: Posterior,
                   query: Query | None) -> bool:
    """Posterior k and query k of resample (k, ``choice``), unless stored already; returns
    whether they were written."""
    row = crud.get_speculation(db, session_id, k, choice)
    if row is None:
        row = crud.add_speculation(db, session_id, k, choice, posterior=None, query=None)
    elif row.posterior is not None:
        return False
    row.posterior, row.error, row.computing = posterior.to_dict(), None, False
    row.query = None if query is None else query.to_dict()
    return True


def write_resample_failure(db: Session, session_id: str, k: int, choice: str,
                           error: str) -> None:
    """Resample (k, ``choice``) raised ``error`` once more."""
    row = crud.get_speculation(db, session_id, k, choice)
    if row is None:
        row = crud.add_speculation(db, session_id, k, choice, posterior=None, query=None)
    row.error, row.failures, row.computing = error[:2000], (row.failures or 0) + 1, False


def resample_failure(db: Session, session_id: str, k: int,
                     choice: str) -> tuple[str, int, int]:
    """What resample (k, ``choice``) raised last, how many times it raised, and how many of
    its workers died."""
    row = crud.get_speculation(db, session_id, k, choice)
    assert row is not None and row.error is not None
    return row.error, row.failures, row.lost or 0


def forget_failures(db: Session, session_id: str) -> None:
    """Delete the session's failed resamples (a retry counts its failures afresh)."""
    crud.delete_failed_speculations(db, session_id)


def resample_done(db: Session, session_id: str, k: int, choice: str) -> bool:
    """Whether resample (k, ``choice``) is done (without reading its posterior)."""
    row = crud.get_speculation(db, session_id, k, choice)
    return row is not None and row.posterior is not None


def done_resamples(db: Session, session_id: str) -> set[tuple[int, str]]:
    """The (k, last choice) resamples of the session that are done."""
    return {(r.n_answers, r.choice) for r in crud.speculations_after(db, session_id, -1)
            if r.posterior is not None}


def prepared_query(db: Session, session_id: str, k: int, choice: str) -> Query | None:
    """Query k of resample (k, ``choice``) once it is done (without reading its posterior);
    ``None`` before, or where the posterior ends the session."""
    row = crud.get_speculation(db, session_id, k, choice)
    return None if row is None or row.query is None else Query.from_dict(row.query)


def prepared_step(db: Session, session_id: str, k: int,
                  choice: str) -> tuple[Posterior, Query | None] | None:
    """Posterior k and query k of resample (k, ``choice``), if it is done."""
    row = crud.get_speculation(db, session_id, k, choice)
    if row is None or row.posterior is None:
        return None
    return (Posterior.from_dict(row.posterior),
            None if row.query is None else Query.from_dict(row.query))

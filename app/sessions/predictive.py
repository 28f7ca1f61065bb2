"""The learner's predictive learning curve of a session: for every answered learning query, the
posterior predictive probability of "A" before the answer (:mod:`core.predictive`), computed
from the stored posterior snapshots when it is first read and kept (:class:`~db.models.PredictionRow`).

Why when read, not in the learner: the prediction needs a batch of rollouts per answer; in the
learner it would sit between an answer and the next query (or need a third kind of job on both
backends), while from the stored rows it is computed by one function for both backends, for
sessions stored before it existed too, and gives the same value whenever it is computed (every
stream is ``core.seeding.session_rng``'s, every posterior the stored one). A read does at most
``budget_s`` seconds of this work and says how many answers are still to do (the dashboard's
next refresh goes on).

The posterior a query was selected with: posterior n itself for query n (``provisional`` None),
else posterior m reweighted by answers m … n−1 (:func:`core.predictive.selected_from`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.domains import session_domain
from app.learner.store import SessionSpec, query_of, spec_of
from app.sessions.predictive_public import PredictivePoint, PredictivePublic
from core.model import Posterior
from core.predictive import probability_of_a, running_scores, selected_from
from db import crud
from db import predictions as store
from db.models import QueryRow, ResponseRow

__all__ = ["Predicted", "fill", "predicted", "scores", "public", "session_predictive",
           "DEFAULT_BUDGET_S"]

#: seconds of predictive work one read may do (the rest waits for the next read)
DEFAULT_BUDGET_S = 2.0


@dataclass(frozen=True)
class Predicted:
    """Answer number ``index`` (a learning query's) of a session, its ``choice`` and the
    learner's P(A) before it (``None``: not computed yet)."""

    index: int
    choice: str
    p_a: float | None


def _history(db: Session, session_id: str) -> list[tuple[QueryRow, ResponseRow]]:
    return crud.answered_history(db, session_id)


def _compute(db: Session, session_id: str, spec: SessionSpec,
             history: list[tuple[QueryRow, ResponseRow]], n: int,
             bases: dict[int, Posterior]) -> float | None:
    """P(A) of answered query n, or ``None`` where its posterior is not stored (yet)."""
    q = history[n][0]
    m = n if q.provisional is None else int(q.provisional["base_answers"])
    if m not in bases:
        snap = crud.get_snapshot(db, session_id, m)
        if snap is None:
            return None
        bases[m] = Posterior.from_dict(snap.posterior)
    domain = session_domain(spec.domain, spec.config)
    since = history[m:n]
    posterior = selected_from(domain, spec.config, spec.seed, bases[m],
                              [query_of(a) for a, _ in since], [r.choice for _, r in since])
    return probability_of_a(domain, spec.config, posterior, query_of(q), spec.seed, n)


def fill(transaction: Callable[..., Session], session_ids: Iterable[str],
         deadline: float) -> None:
    """Compute and keep the missing predictions of ``session_ids``' answered learning queries,
    until ``time.monotonic()`` passes ``deadline`` (each one written in a transaction of its own;
    one written meanwhile by another read is the same value, and kept)."""
    for sid in session_ids:
        if time.monotonic() >= deadline:
            return
        with transaction(read_only=True) as db:
            history = _history(db, sid)
            have = store.stored_predictions(db, [sid])[sid]
            todo = [n for n in range(len(history)) if n not in have]
            row = crud.get_session(db, sid)
            if row is None or not todo:
                db.commit()
                continue
            spec = spec_of(row)
            bases: dict[int, Posterior] = {}
            found: list[tuple[int, float]] = []
            for n in todo:
                if time.monotonic() >= deadline:
                    break
                p_a = _compute(db, sid, spec, history, n, bases)
                if p_a is not None:
                    found.append((n, p_a))
            db.commit()
        if not found:
            continue
        try:
            with transaction() as db:
                for n, p_a in found:
                    store.add_prediction(db, sid, n, p_a)
                db.commit()
        except IntegrityError:  # another read kept some of them first: the same values
            pass


def predicted(db: Session, session_ids: Iterable[str]) -> dict[str, list[Predicted]]:
    """Every answered learning query of ``session_ids`` with its kept prediction, if any."""
    ids = list(session_ids)
    kept = store.stored_predictions(db, ids)
    return {sid: [Predicted(q.index, r.choice, kept[sid].get(q.index))
                  for q, r in _history(db, sid)] for sid in ids}


def scores(answers: list[Predicted]) -> list[tuple[int, float, float, float]]:
    """``[(n answers, P(answer given), running accuracy, running mean log predictive)]`` for the
    "A"/"B" answers whose prediction is kept, in order, up to the first one that is not (a curve
    has no gaps: it stops where the computation has not reached yet)."""
    done = []
    for a in answers:
        if a.p_a is None:
            break
        done.append(a)
    running = running_scores([a.p_a for a in done if a.p_a is not None], [a.choice for a in done])
    out = []
    for a, (acc, mean_log) in zip(done, running, strict=True):
        if a.choice in ("A", "B"):
            assert a.p_a is not None
            out.append((a.index + 1, a.p_a if a.choice == "A" else 1.0 - a.p_a, acc, mean_log))
    return out


def public(answers: list[Predicted]) -> PredictivePublic:
    """The API's view of one session's :func:`predicted` answers."""
    return PredictivePublic(
        curve=[PredictivePoint(n_answers=n, p_answer=p, accuracy=acc, mean_log=ml)
               for n, p, acc, ml in scores(answers)],
        pending=sum(1 for a in answers if a.p_a is None))


def session_predictive(transaction: Callable[..., Session], db: Session, session_id: str,
                       budget_s: float = DEFAULT_BUDGET_S / 2) -> PredictivePublic:
    """One session's predictive curve (``GET /sessions/{id}/policy``), its missing predictions
    computed first for up to ``budget_s`` seconds."""
    fill(transaction, [session_id], time.monotonic() + budget_s)
    view = public(predicted(db, [session_id])[session_id])
    db.commit()
    return view

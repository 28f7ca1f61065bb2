"""The predictive learning curve's body in the API (``GET /sessions/{id}/policy``'s
``predictive``, and each participant's in a study's results): :mod:`app.sessions.predictive`."""

from __future__ import annotations

from pydantic import BaseModel

__all__ = ["PredictivePoint", "PredictivePublic"]


class PredictivePoint(BaseModel):
    """After ``n_answers`` learning answers: the learner's probability of the answer given to
    the last of them, computed before it (from the posterior the query was selected with), and
    its running accuracy and mean log predictive (natural log) over the "A"/"B" answers so far."""

    n_answers: int
    p_answer: float
    accuracy: float
    mean_log: float


class PredictivePublic(BaseModel):
    """How well the learner predicted each answer before it saw it (``core.predictive``):
    needs no target policy. ``pending``: answered learning queries whose prediction is not
    computed yet (a read does a bounded amount of that work; the next read goes on)."""

    curve: list[PredictivePoint]
    pending: int

"""The names and timings the job code and the commands share, without importing the job
engine: ``pip install -e .`` has no procrastinate or psycopg (they come with ``[postgres]``),
and ``tpq serve``, ``tpq run`` and every command's ``--help`` must work without them."""

from __future__ import annotations

__all__ = ["LEARNER_QUEUE", "EXPERIMENTS_QUEUE", "STALLED_AFTER_S"]

#: the queue of the sessions' learner jobs (``app.learner.jobs``)
LEARNER_QUEUE = "learner"
#: the queue of experiment sweeps' runs (``app.jobs``)
EXPERIMENTS_QUEUE = "experiments"
#: a worker silent for this long is taken for dead and its jobs are redone elsewhere
STALLED_AFTER_S = 30.0

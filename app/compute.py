"""The learner's work as picklable module-level calls, run in the learner thread or in worker
processes (``Settings.compute_workers``).

In worker processes the numerical work never competes with the web server's threads for the
interpreter lock, and the two speculative branches (answers A and B) run side by side. Domains
travel by name and are built once per process. Every function is pure: the same arguments give
bit-identical results in any process.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from functools import cache
from typing import Any, TypeVar

import numpy as np

from core.domains import Domain, get_domain
from core.learner import AutomatedExpert, LearnerConfig, Posterior, Query
from core.protocol import evaluate_map, expert_choice, learning_step, provisional_query

__all__ = ["Compute", "step", "provisional", "answer", "evaluate", "references"]

T = TypeVar("T")


@cache
def _domain(name: str) -> Domain:
    return get_domain(name)


def step(
    domain: str, config: LearnerConfig, selector: str, seed: int, queries: Sequence[Query],
    choices: Sequence[str], previous: Posterior | None, max_queries: int,
) -> tuple[Posterior, Query | None]:
    """:func:`core.protocol.learning_step` for the domain called ``domain``."""
    return learning_step(_domain(domain), config, selector, seed, queries, choices, previous,
                         max_queries)


def provisional(
    domain: str, config: LearnerConfig, selector: str, seed: int, base: Posterior,
    queries: Sequence[Query], choices: Sequence[str], known: Sequence[np.ndarray] = (),
) -> tuple[Posterior, Query, list[np.ndarray]]:
    """:func:`core.protocol.provisional_query` for the domain called ``domain``."""
    return provisional_query(_domain(domain), config, selector, seed, base, queries, choices,
                             known)


def answer(domain: str, config: LearnerConfig, noise: str, query: Query, seed: int, index: int) -> str:
    """The automated expert's answer to query ``index``."""
    return expert_choice(AutomatedExpert(_domain(domain), config, noise), query, seed, index)


def evaluate(domain: str, config: LearnerConfig, posterior: Posterior, seed: int, n: int) -> np.ndarray:
    """Returns of the MAP policy after ``n`` answers, ``(config.eval_episodes,)``."""
    return evaluate_map(_domain(domain), config, posterior, seed, n)


#: niceness added to worker processes: their resamples are throughput work, while the server
#: process answers requests and poses provisional queries, which a person waits for
WORKER_NICENESS = 10


def references(domain: str) -> dict[str, float]:
    """Mean returns of the domain's target policy and of uniform random (``tpq experiment``'s
    ``reference.json`` for seed 0): ``{"target", "uniform", "episodes"}``."""
    from app.experiment import reference_returns

    return reference_returns(domain, 0)


def _init_worker() -> None:
    os.nice(WORKER_NICENESS)
    import core.learner  # noqa: F401  (imports numpy/scipy before the first real task)


def _ready() -> None:
    pass


class Compute:
    """Runs the functions above inline (``workers == 0``) or in a pool of worker processes."""

    def __init__(self, workers: int = 0) -> None:
        if workers < 0:
            raise ValueError(f"compute workers must be >= 0, got {workers}")
        # spawn, not fork: the server process has threads (and maybe held locks) when it starts these
        self._pool = (
            ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                initializer=_init_worker)
            if workers else None
        )
        if self._pool is not None:
            for f in [self._pool.submit(_ready) for _ in range(workers)]:
                f.result()

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        future: Future[T] = Future()
        try:
            future.set_result(fn(*args))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

"""Benchmarks of the learner: ``tpq bench posterior`` and ``tpq bench select``.

Both build a realistic state first: a QBD session answered by the automated expert, one
answer at a time, up to ``n_answers − 1`` answers (so the sampler's step size and mass matrix
are adapted as in a running session), and the ``n_answers``-th query answered. Then:

- posterior: the time of one warm-started resample after one more answer (the step every answer
  triggers), its effective sample size and ESS per second; the median of ``repeats`` resamples.
  Beside the wall-clock seconds, the CPU seconds of this process (``resample_cpu_s``): on a
  machine shared with other jobs the wall clock also counts the time spent waiting for a core,
  the CPU seconds only the step's own work (on one core, with no BLAS threads at work, the
  wall time of the same step on a quiet machine).
- select: the time of QBD's and of EBC's selection with the same number of candidates, and
  their ratio (the paper: EBC about 10× QBD).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.domains import get_domain, session_domain
from core.learner import AutomatedExpert, LearnerConfig, select_query, update_posterior
from core.protocol import automated_session
from core.selector_registry import SELECTORS

__all__ = ["learned_state", "time_resample", "bench_posterior", "bench_select"]


def learned_state(domain_name: str, n_answers: int, seed: int, selector: str = "qbd",
                  **overrides: Any):
    """A session after ``n_answers − 1`` answers, run as a real one (:mod:`core.protocol`):
    returns (domain, config, the ``n_answers`` queries, their choices, posterior n − 1).
    ``overrides`` change the domain's default :class:`LearnerConfig`."""
    config = LearnerConfig.for_domain(get_domain(domain_name), **overrides)
    domain = session_domain(domain_name, config)
    expert = AutomatedExpert(domain, config)
    queries, choices, post = [], [], None
    for n, posterior, query, choice in automated_session(domain, config, selector, seed,
                                                         n_answers, expert):
        queries.append(query)
        choices.append(choice)
        if n == n_answers - 1:  # posterior n_answers − 1 and the n_answers-th answered query
            post = posterior
            break
    return domain, config, queries, choices, post


def time_resample(domain_name: str, n_answers: int, repeats: int, seed: int,
                  **overrides: Any) -> dict[str, Any]:
    """Median time, ESS and acceptance of ``repeats`` warm-started resamples after answer
    ``n_answers`` of :func:`learned_state`'s session (``overrides`` as there)."""
    domain, config, queries, choices, post = learned_state(domain_name, n_answers, seed,
                                                           **overrides)
    times, cpu, ess, acc = [], [], [], []
    for r in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        new = update_posterior(domain, config, queries, choices, post,
                               np.random.default_rng([seed, r]))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        ess.append(new.diagnostics["ess"])
        acc.append(new.diagnostics["acceptance"])
    t, e = float(np.median(times)), float(np.median(ess))
    return {"resample_s": t, "resample_cpu_s": float(np.median(cpu)), "ess": e,
            "ess_per_s": e / t, "acceptance": float(np.median(acc)),
            "n_answers": n_answers, "draws": int(config.n_draws),
            "engine": "smc" if config.smc else "hmc"}


def bench_posterior(names: tuple[str, ...], n_answers: int, repeats: int, seed: int,
                    **overrides: Any) -> dict[str, Any]:
    """:func:`time_resample` per domain; ``overrides`` change every domain's defaults."""
    return {name: time_resample(name, n_answers, repeats, seed, **overrides) for name in names}


def bench_select(names: tuple[str, ...], n_answers: int, repeats: int, seed: int,
                 **overrides: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in names:
        domain, config, queries, choices, post = learned_state(name, n_answers, seed,
                                                               **overrides)
        row: dict[str, Any] = {"candidates": config.n_candidates,
                               "bald_candidates": config.bald_candidates}
        for sel in SELECTORS:
            times = []
            for r in range(repeats):
                t0 = time.perf_counter()
                select_query(domain, config, sel, post, np.random.default_rng([seed, r]))
                times.append(time.perf_counter() - t0)
            row[f"{sel}_s"] = float(np.median(times))
        row["ebc_over_qbd"] = row["ebc_s"] / row["qbd_s"]
        row["bald_over_ebc"] = row["bald_s"] / row["ebc_s"]
        out[name] = row
    return out

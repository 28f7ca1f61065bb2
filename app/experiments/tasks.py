"""An experiment's tasks: a *task* is one run of one selector on one domain, ``n_queries``
queries answered by the automated expert, the MAP policy evaluated at a grid of query counts;
and its file of rows in the experiment's folder (:mod:`app.experiments.sweep`).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.domains import get_domain, session_domain
from app.experiments.spreadsheet import csv_writer
from core.learner import AutomatedExpert, LearnerConfig
from core.protocol import automated_session
from core.rollout import episode_returns
from core.seeding import session_rng
from core.selector_registry import selector_entry

__all__ = ["ExperimentSpec", "Point", "CSV_HEADER", "COLUMNS_WITHOUT_PROBABILITY", "run_task",
           "eval_points", "task_work", "missing_tasks", "task_path", "task_csv", "stored_point"]

CSV_HEADER = ("domain", "selector", "run", "n_queries", "map_return", "normalized_score",
              "outcome_probability")
#: how many columns a task file without the last, ``outcome_probability``, has (it is read as
#: empty)
COLUMNS_WITHOUT_PROBABILITY = len(CSV_HEADER) - 1
#: one evaluation point of a run: (answers, mean return of the MAP policy, the posterior
#: probability that the person judges by outcomes, or None where the learner keeps only the
#: paper's model)
Point = tuple[int, float, float | None]


@dataclass(frozen=True)
class ExperimentSpec:
    domains: tuple[str, ...]
    selectors: tuple[str, ...]
    n_queries: int
    runs: int
    seed: int
    noise: str = "probit"
    eval_every: int = 5
    #: overrides of every domain's ``LearnerConfig`` (learner and automated expert), e.g.
    #: ``{"scaled_distance": False}`` for f in the paper's raw units
    settings: dict[str, bool | int | float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["domains"], d["selectors"] = list(self.domains), list(self.selectors)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentSpec:
        """The inverse of :meth:`to_dict` (``DIR/experiment.json``)."""
        return cls(**{**d, "domains": tuple(d["domains"]), "selectors": tuple(d["selectors"])})


def eval_points(n_queries: int, every: int) -> list[int]:
    """Query counts at which the MAP policy is evaluated: 0, every, 2·every, …, n_queries."""
    pts = list(range(0, n_queries + 1, every))
    return pts if pts[-1] == n_queries else pts + [n_queries]


def run_task(domain_name: str, selector: str, run: int, spec: ExperimentSpec) -> list[Point]:
    """One learning run; returns ``(n_queries, mean MAP return, outcome probability)`` at every
    evaluation point (:data:`Point`).

    The MAP policies of all evaluation points are evaluated together in one batch of
    episodes (``session_rng(seed, n_queries, "evaluate")``): Bicycle's 30,000-step episodes
    then cost one simulation per run instead of one per point.
    """
    config = LearnerConfig.for_domain(get_domain(domain_name), **spec.settings)
    domain = session_domain(domain_name, config)
    expert = AutomatedExpert(domain, config, spec.noise)
    seed = spec.seed + run
    points = set(eval_points(spec.n_queries, spec.eval_every))
    maps = []
    for n, posterior, _, _ in automated_session(domain, config, selector, seed,
                                                 spec.n_queries, expert):
        if n in points:
            judge = posterior.outcome_probability if posterior.outcome is not None else None
            maps.append((n, posterior.map_theta, judge))
    thetas = np.stack([t for _, t, _ in maps])
    returns = episode_returns(domain, thetas, config.eval_episodes,
                              session_rng(seed, spec.n_queries, "evaluate"))
    return [(n, float(r), p) for (n, _, p), r in zip(maps, returns.mean(axis=1), strict=True)]


def task_work(domain_name: str, selector: str, spec: ExperimentSpec) -> float:
    """The estimated work of one task in :meth:`LearnerConfig.step_work`'s units: a resample
    after every answer (its work grows with the answers, so half the last one's on average),
    the selection (the selector's part, its registry entry's ``work_part``) and the expert's
    answer of every query, and the evaluations."""
    domain = get_domain(domain_name)
    work = LearnerConfig.for_domain(domain, **spec.settings).step_work(domain, spec.n_queries)
    per_query = (work["one resample"] / 2 + work["the expert's answer"]
                 + work[selector_entry(selector).work_part])
    n_evals = len(eval_points(spec.n_queries, spec.eval_every))
    return spec.n_queries * per_query + n_evals * work["an evaluation"]


def _estimated_work(domain_name: str, selector: str, spec: ExperimentSpec) -> float:
    """:func:`task_work`, or 0 where the settings build no learner: the order is only a
    schedule, and such a task reports its own error where it runs (a worker's names it)."""
    try:
        return task_work(domain_name, selector, spec)
    except (TypeError, ValueError):
        return 0.0


def missing_tasks(out: Path, spec: ExperimentSpec) -> list[tuple[str, str, int]]:
    """The tasks of ``spec`` without a result file in ``out``, as (domain, selector, run), the
    dearest first by :func:`task_work` (the order of the spec among equals). Longest first,
    the last tasks to start are the cheap ones, so no worker idles while another finishes a
    Bicycle run: replayed with the task times of a whole ``--domain all --runs 20`` sweep on
    2 processes, 121.5 min in the spec's order, 120.2 (all work / 2) this way."""
    work = {(d, s): _estimated_work(d, s, spec) for d in spec.domains for s in spec.selectors}
    todo = [(d, s, r) for d in spec.domains for r in range(spec.runs) for s in spec.selectors
            if not task_path(out, d, s, r).exists()]
    return sorted(todo, key=lambda t: -work[t[0], t[1]])


def task_path(out: Path, domain: str, selector: str, run: int) -> Path:
    """The file of one task's rows in the experiment folder ``out``."""
    return out / "runs" / domain / f"{selector}-{run}.csv"


def task_csv(domain: str, selector: str, run: int, curve: Sequence[Sequence[Any]],
             ref: dict[str, float]) -> str:
    """The rows of one task's file ``DIR/runs/<domain>/<selector>-<run>.csv`` (no header), from
    its :data:`Point` s (or ``(n, return)`` pairs, whose probability is left empty)."""
    buf = io.StringIO()
    w = csv_writer(buf, lineterminator="\n")
    span = ref["target"] - ref["uniform"]
    for point in curve:
        n, r = point[0], point[1]
        p = point[2] if len(point) > 2 else None
        w.writerow([domain, selector, run, n, f"{r:.6g}", f"{(r - ref['uniform']) / span:.6g}",
                    "" if p is None else f"{p:.6g}"])
    return buf.getvalue()


def stored_point(stored: Sequence[Any]) -> Point:
    """A :data:`Point` from a sweep's stored ``[n, return]`` or ``[n, return, probability]``."""
    p = stored[2] if len(stored) > 2 else None
    return int(stored[0]), float(stored[1]), None if p is None else float(p)

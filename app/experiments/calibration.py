"""``tpq calibrate``'s driver: simulation-based calibration of a response model's posterior.

Replicate r (seed ``seed + r``): draw the true parameters from the learner's prior
(``session_rng(seed, 0, "calibrate")``), let the model's automated person with those parameters
answer ``n_answers`` queries of a normal session (:func:`core.protocol.automated_session`, the
code path of ``tpq run`` and ``tpq experiment``, so the answers are the expert's
``session_rng(seed, n, "expert")``), and rank every identified coordinate of the truth among the
final posterior's draws (:mod:`core.calibration`; ties broken by
``session_rng(seed, n_answers, "calibrate")``). The same seed gives the same files.

A response model takes part by registering a :class:`CalibrationModel` in
:data:`CALIBRATION_MODELS`: how its truth is drawn, who answers for it, which draws its
posterior holds and which coordinates of them the answers identify.

Layout of the output folder::

    DIR/calibration.json            what was asked (a resumed run must ask the same, but may
                                    ask for more replicates)
    DIR/replicates/<r>.json         one finished replicate each (written atomically)
    DIR/ranks.csv                   replicate, seed, coordinate, truth, rank, n_draws
    DIR/summary.json                coverage of the central 50 % / 90 % intervals, histogram
    DIR/ranks.png                   the pooled rank histogram against its uniform band
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from app.domains import get_domain, session_domain
from app.experiments.folders import check_output_dir, in_processes, write_atomic
from app.experiments.spreadsheet import csv_writer
from core.calibration import (
    default_bins,
    identified_differences,
    rank_coverage,
    rank_histogram,
    ranks,
    uniformity_chi2,
)
from core.domains.base import Domain
from core.learner import AutomatedExpert, LearnerConfig, Posterior, Query
from core.outcome import OutcomePerson, basis_names
from core.protocol import automated_session
from core.seeding import session_rng

__all__ = ["CalibrationModel", "CALIBRATION_MODELS", "CalibrationSpec", "LEVELS",
           "run_replicate", "run_calibration", "summarise_ranks"]

#: the central intervals whose coverage is reported
LEVELS = (0.5, 0.9)


class Person(Protocol):
    """An automated person: answers a query with one of "A", "B", "equal", "skip"."""

    def answer(self, query: Query, rng: np.random.Generator) -> str: ...


@dataclass(frozen=True)
class CalibrationModel:
    """What ``tpq calibrate`` needs of a response model (four functions, no state)."""

    #: one line for ``--help`` and the summary
    description: str
    #: the true parameters, drawn from the learner's prior: (domain, config, rng) -> array
    sample_truth: Callable[[Domain, LearnerConfig, np.random.Generator], np.ndarray]
    #: the automated person who answers as the model says one with these parameters would
    person: Callable[[Domain, LearnerConfig, np.ndarray], Person]
    #: the final posterior's draws, equally weighted, in the truth's shape: ``(M, ...)``
    draws: Callable[[Domain, LearnerConfig, Posterior], np.ndarray]
    #: the coordinates the answers identify: ``(..., *truth shape)`` -> ``(..., C)``
    identified: Callable[[np.ndarray], np.ndarray]
    #: a name for each of the C coordinates
    coordinate_names: Callable[[Domain], list[str]]
    #: ``LearnerConfig`` settings the model needs (``--set`` may not undo them)
    settings: dict[str, bool | int | float] = field(default_factory=dict)


def _target_coordinates(domain: Domain) -> list[str]:
    a0 = domain.action_names[0]
    return [f"{a}-{a0}:{f}" for a in domain.action_names[1:] for f in range(domain.n_features)]


def _outcome_draws(domain: Domain, config: LearnerConfig, posterior: Posterior) -> np.ndarray:
    assert posterior.outcome is not None  # the learner keeps the outcome model (settings)
    return posterior.outcome.weights


#: the registered response models (``--model``)
CALIBRATION_MODELS: dict[str, CalibrationModel] = {
    "target": CalibrationModel(
        description="the paper's: the person compares each run with their target policy's runs",
        sample_truth=lambda domain, config, rng: config.sample_prior(domain, 1, rng)[0],
        person=lambda domain, config, truth: AutomatedExpert(domain, config, theta=truth),
        draws=lambda domain, config, posterior: posterior.samples,
        identified=identified_differences,
        coordinate_names=_target_coordinates,
        settings={"outcome_prior": 0.0},
    ),
    "outcome": CalibrationModel(
        description="the outcome model's: the person prefers the run with the larger shown "
                    "return of a hidden reward w",
        sample_truth=lambda domain, config, rng: (
            config.outcome_prior_sd * rng.standard_normal(len(basis_names(domain)))),
        person=lambda domain, config, truth: OutcomePerson(domain, config, truth),
        draws=_outcome_draws,
        identified=lambda w: np.asarray(w, dtype=np.float64),
        coordinate_names=lambda domain: list(basis_names(domain)),
        # the learner then keeps the outcome model alone, as the person is of that model, and
        # its myopic form alone, as the person answers by the shown steps
        settings={"outcome_prior": 1.0, "outcome_ahead_prior": 0.0},
    ),
}


@dataclass(frozen=True)
class CalibrationSpec:
    domain: str
    selector: str
    n_answers: int
    replicates: int
    seed: int
    model: str = "target"
    #: overrides of the domain's ``LearnerConfig`` (learner and automated person)
    settings: dict[str, bool | int | float] = field(default_factory=dict)

    def config(self) -> LearnerConfig:
        """The learner's (and the automated person's) configuration; ``ValueError`` for a
        setting the model fixes otherwise."""
        model = CALIBRATION_MODELS[self.model]
        clash = {k for k, v in self.settings.items()
                 if k in model.settings and model.settings[k] != v}
        if clash:
            raise ValueError(f"model {self.model!r} needs "
                             f"{', '.join(f'{k}={model.settings[k]}' for k in sorted(clash))}")
        return LearnerConfig.for_domain(get_domain(self.domain),
                                        **{**model.settings, **self.settings})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CalibrationSpec:
        return cls(**d)


def run_replicate(spec: CalibrationSpec, replicate: int) -> dict[str, Any]:
    """One replicate: the truth, the session, the ranks -> a JSON-able record."""
    config = spec.config()
    domain = session_domain(spec.domain, config)
    model = CALIBRATION_MODELS[spec.model]
    seed = spec.seed + replicate
    truth = model.sample_truth(domain, config, session_rng(seed, 0, "calibrate"))
    person = model.person(domain, config, truth)
    *_, (_, posterior, _, _) = automated_session(domain, config, spec.selector, seed,
                                                 spec.n_answers, person)
    draws = model.identified(model.draws(domain, config, posterior))
    true = model.identified(truth)
    rk = ranks(draws, true, session_rng(seed, spec.n_answers, "calibrate"))
    return {"replicate": replicate, "seed": seed, "n_draws": len(draws),
            "truth": true.tolist(), "ranks": rk.tolist(),
            "draw_mean": draws.mean(axis=0).tolist(), "draw_sd": draws.std(axis=0).tolist(),
            "unique_draws": int(len(np.unique(draws, axis=0)))}


def _replicate_worker(args: tuple[CalibrationSpec, int]) -> dict[str, Any]:
    return run_replicate(*args)


def replicate_path(out: Path, replicate: int) -> Path:
    return out / "replicates" / f"{replicate}.json"


def prior_variance(spec: CalibrationSpec, n: int = 4096) -> np.ndarray:
    """The prior variance of every identified coordinate ``(C,)``, from ``n`` draws of the
    model's truth sampler (a fixed seed: the same figure for every run)."""
    config = spec.config()
    domain = session_domain(spec.domain, config)
    model = CALIBRATION_MODELS[spec.model]
    rng = np.random.default_rng(0)
    truths = np.stack([model.sample_truth(domain, config, rng) for _ in range(n)])
    return model.identified(truths).var(axis=0)


def summarise_ranks(records: list[dict[str, Any]], bins: int | None = None,
                    prior_var: np.ndarray | None = None) -> dict[str, Any]:
    """Pooled over replicates and coordinates: the coverage of each central interval of
    :data:`LEVELS` (with a standard error over replicates, whose coordinates are not
    independent), the rank histogram and its χ² against uniform ranks.

    With ``prior_var (C,)``, the law of total variance too: for a calibrated posterior the
    mean posterior variance plus the variance of the posterior means over replicates is the
    prior variance, Var θ = E Var(θ | y) + Var E(θ | y). Reported as the mean over
    coordinates of each term divided by the prior variance (``posterior_variance``,
    ``variance_of_means``; their sum should be near 1, and the first alone says how much the
    answers narrowed the posterior)."""
    n_draws = {r["n_draws"] for r in records}
    if len(n_draws) != 1:
        raise ValueError(f"the replicates hold different numbers of draws: {sorted(n_draws)}")
    M = n_draws.pop()
    rk = np.array([r["ranks"] for r in records])  # (R, C)
    bins = default_bins(M) if bins is None else bins
    counts = rank_histogram(rk, M, bins)
    stat, p = uniformity_chi2(counts, M)
    coverage = {}
    for level in LEVELS:
        per_rep = rank_coverage(rk, M, level).mean(axis=1)
        se = float(per_rep.std(ddof=1) / np.sqrt(len(per_rep))) if len(per_rep) > 1 else 0.0
        coverage[f"{level:g}"] = {"covered": float(per_rep.mean()), "se": se}
    out = {"replicates": len(records), "coordinates": int(rk.shape[1]), "n_draws": M,
           "coverage": coverage, "histogram": counts.tolist(), "bins": bins,
           "chi2": stat, "chi2_p": p,
           "unique_draws_median": float(np.median([r["unique_draws"] for r in records]))}
    if prior_var is not None:
        sd = np.array([r["draw_sd"] for r in records])
        means = np.array([r["draw_mean"] for r in records])
        out["posterior_variance"] = float(((sd * sd).mean(axis=0) / prior_var).mean())
        out["variance_of_means"] = float((means.var(axis=0) / prior_var).mean()
                                         if len(records) > 1 else float("nan"))
    return out


def run_calibration(out: Path, spec: CalibrationSpec, jobs: int = 1, progress: bool = True,
                    bins: int | None = None) -> dict[str, Any]:
    """Run every missing replicate (resuming a half-done DIR), then write ranks.csv,
    summary.json and ranks.png; returns the summary."""
    if spec.model not in CALIBRATION_MODELS:
        raise ValueError(f"unknown model {spec.model!r}; known: {', '.join(CALIBRATION_MODELS)}")
    spec.config()  # refuse a setting the model cannot have before any work
    meta = out / "calibration.json"
    if meta.exists():  # more replicates of the same calibration extend it
        old = json.loads(meta.read_text())
        if isinstance(old, dict) and {**old, "replicates": spec.replicates} == spec.to_dict():
            write_atomic(meta, json.dumps(spec.to_dict(), indent=2))
    check_output_dir(out, spec, meta_name="calibration.json")
    todo = [(spec, r) for r in range(spec.replicates) if not replicate_path(out, r).exists()]
    from tqdm import tqdm

    bar = tqdm(total=spec.replicates, initial=spec.replicates - len(todo), unit="replicate",
               disable=not progress, desc="tpq calibrate")
    (out / "replicates").mkdir(exist_ok=True)
    for record in in_processes(_replicate_worker, todo, jobs):
        write_atomic(replicate_path(out, record["replicate"]), json.dumps(record))
        bar.update(1)
    bar.close()
    records = [json.loads(replicate_path(out, r).read_text()) for r in range(spec.replicates)]
    summary = {**spec.to_dict(), **summarise_ranks(records, bins, prior_variance(spec))}
    names = CALIBRATION_MODELS[spec.model].coordinate_names(get_domain(spec.domain))
    buf = io.StringIO()
    w = csv_writer(buf, lineterminator="\n")
    w.writerow(["replicate", "seed", "coordinate", "truth", "rank", "n_draws"])
    for rec in records:
        for name, t, r in zip(names, rec["truth"], rec["ranks"], strict=True):
            w.writerow([rec["replicate"], rec["seed"], name, f"{t:.6g}", r, rec["n_draws"]])
    write_atomic(out / "ranks.csv", buf.getvalue())
    write_atomic(out / "summary.json", json.dumps(summary, indent=2))
    plot_ranks(summary, out / "ranks.png")
    return summary


def summary_line(summary: dict[str, Any]) -> str:
    """The one-line report ``tpq calibrate`` prints."""
    cov = summary["coverage"]
    covered = ", ".join(f"{float(k):.0%} interval covers {v['covered']:.2f} ± {v['se']:.2f}"
                        for k, v in cov.items())
    return (f"{summary['domain']} {summary['selector']}, {summary['n_answers']} answers, "
            f"{summary['replicates']} replicates x {summary['coordinates']} coordinates, "
            f"{summary['n_draws']} draws: {covered}; rank histogram chi2 = "
            f"{summary['chi2']:.1f} ({summary['bins'] - 1} df, p = {summary['chi2_p']:.3g}); "
            f"posterior variance {summary['posterior_variance']:.2f} + variance of the means "
            f"{summary['variance_of_means']:.2f} of the prior's (calibrated: 1)")


def plot_ranks(summary: dict[str, Any], path: Path) -> None:
    """The pooled rank histogram with the uniform expectation and its 99 % binomial band
    (as Talts et al. plot it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import binom

    counts = np.array(summary["histogram"])
    M, bins = summary["n_draws"], summary["bins"]
    share = np.bincount(np.arange(M + 1) * bins // (M + 1), minlength=bins) / (M + 1)
    n = int(counts.sum())
    lo, hi = binom.ppf(0.005, n, share), binom.ppf(0.995, n, share)
    edges = np.arange(bins + 1)
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    ax.stairs(hi, edges, baseline=lo, fill=True, color="0.85", label="uniform, 99 % band")
    ax.stairs(n * share, edges, color="0.4", ls="--")
    ax.bar(edges[:-1] + 0.5, counts, width=0.8, color="tab:blue", alpha=0.8, label="ranks")
    cov = summary["coverage"]
    ax.set_title(f"{summary['domain'].replace('_', ' ')}, {summary['selector']}, "
                 f"{summary['n_answers']} answers: " + " / ".join(
                     f"{v['covered']:.2f}" for v in cov.values())
                 + " covered", fontsize=9)
    ax.set_xlabel(f"rank of the truth among {M} draws ({bins} bins)")
    ax.set_ylabel(f"coordinates ({summary['replicates']} replicates)")
    ax.set_xticks([])
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

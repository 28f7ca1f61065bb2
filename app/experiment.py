"""Headless experiments: the paper's Figure 1 for any domain and selectors.

A *task* is one run of one selector on one domain: ``n_queries`` queries answered by the
automated expert, the MAP policy evaluated at a grid of query counts. Run r uses seed
``seed + r`` with the step convention of :mod:`core.protocol`, so ``tpq run --seed S`` repeats
run 0 of ``tpq experiment --seed S`` answer for answer. All selectors of run r share that seed
(common random numbers: the same prior draws and expert noise streams).

Layout of the output folder::

    DIR/experiment.json        what was asked (a resumed run must ask the same)
    DIR/reference.json         target and uniform-random returns per domain
    DIR/runs/<domain>/<selector>-<run>.csv   one finished task each (written atomically)
    DIR/curves.csv             all finished tasks, sorted
    DIR/curves.png             mean ± standard error of the MAP return against queries
    DIR/summary.md             normalised score per selector at each query count, and its AUC
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, Self, TypeVar

import numpy as np

from app.domains import get_domain
from app.learner.compute import exit_with_parent
from app.spreadsheet import csv_dict_writer, csv_writer
from core.learner import AutomatedExpert, LearnerConfig
from core.protocol import automated_session, target_and_uniform_returns
from core.rollout import episode_returns
from core.seeding import session_rng
from core.selector_registry import selector_entry

__all__ = ["ExperimentSpec", "run_task", "run_experiment", "run_noise_sweep", "noise_dir",
           "eval_points", "task_path", "task_csv", "task_work", "missing_tasks", "CSV_HEADER",
           "SweepFailed", "in_processes"]

CSV_HEADER = ("domain", "selector", "run", "n_queries", "map_return", "normalized_score",
              "outcome_probability")
#: the columns of a task file without the last, ``outcome_probability`` (read as empty)
_OLD_COLUMNS = len(CSV_HEADER) - 1
#: one evaluation point of a run: (answers, mean return of the MAP policy, the posterior
#: probability that the person judges by outcomes, or None where the learner keeps only the
#: paper's model)
Point = tuple[int, float, float | None]
#: episodes for the target / uniform-random reference returns (Bicycle's are 30,000 steps)
REFERENCE_EPISODES = {"bicycle": 20}
DEFAULT_REFERENCE_EPISODES = 200

T = TypeVar("T")
R = TypeVar("R")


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
    domain = get_domain(domain_name)
    config = LearnerConfig.for_domain(domain, **spec.settings)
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


def reference_returns(domain_name: str, seed: int) -> dict[str, float]:
    """Mean returns of the target policy and of the uniform-random policy (θ = 0)."""
    n = REFERENCE_EPISODES.get(domain_name, DEFAULT_REFERENCE_EPISODES)
    r = target_and_uniform_returns(get_domain(domain_name), n, session_rng(seed, 0, "evaluate"))
    return {"target": float(r[0].mean()), "uniform": float(r[1].mean()), "episodes": n}


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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


def _point(stored: Sequence[Any]) -> Point:
    """A :data:`Point` from a sweep's stored ``[n, return]`` or ``[n, return, probability]``."""
    p = stored[2] if len(stored) > 2 else None
    return int(stored[0]), float(stored[1]), None if p is None else float(p)


def _task_worker(args: tuple) -> tuple[str, str, int, list[Point]]:
    domain, selector, run, spec = args
    return domain, selector, run, run_task(domain, selector, run, spec)


def in_processes(worker: Callable[[T], R], tasks: Sequence[T], jobs: int) -> Iterator[R]:
    """``worker(task)`` of every task, here (``jobs`` <= 1, in order) or in ``jobs`` spawned
    processes (as they finish) that end with this one, even when it is SIGKILLed. ``worker``
    must be a module-level function (it is pickled by name)."""
    if jobs <= 1:
        for task in tasks:
            yield worker(task)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        for fut in as_completed([pool.submit(worker, t) for t in tasks]):
            yield fut.result()


class RecordedSpec(Protocol):
    """What :func:`check_output_dir` records in a folder: an experiment's spec, a
    calibration's."""

    def to_dict(self) -> dict[str, Any]: ...

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self: ...


def check_output_dir(out: Path, spec: RecordedSpec, meta_name: str = "experiment.json") -> None:
    """Refuse an unwritable DIR, or one holding a different experiment, before any work.
    ``spec``: any dataclass with ``to_dict`` / ``from_dict`` (a calibration's too), recorded
    in ``DIR/meta_name``."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".tpq-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"output directory {str(out)!r} is not writable: {exc.strerror}") from None
    meta = out / meta_name
    if meta.exists():
        old = json.loads(meta.read_text())
        try:  # through the spec, so that a field missing from the folder's file has its default
            same = type(spec).from_dict(old) == spec
        except TypeError:
            same = False
        if not same:
            raise ValueError(
                f"{str(out)!r} holds a different experiment ({old}); use another --out to start anew"
            )
    else:
        _write_atomic(meta, json.dumps(spec.to_dict(), indent=2))


def run_experiment(out: Path, spec: ExperimentSpec, jobs: int = 1, progress: bool = True,
                   db: str | None = None, poll_s: float = 1.0) -> Path:
    """Run every missing task (resuming a half-done DIR), then write curves.csv and curves.png.

    With ``db`` (a PostgreSQL URL) the tasks are not run here: each becomes a job for the
    ``tpq worker --db`` processes (:mod:`app.jobs`), and this waits for their results, polling
    every ``poll_s`` seconds; ``jobs`` is then unused."""
    if db is not None:
        from app.jobs import conninfo

        conninfo(db)  # not PostgreSQL: refused before any work
    check_output_dir(out, spec)
    refs_path = out / "reference.json"
    refs = json.loads(refs_path.read_text()) if refs_path.exists() else {}
    for d in spec.domains:
        if d not in refs:
            refs[d] = reference_returns(d, spec.seed)
            _write_atomic(refs_path, json.dumps(refs, indent=2))
    todo = [(d, s, r, spec) for d, s, r in missing_tasks(out, spec)]
    from tqdm import tqdm

    total = len(spec.domains) * len(spec.selectors) * spec.runs
    bar = tqdm(total=total, initial=total - len(todo), unit="run", disable=not progress,
               desc="tpq experiment")

    def finish(domain: str, selector: str, run: int, curve: Sequence[Sequence[Any]]) -> None:
        path = task_path(out, domain, selector, run)
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, task_csv(domain, selector, run, curve, refs[domain]))
        bar.update(1)

    if db is not None:
        _gather_from_workers(db, spec, [(d, s, r) for d, s, r, _ in todo], finish, poll_s)
    else:
        for result in in_processes(_task_worker, todo, jobs):
            finish(*result)
    bar.close()
    curves = combine(out, spec)
    plot_curves(curves, out / "curves.png", refs)
    _write_atomic(out / "summary.md", summary_markdown(curves, refs))
    return out / "curves.csv"


def noise_dir(out: Path, noise: str) -> Path:
    """The experiment folder of one answer-noise preset in a noise sweep's folder ``out``."""
    return out / f"noise-{noise.replace(':', '-')}"


def run_noise_sweep(out: Path, spec: ExperimentSpec, noises: Sequence[str], **kwargs) -> Path:
    """:func:`run_experiment` once per answer-noise preset of ``noises``, each a resumable
    experiment of its own in :func:`noise_dir` with ``spec``'s seeds (every arm sees the same
    prior draws, start states and expert streams as far as its answers allow), then

    - ``DIR/curves.csv``: every arm's rows with a ``noise`` column after :data:`CSV_HEADER`;
    - ``DIR/curves-<domain>.png``: every selector at every noise level, one figure per domain;
    - ``DIR/summary.md``: the tables, a row per selector and noise level.

    ``kwargs`` go to :func:`run_experiment` (``jobs``, ``progress``, ``db``)."""
    check_output_dir(out, replace(spec, noise=",".join(noises)))
    rows: list[dict] = []
    refs: dict = {}
    for noise in noises:
        sub = noise_dir(out, noise)
        if refs and not (sub / "reference.json").exists():  # the same seed: the same references
            sub.mkdir(parents=True, exist_ok=True)
            _write_atomic(sub / "reference.json", json.dumps(refs, indent=2))
        run_experiment(sub, replace(spec, noise=noise), **kwargs)
        refs = json.loads((sub / "reference.json").read_text())
        with open(sub / "curves.csv", newline="") as f:
            rows += [{**row, "noise": noise} for row in csv.DictReader(f)]
    buf = io.StringIO()
    w = csv_dict_writer(buf, (*CSV_HEADER, "noise"), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    _write_atomic(out / "curves.csv", buf.getvalue())
    arms = [{**row, "selector": f"{row['selector']}, {row['noise']}"} for row in rows]
    for d in spec.domains:
        plot_curves([r for r in arms if r["domain"] == d], out / f"curves-{d}.png", refs)
    _write_atomic(out / "summary.md", summary_markdown(arms, refs))
    return out / "curves.csv"


class SweepFailed(RuntimeError):
    """A run of a sweep fanned out to workers ended without success."""


def _gather_from_workers(db_url: str, spec: ExperimentSpec, todo: list[tuple[str, str, int]],
                         finish, poll_s: float) -> None:
    """Queue a job per missing run (unless one waits or runs already: a resumed or parallel
    driver), then write each run's file as its row appears in ``sweep_runs``. A run whose job
    failed on its worker is an error naming it; a worker that died is another worker's job."""
    import time

    from sqlalchemy.orm import Session

    from app import jobs as job_queue
    from db import crud
    from db.engine import make_engine, read_only

    job_queue.prepare_database(db_url)
    sweep = job_queue.sweep_id(spec.to_dict())
    engine = make_engine(db_url)
    app = job_queue.job_app(db_url)
    waiting = set(todo)
    try:
        with app.open():
            with Session(read_only(engine)) as session:
                done = crud.sweep_runs(session, sweep)
            job_queue.defer_runs(app, sweep, spec.to_dict(), sorted(waiting), done)
            while True:
                for key in sorted(waiting & set(done)):
                    finish(*key, [_point(p) for p in done[key]])
                    waiting.discard(key)
                if not waiting:
                    break
                failed = job_queue.failed_runs(app, sweep, sorted(waiting))
                if failed:
                    d, s, r = failed[0]
                    raise SweepFailed(
                        f"run {r} of {s} on {d} failed on its worker (sweep {sweep}; the "
                        f"worker's log has the traceback); {len(failed)} run(s) failed")
                time.sleep(poll_s)
                with Session(read_only(engine)) as session:
                    done = crud.sweep_runs(session, sweep)
    finally:
        engine.dispose()


def combine(out: Path, spec: ExperimentSpec) -> list[dict]:
    """Concatenate the task files in a fixed order into DIR/curves.csv; return the rows."""
    rows: list[dict] = []
    for d in spec.domains:
        for s in spec.selectors:
            for r in range(spec.runs):
                path = task_path(out, d, s, r)
                if path.exists():  # a file without the probability column gets it empty
                    rows.extend(dict(zip(CSV_HEADER, line + [""] * (len(line) == _OLD_COLUMNS),
                                         strict=True))
                                for line in csv.reader(path.read_text().splitlines()))
    buf = io.StringIO()
    w = csv_dict_writer(buf, CSV_HEADER, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    _write_atomic(out / "curves.csv", buf.getvalue())
    return rows


def summarise(rows: Sequence[dict], key: str = "map_return") -> dict:
    """{(domain, selector): (n_queries (k,), mean (k,), standard error (k,), runs)}"""
    groups: dict[tuple[str, str], dict[int, list[float]]] = {}
    for row in rows:
        g = groups.setdefault((row["domain"], row["selector"]), {})
        g.setdefault(int(row["n_queries"]), []).append(float(row[key]))
    out = {}
    for k, g in groups.items():
        ns = np.array(sorted(g))
        vals = [np.array(g[n]) for n in ns]
        mean = np.array([v.mean() for v in vals])
        se = np.array([v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0 for v in vals])
        out[k] = (ns, mean, se, min(len(v) for v in vals))
    return out


def area_under_curve(ns: np.ndarray, values: np.ndarray) -> float:
    """Trapezoid area of ``values`` over ``ns``, divided by the span: the curve's mean height."""
    if len(ns) < 2:
        return float(values[0])
    area = float(np.sum(np.diff(ns) * (values[1:] + values[:-1]) / 2.0))
    return area / float(ns[-1] - ns[0])


def summary_markdown(rows: Sequence[dict], refs: dict) -> str:
    """Markdown tables: normalised score (mean ± s.e.) per domain and selector at every
    evaluated query count, and the area under the normalised-score curve."""
    stats = summarise(rows, "normalized_score")
    lines: list[str] = []
    for d in sorted({d for d, _ in stats}):
        sel = [(s, stats[(d, s)]) for dd, s in sorted(stats) if dd == d]
        ns = sel[0][1][0]
        ref = refs.get(d, {})
        lines += [f"### {d}", "",
                  f"target return {ref.get('target', float('nan')):.2f}, uniform-random return "
                  f"{ref.get('uniform', float('nan')):.2f} ({ref.get('episodes', '?')} episodes)", "",
                  "| selector | runs | " + " | ".join(f"{n} q" for n in ns) + " | AUC |",
                  "|---|---|" + "---|" * (len(ns) + 1)]
        for s, (nq, mean, se, runs) in sel:
            cells = [f"{m:.2f} ± {e:.2f}" for m, e in zip(mean, se, strict=True)]
            lines.append(f"| {s} | {runs} | " + " | ".join(cells) + f" | {area_under_curve(nq, mean):.3f} |")
        lines.append("")
        judged = [r for r in rows if r["domain"] == d and r.get("outcome_probability")]
        if judged:
            lines += judge_markdown(judged)
    return "\n".join(lines)


def judge_markdown(rows: Sequence[dict]) -> list[str]:
    """A table of the posterior probability that the person judges by outcomes: its mean over
    the runs and the share of runs above 0.9 and below 0.1, per selector and query count."""
    groups: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        groups.setdefault(row["selector"], {}).setdefault(int(row["n_queries"]), []).append(
            float(row["outcome_probability"]))
    ns = sorted({n for g in groups.values() for n in g})
    lines = ["P(judges by outcomes): mean (runs ≥ 0.9 / runs ≤ 0.1)", "",
             "| selector | " + " | ".join(f"{n} q" for n in ns) + " |",
             "|---|" + "---|" * len(ns)]
    for sel, g in sorted(groups.items()):
        cells = []
        for n in ns:
            v = np.array(g.get(n, []))
            cells.append(f"{v.mean():.2f} ({int((v >= 0.9).sum())}/{int((v <= 0.1).sum())})"
                         if len(v) else "")
        lines.append(f"| {sel} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def plot_curves(rows: Sequence[dict], path: Path, refs: dict) -> None:
    """The paper's Figure 1 layout: one panel per domain, one line per selector."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = summarise(rows)
    domains = sorted({d for d, _ in stats}, key=lambda d: list(refs).index(d) if d in refs else 0)
    if not domains:
        return
    fig, axes = plt.subplots(1, len(domains), figsize=(4.5 * len(domains), 3.6), squeeze=False)
    for ax, d in zip(axes[0], domains, strict=True):
        for (dd, sel), (ns, mean, se, runs) in sorted(stats.items()):
            if dd != d:
                continue
            line, = ax.plot(ns, mean, label=f"{sel} ({runs} runs)")
            ax.fill_between(ns, mean - se, mean + se, color=line.get_color(), alpha=0.2)
        if d in refs:
            ax.axhline(refs[d]["target"], color="k", ls="--", lw=0.8, label="target")
            ax.axhline(refs[d]["uniform"], color="gray", ls=":", lw=0.8, label="uniform random")
        ax.set_title(d.replace("_", " "))
        ax.set_xlabel("queries")
        ax.set_ylabel("return of the MAP policy")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

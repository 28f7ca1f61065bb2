"""Experiments: the paper's Figure 1 for any domain and selectors, resumable, here or on
``tpq worker`` processes.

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
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from app.experiments.folders import check_output_dir, in_processes, write_atomic
from app.experiments.references import reference_returns
from app.experiments.report import combine, plot_curves, summary_markdown
from app.experiments.spreadsheet import csv_dict_writer
from app.experiments.tasks import (
    CSV_HEADER,
    ExperimentSpec,
    Point,
    missing_tasks,
    run_task,
    stored_point,
    task_csv,
    task_path,
)

__all__ = ["run_experiment", "run_noise_sweep", "noise_dir", "SweepFailed"]


def _task_worker(args: tuple) -> tuple[str, str, int, list[Point]]:
    domain, selector, run, spec = args
    return domain, selector, run, run_task(domain, selector, run, spec)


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
            write_atomic(refs_path, json.dumps(refs, indent=2))
    todo = [(d, s, r, spec) for d, s, r in missing_tasks(out, spec)]
    from tqdm import tqdm

    total = len(spec.domains) * len(spec.selectors) * spec.runs
    bar = tqdm(total=total, initial=total - len(todo), unit="run", disable=not progress,
               desc="tpq experiment")

    def finish(domain: str, selector: str, run: int, curve: Sequence[Sequence[Any]]) -> None:
        path = task_path(out, domain, selector, run)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, task_csv(domain, selector, run, curve, refs[domain]))
        bar.update(1)

    if db is not None:
        _gather_from_workers(db, spec, [(d, s, r) for d, s, r, _ in todo], finish, poll_s)
    else:
        for result in in_processes(_task_worker, todo, jobs):
            finish(*result)
    bar.close()
    curves = combine(out, spec)
    plot_curves(curves, out / "curves.png", refs)
    write_atomic(out / "summary.md", summary_markdown(curves, refs))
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
            write_atomic(sub / "reference.json", json.dumps(refs, indent=2))
        run_experiment(sub, replace(spec, noise=noise), **kwargs)
        refs = json.loads((sub / "reference.json").read_text())
        with open(sub / "curves.csv", newline="") as f:
            rows += [{**row, "noise": noise} for row in csv.DictReader(f)]
    buf = io.StringIO()
    w = csv_dict_writer(buf, (*CSV_HEADER, "noise"), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic(out / "curves.csv", buf.getvalue())
    arms = [{**row, "selector": f"{row['selector']}, {row['noise']}"} for row in rows]
    for d in spec.domains:
        plot_curves([r for r in arms if r["domain"] == d], out / f"curves-{d}.png", refs)
    write_atomic(out / "summary.md", summary_markdown(arms, refs))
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
                    finish(*key, [stored_point(p) for p in done[key]])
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

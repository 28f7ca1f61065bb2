"""Work fanned out to ``tpq worker`` processes on any machine, as durable jobs in PostgreSQL.

The engine is procrastinate (https://procrastinate.readthedocs.io), a job queue that lives in
PostgreSQL itself: the database tpq already needs for several machines is also the queue, so a
deployment has no broker to run, and a job is a row that survives any process. ``docs/deploy.md``
says why it was chosen over Celery, Dramatiq, Ray and Dask, and what it guarantees.

Here: the queue (:func:`job_app`, :func:`prepare_database`), the recovery of jobs whose worker
fell silent, and the runs of an experiment sweep (``tpq experiment --db URL``), one job per
(domain, selector, run), queue ``experiments``; the learner's jobs are
:mod:`app.learner.job_tasks`'s, and the worker process is :mod:`app.worker`. A sweep job's result is a row of ``sweep_runs`` written
by the worker (procrastinate stores no results); writing it twice is harmless, so a job redone
after its worker died cannot duplicate a run.

Crashes: a worker's heartbeat is refreshed every ``stalled_after / 3`` seconds (by procrastinate,
and by a thread of the running job, so that a stop, which ends procrastinate's heartbeat first,
does not make the job look abandoned); every worker also looks, every ``stalled_after / 2``
seconds, for jobs held by workers whose heartbeat is older than ``stalled_after`` (SIGKILLed,
lost machine) and puts them back in the queue (``JobManager.get_stalled_jobs`` /
``retry_job``, procrastinate's own recovery API), so another worker redoes them; a job that
has taken down :data:`MAX_ATTEMPTS` workers is failed instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import procrastinate
import procrastinate.exceptions
import procrastinate.jobs
import procrastinate.worker
from procrastinate.exceptions import AlreadyEnqueued, UniqueViolation
from sqlalchemy import Engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.experiments.tasks import ExperimentSpec, run_task
from app.queues import EXPERIMENTS_QUEUE, STALLED_AFTER_S
from db import crud
from db.engine import make_engine
from db.migrate import advisory_lock, upgrade

__all__ = [
    "EXPERIMENTS_QUEUE",
    "EXPERIMENT_RUN_TASK",
    "STALLED_AFTER_S",
    "MAX_ATTEMPTS",
    "conninfo",
    "job_app",
    "prepare_database",
    "sweep_id",
    "run_key",
    "defer_runs",
    "failed_runs",
    "worker_name",
    "job_heartbeat",
    "redo_stalled_jobs",
]

log = logging.getLogger("tpq.jobs")

#: a job is tried on at most this many workers that die under it, then failed
MAX_ATTEMPTS = 3
_UNSUCCESSFUL = ("failed", "aborted", "cancelled")
#: the name of the task of one experiment run in procrastinate's jobs table
EXPERIMENT_RUN_TASK = "tpq.experiment_run"
_SCHEMA_LOCK = 0x7470_7173  # "tpqs": serialises procrastinate's schema's creation


def conninfo(db_url: str) -> str:
    """The libpq connection string of a SQLAlchemy PostgreSQL URL
    (``postgresql+psycopg://user@host/db`` -> ``postgresql://user@host/db``)."""
    url = make_url(db_url)
    if url.get_backend_name() != "postgresql":
        raise ValueError(f"workers need a PostgreSQL database (postgresql+psycopg://...), "
                         f"got {url.render_as_string(hide_password=True)!r}")
    return url.set(drivername="postgresql").render_as_string(hide_password=False)


def job_app(db_url: str, register: Iterable[Callable[[procrastinate.App], None]] = ()
            ) -> procrastinate.App:
    """A procrastinate app on the database at ``db_url`` (not yet opened) with the experiment
    sweeps' task and whatever ``register`` adds (a worker of the learner's queue:
    :func:`app.learner.job_tasks.register_tasks`). Deferring needs no task registered: a job
    is deferred by its task's name."""
    app = procrastinate.App(connector=procrastinate.PsycopgConnector(conninfo=conninfo(db_url)))
    app.task(name=EXPERIMENT_RUN_TASK, queue=EXPERIMENTS_QUEUE, pass_context=True)(experiment_run)
    for add in register:
        add(app)
    return app


def prepare_database(db_url: str) -> None:
    """Bring tpq's tables to the newest migration (:func:`db.migrate.upgrade`, which locks)
    and create procrastinate's schema once, under an advisory lock of its own: workers and
    drivers starting together would otherwise race to create the same tables."""
    engine = make_engine(db_url)
    try:
        upgrade(engine)
        with advisory_lock(engine, _SCHEMA_LOCK):
            with engine.connect() as conn:
                exists = conn.scalar(text("SELECT to_regclass('procrastinate_jobs')"))
            if exists is None:
                app = job_app(db_url)
                with app.open():
                    app.schema_manager.apply_schema()
    finally:
        engine.dispose()


def sweep_id(spec: dict) -> str:
    """The name of a sweep: a digest of its ``experiment.json`` (``ExperimentSpec.to_dict()``),
    so the same experiment asked again finds its finished runs."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:32]


def run_key(sweep: str, domain: str, selector: str, run: int) -> str:
    """The job's lock and queueing lock: one job per run may wait, and one may run."""
    return f"sweep:{sweep}:{domain}:{selector}:{run}"


def experiment_run(context: procrastinate.JobContext, sweep: str, spec: dict, domain: str,
                   selector: str, run: int) -> None:
    """The task of one run of an experiment sweep (:data:`EXPERIMENT_RUN_TASK`); its curve
    goes to ``sweep_runs``. A run already recorded (a job redone after its worker wrote the
    row, or queued twice by two drivers) is not computed again."""
    engine = make_engine(context.additional_context["db_url"])
    try:
        with Session(engine) as db:
            added = not crud.sweep_run_recorded(db, sweep, domain, selector, run)
        if added:
            t0 = time.perf_counter()
            with job_heartbeat(engine, context.job.worker_id,
                            context.additional_context["heartbeat_s"]):
                curve = run_task(domain, selector, run, ExperimentSpec.from_dict(spec))
            try:
                with Session(engine) as db, db.begin():
                    added = crud.add_sweep_run(db, sweep, domain, selector, run,
                                               [list(point) for point in curve], worker_name(),
                                               time.perf_counter() - t0)
            except IntegrityError:  # another worker recorded the same run a moment ago
                added = False
    finally:
        engine.dispose()
    log.info("%s %s run %d of sweep %s: %s", domain, selector, run, sweep,
             "recorded" if added else "already recorded")


@contextmanager
def job_heartbeat(engine: Engine, worker_id: int | None, every_s: float) -> Iterator[None]:
    """Keep the worker's heartbeat fresh from a thread while a job computes. procrastinate's
    own heartbeat is a task of the worker's event loop, which a stop cancels before it waits
    for the running job; without this, other workers would take a job that is still running
    for stalled and run it a second time."""
    if worker_id is None:
        yield
        return
    done = threading.Event()

    def beat() -> None:
        while not done.wait(every_s):
            try:
                with engine.begin() as conn:
                    conn.execute(text("SELECT procrastinate_update_heartbeat_v1(:w)"),
                                 {"w": worker_id})
            except Exception:  # the next beat tries again; a long outage makes the job stall
                log.exception("heartbeat of worker %s failed", worker_id)

    thread = threading.Thread(target=beat, name="tpq-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def defer_runs(app: procrastinate.App, sweep: str, spec: dict,
               runs: Iterable[tuple[str, str, int]],
               recorded: Iterable[tuple[str, str, int]] = ()) -> list[tuple[str, str, int]]:
    """Queue a job for each run ``(domain, selector, run)`` that is neither ``recorded`` (in
    ``sweep_runs``) nor has a job waiting or running; returns the runs queued now. ``app``
    must be open (``app.open()``)."""
    task = app.tasks[EXPERIMENT_RUN_TASK]
    done = set(recorded)
    queued = []
    for domain, selector, run in runs:
        if (domain, selector, run) in done:
            continue
        key = run_key(sweep, domain, selector, run)
        if any(j.status in ("todo", "doing") for j in app.job_manager.list_jobs(lock=key)):
            continue
        try:
            task.configure(lock=key, queueing_lock=key).defer(
                sweep=sweep, spec=spec, domain=domain, selector=selector, run=run)
        except AlreadyEnqueued:  # another driver of the same sweep queued it meanwhile
            continue
        queued.append((domain, selector, run))
    return queued


def failed_runs(app: procrastinate.App, sweep: str,
                runs: Iterable[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    """The runs whose newest job ended without success (the task raised on its worker, the
    run killed :data:`MAX_ATTEMPTS` workers, or someone cancelled it)."""
    ended = {j.lock for status in _UNSUCCESSFUL
             for j in app.job_manager.list_jobs(task=EXPERIMENT_RUN_TASK, status=status)}
    out = []
    for domain, selector, run in runs:
        key = run_key(sweep, domain, selector, run)
        if key in ended:
            newest = max(app.job_manager.list_jobs(lock=key), key=lambda j: j.id or 0)
            if newest.status in _UNSUCCESSFUL:  # not queued again since (a resumed sweep)
                out.append((domain, selector, run))
    return out


def worker_name() -> str:
    """This process, as the sweeps' rows and the workers' table name it."""
    return f"{socket.gethostname()}:{os.getpid()}"


async def redo_stalled_jobs(app: procrastinate.App, stalled_after: float) -> None:
    """Put the jobs of workers silent for ``stalled_after`` seconds back in the queue; a job
    whose run has taken down :data:`MAX_ATTEMPTS` workers is failed instead (an
    out-of-memory run would otherwise kill every worker in turn), and one whose twin (the same
    queueing lock) already waits is ended, as the twin does its work."""
    try:
        stalled = await app.job_manager.get_stalled_jobs(seconds_since_heartbeat=stalled_after)
    except Exception:  # a lost connection: try again next round
        log.exception("looking for stalled jobs failed")
        return
    for job in stalled:
        assert job.id is not None  # a job read from the database
        try:
            now = list(await app.job_manager.list_jobs_async(id=job.id))
            # another worker's round may have requeued it and a third taken it since
            if not now or now[0].status != "doing" or now[0].worker_id != job.worker_id:
                continue
            if job.attempts + 1 >= MAX_ATTEMPTS:
                log.error("job %s (%s) was held by %d workers that all went silent; failed",
                          job.id, job.task_name, job.attempts + 1)
                await app.job_manager.finish_job_by_id_async(
                    job.id, status=procrastinate.jobs.Status.FAILED, delete_job=False)
                continue
            try:
                await app.job_manager.retry_job(job)
                log.warning("job %s (%s) was held by a silent worker; queued again",
                            job.id, job.task_name)
            except UniqueViolation:
                # the twin was queued after the worker fell silent; left "doing", this job
                # would hold its lock for ever and keep the twin from running
                await app.job_manager.finish_job_by_id_async(
                    job.id, status=procrastinate.jobs.Status.ABORTED, delete_job=False)
                log.warning("job %s (%s) was held by a silent worker; its twin (%s) waits "
                            "already and redoes it", job.id, job.task_name, job.queueing_lock)
        except Exception:
            log.exception("requeueing job %s failed", job.id)

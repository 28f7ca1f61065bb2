"""Work fanned out to ``tpq worker`` processes on any machine, as durable jobs in PostgreSQL.

The engine is procrastinate (https://procrastinate.readthedocs.io), a job queue that lives in
PostgreSQL itself: the database tpq already needs for several machines is also the queue, so a
deployment has no broker to run, and a job is a row that survives any process. ``docs/deploy.md``
says why it was chosen over Celery, Dramatiq, Ray and Dask, and what it guarantees.

What runs here today: the runs of an experiment sweep (``tpq experiment --db URL``), one job per
(domain, selector, run), queue ``experiments``. A job's result is a row of ``sweep_runs`` written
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

import asyncio
import contextlib
import hashlib
import json
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import procrastinate
import procrastinate.exceptions
import procrastinate.jobs
import procrastinate.worker
import psycopg
from procrastinate.exceptions import AlreadyEnqueued, UniqueViolation
from sqlalchemy import Engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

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
    "run_worker",
    "WorkerCannotGoOn",
    "permanent_reason",
    "job_heartbeat",
    "redo_stalled_jobs",
]

log = logging.getLogger("tpq.jobs")

#: seconds between a worker's looks for jobs besides the wake-up on each defer (NOTIFY): how late
#: a job deferred to run later (a provisional query) may start
FETCH_POLL_S = 0.25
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
    from app.experiments.tasks import ExperimentSpec, run_task  # the worker's import, not the app's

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
                                               [list(point) for point in curve], _worker_name(),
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


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


async def _redo_stalled(app: procrastinate.App, stalled_after: float) -> None:
    """Every ``stalled_after / 2`` seconds, :func:`redo_stalled_jobs`."""
    while True:
        await asyncio.sleep(stalled_after / 2)
        await redo_stalled_jobs(app, stalled_after)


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


#: seconds before the first attempt to reach the database again after losing it; doubled after
#: every failed attempt up to :data:`RECONNECT_MAX_S`
RECONNECT_FIRST_S = 0.5
RECONNECT_MAX_S = 30.0
#: what PostgreSQL says when a connection is refused for a reason that waiting does not mend
#: (a wrong database, role or password, or no permission): the worker exits non-zero
_PERMANENT = ("does not exist", "password authentication failed", "no pg_hba.conf entry",
              "permission denied", "authentication failed")


class WorkerCannotGoOn(RuntimeError):
    """The worker cannot do its work for a reason waiting does not mend (a wrong database,
    role or password), or could not reach its database for ``--give-up-after`` seconds:
    ``tpq worker`` reports it in one line and exits with status 1."""


def permanent_reason(exc: BaseException) -> str | None:
    """What makes ``exc`` (or an exception it was raised from) a refusal that waiting does not
    mend, or ``None`` for a fault that may pass (a restart, a dropped connection, a full disk)."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        text = str(cur)
        if isinstance(cur, psycopg.OperationalError) and any(p in text for p in _PERMANENT):
            return text.strip().splitlines()[-1].strip()
        cur = cur.__cause__ or cur.__context__
    return None


class _Worker(procrastinate.worker.Worker):
    """procrastinate's worker, but a job whose end cannot be recorded stops it (so that
    :func:`run_worker` starts a new one) instead of leaving the job ``doing`` under a worker
    that goes on beating: such a job holds its lock (a session's steps) for ever. Unregistered
    or silent, the old worker's job is redone elsewhere (:func:`redo_stalled_jobs`); every
    write of a tpq job is idempotent. A job that another worker took over while this one was
    stopped (SIGSTOP) is not found when it ends; that is logged, and the worker goes on."""

    async def _persist_job_status(self, job, status, retry_decision, context, job_result):
        try:
            await super()._persist_job_status(job, status, retry_decision, context, job_result)
        except procrastinate.exceptions.ConnectorException as exc:
            if "Job was not found" in str(exc.__cause__ or exc):
                log.warning("job %s (%s) ended here after another worker took it over (this "
                            "worker was silent for too long); the other worker's result stands",
                            job.id, job.task_name)
                return
            log.warning("the end of job %s (%s) could not be recorded (%s); restarting the "
                        "worker so that the job is redone", job.id, job.task_name,
                        exc.__cause__ or exc)
            self.stop()


def run_worker(db_url: str, queues: list[str], stalled_after: float = STALLED_AFTER_S,
               speculate: bool = True, give_up_after: float | None = None,
               register: Iterable[Callable[[procrastinate.App], None]] = ()) -> None:
    """Run one worker until SIGINT/SIGTERM (which let the running job finish): one job at a
    time, as tpq's jobs are CPU-bound; start one worker per core. ``stalled_after`` > 0 (the
    command checks it, naming its flag). ``speculate``: this worker queues the speculations
    of a person's next answer (``app.learner.jobs``) when it poses a query. ``register``: adds
    tasks besides the experiment sweeps' (:func:`job_app`).

    A lost database (a restart, a dropped connection) does not end it: procrastinate's worker
    stops when its connection fails, and this starts a new one once the database answers
    again, waiting :data:`RECONNECT_FIRST_S` doubling to :data:`RECONNECT_MAX_S` between tries.
    Raises :class:`WorkerCannotGoOn` for a refusal waiting does not mend (:func:`permanent_reason`)
    or after ``give_up_after`` seconds without the database (``None``: never give up)."""
    engine = make_engine(db_url)
    stop = threading.Event()
    before = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT,
                                                                         signal.SIGTERM)}
    try:
        _reach_database(lambda: prepare_database(db_url), stop, give_up_after)
        if not stop.is_set():
            asyncio.run(_supervise(db_url, engine, queues, stalled_after, speculate, stop,
                                   give_up_after, tuple(register)))
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
        engine.dispose()


def _reach_database(attempt: Callable[[], None], stop: threading.Event,
                    give_up_after: float | None) -> None:
    """Call ``attempt`` until it does not raise a passing fault (backing off between tries)."""
    wait, since = RECONNECT_FIRST_S, time.monotonic()
    while not stop.is_set():
        try:
            attempt()
            return
        except Exception as exc:
            _give_up_or_wait(exc, since, give_up_after)
            log.warning("cannot reach the database (%s); trying again in %.1f s",
                        _first_line(exc), wait)
            stop.wait(wait)
            wait = min(RECONNECT_MAX_S, 2 * wait)


def _give_up_or_wait(exc: BaseException, since: float, give_up_after: float | None) -> None:
    if (reason := permanent_reason(exc)) is not None:
        raise WorkerCannotGoOn(f"the database refuses this worker: {reason}") from exc
    if give_up_after is not None and time.monotonic() - since > give_up_after:
        raise WorkerCannotGoOn(f"the database could not be reached for {give_up_after:g} s: "
                               f"{_first_line(exc)}") from exc


def _first_line(exc: BaseException) -> str:
    cause = exc.__cause__ or exc
    lines = str(cause).strip().splitlines()
    return lines[0] if lines else type(cause).__name__


async def _supervise(db_url: str, engine: Engine, queues: list[str], stalled_after: float,
                     speculate: bool, stop: threading.Event, give_up_after: float | None,
                     register: tuple[Callable[[procrastinate.App], None], ...]) -> None:
    """Run procrastinate workers one after the other until a signal asks to stop."""
    loop = asyncio.get_running_loop()
    stopping = asyncio.Event()

    def on_signal() -> None:
        log.info("stop requested: the running job finishes first (again to stop at once)")
        stop.set()
        stopping.set()
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal ends the process
            loop.remove_signal_handler(sig)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal)
    if stop.is_set():  # a signal came while the loop was starting
        stopping.set()
    wait, since = RECONNECT_FIRST_S, None
    while not stopping.is_set():
        started = time.monotonic()
        try:
            await _one_worker(db_url, engine, queues, stalled_after, speculate, stopping,
                              register)
            if stopping.is_set():
                return
            raise ConnectionError("the worker stopped by itself (its database connection was "
                                  "lost)")
        except Exception as exc:
            if time.monotonic() - started > RECONNECT_MAX_S:  # it had been working: a new fault
                wait, since = RECONNECT_FIRST_S, None
            since = time.monotonic() if since is None else since
            _give_up_or_wait(exc, since, give_up_after)
            log.warning("the worker lost its database (%s); a new one in %.1f s",
                        _first_line(exc), wait)
        try:
            await asyncio.wait_for(stopping.wait(), wait)
        except TimeoutError:
            pass
        wait = min(RECONNECT_MAX_S, 2 * wait)


async def _one_worker(db_url: str, engine: Engine, queues: list[str], stalled_after: float,
                      speculate: bool, stopping: asyncio.Event,
                      register: tuple[Callable[[procrastinate.App], None], ...]) -> None:
    """One procrastinate worker on a new connection pool, until it stops by itself (a lost
    connection) or ``stopping`` is set (it then lets its running job finish)."""
    app = job_app(db_url, register)  # a new app each time: a pool that failed to open is not reused
    try:
        await app.open_async()
        worker = _Worker(
            app=app, queues=queues, name=_worker_name(), concurrency=1,
            additional_context={"db_url": db_url, "engine": engine,
                                "heartbeat_s": stalled_after / 3, "speculate": speculate},
            fetch_job_polling_interval=FETCH_POLL_S, update_heartbeat_interval=stalled_after / 3,
            stalled_worker_timeout=stalled_after, install_signal_handlers=False)
        redo = asyncio.create_task(_redo_stalled(app, stalled_after))
        run = asyncio.create_task(worker.run())
        stop_wait = asyncio.create_task(stopping.wait())
        try:
            await asyncio.wait({run, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
            if not run.done():
                worker.stop()
            await run
        finally:
            stop_wait.cancel()
            redo.cancel()
    finally:
        with contextlib.suppress(Exception):
            await app.close_async()

"""``tpq worker``: one process that takes jobs from the queues in PostgreSQL (:mod:`app.jobs`)
and runs them one at a time, riding out a lost database and redoing the jobs of workers that
fell silent.

Crashes: a worker's heartbeat is refreshed every ``stalled_after / 3`` seconds (by procrastinate,
and by a thread of the running job, :func:`app.jobs.job_heartbeat`); every worker also looks,
every ``stalled_after / 2`` seconds, for jobs held by workers whose heartbeat is older than
``stalled_after`` (SIGKILLed, lost machine) and puts them back in the queue
(:func:`app.jobs.redo_stalled_jobs`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable

import procrastinate
import procrastinate.worker
import psycopg
from sqlalchemy import Engine

from app.jobs import job_app, prepare_database, redo_stalled_jobs, worker_name
from app.queues import STALLED_AFTER_S
from db.engine import make_engine

__all__ = ["run_worker", "WorkerCannotGoOn", "permanent_reason", "FETCH_POLL_S"]

log = logging.getLogger("tpq.jobs")

#: seconds between a worker's looks for jobs besides the wake-up on each defer (NOTIFY): how late
#: a job deferred to run later may start
FETCH_POLL_S = 0.25


async def _redo_stalled(app: procrastinate.App, stalled_after: float) -> None:
    """Every ``stalled_after / 2`` seconds, :func:`redo_stalled_jobs`."""
    while True:
        await asyncio.sleep(stalled_after / 2)
        await redo_stalled_jobs(app, stalled_after)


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
            app=app, queues=queues, name=worker_name(), concurrency=1,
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

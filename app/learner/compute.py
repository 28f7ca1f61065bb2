"""The learner's work as picklable module-level calls, run in the learner thread or in worker
processes (``Settings.compute_workers``), and :class:`Compute`, which shares those processes
fairly between sessions.

In worker processes the numerical work never competes with the web server's threads for the
interpreter lock, and the two speculative branches (answers A and B) run side by side. Domains
travel by name and are built once per process. Every function is pure: the same arguments give
bit-identical results in any process.

Sharing: jobs wait in :class:`Compute`, not in the process pool, and a worker that frees up takes
the waiting job of the most urgent class (a person waiting before a speculation before an
automated session), and within it the one first in start-time fair queuing over sessions
(:class:`FairShare`). A session that asks for heavy work waits in proportion to the worker time
it used, and a fresh session's first query overtakes every busy one; no job waits behind more
than one running job per worker.

Worker processes ignore SIGINT and SIGTERM (Ctrl+C or a stop signal sent to the whole process
group is the server's to handle: it stops them in order, so a stop never looks like a failed
computation), and exit by themselves within ``ORPHAN_POLL_S`` once their parent is gone (a
SIGKILLed server leaves no learner processes behind).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import cache, partial
from typing import Any, TypeVar

import numpy as np

from app.domains import has_target, session_domain
from app.experiments.references import reference_returns
from app.learner.decide import PRIORITY_ORDER, WORKER_DIED, Priority
from app.learner.store import SessionSpec
from core.domains import Domain
from core.learner import AutomatedExpert, LearnerConfig, Posterior, Query
from core.protocol import evaluate_map, expert_choice, learning_step, provisional_query

__all__ = ["Compute", "FairShare", "WorkerLost", "step", "provisional", "answer", "evaluate",
           "references", "exit_with_parent", "PRIORITIES"]

T = TypeVar("T")


@cache
def _domain(name: str, segment_length: int) -> Domain:
    """The session's domain (:func:`app.domains.session_domain`), one per process: a pymunk
    domain keeps its pool of spaces from step to step."""
    return session_domain(name, LearnerConfig(segment_length=segment_length))


def step(
    domain: str, config: LearnerConfig, selector: str, seed: int, queries: Sequence[Query],
    choices: Sequence[str], previous: Posterior | None, max_queries: int,
) -> tuple[Posterior, Query | None]:
    """:func:`core.protocol.learning_step` for the domain called ``domain``."""
    return learning_step(_domain(domain, config.segment_length), config, selector, seed, queries,
                         choices, previous, max_queries)


def session_step(
    spec: SessionSpec, queries: Sequence[Query], choices: Sequence[str],
    previous: Posterior | None,
) -> tuple[Posterior, Query | None]:
    """:func:`step` for the session ``spec`` describes (its domain, learner, selector, seed
    and length): posterior n and query n after ``len(choices)`` answers."""
    return step(spec.domain, spec.config, spec.selector, spec.seed, queries, choices, previous,
                spec.max_queries)


def provisional(
    domain: str, config: LearnerConfig, selector: str, seed: int, base: Posterior,
    queries: Sequence[Query], choices: Sequence[str], known: Sequence[np.ndarray] = (),
) -> tuple[Posterior, Query, list[np.ndarray]]:
    """:func:`core.protocol.provisional_query` for the domain called ``domain``."""
    return provisional_query(_domain(domain, config.segment_length), config, selector, seed, base,
                             queries, choices, known)


def answer(domain: str, config: LearnerConfig, noise: str, query: Query, seed: int, index: int) -> str:
    """The automated expert's answer to query ``index``."""
    expert = AutomatedExpert(_domain(domain, config.segment_length), config, noise)
    return expert_choice(expert, query, seed, index)


def evaluate(domain: str, config: LearnerConfig, posterior: Posterior, seed: int, n: int) -> np.ndarray:
    """Returns of the MAP policy after ``n`` answers, ``(config.eval_episodes,)``."""
    return evaluate_map(_domain(domain, config.segment_length), config, posterior, seed, n)


#: niceness added to worker processes: their resamples are throughput work, while the server
#: process answers requests and poses provisional queries, which a person waits for
WORKER_NICENESS = 10
#: seconds between a worker's checks that its parent still lives
ORPHAN_POLL_S = 0.5
#: rank of each job class (:data:`app.learner.decide.PRIORITY_ORDER`; lower runs first)
PRIORITIES = {name: rank for rank, name in enumerate(PRIORITY_ORDER)}


def references(domain: str) -> dict[str, float] | None:
    """Mean returns of the domain's target policy and of uniform random (``tpq experiment``'s
    ``reference.json`` for seed 0): ``{"target", "uniform", "episodes"}``; ``None`` for a domain
    without a target."""
    return reference_returns(domain, 0) if has_target(domain) else None


def exit_with_parent(parent: int, poll_s: float = ORPHAN_POLL_S) -> None:
    """In a worker process: a daemon thread that ends the process once its ``parent`` (the pid
    the parent passed, ``os.getpid()`` there) is gone.

    A SIGKILLed parent runs no clean-up, and an idle worker would wait on its task queue for
    ever with PPID 1; polling ``getppid`` is portable and needs no cooperation from the parent.
    The pid comes from the parent, not from ``getppid`` here: a parent killed while the worker
    was still starting (a spawned interpreter takes a second to import its modules) had left
    PPID 1 to be taken for the parent, and the worker running for ever.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(0)

    threading.Thread(target=watch, name="tpq-orphan-guard", daemon=True).start()


def _init_worker(parent: int) -> None:
    # the server stops its workers itself, in order, when it is told to stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    exit_with_parent(parent)
    os.nice(WORKER_NICENESS)
    import core.learner  # noqa: F401  (imports numpy/scipy before the first real task)


def _ready() -> None:
    pass


class FairShare:
    """Start-time fair queuing over owners (sessions): the order in which to serve their work.

    Every owner has a finish tag, the virtual time up to which it has been served; a task gets
    the start tag ``max(virtual time, owner's finish tag)`` when it is queued and moves the
    finish tag on by the owner's last task's duration (an estimate, corrected once the task's
    real duration is known); the lowest start tag is served first, and serving it moves the
    virtual time up to its tag. So an owner that used more waits
    longer for its next turn, in proportion to what it used, and an owner that used nothing
    (a fresh session) starts at the current virtual time, ahead of every owner with work
    queued, but never starves anyone: tags only grow with an owner's own use. Thread-safe.
    """

    #: the estimated duration of a new owner's first task (seconds)
    FIRST_ESTIMATE = 0.01

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._virtual = 0.0
        self._finish: dict[str, float] = {}
        self._estimate: dict[str, float] = {}

    def start_tag(self, owner: str) -> float:
        """The start tag of a task of ``owner`` queued now."""
        with self._lock:
            tag = max(self._virtual, self._finish.get(owner, 0.0))
            self._finish[owner] = tag + self._estimate.get(owner, self.FIRST_ESTIMATE)
            return tag

    def serve(self, tag: float) -> None:
        """A task with start tag ``tag`` is being served."""
        with self._lock:
            self._virtual = max(self._virtual, tag)

    def charge(self, owner: str, seconds: float) -> None:
        """``owner``'s task took ``seconds``: its finish tag moves on by what the estimate missed."""
        with self._lock:
            estimate = self._estimate.get(owner, self.FIRST_ESTIMATE)
            self._finish[owner] = self._finish.get(owner, self._virtual) + seconds - estimate
            self._estimate[owner] = seconds
            if len(self._finish) > 4096:  # forget owners that have been served past
                for key in [k for k, t in self._finish.items() if t <= self._virtual]:
                    del self._finish[key]
                    self._estimate.pop(key, None)

    def used(self, owner: str) -> float:
        """How far ``owner`` is ahead of the virtual time (0: it would be served next)."""
        with self._lock:
            return max(0.0, self._finish.get(owner, 0.0) - self._virtual)


class WorkerLost(Exception):
    """The worker process running a job died (killed, out of memory) or the pool was shut down
    under it: no verdict on the job itself, which may be submitted again."""


@dataclass
class _Job:
    priority: int
    tag: float
    seq: int
    owner: str
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    future: Future[Any] = field(default_factory=Future)


class Compute:
    """Runs the functions above inline (``workers == 0``) or in a pool of worker processes,
    shared fairly between owners (sessions): see the module docstring."""

    def __init__(self, workers: int = 0) -> None:
        if workers < 0:
            raise ValueError(f"compute workers must be >= 0, got {workers}")
        self.workers = workers
        self._lock = threading.Lock()
        self._waiting: list[_Job] = []
        self._running = 0
        self._seq = 0
        #: worker time of each owner
        self._share = FairShare()
        self._closed = False
        self._pool = self._new_pool() if workers else None

    def _new_pool(self, wait_ready: bool = True) -> ProcessPoolExecutor:
        """A pool of ``workers`` processes; with ``wait_ready``, once every one has started."""
        # spawn, not fork: the server process has threads (and maybe held locks) when it starts these
        pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=(os.getpid(),))
        if wait_ready:
            for f in [pool.submit(_ready) for _ in range(self.workers)]:
                f.result()
        return pool

    def submit(self, fn: Callable[..., T], *args: Any, owner: str = "",
               priority: Priority = "waiting") -> Future[T]:
        """Run ``fn(*args)``: at once in this thread without workers, else when a worker is
        free and no more urgent or fairer job waits. A lost worker sets :class:`WorkerLost`."""
        if self._pool is None:
            return self.run_here(fn, *args)
        with self._lock:
            if self._closed:
                raise WorkerLost("the compute workers are shut down")
            self._seq += 1
            job = _Job(PRIORITIES[priority], self._share.start_tag(owner), self._seq, owner, fn,
                       args)
            self._waiting.append(job)
        self._dispatch()
        return job.future

    @staticmethod
    def run_here(fn: Callable[..., T], *args: Any) -> Future[T]:
        """Run ``fn(*args)`` now, in this thread: a done future (for milliseconds of work that a
        person waits for, which must not wait for a worker to free up)."""
        future: Future[T] = Future()
        try:
            future.set_result(fn(*args))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def prioritise(self, future: Future[Any], priority: Priority) -> None:
        """Move a waiting job up to ``priority`` (a speculation that the answer made needed)."""
        with self._lock:
            for job in self._waiting:
                if job.future is future:
                    job.priority = min(job.priority, PRIORITIES[priority])

    def usage(self, owner: str) -> float:
        """Worker seconds by which ``owner`` is ahead of its fair share (:class:`FairShare`)."""
        return self._share.used(owner)

    def _dispatch(self) -> None:
        """Hand waiting jobs to free workers: the most urgent class first, then the lowest
        start tag (:class:`FairShare`)."""
        started: list[tuple[_Job, Future[Any], float]] = []
        with self._lock:
            while self._running < self.workers and self._waiting and not self._closed:
                now = time.monotonic()
                job = min(self._waiting, key=lambda j: (j.priority, j.tag, j.seq))
                self._waiting.remove(job)
                self._share.serve(job.tag)
                if not job.future.set_running_or_notify_cancel():
                    continue
                assert self._pool is not None
                try:
                    inner = self._pool.submit(job.fn, *job.args)
                except (BrokenProcessPool, RuntimeError) as exc:
                    job.future.set_exception(WorkerLost(f"no compute worker: {exc}"))
                    self._replace_pool()
                    continue
                self._running += 1
                started.append((job, inner, now))
        # callbacks outside the lock: one may run at once, in this thread, and dispatch again
        for job, inner, t0 in started:
            inner.add_done_callback(partial(self._finished, job, t0=t0))

    def _finished(self, job: _Job, inner: Future[Any], t0: float) -> None:
        with self._lock:
            self._running -= 1
            self._share.charge(job.owner, time.monotonic() - t0)
            lost = inner.cancelled() or isinstance(inner.exception(), BrokenProcessPool)
            if lost and not self._closed:
                self._replace_pool()
        if lost:
            job.future.set_exception(WorkerLost(WORKER_DIED))
        elif inner.exception() is not None:
            job.future.set_exception(inner.exception())
        else:
            job.future.set_result(inner.result())
        self._dispatch()

    def _replace_pool(self) -> None:
        """Under the lock: a broken pool takes no jobs again; start a fresh one (once; not
        waited for, as the lock is held)."""
        assert self._pool is not None
        if getattr(self._pool, "_broken", False):
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool(wait_ready=False)

    def close(self) -> None:
        """Refuse new jobs and cancel the waiting ones (their futures raise ``CancelledError``
        at once); the running ones go on."""
        with self._lock:
            self._closed = True
            waiting, self._waiting = self._waiting, []
        for job in waiting:
            job.future.cancel()

    def shutdown(self, finish: bool = True) -> None:
        """:meth:`close`, then wait for the running jobs to end; with ``finish`` false, end
        them instead: their worker processes are killed (a job is pure, so one that a stop
        ends is only computed again; a resample may take many seconds)."""
        self.close()
        if self._pool is not None:
            if not finish:
                kill = getattr(self._pool, "kill_workers", None)  # Python 3.14
                if kill is not None:
                    kill()
                else:
                    for process in list(getattr(self._pool, "_processes", {}).values()):
                        process.kill()
            self._pool.shutdown(wait=True, cancel_futures=True)

"""The fair share of the learner's worker processes (:class:`app.learner.compute.Compute`), with a real
process pool: which job a freed worker takes, and what a lost worker does to the jobs."""

from __future__ import annotations

import os
import threading
import time

import pytest

from app.learner.compute import Compute, WorkerLost


def _in_order(compute: Compute, jobs: list[tuple[str, str, float]]) -> list[str]:
    """Submit ``(name, owner, seconds)`` sleeps at once as "waiting" jobs except where the name
    says otherwise; returns the names in the order they finished."""
    done: list[str] = []
    lock = threading.Lock()
    futures = []
    for name, owner, seconds in jobs:
        priority = name.split(":")[0] if ":" in name else "waiting"
        f = compute.submit(time.sleep, seconds, owner=owner, priority=priority)
        f.add_done_callback(lambda _, name=name: (lock.acquire(), done.append(name), lock.release()))
        futures.append(f)
    for f in futures:
        f.result(timeout=60)
    return done


@pytest.fixture
def one_worker():
    compute = Compute(workers=1)
    yield compute
    compute.shutdown()


def test_a_fresh_owner_overtakes_a_busy_one(one_worker):
    # the busy owner queued four jobs before the fresh one asked for its first: in a FIFO pool
    # the fresh one would finish last
    order = _in_order(one_worker, [("busy1", "busy", 0.3), ("busy2", "busy", 0.05),
                                   ("busy3", "busy", 0.05), ("busy4", "busy", 0.05),
                                   ("fresh", "fresh", 0.01)])
    assert order[0] == "busy1"  # it was running already: no job is preempted
    assert order[1] == "fresh"
    assert one_worker.usage("busy") > one_worker.usage("fresh")


def test_heavy_owner_waits_its_turn_behind_every_lighter_one(one_worker):
    # the heavy owner has used 0.4 s, each light owner 0.02 s: every light job goes first
    _in_order(one_worker, [("h0", "heavy", 0.4), *[(f"l{i}", f"light{i}", 0.02) for i in range(3)]])
    order = _in_order(one_worker, [("blocker", "blocker", 0.2), ("h1", "heavy", 0.02),
                                   *[(f"m{i}", f"light{i}", 0.02) for i in range(3)]])
    assert order[0] == "blocker" and order[-1] == "h1", order


def test_more_urgent_class_first_whatever_the_usage(one_worker):
    _in_order(one_worker, [("warm", "a", 0.3)])  # owner a has used more than b
    order = _in_order(one_worker, [("blocker", "c", 0.2), ("speculate:b", "b", 0.01),
                                   ("automated:b2", "b2", 0.01), ("a", "a", 0.01)])
    assert order == ["blocker", "a", "speculate:b", "automated:b2"], order


def test_prioritise_moves_a_waiting_job_up(one_worker):
    blocker = one_worker.submit(time.sleep, 0.2, owner="x")
    spec = one_worker.submit(time.sleep, 0.01, owner="s", priority="speculate")
    auto = one_worker.submit(time.sleep, 0.01, owner="t", priority="automated")
    one_worker.prioritise(spec, "waiting")
    finished: list[str] = []
    spec.add_done_callback(lambda _: finished.append("spec"))
    auto.add_done_callback(lambda _: finished.append("auto"))
    for f in (blocker, spec, auto):
        f.result(timeout=30)
    assert finished == ["spec", "auto"]


def test_a_lost_worker_is_worker_lost_and_the_pool_goes_on(one_worker):
    doomed = one_worker.submit(os._exit, 3, owner="x")  # the worker process dies mid-job
    with pytest.raises(WorkerLost):
        doomed.result(timeout=60)
    assert one_worker.submit(pow, 2, 10, owner="y").result(timeout=60) == 1024


def test_an_error_of_the_job_is_its_own(one_worker):
    with pytest.raises(ZeroDivisionError):
        one_worker.submit(divmod, 1, 0, owner="x").result(timeout=60)


def test_inline_without_workers_and_closed_after_shutdown():
    inline = Compute(workers=0)
    assert inline.submit(pow, 3, 2, owner="a", priority="speculate").result() == 9
    pool = Compute(workers=1)
    pool.shutdown()
    with pytest.raises(WorkerLost):
        pool.submit(pow, 3, 2)


def test_fair_share_serves_time_in_equal_parts_and_a_newcomer_next():
    """One server, always-backlogged owners: a heavy one (1 s tasks) and a light one (0.1 s):
    each gets about half the server's time, and an owner arriving late is served next."""
    from app.learner.compute import FairShare

    share, queue, served, t = FairShare(), [], {"heavy": 0.0, "light": 0.0, "late": 0.0}, 0.0
    cost = {"heavy": 1.0, "light": 0.1, "late": 0.1}
    seq = 0
    for owner in ("heavy", "light"):
        queue.append((share.start_tag(owner), seq, owner))
        seq += 1
    order = []
    while t < 100.0:
        if t >= 50.0 and "late" not in order:
            queue.append((share.start_tag("late"), seq, "late"))
            seq += 1
        queue.sort()
        tag, _, owner = queue.pop(0)
        share.serve(tag)
        t += cost[owner]
        share.charge(owner, cost[owner])
        served[owner] += cost[owner]
        order.append(owner)
        if owner != "late":  # backlogged: the next task is queued at once
            queue.append((share.start_tag(owner), seq, owner))
            seq += 1
    assert abs(served["heavy"] - served["light"]) < 2.0, served
    i = order.index("late")
    assert sum(cost[o] for o in order[:i]) <= 50.0 + 1.0  # at most one running task before it

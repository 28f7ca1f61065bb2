"""Faults for the learner conformance suite (``tests/system/test_learner_conformance.py``),
loaded by every interpreter whose ``PYTHONPATH`` starts with this folder: the servers, the
``tpq worker`` processes and their compute processes alike.

With ``TPQ_FAULT_FILE`` set, the learner's resample whose last answer is
``TPQ_FAULT_CHOICE`` raises ``ValueError("injected fault")`` on its first ``TPQ_FAULT_TIMES``
computations, counted in that file across processes (one line per computation); with
``TPQ_FAULT_KILL`` set too, it SIGKILLs the process computing it instead (a worker lost).

With ``TPQ_FAULT_SLOW_S`` set, every resample after an answer takes that many seconds longer:
slept (no CPU is used, so the test does not slow its neighbours down) and counted in the time
the posterior records, which is what the job backend reads to tell a slow session."""

import os

if os.environ.get("TPQ_FAULT_FILE") or os.environ.get("TPQ_FAULT_SLOW_S"):
    import fcntl
    import signal
    import time

    import app.learner.compute as _compute

    _real_step = _compute.step

    def _raise_if_due(choices: list[str]) -> None:
        if not os.environ.get("TPQ_FAULT_FILE"):
            return
        if choices and choices[-1] == os.environ["TPQ_FAULT_CHOICE"]:
            with open(os.environ["TPQ_FAULT_FILE"], "a+") as f:
                fcntl.flock(f, fcntl.LOCK_EX)
                f.seek(0)
                seen = len(f.readlines())
                f.write(f"{len(choices)}\n")
            if seen < int(os.environ["TPQ_FAULT_TIMES"]):
                if os.environ.get("TPQ_FAULT_KILL"):  # the process dies, as out of memory
                    os.kill(os.getpid(), signal.SIGKILL)
                raise ValueError("injected fault")

    def _step(*args: object, **kwargs: object) -> object:
        choices = args[5]
        _raise_if_due(choices)  # type: ignore[arg-type]
        posterior, query = _real_step(*args, **kwargs)
        slow = float(os.environ.get("TPQ_FAULT_SLOW_S") or 0)
        if slow and choices:
            time.sleep(slow)
            posterior.diagnostics["seconds"] = posterior.diagnostics.get("seconds", 0.0) + slow
        return posterior, query

    _compute.step = _step

"""Faults for the learner conformance suite (``tests/system/test_learner_conformance.py``),
loaded by every interpreter whose ``PYTHONPATH`` starts with this folder: the servers, the
``tpq worker`` processes and their compute processes alike.

With ``TPQ_FAULT_FILE`` set, the learner's resample whose last answer is
``TPQ_FAULT_CHOICE`` raises ``ValueError("injected fault")`` on its first ``TPQ_FAULT_TIMES``
computations, counted in that file across processes (one line per computation)."""

import os

if os.environ.get("TPQ_FAULT_FILE"):
    import fcntl

    import app.learner.compute as _compute

    _real_step = _compute.step

    def _step(*args: object, **kwargs: object) -> object:
        choices = args[5]
        if choices and choices[-1] == os.environ["TPQ_FAULT_CHOICE"]:
            with open(os.environ["TPQ_FAULT_FILE"], "a+") as f:
                fcntl.flock(f, fcntl.LOCK_EX)
                f.seek(0)
                seen = len(f.readlines())
                f.write(f"{len(choices)}\n")
            if seen < int(os.environ["TPQ_FAULT_TIMES"]):
                raise ValueError("injected fault")
        return _real_step(*args, **kwargs)

    _compute.step = _step

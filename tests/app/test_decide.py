"""The learner's decision of what to do next for a session (:func:`app.learner.decide.next_actions`),
as a table: where the session stands -> the actions, in order."""

from __future__ import annotations

import pytest

from app.learner.decide import (
    PRIORITY_ORDER,
    ExpertAnswers,
    Prioritise,
    Speculate,
    Standing,
    StartStep,
    StepFailed,
    WriteProvisional,
    WriteStep,
    after_failure,
    failure_message,
    next_actions,
)


def human(n, m, pending, steps=None, max_queries=10):
    return Standing(n=n, m=m, pending=pending, automated=False, max_queries=max_queries,
                    steps=steps or {})


def automated(n, m, pending, steps=None, max_queries=10):
    return Standing(n=n, m=m, pending=pending, automated=True, max_queries=max_queries,
                    steps=steps or {})


CASES = [
    # a new session: the first posterior and query, for a person who waits for them
    ("fresh session", human(0, -1, False), [StartStep("waiting")]),
    ("fresh automated session", automated(0, -1, False), [StartStep("automated")]),
    ("first step running", human(0, -1, False, {0: "running"}), [Prioritise((0,), "waiting")]),
    ("first step done", human(0, -1, False, {0: "done"}), [WriteStep(0)]),
    ("first step failed", human(0, -1, False, {0: "failed"}), [StepFailed(0)]),
    # query n shown with posterior n written: prepare both answers, or let the expert answer
    ("query shown", human(3, 3, True), [Speculate()]),
    ("automated query shown", automated(3, 3, True), [ExpertAnswers()]),
    ("nothing to do", human(3, 3, False), []),
    ("finished", human(10, 10, False), []),
    # answered before the resample: the resample, and a provisional query at once
    ("answered, nothing running", human(4, 3, False), [StartStep("behind"), WriteProvisional()]),
    ("answered, the speculation runs", human(4, 3, False, {4: "running"}),
     [Prioritise((4,), "behind"), WriteProvisional()]),
    ("answered, the speculation is done", human(4, 3, False, {4: "done"}), [WriteStep(4)]),
    ("provisional query shown", human(4, 3, True, {4: "running"}),
     [Prioritise((4,), "behind"), Speculate()]),
    ("two answers behind, the newest done", human(5, 3, False, {4: "done", 5: "done"}),
     [WriteStep(5)]),
    ("two answers behind, the older done", human(5, 3, True, {4: "done", 5: "running"}),
     [WriteStep(4)]),
    ("two answers behind, the newest failed", human(5, 3, False, {4: "done", 5: "failed"}),
     [StepFailed(5)]),
    ("the last answer: no provisional query after it", human(10, 9, False),
     [StartStep("behind")]),
    ("automated, answered", automated(4, 3, False), [StartStep("automated")]),
    ("automated, its resample runs", automated(4, 3, False, {4: "running"}),
     [Prioritise((4,), "automated")]),
]


@pytest.mark.parametrize(("standing", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_next_actions(standing, expected):
    assert next_actions(standing) == expected


@pytest.mark.parametrize(("raised", "lost", "expected"), [
    (1, 0, "again"), (0, 1, "again"), (1, 2, "again"),  # once more; a lost worker says little
    (2, 0, "fail"), (0, 3, "fail"), (2, 3, "fail"),  # an error that comes back; workers dying
])
def test_after_failure(raised, lost, expected):
    assert after_failure(raised, lost) == expected


def test_the_failure_message_names_the_step_and_the_cause():
    assert failure_message(4, 2, 0, "ValueError: NaN") == (
        "resampling after 4 answers failed 2 times: ValueError: NaN")
    assert failure_message(0, 0, 3, "WorkerLost: killed").startswith(
        "the learner process computing the resample after 0 answers died 3 times in a row")


def test_priorities_are_one_order_in_both_backends():
    from app.learner.compute import PRIORITIES as POOL
    from app.learner.jobs import PRIORITIES as JOBS

    assert sorted(POOL, key=POOL.__getitem__) == list(PRIORITY_ORDER)  # lower runs first
    assert sorted(JOBS, key=JOBS.__getitem__, reverse=True) == list(PRIORITY_ORDER)

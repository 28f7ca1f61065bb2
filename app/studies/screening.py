"""Screening a participant out by their attention checks (a study's ``screen_out``): once
they have answered :data:`JUDGED_FROM` checks, a pass rate below the study's
``min_check_pass`` ends their path at the stage ``screened_out``, judged again after every
check they answer. Judged from the second check on, so that one slip on the first check (a
person still learning the keys) ends nobody's participation, and at every check after it, so
that someone who stops paying attention later is caught too."""

from __future__ import annotations

from collections.abc import Iterable

from db.models import StudyRow, TrialRow

__all__ = ["JUDGED_FROM", "screened_out"]

#: checks answered before the pass rate is judged
JUDGED_FROM = 2


def screened_out(study: StudyRow, trials: Iterable[TrialRow], number: int, choice: str) -> bool:
    """Whether the participant of ``trials`` (their rows as read before this answer) is
    screened out after answering trial ``number`` with ``choice``."""
    if not study.screen_out:
        return False
    checks = [(t.expected, choice if t.number == number else t.choice) for t in trials
              if t.kind not in ("practice", "calibration")]
    answered = [(expected, given) for expected, given in checks if given is not None]
    if len(answered) < JUDGED_FROM:
        return False
    passed = sum(1 for expected, given in answered if given == expected)
    return passed / len(answered) < study.min_check_pass

"""What a study's participant does and sees, as pure functions of the study's and the
participant's rows: the order of their steps, where the checks go, their session's seed, their
practice pairs and checks (each one the same whenever it is made), and the texts they read.

Randomness comes from the study's seed and the participant's enrolment number
(:func:`core.seeding.session_rng` with the study's purposes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from markdown_it import MarkdownIt

from app.domains import get_domain, session_domain
from app.studies.schemas import session_body
from core.checks import (
    KnownPair,
    attention_check,
    check_kind,
    default_check_kinds,
    practice_pair,
)
from core.model import LearnerConfig, actions_to_json
from core.seeding import session_rng
from db.models import ParticipantRow, StudyRow, TrialRow

__all__ = ["Step", "step_order", "planned_trials", "participant_steps", "assign_condition",
           "check_positions", "draws", "trial_rng", "make_trial", "render_markdown", "now",
           "utc", "study_check_kinds", "shared_segment_length", "PANEL_ID_PARAMS",
           "PANEL_SESSION_PARAMS", "BUSY_RETRY_S"]

#: the query parameters that carry a recruitment panel's participant id, in the order they are
#: looked for: tpq's own, Prolific's, MTurk's, CloudResearch's, and two common spellings
PANEL_ID_PARAMS = ("pid", "PROLIFIC_PID", "workerId", "participantId", "participant_id",
                   "subject_id")
#: the panels' ids of one sitting, sent along with their participant id (Prolific's, MTurk's):
#: the same value as at the first join is the same person coming back, in any browser
PANEL_SESSION_PARAMS = ("SESSION_ID", "assignmentId")
#: Retry-After of a join or a begin refused by the study's cap of active participants (when one
#: finishes is not known)
BUSY_RETRY_S = 60

_markdown = MarkdownIt("commonmark", {"html": False})


def render_markdown(text: str) -> str:
    """Markdown as HTML that is safe to insert: raw HTML in the text is escaped, and links to
    ``javascript:``, ``vbscript:``, ``file:`` and ``data:`` (but images) are refused
    (markdown-it's own validation)."""
    return _markdown.render(text)


def assign_condition(enrolled: list[int], target: int, rng: np.random.Generator) -> int | None:
    """Balanced randomisation: the least-filled condition, ties broken at random; ``None`` when
    every condition has its ``target`` participants."""
    counts = np.asarray(enrolled)
    if counts.min() >= target:
        return None
    least = np.flatnonzero(counts == counts.min())
    return int(least[rng.integers(len(least))])


def check_positions(max_queries: int, rate: float, rng: np.random.Generator) -> list[int]:
    """Before which learning queries (by answers given) the checks go: ``round(rate · M)`` of
    them (at least one for a rate above 0), at distinct random places after the first query."""
    if rate <= 0:
        return []
    places = np.arange(1, max_queries) if max_queries > 1 else np.arange(1)
    n = min(len(places), max(1, round(rate * max_queries)))
    return sorted(int(p) for p in rng.choice(places, size=n, replace=False))


@dataclass(frozen=True)
class Step:
    """One step of a participant: trial ``trial_number`` (``trial``: its row, ``None`` until it
    is made) or learning query ``query_index``."""

    number: int
    trial_number: int | None = None
    trial: TrialRow | None = None
    query_index: int | None = None


def planned_trials(practice_queries: int, check_after: Sequence[int],
                   calibration_pairs: int = 0) -> list[tuple[int, int | None]]:
    """A participant's trials as ``(number, after_answers)``, made or not: the practice pairs
    0..P-1 (``None``), then the checks P, P+1, ... with the places drawn at enrolment, then the
    study's calibration pairs, all before the first question (after 0 answers)."""
    first = practice_queries + len(check_after)
    trials: list[tuple[int, int | None]] = [(i, None) for i in range(practice_queries)]
    trials += [(practice_queries + i, int(after)) for i, after in enumerate(check_after)]
    return trials + [(first + i, 0) for i in range(calibration_pairs)]


def step_order(trials: Sequence[tuple[int, int | None]],
               max_queries: int) -> list[tuple[int | None, int | None]]:
    """The order of a participant's steps from their trials' ``(number, after_answers)``:
    ``[(trial number, None) or (None, learning query index), ...]``, the practice pairs first
    (``after_answers`` None), then before each query n the checks due at n, by number."""
    ordered = sorted(trials)
    order: list[tuple[int | None, int | None]] = [
        (number, None) for number, after in ordered if after is None]
    for n in range(max_queries):
        order += [(number, None) for number, after in ordered if after == n]
        order.append((None, n))
    return order


def participant_steps(study: StudyRow, p: ParticipantRow, trials: Sequence[TrialRow]) -> list[Step]:
    """The participant's steps, with the rows of the trials made so far."""
    by_number = {t.number: t for t in trials}
    order = step_order(planned_trials(study.practice_queries, p.check_after,
                                      study.calibration_pairs), study.max_queries)
    return [Step(i, trial_number=number, query_index=q,
                 trial=by_number.get(number) if number is not None else None)
            for i, (number, q) in enumerate(order)]


def trial_rng(seed: int, number: int, purpose: str, i: int) -> np.random.Generator:
    """Participant ``number``'s own stream for their ``i``-th practice pair or check: the
    ``i``-th child of the ``purpose`` stream (the same whatever was made before)."""
    parent = session_rng(seed, number, purpose).bit_generator.seed_seq
    assert isinstance(parent, np.random.SeedSequence)
    return np.random.default_rng(
        np.random.SeedSequence(parent.entropy, spawn_key=(*parent.spawn_key, i)))


def now() -> datetime:
    return datetime.now(UTC)


def utc(value: datetime) -> datetime:
    """A stored time as an aware UTC datetime (SQLite's come back naive)."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def draws(study: StudyRow, number: int) -> tuple[int, list[int]]:
    """Participant ``number``'s session seed and check places, from the study's seed."""
    rng = session_rng(study.seed, number, "participant")
    seed = int(rng.integers(2**63))
    return seed, check_positions(study.max_queries, study.check_rate, rng)


def study_check_kinds(study: StudyRow) -> tuple[str, ...]:
    """The kinds of the study's attention checks, alternated (``core.checks``)."""
    if study.check_kinds:
        return tuple(study.check_kinds)
    return default_check_kinds(get_domain(study.domain).has_target)


def shared_segment_length(study: StudyRow) -> int:
    """The query length of the study's calibration pairs, which every participant sees alike:
    the conditions' ``segment_length`` where they all set the same, else 0 (the domain's K)."""
    lengths = {int((c.get("settings") or {}).get("segment_length", 0)) for c in study.conditions}
    return lengths.pop() if len(lengths) == 1 else 0


def make_trial(study: StudyRow, p: ParticipantRow, number: int) -> TrialRow:
    """The participant's trial ``number`` (an unsaved row): it depends only on the study's
    seed, the enrolment number and ``number``, so making it again gives the same."""
    c = study.conditions[p.condition]
    config = session_body(study.domain, c["selector"], c.get("settings"),
                          study.max_queries, 0).learner_config()
    domain = session_domain(study.domain, config)  # the condition's K
    if number < study.practice_queries:
        after = None
        pair = practice_pair(domain, config,
                             trial_rng(study.seed, p.number, "practice", number))
    elif number >= study.practice_queries + len(p.check_after):
        # a calibration pair: the same for every participant (the study's seed and the pair's
        # number only, and the domain's default prior, whatever the condition's settings; its
        # runs as long as every condition's, where they all have one K, else the domain's own)
        i = number - study.practice_queries - len(p.check_after)
        after = 0
        plain = LearnerConfig.for_domain(get_domain(study.domain),
                                         segment_length=shared_segment_length(study))
        shared = practice_pair(session_domain(study.domain, plain), plain,
                               session_rng(study.seed, i, "shared"))
        pair = KnownPair(shared.query, "calibration", None)
    else:
        i = number - study.practice_queries
        after = int(p.check_after[i])
        pair = attention_check(domain, config, check_kind(i, study_check_kinds(study)),
                               trial_rng(study.seed, p.number, "checks", i))
    q = pair.query
    return TrialRow(participant_id=p.id, number=number, kind=pair.kind, after_answers=after,
                    expected=pair.expected, start_state=q.start.tolist(),
                    states=q.states.tolist(), actions=actions_to_json(q.actions),
                    thetas=q.thetas.tolist())


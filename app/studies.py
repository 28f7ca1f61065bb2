"""Studies: one link, participants assigned to conditions, practice pairs, attention checks.

A participant is a person's learning session (:class:`app.service.Service` runs it as any
other) wrapped in a study's sequence of *steps*::

    practice pairs | for n in 0..max_queries-1: [the checks due before query n], query n

Practice pairs and checks are :class:`~db.models.TrialRow` s, a table the learner never reads,
so they never reach the likelihood. A participant's page sees steps only: the pair, its replay,
"step k of N", never the condition, the selector or whether a pair is a check.

Randomness comes from the study's seed and the participant's enrolment number
(:func:`core.seeding.session_rng` with the study's purposes): the condition's tie-break, the
participant's session seed, where the checks go, and the practice and check pairs.
"""

from __future__ import annotations

import secrets
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from markdown_it import MarkdownIt
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api import signing
from app.domains import get_domain
from app.service import Conflict, NotFound, Service, hash_token, token_matches
from app.study_schemas import (
    ConditionPublic,
    ParticipantPublic,
    StepAnswered,
    StudyCreate,
    StudyPublic,
    StudyUpdate,
    session_body,
)
from app.views import pair_digest
from core.checks import KnownPair, attention_check, check_kind, practice_pair
from core.seeding import session_rng
from db import crud
from db import studies as store
from db.models import ParticipantRow, SessionRow, StudyRow, TrialRow

__all__ = ["Studies", "Step", "step_order", "assign_condition", "check_positions",
           "render_markdown", "PANEL_ID_PARAMS", "TRIAL_REPLAY"]

#: the query parameters that carry a recruitment panel's participant id, in the order they are
#: looked for: tpq's own, Prolific's, MTurk's, CloudResearch's, and two common spellings
PANEL_ID_PARAMS = ("pid", "PROLIFIC_PID", "workerId", "participantId", "participant_id",
                   "subject_id")
#: a trial's replay (signed with the participant's token hash, :mod:`app.api.signing`)
TRIAL_REPLAY = "/api/v1/participants/{participant_id}/trials/{number}/replay.viser"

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
    """One step of a participant: a trial (``trial``) or learning query ``query_index``."""

    number: int
    trial: TrialRow | None = None
    query_index: int | None = None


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


def _steps(trials: Sequence[TrialRow], max_queries: int) -> list[Step]:
    by_number = {t.number: t for t in trials}
    return [Step(i, trial=by_number[number] if number is not None else None, query_index=q)
            for i, (number, q) in enumerate(
                step_order([(t.number, t.after_answers) for t in trials], max_queries))]


def _now() -> datetime:
    return datetime.now(UTC)


class Studies:
    """Studies over the service's database; sessions are created and answered by ``service``."""

    def __init__(self, service: Service) -> None:
        self.service = service

    # ---- the researcher --------------------------------------------------------------------
    def create(self, db: Session, body: StudyCreate) -> StudyPublic:
        row = StudyRow(
            id=uuid.uuid4().hex, name=body.name, domain=body.domain,
            conditions=[c.model_dump() for c in body.conditions],
            participants_per_condition=body.participants_per_condition,
            max_queries=body.max_queries, instructions=body.instructions, consent=body.consent,
            practice_queries=body.practice_queries, check_rate=body.check_rate,
            seed=body.seed if body.seed is not None else secrets.randbelow(2**63),
            status="open", min_check_pass=body.min_check_pass,
            completion_url=body.completion_url,
        )
        db.add(row)
        db.flush()
        view = self.view(db, row)
        db.commit()
        return view

    def get(self, db: Session, study_id: str) -> StudyRow:
        row = store.get_study(db, study_id)
        if row is None:
            raise NotFound(f"no study {study_id!r}")
        return row

    def view(self, db: Session, row: StudyRow) -> StudyPublic:
        counts = store.condition_counts(db, row.id)
        conditions = [
            ConditionPublic(index=i, selector=c["selector"], settings=c.get("settings"),
                            enrolled=counts.get(i, (0, 0))[0], completed=counts.get(i, (0, 0))[1],
                            target=row.participants_per_condition)
            for i, c in enumerate(row.conditions)
        ]
        return StudyPublic(
            id=row.id, name=row.name, domain=row.domain, status=row.status,  # type: ignore[arg-type]
            conditions=conditions, participants_per_condition=row.participants_per_condition,
            max_queries=row.max_queries, practice_queries=row.practice_queries,
            check_rate=row.check_rate, min_check_pass=row.min_check_pass, seed=row.seed,
            instructions=row.instructions, consent=row.consent,
            completion_url=row.completion_url,
            enrolled=sum(c.enrolled for c in conditions),
            completed=sum(c.completed for c in conditions),
            join_url=f"/studies/{row.id}/join", created_at=row.created_at,
            closed_at=row.closed_at,
        )

    def list(self, db: Session) -> list[StudyPublic]:
        views = [self.view(db, row) for row in store.list_studies(db)]
        db.commit()
        return views

    def read(self, db: Session, study_id: str) -> StudyPublic:
        view = self.view(db, self.get(db, study_id))
        db.commit()
        return view

    def update(self, db: Session, study_id: str, body: StudyUpdate) -> StudyPublic:
        """Pause, resume or close (a closed study stays closed); set the exclusion threshold."""
        row = store.lock_study(db, study_id)
        if row is None:
            raise NotFound(f"no study {study_id!r}")
        if body.status is not None and body.status != row.status:
            if row.status == "closed":
                raise Conflict(f"study {study_id!r} is closed; a closed study is not reopened")
            row.status = body.status
            if body.status == "closed":
                row.closed_at = _now()
        if body.min_check_pass is not None:
            row.min_check_pass = body.min_check_pass
        db.flush()
        view = self.view(db, row)
        db.commit()
        return view

    # ---- joining ---------------------------------------------------------------------------
    def join(self, study_id: str, external_id: str | None, panel: dict[str, str],
             admit: Callable[[], None] = lambda: None) -> tuple[str, str, bool]:
        """Enrol a participant (or, for a known ``external_id``, resume theirs): returns
        ``(participant id, a new bearer token, resumed)``. :class:`NotFound` for an unknown
        study, :class:`Conflict` for one that takes nobody new (paused, closed, full);
        ``admit()`` is called before a new participant's session is made (it raises to refuse:
        the server's cap of active sessions)."""
        for _ in range(2):  # a concurrent join of the same external id: the second one resumes
            try:
                pid, token, resumed = self._enrol(study_id, external_id, panel, admit)
                break
            except IntegrityError:
                if external_id is None:
                    raise
        else:
            raise Conflict(f"could not enrol {external_id!r} in study {study_id!r}; try again")
        self.ensure_trials(pid)
        return pid, token, resumed

    def _enrol(self, study_id: str, external_id: str | None, panel: dict[str, str],
               admit: Callable[[], None]) -> tuple[str, str, bool]:
        token = secrets.token_urlsafe(32)
        # No second connection is opened while the write transaction is held: a holder of
        # SQLite's write lock that waited for a pooled connection, while the pool's connections
        # all waited for that lock, stalled 50 joins at once for the pool's 30 s timeout.
        with self.service.reader() as db:
            if store.get_study(db, study_id) is None:
                raise NotFound(f"no study {study_id!r}")
            known = (store.participant_by_external_id(db, study_id, external_id)
                     if external_id is not None else None)
            db.commit()
        if known is not None:  # coming back: their own session, a new link
            with self.service.sessionmaker() as db:
                db.execute(update(ParticipantRow).where(ParticipantRow.id == known.id)
                           .values(token_hash=hash_token(token)))
                db.commit()
            return known.id, token, True
        admit()
        with self.service.sessionmaker() as db:
            study = store.lock_study(db, study_id)
            assert study is not None  # studies are never deleted
            if study.status != "open":
                raise Conflict(f"the study {study.name!r} is {study.status} and takes no new "
                               "participants")
            counts = store.condition_counts(db, study_id)
            number = store.count_participants(db, study_id)
            condition = assign_condition(
                [counts.get(i, (0, 0))[0] for i in range(len(study.conditions))],
                study.participants_per_condition, session_rng(study.seed, number, "assign"))
            if condition is None:
                raise Conflict(f"the study {study.name!r} has all the participants it needs")
            rng = session_rng(study.seed, number, "participant")
            seed = int(rng.integers(2**63))
            c = study.conditions[condition]
            body = session_body(study.domain, c["selector"], c.get("settings"),
                                study.max_queries, seed)
            participant = ParticipantRow(
                id=uuid.uuid4().hex, study_id=study_id, number=number, external_id=external_id,
                panel=panel, condition=condition, token_hash=hash_token(token),
                stage="consent" if study.consent.strip() else "instructions",
                check_after=check_positions(study.max_queries, study.check_rate, rng),
                completion_code=secrets.token_hex(4).upper(),
            )

            def link(session: SessionRow) -> None:
                participant.session_id = session.id
                db.add(participant)

            self.service.create_session(db, body, link=link)
            return participant.id, token, False

    def ensure_trials(self, participant_id: str) -> None:
        """Make and store the participant's practice pairs and checks, once (they depend only on
        the study's seed and the enrolment number, so making them again gives the same)."""
        with self.service.reader() as db:
            p = store.get_participant(db, participant_id)
            if p is None or p.trials_ready:
                return
            study = self.get(db, p.study_id)
            number, check_after = p.number, list(p.check_after)
            c = study.conditions[p.condition]
            config = session_body(study.domain, c["selector"], c.get("settings"),
                                  study.max_queries, 0).learner_config()
            domain, seed, n_practice = get_domain(study.domain), study.seed, study.practice_queries
            db.commit()
        rng = session_rng(seed, number, "practice")
        pairs: list[tuple[KnownPair, int | None]] = [
            (practice_pair(domain, config, rng), None) for _ in range(n_practice)]
        rng = session_rng(seed, number, "checks")
        pairs += [(attention_check(domain, config, check_kind(i), rng), after)
                  for i, after in enumerate(check_after)]
        try:
            with self.service.sessionmaker() as db:
                for i, (pair, after) in enumerate(pairs):
                    q = pair.query
                    db.add(TrialRow(participant_id=participant_id, number=i, kind=pair.kind,
                                    after_answers=after, expected=pair.expected,
                                    start_state=q.start.tolist(), states=q.states.tolist(),
                                    actions=q.actions.tolist(), thetas=q.thetas.tolist()))
                db.execute(update(ParticipantRow).where(ParticipantRow.id == participant_id)
                           .values(trials_ready=True))
                db.commit()
        except IntegrityError:
            pass  # made concurrently by another request: the same rows

    # ---- the participant -------------------------------------------------------------------
    def authenticate(self, db: Session, participant_id: str, token: str) -> ParticipantRow:
        """The participant if ``token`` is theirs; :class:`NotFound` or ``PermissionError``."""
        row = self._row(db, participant_id)
        if not token_matches(token, row.token_hash):
            raise PermissionError(f"the token is not valid for participant {participant_id!r}")
        return row

    def _standing(self, db: Session, p: ParticipantRow) -> tuple[StudyRow, SessionRow,
                                                                  list[Step], int]:
        """The study, the session, the steps and how many of them are answered."""
        study = self.get(db, p.study_id)
        session = self.service.get_session(db, p.session_id)
        steps = _steps(store.list_trials(db, p.id), study.max_queries)
        answers = crud.count_answers(db, p.session_id)
        done = sum(1 for s in steps if (s.trial is not None and s.trial.choice is not None)
                   or (s.query_index is not None and s.query_index < answers))
        return study, session, steps, done

    def participant(self, db: Session, p: ParticipantRow) -> ParticipantPublic:
        if not p.trials_ready:  # its enrolment's request ended before making them
            self.ensure_trials(p.id)
            db.expire_all()
        p = self._row(db, p.id)
        study, _, steps, done = self._standing(db, p)
        view = ParticipantPublic(
            id=p.id, study_name=study.name, domain=study.domain,
            stage="practice" if p.stage == "tasks" and done < study.practice_queries
            else "questions" if p.stage == "tasks" else p.stage,
            consent_html=render_markdown(study.consent),
            instructions_html=render_markdown(study.instructions),
            practice_steps=study.practice_queries, total_steps=len(steps), answered_steps=done,
            completion_code=p.completion_code if p.stage == "complete" else None,
            completion_url=(study.completion_url.replace("{code}", p.completion_code)
                            if p.stage == "complete" and study.completion_url else None),
        )
        db.commit()
        return view

    def _row(self, db: Session, participant_id: str) -> ParticipantRow:
        """The participant as this transaction sees it."""
        row = store.get_participant(db, participant_id)
        if row is None:
            raise NotFound(f"no participant {participant_id!r}")
        return row

    def consent(self, db: Session, p: ParticipantRow, agree: bool) -> ParticipantPublic:
        """Record the answer to the consent text: on to the instructions, or declined."""
        p = self._row(db, p.id)
        if p.stage != "consent":
            if (p.stage == "declined") == (not agree):
                return self.participant(db, p)  # the same answer again
            raise Conflict(f"participant {p.id!r} already answered the consent ({p.stage})")
        p.stage, p.consented_at = ("instructions", _now()) if agree else ("declined", None)
        db.flush()
        return self.participant(db, p)

    def begin(self, db: Session, p: ParticipantRow) -> ParticipantPublic:
        """The instructions were read: on to the tasks."""
        p = self._row(db, p.id)
        if p.stage in ("consent", "declined"):
            raise Conflict(f"participant {p.id!r} has not consented ({p.stage})")
        if p.stage == "instructions":
            p.stage = "tasks"
            db.flush()
        return self.participant(db, p)

    def current_step(self, db: Session, p: ParticipantRow,
                     replay_url: Callable[[SessionRow, int], str],
                     next_replay_url: Callable[[SessionRow, int], str]) -> dict[str, Any] | None:
        """The step to answer now as :class:`~app.study_schemas.StepPublic`'s fields, ``None``
        while its query is being prepared; :class:`Conflict` outside the tasks."""
        if p.stage != "tasks":
            raise Conflict(f"participant {p.id!r} has no pair to answer now ({p.stage})")
        study, session, steps, done = self._standing(db, p)
        if done >= len(steps):
            db.commit()
            raise Conflict(f"participant {p.id!r} answered every step")
        step = steps[done]
        if step.trial is not None:
            t = step.trial
            start, states, actions = t.start_state, t.states, t.actions
            url = self.trial_replay_url(p, t.number)
        else:
            assert step.query_index is not None
            q = crud.query_at(db, session.id, step.query_index)
            if q is None:
                db.commit()
                return None
            start, states, actions = q.start_state, q.states, q.actions
            url = replay_url(session, q.id)
        nxt, known = None, False
        if done + 1 < len(steps):
            following = steps[done + 1]
            if following.trial is not None:
                nxt, known = self.trial_replay_url(p, following.trial.number), True
            else:
                assert following.query_index is not None
                posed = crud.query_at(db, session.id, following.query_index)
                before = crud.query_at(db, session.id, following.query_index - 1) \
                    if following.query_index > 0 else None
                known = posed is not None and step.query_index is None
                nxt = (replay_url(session, posed.id) if posed is not None
                       else next_replay_url(session, before.id) if before is not None else None)
        db.commit()
        return {"step": step.number, "total_steps": len(steps),
                "practice": step.number < study.practice_queries, "start_state": start,
                "trajectories": [{"states": states[i], "actions": actions[i]} for i in range(2)],
                "replay_url": url, "next_replay_url": nxt, "next_known": known,
                "digest": pair_digest(states)}

    def branching_query(self, db: Session, p: ParticipantRow,
                        number: int) -> tuple[SessionRow, int, int] | None:
        """``(session, query id, index)`` when step ``number`` is learning query n and the step
        after it learning query n+1 (which then depends on the answer); else ``None``."""
        study, session, steps, _ = self._standing(db, p)
        if not 0 <= number < len(steps) - 1:
            return None
        here, after = steps[number].query_index, steps[number + 1].query_index
        if here is None or after is None:
            return None
        q = crud.query_at(db, session.id, here)
        db.commit()
        return (session, q.id, here) if q is not None else None

    async def wait_step(self, p: ParticipantRow, wait: float, disconnected: Callable[[], Any],
                        replay_url: Callable[[SessionRow, int], str],
                        next_replay_url: Callable[[SessionRow, int], str]) -> dict[str, Any] | None:
        """:meth:`current_step`, waiting up to ``wait`` seconds for its query (a long poll, as
        :meth:`app.service.Service.wait_for_query`, and like it
        :class:`~app.service.CannotStore` while the storage refuses the learner's writes for
        the participant's session)."""
        deadline = time.monotonic() + wait

        def read() -> dict[str, Any] | None:
            with self.service.reader() as db:
                return self.current_step(db, self._row(db, p.id), replay_url,
                                         next_replay_url)

        while True:
            seen = self.service.changes.generation(p.session_id)
            view = await run_in_threadpool(read)
            left = deadline - time.monotonic()
            if view is None:
                self.service.check_storage(p.session_id)
            if view is not None or left <= 0 or await disconnected():
                return view
            await self.service.changes.wait(p.session_id, seen, min(1.0, left))

    def answer(self, db: Session, p: ParticipantRow, number: int, choice: str,
               response_ms: int) -> StepAnswered:
        """Store the answer to step ``number``; the same answer again returns the same body;
        another answer, or a step that is not the current one, is a :class:`Conflict`."""
        p = self._row(db, p.id)
        if p.stage not in ("tasks", "complete"):
            raise Conflict(f"participant {p.id!r} has no pair to answer now ({p.stage})")
        study, session, steps, done = self._standing(db, p)
        if number >= len(steps):
            raise NotFound(f"participant {p.id!r} has {len(steps)} steps, not {number + 1}")
        step = steps[number]
        if number > done:
            raise Conflict(f"step {number} is not the current step ({done})")
        if step.trial is not None:
            t = step.trial
            if t.choice is not None:
                if t.choice != choice:
                    raise Conflict(f"step {number} was already answered {t.choice!r}; an "
                                   f"answer cannot be changed to {choice!r}")
            else:
                stored = db.execute(
                    update(TrialRow).where(TrialRow.id == t.id, TrialRow.choice.is_(None))
                    .values(choice=choice, response_ms=response_ms, answered_at=_now()))
                if stored.rowcount == 0:  # answered concurrently: one answer wins
                    db.rollback()
                    return self.answer(db, p, number, choice, response_ms)
                done += 1
            db.commit()
        else:
            assert step.query_index is not None
            q = crud.query_at(db, session.id, step.query_index)
            if q is None:
                raise Conflict(f"step {number} is still being prepared")
            was_answered = q.response is not None
            self.service.answer(db, session, q.id, choice, response_ms)  # commits
            done += 0 if was_answered else 1
        stage = p.stage
        if done >= len(steps) and stage != "complete":
            with self.service.sessionmaker() as w:
                w.execute(update(ParticipantRow).where(ParticipantRow.id == p.id)
                          .values(stage="complete", completed_at=_now()))
                w.commit()
            stage = "complete"
        return StepAnswered(step=number, choice=choice, answered_steps=done,  # type: ignore[arg-type]
                            stage=stage)

    def trial_replay_url(self, p: ParticipantRow, number: int) -> str:
        path = TRIAL_REPLAY.format(participant_id=p.id, number=number)
        return signing.signed_url(p.token_hash, path)

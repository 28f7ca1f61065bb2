"""A study participant's path: the consent, the instructions, the beginning of the tasks
(their learning session made under the study's cap of participants active at once), and the
steps: the current one, its replays, the pairs prepared ahead of an answer, and the answer.

Practice pairs and checks are :class:`~db.models.TrialRow` s, a table the learner never reads,
so they never reach the likelihood; each one is made when the participant reaches the step
before it (:meth:`Participants.prepare`), so a person who stops early costs only what they saw.
A participant's page sees steps only: the pair, its replay, "step k of N", never the
condition, the selector or whether a pair is a check.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, cast

from sqlalchemy import CursorResult, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.replay.links import query_replay_url, trial_replay_url
from app.replay.service import wait_branches
from app.sessions.errors import Conflict, NotFound, token_matches
from app.sessions.schemas import BranchesPublic, TrajectoryPublic
from app.sessions.views import pair_digest
from app.studies import questionnaire
from app.studies.outcomes import completion_code, completion_form, completion_link
from app.studies.plan import Step, draws, make_trial, now, participant_steps, render_markdown
from app.studies.schemas import (
    CompletionFormPublic,
    ParticipantPublic,
    StepAnswered,
    StepPublic,
    session_body,
)
from app.studies.screening import screened_out
from app.studies.service import Studies
from app.studies.step_links import branching_query, moved_on, next_step_link
from app.studies.viewing import Viewing, record
from core.checks import instruction
from core.vocabulary import Choice
from db import crud
from db import studies as store
from db.models import ParticipantRow, SessionRow, StudyRow, TrialRow

__all__ = ["Participants"]


class Participants:
    """The participants of ``studies``: their stages, steps and answers."""

    def __init__(self, studies: Studies) -> None:
        self.studies = studies
        self.service = studies.service

    # ---- beginning -------------------------------------------------------------------------
    def _start(self, p: ParticipantRow, admit: Callable[[], None]) -> None:
        """Make the participant's learning session and the trials of their first two steps
        and set them to the tasks, in one transaction; nothing if they have begun meanwhile
        (or are expired now)."""
        with self.service.transaction(read_only=True) as db:
            study = self.studies.get(db, p.study_id)
            db.commit()
        if p.session_id is not None:  # enrolled when the session came with the join
            with self.service.transaction() as db:
                db.execute(update(ParticipantRow).where(ParticipantRow.id == p.id,
                                                        ParticipantRow.stage == "instructions")
                           .values(stage="tasks"))
                db.commit()
            return
        trials = [make_trial(study, p, s.trial_number)  # before any transaction begins
                  for s in participant_steps(study, p, [])[:2] if s.trial_number is not None]
        admit()
        with self.service.transaction() as db:
            locked = store.lock_study(db, p.study_id)
            assert locked is not None
            study = locked
            self.studies.expire_in(db, study.id)
            row = self.studies.participant_row(db, p.id)
            if row.stage != "instructions":
                db.commit()
                return
            self.studies.check_room(db, study)
            c = study.conditions[row.condition]
            body = session_body(study.domain, c["selector"], c.get("settings"),
                                study.max_queries, draws(study, row.number)[0])

            def link(session: SessionRow) -> None:
                row.stage, row.session_id, row.last_active_at = "tasks", session.id, now()
                db.add_all(trials)

            self.service.create_session(db, body, link=link)

    def prepare(self, participant_id: str) -> None:
        """Make the trials of the participant's current step and of the one after it (whose
        replay the page loads ahead), where they are not made yet; each in a transaction of
        its own, computed before it begins."""
        with self.service.transaction(read_only=True) as db:
            p = self.studies.participant_row(db, participant_id)
            if p.stage != "tasks" or p.session_id is None:
                db.commit()
                return
            study, _, steps, done = self._standing(db, p)
            db.commit()
        for step in steps[done:done + 2]:
            if step.trial_number is None or step.trial is not None:
                continue
            row = make_trial(study, p, step.trial_number)
            try:
                with self.service.transaction() as db:
                    db.add(row)
                    db.commit()
            except IntegrityError:
                pass  # made concurrently by another request: the same row

    # ---- the participant -------------------------------------------------------------------
    def authenticate(self, participant_id: str, token: str) -> ParticipantRow:
        """The participant if ``token`` is theirs; :class:`NotFound` or ``PermissionError``.

        Read in a transaction of its own, ended before the request's own begins (as
        :func:`app.api.deps.authenticated_session` reads a session).
        """
        with self.service.transaction(read_only=True) as db:
            try:
                row = self.studies.participant_row(db, participant_id)
                if not token_matches(token, row.token_hash):
                    raise PermissionError(
                        f"the token is not valid for participant {participant_id!r}")
                late = self.studies.timed_out(self.studies.get(db, row.study_id), row)
            finally:
                db.commit()
        if late:  # past the study's time limit or inactivity limit: marked so first
            self.studies.expire(row.study_id)
            with self.service.transaction(read_only=True) as db:
                row = self.studies.participant_row(db, participant_id)
                db.commit()
        return row

    def _standing(self, db: Session, p: ParticipantRow) -> tuple[StudyRow, SessionRow,
                                                                  list[Step], int]:
        """The study, the session, the steps and how many of them are answered."""
        assert p.session_id is not None  # begun: set with the stage "tasks" (_start)
        study = self.studies.get(db, p.study_id)
        session = self.service.get_session(db, p.session_id)
        steps = participant_steps(study, p, store.list_trials(db, p.id))
        answers = crud.count_answers(db, p.session_id)
        done = sum(1 for s in steps if (s.trial is not None and s.trial.choice is not None)
                   or (s.query_index is not None and s.query_index < answers))
        return study, session, steps, done

    def participant(self, db: Session, p: ParticipantRow) -> ParticipantPublic:
        p = self.studies.participant_row(db, p.id)
        if p.session_id is None:  # not begun: nothing answered, the steps as planned
            study = self.studies.get(db, p.study_id)
            total, done = len(participant_steps(study, p, [])), 0
        else:
            study, _, steps, done = self._standing(db, p)
            total = len(steps)
        stage = "expired" if self.studies.overdue(p) else p.stage
        part = questionnaire.due(study, p, done, total, questionnaire.answered_parts(db, p.id))
        code = completion_code(study, p, stage)
        form = completion_form(study, p, code)
        view = ParticipantPublic(
            id=p.id, study_name=study.name, domain=study.domain,
            stage="questionnaire" if part is not None and stage == p.stage
            else "practice" if stage == "tasks" and done < study.practice_queries
            else "questions" if stage == "tasks" else stage,
            questionnaire=part,
            questions=questionnaire.items(study, part) if part is not None else [],
            min_view_s=study.min_view_s,
            consent_html=render_markdown(study.consent),
            instructions_html=render_markdown(study.instructions),
            practice_steps=study.practice_queries, total_steps=total, answered_steps=done,
            completion_code=code, completion_link=completion_link(study, code),
            completion_form=(CompletionFormPublic(action=form.action, fields=form.fields)
                             if form is not None else None),
        )
        db.commit()
        return view

    def consent(self, db: Session, p: ParticipantRow, agree: bool) -> ParticipantPublic:
        """Record the answer to the consent text: on to the instructions, or declined."""
        p = self.studies.participant_row(db, p.id)
        if self.studies.overdue(p):
            p.stage = "expired"
            db.commit()
        if p.stage == "expired":
            raise self._expired(p)
        if p.stage in ("timed_out", "returned", "screened_out"):
            raise Conflict(f"participant {p.id!r} can no longer answer the consent ({p.stage})")
        if p.stage != "consent":
            if (p.stage == "declined") == (not agree):
                return self.participant(db, p)  # the same answer again
            raise Conflict(f"participant {p.id!r} already answered the consent ({p.stage})")
        p.stage, p.consented_at = ("instructions", now()) if agree else ("declined", None)
        p.last_active_at = now()
        if not agree:
            p.ended_at = p.last_active_at
        db.flush()
        return self.participant(db, p)

    def begin(self, db: Session, p: ParticipantRow,
              admit: Callable[[], None] = lambda: None) -> ParticipantPublic:
        """The instructions were read: the learning session and the trials of the first two
        steps are made (one transaction) and the tasks begin. ``admit()`` is called before (it
        raises to refuse: the server's cap of active sessions); :class:`Busy` while the study
        has its cap of participants in the tasks. ``db`` is used only after (SQLite has one
        writer)."""
        if p.stage == "instructions":
            study = self.studies.get(db, p.study_id)
            if questionnaire.due(study, p, 0, 1, questionnaire.answered_parts(db, p.id)):
                db.commit()
                raise Conflict(f"participant {p.id!r} has a questionnaire to answer first")
            db.commit()
            self._start(p, admit)
        p = self.studies.participant_row(db, p.id)
        if p.stage == "expired":
            raise self._expired(p)
        if p.stage in ("timed_out", "returned", "screened_out"):
            raise Conflict(f"participant {p.id!r} has no tasks to begin ({p.stage})")
        if p.stage in ("consent", "declined"):
            raise Conflict(f"participant {p.id!r} has not consented ({p.stage})")
        return self.participant(db, p)

    def questionnaire(self, db: Session, p: ParticipantRow,
                      answers: dict[str, str | int]) -> ParticipantPublic:
        """Store the answers to the questionnaire due now and move on
        (:func:`app.studies.questionnaire.answer`)."""
        questionnaire.answer(self.studies, db, p, answers)
        return self.participant(db, p)

    def _expired(self, p: ParticipantRow) -> Conflict:
        return Conflict(f"participant {p.id!r} did not begin the tasks within "
                        f"{self.studies.join_expire_s} s of joining: their place was given to someone "
                        "else (expired)")

    def current_step(self, db: Session, p: ParticipantRow) -> StepPublic | None:
        """The step to answer now, ``None`` while its query is being prepared;
        :class:`Conflict` outside the tasks. The replay links are for the participant's token
        (:func:`app.replay.links.link_holder`)."""
        if p.stage != "tasks":
            raise Conflict(f"participant {p.id!r} has no pair to answer now ({p.stage})")
        study, session, steps, done = self._standing(db, p)
        if done >= len(steps):
            db.commit()
            raise Conflict(f"participant {p.id!r} answered every step")
        step = steps[done]
        asked: Choice | None = None
        if step.trial_number is not None:
            t = step.trial
            if t is None:  # made by prepare()
                db.commit()
                return None
            start, states, actions = t.start_state, t.states, t.actions
            url = self.trial_replay_url(p, t.number)
            if t.kind == "instructed":
                assert t.expected is not None
                asked = cast(Choice, t.expected)
        else:
            assert step.query_index is not None
            q = crud.query_at(db, session.id, step.query_index)
            if q is None:
                db.commit()
                return None
            start, states, actions = q.start_state, q.states, q.actions
            url = query_replay_url(self.service.link_keys, session, q.id, p.token_hash)
        nxt, known = next_step_link(self.service.link_keys, db, session, steps, done, p)
        db.commit()
        return StepPublic(
            step=step.number, total_steps=len(steps),
            practice=step.number < study.practice_queries, start_state=start,
            trajectories=[TrajectoryPublic(states=states[i], actions=actions[i])
                          for i in range(2)],
            replay_url=url, next_replay_url=nxt, next_known=known, digest=pair_digest(states),
            instruction=instruction(asked) if asked is not None else None,
            instructed_choice=asked)

    async def branches(self, p: ParticipantRow, number: int, wait: float,
                       disconnected: Callable[[], Any]) -> BranchesPublic:
        """The next pair prepared for each answer "A" and "B" to step ``number``, where it
        depends on the answer (a question followed by a question), waiting up to ``wait``
        seconds (:func:`app.replay.service.wait_branches`); all ``None`` where it does not or
        while it is not prepared."""
        def read() -> tuple[SessionRow, int, int] | None:
            with self.service.transaction(read_only=True) as db:
                if p.session_id is None:
                    return None
                _, session, steps, _ = self._standing(db, p)
                found = branching_query(db, session, steps, number)
                db.commit()
                return found

        found = await run_in_threadpool(read)
        if found is None:
            return BranchesPublic()
        session, query_id, index = found
        return await wait_branches(self.service, session, query_id, index, wait, disconnected,
                                   p.token_hash)

    async def wait_step(self, p: ParticipantRow, wait: float,
                        disconnected: Callable[[], Any]) -> StepPublic | None:
        """:meth:`current_step` (its trials made first, :meth:`prepare`), waiting up to ``wait``
        seconds for its query (a long poll, :meth:`app.sessions.service.Service.long_poll`, and like it
        :class:`~app.sessions.service.CannotStore` while the storage refuses the learner's writes for
        the participant's session)."""
        deadline = time.monotonic() + wait

        def read() -> StepPublic | None:
            with self.service.transaction(read_only=True) as db:
                return self.current_step(db, self.studies.participant_row(db, p.id))

        await run_in_threadpool(self.prepare, p.id)  # the step changes only with an answer
        # None before the participant has begun (read() then refuses): "" keys nothing, as None did
        sid = p.session_id or ""
        return await self.service.long_poll(sid, read, max(0.0, deadline - time.monotonic()),
                                            disconnected)

    def answer(self, db: Session, p: ParticipantRow, number: int, choice: Choice,
               response_ms: int, viewing: Viewing | None = None) -> StepAnswered:
        """Store the answer to step ``number`` and then how it was watched (``viewing``); the
        same answer again returns the same body; another answer, or a step that is not the
        current one, is a :class:`Conflict`."""
        answered = self._answer(db, p, number, choice, response_ms)
        if viewing is not None:
            with self.service.transaction() as w:
                record(w, p.id, number, viewing)
        return answered

    def _answer(self, db: Session, p: ParticipantRow, number: int, choice: Choice,
                response_ms: int) -> StepAnswered:
        p = self.studies.participant_row(db, p.id)
        if p.stage not in ("tasks", "complete"):
            raise Conflict(f"participant {p.id!r} has no pair to answer now ({p.stage})")
        study, session, steps, done = self._standing(db, p)
        if number >= len(steps):
            raise NotFound(f"participant {p.id!r} has {len(steps)} steps, not {number + 1}")
        step = steps[number]
        if number > done:
            raise Conflict(f"step {number} is not the current step ({done})")
        if step.trial_number is not None:
            t = step.trial
            if t is None:
                raise Conflict(f"step {number} is still being prepared")
            if t.choice is not None:
                if t.choice != choice:
                    raise Conflict(f"step {number} was already answered {t.choice!r}; an "
                                   f"answer cannot be changed to {choice!r}")
            else:
                # an UPDATE's result is a CursorResult, which Session.execute's types do not promise
                stored = cast(CursorResult[Any], db.execute(
                    update(TrialRow).where(TrialRow.id == t.id, TrialRow.choice.is_(None))
                    .values(choice=choice, response_ms=response_ms, answered_at=now())))
                if stored.rowcount == 0:  # answered concurrently: one answer wins
                    db.rollback()
                    return self._answer(db, p, number, choice, response_ms)
                done += 1
                moved_on(db, study, p.id)
                if screened_out(study, [s.trial for s in steps if s.trial is not None],
                                t.number, choice):
                    store.end_participant(db, p.id, "screened_out", now())
                    if p.session_id is not None:
                        store.stop_sessions(db, [p.session_id])
                    db.commit()
                    return StepAnswered(step=number, choice=choice, answered_steps=done,
                                        stage="screened_out")
            db.commit()
        else:
            assert step.query_index is not None
            q = crud.query_at(db, session.id, step.query_index)
            if q is None:
                raise Conflict(f"step {number} is still being prepared")
            was_answered = q.response is not None
            self.service.answer(db, session, q.id, choice, response_ms)  # commits
            done += 0 if was_answered else 1
            if not was_answered and study.inactivity_limit_s:
                with self.service.transaction() as w:
                    moved_on(w, study, p.id)
                    w.commit()
        stage: str = p.stage
        if done >= len(steps) and stage != "complete" and questionnaire.items(study, "after"):
            stage = "questionnaire"  # the questionnaire after the tasks completes them
        elif done >= len(steps) and stage != "complete":
            with self.service.transaction() as w:
                w.execute(update(ParticipantRow).where(ParticipantRow.id == p.id)
                          .values(stage="complete", completed_at=now()))
                w.commit()
            stage = "complete"
        return StepAnswered(step=number, choice=choice, answered_steps=done, stage=stage)

    def trial_replay_url(self, p: ParticipantRow, number: int) -> str:
        """A signed link to trial ``number``'s replay for the participant's current token."""
        return trial_replay_url(self.service.link_keys, p.id, number, p.token_hash)

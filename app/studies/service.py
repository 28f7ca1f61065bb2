"""The researcher's studies (create, list, read, pause, resume, close) and the joins: a
participant enrolled in a condition, or one coming back through the join link, and the expiry of
those who joined and never began (their place in the condition goes back).

A join writes the participant's row alone (their condition, number and check places); their
learning session is made when they begin the tasks (:mod:`app.studies.participants`).
"""

from __future__ import annotations

import hmac
import secrets
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.sessions.errors import Conflict, NotFound, ServiceError, hash_token, token_matches
from app.sessions.service import Service
from app.studies.plan import (
    BUSY_RETRY_S,
    PANEL_SESSION_PARAMS,
    assign_condition,
    draws,
    now,
    render_markdown,
    study_check_kinds,
    utc,
)
from app.studies.questionnaire import items
from app.studies.schemas import ConditionPublic, StudyCreate, StudyPublic, StudyUpdate
from core.seeding import session_rng
from db import studies as store
from db.models import ParticipantRow, StudyRow

__all__ = ["Studies", "Joined", "Busy", "NotRecognised"]

#: values of the panels' session ids that name nobody (MTurk's assignmentId while a HIT is previewed)
_NOBODYS_SESSION = frozenset({"", "ASSIGNMENT_ID_NOT_AVAILABLE"})


class Busy(ServiceError):
    """The study has its cap of active participants for now: try again in ``retry_after_s``."""

    def __init__(self, message: str, retry_after_s: int = BUSY_RETRY_S) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class NotRecognised(Conflict):
    """A known external id from a browser that is not the one that joined with it, without the
    panel's session id of that join: the participant is not resumed and nothing changes."""


@dataclass(frozen=True)
class Joined:
    """A join's outcome: the participant, their new bearer token, whether they came back, and
    the resume secret for the joining browser's cookie (``None``: no cookie to set)."""

    participant_id: str
    token: str
    resumed: bool
    resume_secret: str | None


def _same_panel_session(first: dict[str, Any], now: dict[str, str]) -> bool:
    """Whether ``now`` carries a panel's session id equal to the one stored at the first join."""
    for key in PANEL_SESSION_PARAMS:
        a, b = first.get(key), now.get(key)
        if (isinstance(a, str) and isinstance(b, str) and a not in _NOBODYS_SESSION
                and hmac.compare_digest(a.encode(), b.encode())):
            return True
    return False


class Studies:
    """Studies over the service's database and their joins; sessions are created and answered
    by ``service``, a participant's steps by :class:`app.studies.participants.Participants`."""

    def __init__(self, service: Service, join_expire_s: int = 0) -> None:
        """``join_expire_s``: a participant who has not begun the tasks this many seconds after
        joining is expired (0: never)."""
        self.service = service
        self.join_expire_s = join_expire_s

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
            max_active_participants=body.max_active_participants,
            questions=[q.model_dump(exclude_none=True) for q in body.questions] or None,
            min_view_s=body.min_view_s, check_kinds=body.check_kinds,
            screen_out=body.screen_out, calibration_pairs=body.calibration_pairs,
            completion_codes=(body.completion_codes.model_dump(exclude_none=True)
                              if body.completion_codes is not None else {}),
            frame_origins=list(body.frame_origins), time_limit_s=body.time_limit_s,
            inactivity_limit_s=body.inactivity_limit_s,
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
            id=row.id, name=row.name, domain=row.domain, status=row.status,
            conditions=conditions, participants_per_condition=row.participants_per_condition,
            max_queries=row.max_queries, practice_queries=row.practice_queries,
            check_rate=row.check_rate, min_check_pass=row.min_check_pass, seed=row.seed,
            instructions=row.instructions, consent=row.consent,
            completion_url=row.completion_url,
            max_active_participants=row.max_active_participants, questions=items(row),
            min_view_s=row.min_view_s, check_kinds=list(study_check_kinds(row)),
            screen_out=row.screen_out, calibration_pairs=row.calibration_pairs,
            completion_codes=dict(row.completion_codes or {}),
            frame_origins=list(row.frame_origins or []), time_limit_s=row.time_limit_s,
            inactivity_limit_s=row.inactivity_limit_s,
            enrolled=sum(c.enrolled for c in conditions),
            completed=sum(c.completed for c in conditions),
            active=store.count_begun(db, row.id),
            join_url=f"/studies/{row.id}/join", created_at=row.created_at,
            closed_at=row.closed_at,
        )

    def list(self, db: Session) -> list[StudyPublic]:
        rows = store.list_studies(db)
        db.commit()
        for row in rows:
            self.expire(row.id)
        views = [self.view(db, row) for row in store.list_studies(db)]
        db.commit()
        return views

    def read(self, db: Session, study_id: str) -> StudyPublic:
        self.expire(study_id)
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
                row.closed_at = now()
        if body.min_check_pass is not None:
            row.min_check_pass = body.min_check_pass
        if body.max_active_participants is not None:
            row.max_active_participants = body.max_active_participants
        db.flush()
        view = self.view(db, row)
        db.commit()
        return view

    def preview(self, study_id: str) -> tuple[str, str]:
        """The study's name and its instructions as safe HTML: what a panel's preview of the
        task shows (MTurk's, before a worker accepts); nothing is stored."""
        with self.service.transaction(read_only=True) as db:
            row = self.get(db, study_id)
            db.commit()
        return row.name, render_markdown(row.instructions)

    def participant_row(self, db: Session, participant_id: str) -> ParticipantRow:
        """The participant as this transaction sees it; :class:`NotFound` if there is none."""
        row = store.get_participant(db, participant_id)
        if row is None:
            raise NotFound(f"no participant {participant_id!r}")
        return row

    # ---- joining ---------------------------------------------------------------------------
    def join(self, study_id: str, external_id: str | None, panel: dict[str, str],
             resume_secret: str | None = None,
             admit: Callable[[], None] = lambda: None) -> Joined:
        """Enrol a participant, or resume the one of a known ``external_id``.

        A known external id resumes (a new bearer token; the old one stops working) only with
        that participant's ``resume_secret`` (the cookie of the browser that joined) or the
        panel's session id of their first join in ``panel`` (:data:`PANEL_SESSION_PARAMS`);
        otherwise :class:`NotRecognised`, and nothing changes. :class:`NotFound` for an
        unknown study, :class:`Conflict` for one that takes nobody new (paused, closed, full),
        :class:`Busy` while it has its cap of active participants; ``admit()`` is called
        before a new participant is written (it raises to refuse: the join limits, the server's
        cap of active sessions). A new participant is one row written in one transaction (with
        the study's expiries): all of it or, on any error, nothing.
        """
        try:
            return self._enrol(study_id, external_id, panel, resume_secret, admit)
        except IntegrityError:
            if external_id is None:
                raise
        # a concurrent join of the same external id enrolled it first: this one comes back
        return self._enrol(study_id, external_id, panel, resume_secret, admit)

    def _enrol(self, study_id: str, external_id: str | None, panel: dict[str, str],
               resume_secret: str | None, admit: Callable[[], None]) -> Joined:
        # No second connection is opened while the write transaction is held: a holder of
        # SQLite's write lock that waited for a pooled connection, while the pool's connections
        # all waited for that lock, stalled 50 joins at once for the pool's 30 s timeout.
        with self.service.transaction(read_only=True) as db:
            if store.get_study(db, study_id) is None:
                raise NotFound(f"no study {study_id!r}")
            known = (store.participant_by_external_id(db, study_id, external_id)
                     if external_id is not None else None)
            db.commit()
        if known is not None:
            return self._resume(known, panel, resume_secret)
        admit()
        token = secrets.token_urlsafe(32)
        secret = secrets.token_urlsafe(32) if external_id is not None else None
        with self.service.transaction() as db:
            study = store.lock_study(db, study_id)
            assert study is not None  # studies are never deleted
            if study.status != "open":
                raise Conflict(f"the study {study.name!r} is {study.status} and takes no new "
                               "participants")
            self.expire_in(db, study_id)
            counts = store.condition_counts(db, study_id)
            number = store.count_participants(db, study_id)
            condition = assign_condition(
                [counts.get(i, (0, 0))[0] for i in range(len(study.conditions))],
                study.participants_per_condition, session_rng(study.seed, number, "assign"))
            if condition is None:
                raise Conflict(f"the study {study.name!r} has all the participants it needs")
            self.check_room(db, study)
            participant = ParticipantRow(
                id=uuid.uuid4().hex, study_id=study_id, number=number, external_id=external_id,
                panel=panel, condition=condition, token_hash=hash_token(token),
                resume_hash=hash_token(secret) if secret is not None else None,
                stage="consent" if study.consent.strip() else "instructions",
                check_after=draws(study, number)[1],
                completion_code=secrets.token_hex(4).upper(), last_active_at=now(),
            )
            db.add(participant)
            db.commit()
        return Joined(participant.id, token, False, secret)

    def _resume(self, known: ParticipantRow, panel: dict[str, str],
                resume_secret: str | None) -> Joined:
        """``known`` coming back: a new token if the browser or the panel's session says it
        is them (:meth:`join`); a browser recognised by the panel gets a new resume secret."""
        by_cookie = (resume_secret is not None and known.resume_hash is not None
                     and token_matches(resume_secret, known.resume_hash))
        if not by_cookie and not _same_panel_session(known.panel, panel):
            raise NotRecognised(
                "this participant id has already started the study in another browser: "
                "return to the browser you started in, or contact the researcher")
        token = secrets.token_urlsafe(32)
        values = {"token_hash": hash_token(token)}
        secret = resume_secret
        if not by_cookie:
            secret = secrets.token_urlsafe(32)
            values["resume_hash"] = hash_token(secret)
        with self.service.transaction() as db:
            db.execute(update(ParticipantRow).where(ParticipantRow.id == known.id)
                       .values(**values))
            db.commit()
        return Joined(known.id, token, True, secret)

    def check_room(self, db: Session, study: StudyRow) -> None:
        """:class:`Busy` while the study has its cap of participants in the tasks."""
        begun = store.count_begun(db, study.id)
        if begun >= study.max_active_participants:
            raise Busy(f"the study {study.name!r} has {begun} participants doing its tasks, "
                       f"as many as it takes at once: please try again in a few minutes")

    # ---- expiry and time-outs ----------------------------------------------------------------
    @staticmethod
    def _late(study: StudyRow) -> tuple[datetime | None, datetime | None]:
        """Unfinished participants who joined before the first, or made their last step
        forward before the second, are past the study's time limit or inactivity limit
        (``None``: no such limit)."""
        t = now()
        return (t - timedelta(seconds=study.time_limit_s) if study.time_limit_s else None,
                t - timedelta(seconds=study.inactivity_limit_s)
                if study.inactivity_limit_s else None)

    def timed_out(self, study: StudyRow, p: ParticipantRow) -> bool:
        """Whether ``p`` is past the study's time limit or inactivity limit and has not
        finished (timed out, if not yet marked)."""
        enrolled_before, idle_before = self._late(study)
        return p.stage in store.UNFINISHED and (
            (enrolled_before is not None and utc(p.created_at) < enrolled_before)
            or (idle_before is not None
                and utc(p.last_active_at or p.created_at) < idle_before))

    def _cutoff(self) -> datetime | None:
        """Participants who joined before this and have not begun are expired (``None``: no
        expiry)."""
        return now() - timedelta(seconds=self.join_expire_s) if self.join_expire_s else None

    def expire_in(self, db: Session, study_id: str) -> None:
        """Mark the study's participants past its time limit or inactivity limit timed out
        (their sessions stopped) and those who joined too long ago without beginning expired
        (in ``db``'s transaction, which holds the study's lock)."""
        study = store.get_study(db, study_id)
        if study is not None and (study.time_limit_s or study.inactivity_limit_s):
            store.time_out(db, study_id, *self._late(study), at=now())
        cutoff = self._cutoff()
        if cutoff is not None:
            store.expire_unbegun(db, study_id, cutoff)

    def expire(self, study_id: str) -> None:
        """:meth:`expire_in` in a transaction of its own (under the study's lock, as
        enrolments)."""
        with self.service.transaction(read_only=True) as db:
            study = store.get_study(db, study_id)
            limited = study is not None and bool(study.time_limit_s or study.inactivity_limit_s)
            db.commit()
        if self._cutoff() is None and not limited:
            return
        with self.service.transaction() as db:
            if store.lock_study(db, study_id) is not None:
                self.expire_in(db, study_id)
            db.commit()

    def mark_returned(self, db: Session, study_id: str, participant_id: str) -> StudyPublic:
        """The researcher's word that the participant gave their place back on the panel:
        ``returned``, their session stopped and their place free for a replacement;
        :class:`Conflict` for one who completed, declined or was screened out."""
        if store.lock_study(db, study_id) is None:
            raise NotFound(f"no study {study_id!r}")
        p = self.participant_row(db, participant_id)
        if p.study_id != study_id:
            raise NotFound(f"study {study_id!r} has no participant {participant_id!r}")
        if p.stage in ("complete", "declined", "screened_out"):
            raise Conflict(f"participant {participant_id!r} is {p.stage}; only a participant "
                           "who has not finished, or timed out, can be marked returned")
        if p.stage != "returned":
            store.end_participant(db, p.id, "returned", now())
            if p.session_id is not None:
                store.stop_sessions(db, [p.session_id])
        db.flush()
        view = self.view(db, self.get(db, study_id))
        db.commit()
        return view

    def overdue(self, p: ParticipantRow) -> bool:
        """Whether ``p`` has not begun and is past the time to (expired, if not yet marked)."""
        cutoff = self._cutoff()
        return (cutoff is not None and p.stage in store.UNBEGUN
                and utc(p.created_at) < cutoff)

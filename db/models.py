"""The tables of tpq: learning sessions, the queries shown, the answers given, posterior snapshots.

Arrays are stored as JSON lists (batch-first, as in ``core``): Python's JSON writes floats with
``repr``, so a stored array reads back bit for bit. Nothing here is SQLite-specific.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from core.vocabulary import (
    CHOICES,
    EXPERT_KINDS,
    PARTICIPANT_STAGES,
    SESSION_STATUSES,
    STUDY_STATUSES,
    TRIAL_KINDS,
    Choice,
    ExpertKind,
    ParticipantStage,
    SessionStatus,
    StudyStatus,
    TrialKind,
)

__all__ = [
    "Base",
    "SessionRow",
    "QueryRow",
    "ResponseRow",
    "SnapshotRow",
    "SweepRunRow",
    "StudyRow",
    "ParticipantRow",
    "TrialRow",
    "DeletionRow",
    "LinkKeyRow",
    "PredictionRow",
    "QuestionnaireRow",
    "AnswerViewRow",
    "QUESTIONNAIRE_WHEN",
    "EXPERT_KINDS",
    "SESSION_STATUSES",
    "CHOICE_NAMES",
]

#: the session's vocabulary (core.vocabulary), as table constraints
CHOICE_NAMES = CHOICES


def utcnow() -> datetime:
    return datetime.now(UTC)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


# named constraints so that migrations can refer to them on every backend
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class SessionRow(Base):
    """One learning session: a domain, a selector, an expert and the seed of all its randomness."""

    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint(_in("expert", EXPERT_KINDS), name="expert"),
        CheckConstraint(_in("status", SESSION_STATUSES), name="status"),
        CheckConstraint("max_queries >= 1", name="max_queries"),
        CheckConstraint("seed >= 0", name="seed"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    domain: Mapped[str] = mapped_column(String(64))
    selector: Mapped[str] = mapped_column(String(16))
    #: the learner configuration (``LearnerConfig.to_dict()``) plus service options
    settings: Mapped[dict[str, Any]]
    seed: Mapped[int] = mapped_column(BigInteger)
    expert: Mapped[ExpertKind] = mapped_column(String(16))
    status: Mapped[SessionStatus] = mapped_column(String(16), default="active", index=True)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    #: sha256 hex digest of the bearer token; the token itself is never stored
    token_hash: Mapped[str] = mapped_column(String(64))
    max_queries: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)

    queries: Mapped[list[QueryRow]] = relationship(
        back_populates="session", order_by="QueryRow.index", cascade="all, delete-orphan"
    )
    snapshots: Mapped[list[SnapshotRow]] = relationship(
        back_populates="session", order_by="SnapshotRow.n_answers", cascade="all, delete-orphan"
    )


class QueryRow(Base):
    """Query number ``index`` of a session: a start state and one K-step run of each of 2 policies.

    - ``start_state``: ``(S,)``; ``states``: ``(2, K+1, S)``; ``actions``: ``(2, K)`` int, ``-1``
      after a terminal state; ``thetas``: ``(2, A, F)``. Row 0 is trajectory A, row 1 is B.
    - ``provisional``: ``None`` when the query was selected from posterior ``index``; else
      ``{"base_answers": m, "weight_ess": e}``: it was selected from posterior m reweighted by the
      answers since (the person answered before the sampler had finished).
    """

    __tablename__ = "queries"
    __table_args__ = (UniqueConstraint("session_id", "index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    start_state: Mapped[list[Any]]
    states: Mapped[list[Any]]
    actions: Mapped[list[Any]]
    thetas: Mapped[list[Any]]
    provisional: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    session: Mapped[SessionRow] = relationship(back_populates="queries")
    response: Mapped[ResponseRow | None] = relationship(
        back_populates="query", cascade="all, delete-orphan", uselist=False
    )


class ResponseRow(Base):
    """The one answer to a query (unique per query: an answer never counts twice)."""

    __tablename__ = "responses"
    __table_args__ = (
        CheckConstraint(_in("choice", CHOICE_NAMES), name="choice"),
        CheckConstraint("response_ms >= 0", name="response_ms"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    query_id: Mapped[int] = mapped_column(
        ForeignKey("queries.id", ondelete="CASCADE"), unique=True
    )
    choice: Mapped[Choice] = mapped_column(String(8))
    response_ms: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    query: Mapped[QueryRow] = relationship(back_populates="response")


class SnapshotRow(Base):
    """The posterior after ``n_answers`` answers (0 = the prior).

    ``map_theta``: ``(A, F)``; ``posterior``: ``Posterior.to_dict()``, which restores the sampler
    exactly (the warm start of the next resample); rows written before format 2 hold format 1,
    which ``Posterior.from_dict`` reads too. ``posterior["diagnostics"]`` and
    ``posterior["outcome_log_odds"]`` are at the same place in both (read without loading it).
    ``estimated_return`` is filled in later by a low-priority evaluation (``None`` until then,
    or where the domain has no reward).
    """

    __tablename__ = "posterior_snapshots"
    __table_args__ = (UniqueConstraint("session_id", "n_answers"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    n_answers: Mapped[int] = mapped_column(Integer)
    map_theta: Mapped[list[Any]]
    acceptance: Mapped[float] = mapped_column(Float)
    ess: Mapped[float] = mapped_column(Float)
    seconds: Mapped[float] = mapped_column(Float)
    estimated_return: Mapped[float | None] = mapped_column(Float, default=None)
    return_std: Mapped[float | None] = mapped_column(Float, default=None)
    posterior: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    session: Mapped[SessionRow] = relationship(back_populates="snapshots")


class SpeculationRow(Base):
    """A resample of the job backend computed outside the step that writes it (``tpq.resample``):
    posterior ``n_answers`` and query ``n_answers`` for the answers given, whose last one is
    ``choice`` (``""`` for posterior 0). A speculation prepares "A" and "B" before the answer
    to query ``n_answers`` − 1 is given; a slow resample after an answer runs the same way while
    its provisional query is shown. When the step reaches it, it writes these instead of
    computing them again (the same rows, bit for bit).

    One row per resample and state: ``posterior`` ``None`` and ``error`` ``None`` while it runs;
    ``posterior`` (``Posterior.to_dict()``) and ``query`` (a ``Query.to_dict()``, ``None``
    where the posterior ends the session) once done; ``error`` once it raised, with
    ``failures`` the times it raised; ``computing`` while a worker computes it, and ``lost``
    the computations that never ended (their worker died); :func:`app.learner.decide.after_failure`
    decides from the two counts. Rows of steps the session has passed are deleted."""

    __tablename__ = "speculations"
    __table_args__ = (UniqueConstraint("session_id", "n_answers", "choice"),
                      CheckConstraint("choice IN ('', 'A', 'B', 'equal', 'skip')", name="choice"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    n_answers: Mapped[int] = mapped_column(Integer)
    choice: Mapped[str] = mapped_column(String(8))
    posterior: Mapped[dict[str, Any] | None]
    query: Mapped[dict[str, Any] | None]
    error: Mapped[str | None] = mapped_column(Text, default=None)
    failures: Mapped[int] = mapped_column(Integer, default=0)
    computing: Mapped[bool] = mapped_column(Boolean, default=False)
    lost: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SweepRunRow(Base):
    """One finished task of an experiment sweep fanned out to workers (``tpq experiment --db``):
    one run of one selector on one domain.

    ``sweep`` names the experiment (a digest of its ``experiment.json``), so a resumed sweep finds
    its finished runs; ``curve`` is ``[[n_queries, mean MAP return], ...]`` at every evaluation
    point; ``worker`` is the worker process that computed it (``host:pid``).
    """

    __tablename__ = "sweep_runs"
    __table_args__ = (UniqueConstraint("sweep", "domain", "selector", "run"),
                      CheckConstraint("run >= 0", name="run"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    sweep: Mapped[str] = mapped_column(String(64), index=True)
    domain: Mapped[str] = mapped_column(String(64))
    selector: Mapped[str] = mapped_column(String(16))
    run: Mapped[int] = mapped_column(Integer)
    curve: Mapped[list[Any]]
    worker: Mapped[str] = mapped_column(String(128))
    seconds: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class StudyRow(Base):
    """A study: participants join by one link and are assigned to a condition at random.

    ``conditions``: ``[{"selector": str, "settings": dict | None}, ...]``, each the learner of a
    participant's session (``settings`` as ``POST /sessions`` takes them). ``min_check_pass``:
    participants whose attention-check pass rate is below it are left out of the analysis
    (never out of the database).
    """

    __tablename__ = "studies"
    __table_args__ = (
        CheckConstraint(_in("status", STUDY_STATUSES), name="status"),
        CheckConstraint("participants_per_condition >= 1", name="participants_per_condition"),
        CheckConstraint("max_queries >= 1", name="max_queries"),
        CheckConstraint("practice_queries >= 0", name="practice_queries"),
        CheckConstraint("check_rate >= 0 AND check_rate <= 1", name="check_rate"),
        CheckConstraint("seed >= 0", name="seed"),
        CheckConstraint("max_active_participants >= 1", name="max_active_participants"),
        CheckConstraint("time_limit_s >= 1", name="time_limit_s"),
        CheckConstraint("inactivity_limit_s >= 1", name="inactivity_limit_s"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    domain: Mapped[str] = mapped_column(String(64))
    conditions: Mapped[list[Any]]
    participants_per_condition: Mapped[int] = mapped_column(Integer)
    max_queries: Mapped[int] = mapped_column(Integer)
    instructions: Mapped[str] = mapped_column(Text, default="")
    consent: Mapped[str] = mapped_column(Text, default="")
    practice_queries: Mapped[int] = mapped_column(Integer, default=0)
    check_rate: Mapped[float] = mapped_column(Float, default=0.0)
    seed: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[StudyStatus] = mapped_column(String(16), default="open")
    min_check_pass: Mapped[float] = mapped_column(Float, default=0.0)
    #: where a participant goes after the completion page (``{code}``: the completion code)
    completion_url: Mapped[str | None] = mapped_column(Text, default=None)
    #: participants who have begun the tasks and not finished them, at most (a new join beyond
    #: it is refused for now): the study's share of the server's active sessions (server
    #: default 200)
    max_active_participants: Mapped[int] = mapped_column(Integer, server_default="200")
    #: the questionnaire's items (``app.studies.questionnaire``); ``None``: none (rows from
    #: before migration 0010)
    questions: Mapped[list[Any] | None] = mapped_column(default=None)
    #: seconds a pair is shown before its answer buttons work (``None``: at once)
    min_view_s: Mapped[float | None] = mapped_column(Float, default=None)
    #: the attention checks' kinds, alternated (``core.checks``); ``None``: the domain's default
    check_kinds: Mapped[list[Any] | None] = mapped_column(default=None)
    #: pairs every participant answers, the same for all, before the first question
    calibration_pairs: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: a participant whose check pass rate falls below ``min_check_pass`` is screened out
    screen_out: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    #: outcome (``completed``, ``declined``, ``screened_out``, ``timed_out``) -> the panel's
    #: code for it; an outcome without one gets the participant's own ``completion_code``
    completion_codes: Mapped[dict[str, Any]] = mapped_column(default=dict, server_default="{}")
    #: origins (``https://host[:port]``) that may frame the study's participant pages and
    #: receive their forms (a panel that shows the task in an iframe: MTurk)
    frame_origins: Mapped[list[Any]] = mapped_column(default=list, server_default="[]")
    #: seconds from enrolment, and seconds without progress, after which a participant who
    #: has not finished is ``timed_out`` (``None``: no limit)
    time_limit_s: Mapped[int | None] = mapped_column(Integer, default=None)
    inactivity_limit_s: Mapped[int | None] = mapped_column(Integer, default=None)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    closed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)


class ParticipantRow(Base):
    """One participant of a study: enrolment number, condition and their own learning session.

    ``external_id``: the recruitment panel's id of the person (``?pid=``, ``PROLIFIC_PID``...),
    unique within the study; ``panel``: the other parameters the panel appended to the link.
    The same external id coming back resumes only from the browser that joined (``resume_hash``,
    the sha256 of the secret in its cookie) or with the panel's session id of the first join.
    ``check_after``: before which learning query (by the number of learning answers given)
    each attention check is shown. ``session_id`` is ``None`` until the participant begins the
    tasks; their trials are stored as they reach them (:class:`TrialRow`).
    """

    __tablename__ = "participants"
    __table_args__ = (
        UniqueConstraint("study_id", "number", name="uq_participants_number"),
        UniqueConstraint("study_id", "external_id", name="uq_participants_external_id"),
        CheckConstraint(_in("stage", PARTICIPANT_STAGES), name="stage"),
        CheckConstraint("condition >= 0", name="condition"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    external_id: Mapped[str | None] = mapped_column(String(128), default=None)
    panel: Mapped[dict[str, Any]] = mapped_column(default=dict)
    condition: Mapped[int] = mapped_column(Integer)
    session_id: Mapped[str | None] = mapped_column(
        ForeignKey("sessions.id", ondelete="CASCADE"), unique=True, default=None)
    #: sha256 of the participant's bearer token (a new one on every return through the link)
    token_hash: Mapped[str] = mapped_column(String(64))
    #: sha256 of the resume secret kept in the joining browser's cookie (``None``: no external
    #: id, or a row from before migration 0007)
    resume_hash: Mapped[str | None] = mapped_column(String(64), default=None)
    stage: Mapped[ParticipantStage] = mapped_column(String(16), default="consent")
    check_after: Mapped[list[Any]] = mapped_column(default=list)
    completion_code: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    consented_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)
    completed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)
    #: the participant's last step forward (the join, the consent, "Begin", an answer): the
    #: study's inactivity limit counts from it
    last_active_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)
    #: when the path ended other than by completing it (timed out, returned, declined)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)

    trials: Mapped[list[TrialRow]] = relationship(
        order_by="TrialRow.number", cascade="all, delete-orphan")


class TrialRow(Base):
    """A pair a participant answers that never reaches the learner: a practice pair, or an
    attention check with its ``expected`` answer, stored when the participant reaches the step
    before it. Arrays as in :class:`QueryRow`;
    ``after_answers``: shown once the learning session has this many answers (``None``: a
    practice pair, shown before the first question)."""

    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("participant_id", "number"),
        CheckConstraint(_in("kind", TRIAL_KINDS), name="kind"),
        CheckConstraint(f"choice IS NULL OR {_in('choice', CHOICE_NAMES)}", name="choice"),
        CheckConstraint("response_ms IS NULL OR response_ms >= 0", name="response_ms"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    kind: Mapped[TrialKind] = mapped_column(String(24))
    after_answers: Mapped[int | None] = mapped_column(Integer, default=None)
    expected: Mapped[str | None] = mapped_column(String(8), default=None)
    start_state: Mapped[list[Any]]
    states: Mapped[list[Any]]
    actions: Mapped[list[Any]]
    thetas: Mapped[list[Any]]
    choice: Mapped[str | None] = mapped_column(String(8), default=None)
    response_ms: Mapped[int | None] = mapped_column(Integer, default=None)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), default=None)


class DeletionRow(Base):
    """The record that a participant's data was deleted at their request: which participant
    of which study (tpq's id and enrolment number, nothing they gave, not the panel's id), when,
    and by whom (the researcher's word for it, e.g. "the admin, by email of 3 May")."""

    __tablename__ = "deletions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"),
                                          index=True)
    participant_id: Mapped[str] = mapped_column(String(32))
    number: Mapped[int] = mapped_column(Integer)
    requested_by: Mapped[str] = mapped_column(String(200), default="")
    deleted_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class LinkKeyRow(Base):
    """A secret that signs replay links (:mod:`app.replay.signing`): the newest signs, and each
    older one still verifies for a while after the next was made. Read by the API processes
    only; never exported, never logged."""

    __tablename__ = "link_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    secret: Mapped[bytes] = mapped_column(LargeBinary(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class PredictionRow(Base):
    """The learner's posterior predictive probability that learning query ``query_index`` is
    answered "A", from the posterior it was selected with, before its answer
    (:mod:`core.predictive`): computed when first read and kept (the same stored rows give the
    same value)."""

    __tablename__ = "predictions"
    __table_args__ = (UniqueConstraint("session_id", "query_index"),
                      CheckConstraint("p_a >= 0 AND p_a <= 1", name="p_a"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id", ondelete="CASCADE"), index=True)
    query_index: Mapped[int] = mapped_column(Integer)
    p_a: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


#: when a questionnaire is shown: before the tasks (after the consent) or after them
QUESTIONNAIRE_WHEN = ("before", "after")


class QuestionnaireRow(Base):
    """A participant's answers to one of their study's questionnaires: ``answers``
    ``{question id: value}`` (text, a Likert point, or a choice), validated against the study's
    ``questions``."""

    __tablename__ = "questionnaires"
    __table_args__ = (UniqueConstraint("participant_id", "part"),
                      CheckConstraint(_in("part", QUESTIONNAIRE_WHEN), name="part"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    #: "before" or "after" the tasks (the question's ``when``)
    part: Mapped[str] = mapped_column(String(8))
    answers: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AnswerViewRow(Base):
    """How a participant answered step ``step`` (any step: practice, check or question), as
    their page measured it: whether each run was played to its end, how often the replay was
    started again, and how long the tab was hidden while the pair was shown. Each field is
    ``None`` where the page did not send it."""

    __tablename__ = "answer_views"
    __table_args__ = (UniqueConstraint("participant_id", "step"),
                      CheckConstraint("replays IS NULL OR replays >= 0", name="replays"),
                      CheckConstraint("hidden_ms IS NULL OR hidden_ms >= 0", name="hidden_ms"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    step: Mapped[int] = mapped_column(Integer)
    played_a: Mapped[bool | None] = mapped_column(Boolean, default=None)
    played_b: Mapped[bool | None] = mapped_column(Boolean, default=None)
    replays: Mapped[int | None] = mapped_column(Integer, default=None)
    hidden_ms: Mapped[int | None] = mapped_column(Integer, default=None)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

"""Request and response bodies of the study API (``/api/v1/studies``, ``/api/v1/participants``).

Participants' bodies (:class:`ParticipantPublic`, :class:`StepPublic`) never name the
condition, the selector or whether a pair is an attention check.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from app.domains import has_target
from app.sessions.schemas import (
    DomainName,
    FiniteNumber,
    RequestBody,
    ResponseMs,
    Seed,
    SessionCreate,
    TrajectoryPublic,
    UtcDatetime,
)
from app.studies.calibration import MAX_CALIBRATION_PAIRS, CalibrationPublic
from app.studies.outcomes import origin_of
from app.studies.predictive import StudyPredictive
from app.studies.questions import Part, Question, Questions
from app.studies.viewing import MAX_MIN_VIEW_S, Replays, Viewing
from core.vocabulary import Choice, StudyStatus

CheckKind = Literal["target_vs_uniform", "identical", "instructed"]

__all__ = [
    "ConditionCreate",
    "StudyCreate",
    "StudyUpdate",
    "ConditionPublic",
    "StudyPublic",
    "ParticipantSummary",
    "CurvePoint",
    "ConditionCurve",
    "StudyResults",
    "ParticipantPublic",
    "ConsentCreate",
    "StepPublic",
    "StepAnswer",
    "StepAnswered",
    "CompletionCodes",
    "ParticipantUpdate",
    "CompletionFormPublic",
    "MAX_CONDITIONS",
    "DEFAULT_MAX_ACTIVE_PARTICIPANTS",
]

#: conditions of one study (Random vs QBD vs EBC vs BALD, or a few settings of one)
MAX_CONDITIONS = 12
#: markdown texts (instructions, consent) up to this many characters
MAX_TEXT = 20_000


#: a study's cap of participants active at once unless it names one
DEFAULT_MAX_ACTIVE_PARTICIPANTS = 200
MaxActiveParticipants = Annotated[int, Field(ge=1, le=100_000)]


#: a panel's completion code: letters, digits, ``-`` and ``_``
PanelCode = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]
#: a time limit, in seconds (1 s to 30 days)
LimitS = Annotated[int, Field(ge=1, le=30 * 24 * 3600)]


class CompletionCodes(RequestBody):
    """The panel's code for each way a participant's path ends (each optional: an outcome
    without one gives the participant's own random code)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    completed: PanelCode | None = None
    declined: PanelCode | None = None
    screened_out: PanelCode | None = None
    timed_out: PanelCode | None = None


class ConditionCreate(RequestBody):
    """One condition: a selector and, optionally, overrides of the learner's settings."""

    model_config = ConfigDict(extra="forbid", strict=True)

    selector: str
    settings: dict[str, bool | int | FiniteNumber] | None = None


class StudyCreate(RequestBody):
    """A new study (``POST /api/v1/studies``, admin token)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    name: Annotated[str, Field(min_length=1, max_length=200)]
    domain: DomainName
    conditions: Annotated[list[ConditionCreate], Field(min_length=1, max_length=MAX_CONDITIONS)]
    participants_per_condition: Annotated[int, Field(ge=1, le=100_000)]
    max_queries: Annotated[int, Field(ge=1, le=1000)]
    instructions: Annotated[str, Field(max_length=MAX_TEXT)] = ""
    consent: Annotated[str, Field(max_length=MAX_TEXT)] = ""
    practice_queries: Annotated[int, Field(ge=0, le=20)] = 0
    #: attention checks per learning query (0.1: one check for every 10 questions)
    check_rate: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    seed: Seed | None = None
    #: where the completion page sends a participant, ``{code}`` standing for their code
    #: (e.g. a panel's ``https://app.prolific.com/submissions/complete?cc={code}``)
    completion_url: Annotated[str, Field(max_length=2000)] | None = None
    min_check_pass: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    #: participants who have begun and not finished, at most: beyond it the join link asks
    #: newcomers to come back later (429), so that one study cannot take every active session
    max_active_participants: MaxActiveParticipants = DEFAULT_MAX_ACTIVE_PARTICIPANTS
    #: the questionnaire's items, before the tasks or after them (:mod:`app.studies.questionnaire`)
    questions: Questions = []
    #: the attention checks' kinds, alternated in this order (``core.checks``); default: the
    #: target against uniform and identical runs where the domain has a target, else identical
    check_kinds: Annotated[list[CheckKind], Field(min_length=1, max_length=3)] | None = None
    #: a participant whose check pass rate falls below ``min_check_pass`` (judged from the
    #: second check answered on) is screened out: their path ends there
    screen_out: bool = False
    #: pairs every participant answers, the same for all, before the first question and outside
    #: the likelihood; their agreement is Krippendorff's α (:mod:`app.studies.calibration`)
    calibration_pairs: Annotated[int, Field(ge=0, le=MAX_CALIBRATION_PAIRS)] = 0
    #: seconds each pair is shown before its answer buttons and keys work (the page's rule)
    min_view_s: Annotated[float, Field(ge=0, le=MAX_MIN_VIEW_S, allow_inf_nan=False)] | None = None
    #: the panel's code per outcome (Prolific's completion codes)
    completion_codes: CompletionCodes | None = None
    #: origins that may frame the participant pages and receive their forms (MTurk)
    frame_origins: Annotated[list[str], Field(max_length=20)] = []
    #: a participant who has not finished this many seconds after joining is timed out
    time_limit_s: LimitS | None = None
    #: a participant without a step forward (an answer, the consent, "Begin") for this many
    #: seconds is timed out
    inactivity_limit_s: LimitS | None = None

    @field_validator("frame_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        out: list[str] = []
        for i, o in enumerate(v):
            origin = origin_of(o) if len(o) <= 300 else None
            if origin is None or o.rstrip("/").lower() != origin:
                raise ValueError(f"frame_origins[{i}] must be an origin, scheme://host[:port] "
                                 f"(http or https, no path), got {o!r}")
            if origin not in out:
                out.append(origin)
        return out

    @field_validator("completion_url")
    @classmethod
    def _web_url(cls, v: str | None) -> str | None:
        if v is not None and (urlsplit(v).scheme not in ("http", "https") or not urlsplit(v).netloc):
            raise ValueError(f"completion_url must be an http(s) URL, got {v!r}")
        return v

    @model_validator(mode="after")
    def _valid_conditions(self) -> StudyCreate:
        kinds = self.check_kinds or []
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"check_kinds names a kind twice: {kinds}")
        if "target_vs_uniform" in kinds and not has_target(self.domain):
            raise ValueError(f"target_vs_uniform checks show {self.domain}'s target policy "
                             "against uniform-random actions, and it has none: leave it out of "
                             "check_kinds or give the domain target weights (docs/domains.md)")
        for i, c in enumerate(self.conditions):
            try:
                self.session_body(i)
            except ValidationError as exc:
                reasons = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}"
                                    for e in exc.errors())
                raise ValueError(f"conditions[{i}] ({c.selector}): {reasons}") from None
        return self

    def session_body(self, condition: int, seed: int | None = None) -> SessionCreate:
        """The ``POST /sessions`` body of a participant in ``condition`` (validated as one)."""
        c = self.conditions[condition]
        return session_body(self.domain, c.selector, c.settings, self.max_queries, seed)


def session_body(domain: str, selector: str, settings: dict[str, Any] | None, max_queries: int,
                 seed: int | None) -> SessionCreate:
    """A person's learning session of a study's condition."""
    return SessionCreate(domain=domain, selector=selector, expert="human", seed=seed,
                         max_queries=max_queries, settings=dict(settings or {}))


class StudyUpdate(RequestBody):
    """``PATCH /api/v1/studies/{id}``: pause, resume or close; change the exclusion threshold
    or the cap of participants active at once."""

    model_config = ConfigDict(extra="forbid", strict=True)

    status: StudyStatus | None = None
    min_check_pass: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = None
    max_active_participants: MaxActiveParticipants | None = None


class ConditionPublic(BaseModel):
    index: int
    selector: str
    settings: dict[str, Any] | None
    enrolled: int
    completed: int
    target: int


class StudyPublic(BaseModel):
    id: str
    name: str
    domain: str
    status: StudyStatus
    conditions: list[ConditionPublic]
    participants_per_condition: int
    max_queries: int
    practice_queries: int
    check_rate: float
    min_check_pass: float
    seed: int
    instructions: str
    consent: str
    completion_url: str | None
    completion_codes: dict[str, str]
    frame_origins: list[str]
    time_limit_s: int | None
    inactivity_limit_s: int | None
    max_active_participants: int
    questions: list[Question] = []
    min_view_s: float | None = None
    check_kinds: list[str] = []
    screen_out: bool = False
    calibration_pairs: int = 0
    enrolled: int
    completed: int
    #: participants who have begun the tasks and not finished them
    active: int
    join_url: str
    created_at: UtcDatetime
    closed_at: UtcDatetime | None


class ParticipantSummary(BaseModel):
    """A participant as the researcher sees them (``GET /studies/{id}/results``)."""

    id: str
    number: int
    external_id: str | None
    condition: int
    selector: str
    #: ``None`` until the participant begins the tasks
    session_id: str | None
    stage: str
    session_status: str | None
    answers: int
    practice_answered: int
    checks_answered: int
    checks_passed: int
    check_pass_rate: float | None
    median_response_ms: float | None
    excluded: bool
    #: ``[[n answers, estimated return of the MAP policy], ...]``
    curve: list[tuple[int, float]]
    #: the posterior probability that this participant judges by outcomes (a hidden reward of
    #: what they see) rather than by a target policy; ``None`` where the condition's learner
    #: keeps only the paper's model (``outcome_prior`` 0) or before the first answer
    outcome_probability: float | None = None
    created_at: UtcDatetime
    completed_at: UtcDatetime | None


class CurvePoint(BaseModel):
    n_answers: int
    mean: float
    se: float | None
    count: int


class ConditionCurve(BaseModel):
    index: int
    selector: str
    participants: int
    curve: list[CurvePoint]


class StudyResults(BaseModel):
    """The dashboard's data: every participant and the per-condition curves (mean ± s.e. over
    the participants not excluded, at every number of answers where some have an estimate)."""

    study: StudyPublic
    participants: list[ParticipantSummary]
    conditions: list[ConditionCurve]
    reference_returns: dict[str, float] | None
    #: the predictive learning curves (:mod:`app.studies.predictive`)
    predictive: StudyPredictive | None = None
    #: the agreement on the calibration pairs; ``None`` without them
    calibration: CalibrationPublic | None = None


class CompletionFormPublic(BaseModel):
    """A form the page submits at the end: ``POST`` ``fields`` to ``action``."""

    action: str
    fields: dict[str, str]


class ParticipantPublic(BaseModel):
    """What a participant's page shows (``GET /api/v1/participants/{id}``)."""

    id: str
    study_name: str
    domain: str
    stage: str
    consent_html: str
    instructions_html: str
    practice_steps: int
    total_steps: int
    answered_steps: int
    #: once the path has ended (completed, declined, screened out, timed out): the code for
    #: that outcome, the study's ``completion_url`` with it, and MTurk's submit form
    completion_code: str | None
    completion_link: str | None
    completion_form: CompletionFormPublic | None = None
    #: at the stage ``questionnaire``: which one, and its items
    questionnaire: Part | None = None
    questions: list[Question] = []
    #: seconds a pair is shown before it can be answered
    min_view_s: float | None = None


class ParticipantUpdate(RequestBody):
    """``PATCH /api/v1/studies/{id}/participants/{pid}``: mark a participant ``returned`` (they
    gave their place back on the panel); their place goes to a replacement."""

    model_config = ConfigDict(extra="forbid", strict=True)

    stage: Literal["returned"]


class ConsentCreate(RequestBody):
    model_config = ConfigDict(extra="forbid", strict=True)
    agree: bool


class StepPublic(BaseModel):
    """The pair a participant answers now: step ``step`` of ``total_steps``."""

    step: int
    total_steps: int
    practice: bool
    start_state: list[float]
    trajectories: list[TrajectoryPublic]
    replay_url: str
    #: the next step's replay, if it can be named now (the page loads it in a spare player);
    #: where the next step depends on this answer, ``…/branches`` names one per answer
    next_replay_url: str | None
    #: the next step is that pair whatever this answer (a practice pair or check, or a posed
    #: question after a check): the page may show it the moment the answer is given
    next_known: bool
    #: names the pair (:attr:`app.sessions.schemas.QueryPublic.digest`)
    digest: str
    #: an instructed-response item's instruction, shown with the pair, and the answer it asks
    #: for (``None`` for every other pair)
    instruction: str | None = None
    instructed_choice: Choice | None = None


class StepAnswer(RequestBody):
    model_config = ConfigDict(extra="forbid", strict=True)

    step: Annotated[int, Field(ge=0, le=100_000)]
    choice: Choice
    response_ms: ResponseMs
    #: how the pair was watched (:mod:`app.studies.viewing`), each optional
    played_a: bool | None = None
    played_b: bool | None = None
    replays: Replays | None = None
    hidden_ms: ResponseMs | None = None

    def viewing(self) -> Viewing:
        return Viewing(played_a=self.played_a, played_b=self.played_b, replays=self.replays,
                       hidden_ms=self.hidden_ms)


class StepAnswered(BaseModel):
    step: int
    choice: Choice
    answered_steps: int
    stage: str

"""Request (``XCreate``) and response (``XPublic``) bodies of the REST API (``/api/v1``)."""

from __future__ import annotations

from dataclasses import fields
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from app.domains import check_domain, get_domain
from app.sessions.predictive_public import PredictivePublic
from app.sessions.storable import value_problem
from core.learner import AutomatedExpert, LearnerConfig, make_selector, parse_noise
from core.model import SETTING_RANGES
from core.selector_registry import selector_entry
from core.vocabulary import Choice, ExpertKind, SessionStatus

__all__ = ["RequestBody", "SessionCreate", "SessionPublic", "SessionCreated",
           "TrajectoryPublic", "QueryPublic", "BranchPublic", "BranchesPublic",
           "AnswerCreate", "AnswerPublic", "PolicyPublic", "ReferenceReturns",
           "SnapshotPublic", "Provisional", "QueryExport", "ExportPublic", "Preparing"]


def _as_utc(value: datetime) -> datetime:
    # SQLite hands back naive datetimes; they were written in UTC
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _known_domain(v: str) -> str:
    return check_domain(v)


UtcDatetime = Annotated[datetime, AfterValidator(_as_utc)]
FiniteNumber = Annotated[float, Field(allow_inf_nan=False)]
#: a domain's name (built-in, plugin or ``gymnasium:<env id>``: :func:`app.domains.check_domain`) (a session's, a study's)
DomainName = Annotated[str, AfterValidator(_known_domain)]
#: the seed of every random choice (a session's, a study's)
Seed = Annotated[int, Field(ge=0, le=2**63 - 1)]
#: milliseconds from showing a pair to its answer (at most a week)
ResponseMs = Annotated[int, Field(ge=0, le=7 * 24 * 3600 * 1000)]
#: the most work one learning step of a session may ask for, in policy evaluations
#: (:meth:`core.model.LearnerConfig.step_work`): about 15-25 s of one core at the 2-3e9 per
#: second measured here (``tpq bench posterior``: Bicycle's resample at 50 answers is 1.1e10 in
#: 3.3 s with the paper's HMC, 1.4e10 in 5.5 s with its default SMC engine), so that no session
#: holds a learner process for longer than that; Bicycle's defaults pass up to 173 queries
MAX_STEP_WORK = 50_000_000_000
#: bound of the elements of any one array a session's learner builds (float64: 800 MB), so that
#: settings cannot make the server run out of memory
MAX_ARRAY_ELEMENTS = 100_000_000


class RequestBody(BaseModel):
    """The base of every request body: no unknown fields, no type coercion, and no value that
    either database cannot store (:mod:`app.sessions.storable`: NUL, lone surrogates, integers beyond
    64 bits, in any field at any depth), refused with a 422 that names the field."""

    model_config = ConfigDict(extra="forbid", strict=True)

    @field_validator("*", mode="after")
    @classmethod
    def _storable(cls, value: Any) -> Any:
        # after each field's own validation, so that its own messages come first; a nested
        # body (a model, which value_problem passes over) has checked its own fields
        if (problem := value_problem(value)) is not None:
            raise PydanticCustomError("unstorable", "{problem}", {"problem": problem})
        return value


class SessionCreate(RequestBody):
    """A new session. ``settings`` override fields of the domain's ``LearnerConfig``."""

    model_config = ConfigDict(extra="forbid", strict=True)

    domain: DomainName
    selector: str = "qbd"
    expert: ExpertKind = "human"
    #: the automated expert's answer noise: a name of ``core.expert.NOISE_PRESETS``, or
    #: ``name:value`` with its parameter (``core.expert.parse_noise``)
    expert_noise: str = "probit"
    #: seed of every random choice of the session; drawn by the server if omitted
    seed: Seed | None = None
    max_queries: Annotated[int, Field(ge=1, le=10_000)] = 50
    settings: dict[str, bool | int | FiniteNumber] = Field(
        default_factory=dict,
        description="overrides of the domain's learner defaults, each within its range; "
        f"together they may ask for at most {MAX_STEP_WORK:.0e} policy evaluations in any "
        "part of one learning step (the 422 names the part and the settings that raised it)",
        json_schema_extra=lambda schema: schema.update(_settings_schema()),
    )

    @field_validator("selector")
    @classmethod
    def _known_selector(cls, v: str) -> str:
        return selector_entry(v).name

    @field_validator("expert_noise")
    @classmethod
    def _known_noise(cls, v: str) -> str:
        parse_noise(v)
        return v

    @model_validator(mode="after")
    def _valid_settings(self) -> SessionCreate:
        domain = get_domain(self.domain)
        if self.expert == "automated" and not domain.has_target:
            raise ValueError(f"the automated expert answers by a target policy, and {self.domain} "
                             "has none: give it target weights (docs/domains.md, "
                             "TPQ_GYMNASIUM_TARGETS) or teach it as a person (expert: human)")
        config = self.learner_config()
        if self.expert == "automated":  # a judge the domain cannot serve, named now
            AutomatedExpert(domain, config, self.expert_noise)
        make_selector(self.selector, domain, config)  # a selector it cannot serve, named now
        sizes = config.array_sizes(domain, self.max_queries)
        for part, size in sizes.items():
            if size > MAX_ARRAY_ELEMENTS:
                raise ValueError(
                    f"these settings make {part} hold {size:.3g} numbers, more than the "
                    f"{MAX_ARRAY_ELEMENTS:.0e} one session may use; lower the counts involved "
                    f"(or max_queries)"
                )
        for part, work in config.step_work(domain, self.max_queries).items():
            if work > MAX_STEP_WORK:
                defaults = LearnerConfig.for_domain(domain)
                raised = [f"{k}={v}" for k, v in self.settings.items()
                          if not isinstance(v, bool) and v > getattr(defaults, k)]
                raise ValueError(
                    f"these settings make {part} {work:.3g} policy evaluations, more than the "
                    f"{MAX_STEP_WORK:.0e} one learning step of a session may use; lower "
                    + (", ".join(raised) + " or " if raised else "") + f"max_queries={self.max_queries}"
                )
        return self

    def learner_config(self) -> LearnerConfig:
        """The learner configuration: the domain's defaults with ``settings`` on top."""
        defaults: dict[str, Any] = {f.name: f.default for f in fields(LearnerConfig)}
        overrides: dict[str, bool | int | float] = {}
        for name, value in self.settings.items():
            if name not in defaults:
                raise ValueError(
                    f"unknown learner setting {name!r}; known: {', '.join(sorted(defaults))}"
                )
            want = type(defaults[name])
            ok = isinstance(value, bool) if want is bool else (
                not isinstance(value, bool) and isinstance(value, int if want is int else (int, float))
            )
            if not ok:
                raise ValueError(f"learner setting {name!r} must be {want.__name__}, got {value!r}")
            low, high, _ = SETTING_RANGES[name]
            if want is not bool and not low <= value <= high:
                # also keeps numpy from seeing ints beyond 64 bits (else a 500)
                raise ValueError(
                    f"learner setting {name!r} must lie in [{low:g}, {high:g}], got {value!r}"
                )
            if want is float and not isinstance(value, float):
                try:  # an integer for a real setting: numpy cannot take one beyond 64 bits
                    value = float(value)
                except OverflowError:
                    raise ValueError(f"learner setting {name!r} is too large: {value!r}") from None
            overrides[name] = value
        return LearnerConfig.for_domain(get_domain(self.domain), **overrides)


def _settings_schema() -> dict[str, Any]:
    """The JSON schema of ``SessionCreate.settings``: every learner setting with its type, range
    and meaning (the defaults depend on the domain: ``LearnerConfig.for_domain``)."""
    types = {bool: "boolean", int: "integer", float: "number"}
    props: dict[str, Any] = {}
    for f in fields(LearnerConfig):
        low, high, what = SETTING_RANGES[f.name]
        prop: dict[str, Any] = {"type": types[type(f.default)], "description": what,
                                "default": f.default}
        if type(f.default) is not bool:
            prop |= {"minimum": low, "maximum": high}
        props[f.name] = prop
    return {"type": "object", "properties": props, "additionalProperties": False}


class SessionPublic(BaseModel):
    id: str
    domain: str
    selector: str
    expert: ExpertKind
    expert_noise: str
    seed: int
    max_queries: int
    #: ``active`` | ``finished`` | ``failed`` (then ``error`` says why)
    status: SessionStatus
    #: how many queries have been answered (skips included)
    answers: int
    #: the query waiting for an answer; ``null`` while the next one is being prepared or at the end
    current_query_id: int | None
    settings: dict[str, Any]
    #: K, steps per run of its queries (``settings.segment_length``, else the domain's own)
    segment_length: int | None
    error: str | None
    created_at: UtcDatetime
    finished_at: UtcDatetime | None


class SessionCreated(SessionPublic):
    #: send as ``Authorization: Bearer <token>`` on every later call; shown only once
    token: str


class TrajectoryPublic(BaseModel):
    #: ``(K+1, S)``: s_0 .. s_K
    states: list[list[float]]
    #: ``(K,)`` action indices, ``-1`` once terminal; a Box's ``(K, U)`` draws, ``null`` once terminal
    actions: list[int] | list[list[float | None]]


class QueryPublic(BaseModel):
    id: int
    index: int
    #: ``(S,)``
    start_state: list[float]
    #: trajectory 0 is A, 1 is B
    trajectories: list[TrajectoryPublic]
    created_at: UtcDatetime
    #: a signed link (``…/replay.viser?exp=…&sig=…``, minutes long) to this query's replay,
    #: for clients that cannot send headers (the viser client); ``null`` in the export
    replay_url: str | None = None
    #: the same for the replay of the query after this one (held open until it exists)
    next_replay_url: str | None = None
    #: names the pair of runs (a hash of both trajectories' states): a page that showed a
    #: branch's replay ahead of the answer checks with it that the query stored is that one
    digest: str = ""


class BranchPublic(BaseModel):
    """The next query as prepared for one answer, before it is given (a speculation)."""

    #: a signed link to its replay
    replay_url: str
    #: its :attr:`QueryPublic.digest`, to match against the query stored after the answer
    digest: str


class BranchesPublic(BaseModel):
    """The next query prepared for each of the answers "A" and "B" (``null`` while it is not,
    or where this process does not prepare it: an API replica without a learner)."""

    A: BranchPublic | None = None
    B: BranchPublic | None = None


class AnswerCreate(RequestBody):
    model_config = ConfigDict(extra="forbid", strict=True)

    choice: Choice
    #: milliseconds from showing the query to the answer
    response_ms: ResponseMs


class AnswerPublic(BaseModel):
    query_id: int
    index: int
    choice: Choice
    response_ms: int
    answered_at: UtcDatetime


class InferredNoise(BaseModel):
    """The response noise c the learner infers with θ (``noise_log_sd`` > 0), over the draws:
    in units of f, as σ_r is (the automated expert's ``probit:σ`` answers with c = σ)."""

    median: float
    q10: float
    q90: float


class JudgePublic(BaseModel):
    """Which kind of person the answers point to, where the learner keeps both models of a
    person (``outcome_prior`` > 0, ``docs/learner.md``): one who compares each run with what a
    target policy would do (the paper's model), or one who prefers the run that does better by
    a hidden reward of what they see (the outcome model)."""

    #: the posterior probability that this person judges by outcomes
    outcome_probability: float
    #: the model the reported policy comes from: ``target`` or ``outcome`` (the more probable)
    reported: Literal["target", "outcome"]
    #: the posterior probability that, judging by outcomes, this person looks past the shown
    #: steps to where each run leads; None where the learner keeps only the shown steps
    #: (``outcome_ahead_prior`` 0)
    looks_ahead: float | None = None
    #: the outcome model's reward: the posterior mean weight of each term of the domain's
    #: reward basis (what one sees, per step; ``absorbed``: a step spent in a terminal state)
    reward: dict[str, float]


class Diagnostics(BaseModel):
    """How the posterior of ``n_answers`` answers was computed."""

    #: ``hmc`` (HMC on the importance-sampling surrogate) or ``smc`` (sequential Monte Carlo)
    engine: str
    #: mean acceptance of HMC's transitions or of SMC's rejuvenating moves
    acceptance: float
    #: HMC: effective sample size of the draws; SMC: effective number of particles after the
    #: reweighting by the new answers (1 … n_particles)
    ess: float
    seconds: float
    n_answers: int
    #: the inferred response noise; None where the learner's c is fixed (the default)
    noise: InferredNoise | None = None


class ReferenceReturns(BaseModel):
    """The two ends of the scale a return is read on: the domain's built-in target policy and
    a uniformly random one, each averaged over ``episodes`` episodes from P0."""

    target: float
    uniform: float
    episodes: int


class PolicyPublic(BaseModel):
    session_id: str
    domain: str
    n_answers: int  # answers the posterior is conditioned on
    theta: list[list[float]]  # the MAP's (A, F): softmax; a Box's Gaussian mean θφ, (U, F)
    policy: Literal["softmax", "gaussian"] = "softmax"
    action_names: list[str]
    #: mean return of ``eval_episodes`` episodes of the MAP policy; ``null`` until evaluated
    estimated_return: float | None
    return_std: float | None
    eval_episodes: int
    #: ``null`` until estimated (once per domain and server, after the first evaluation)
    reference_returns: ReferenceReturns | None = None
    diagnostics: Diagnostics
    #: a signed link (minutes long) to an episode of this policy (``…/policy/replay.viser``)
    replay_url: str | None = None
    #: which kind of person the answers point to; ``null`` where the learner keeps only the
    #: paper's model (``outcome_prior`` 0, the default)
    judge: JudgePublic | None = None
    #: the predictive learning curve: how well the learner predicted each answer before it
    predictive: PredictivePublic | None = None


class SnapshotPublic(BaseModel):
    n_answers: int
    map_theta: list[list[float]]
    acceptance: float
    ess: float
    seconds: float
    estimated_return: float | None
    return_std: float | None
    created_at: UtcDatetime
    #: the inferred response noise; None where the learner's c is fixed (the default)
    noise: InferredNoise | None = None
    #: the posterior probability that the person judges by outcomes; None without that model
    outcome_probability: float | None = None
    #: ``Posterior.to_dict()`` as stored (``"format": 2``; a snapshot stored before that
    #: format has no ``"format"`` key: ``core.model.Posterior.from_dict`` reads both); only with
    #: ``?posterior=true``
    posterior: dict[str, Any] | None = None


class Provisional(BaseModel):
    """A query posed before the sampler had taken in every answer: selected from posterior
    ``base_answers`` reweighted by the answers since (importance resampling)."""

    base_answers: int
    #: effective number of distinct draws left by the reweighting (1 … number of draws)
    weight_ess: float


class QueryExport(QueryPublic):
    #: ``(2, A, F)``: the policies that made trajectories A and B
    thetas: list[list[list[float]]]
    #: ``null``: selected from the posterior after all earlier answers
    provisional: Provisional | None = None
    answer: AnswerPublic | None


class ExportPublic(BaseModel):
    session: SessionPublic
    queries: list[QueryExport]
    snapshots: list[SnapshotPublic]


class Preparing(BaseModel):
    """Body of a 202: the thing asked for is being computed; poll again."""

    status: Literal["preparing"] = "preparing"
    detail: str

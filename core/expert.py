"""The automated expert: answers TPQs as the response model says a person with target θ* would.

It estimates d(ξ_A, θ*) and d(ξ_B, θ*) with its own rollouts of θ* and answers
y ~ Bernoulli(Φ(f*/σ_r)) (``"probit"``), or noiselessly y = 1[f* > 0] (``"noiseless"``).
Presets after B-Pref (Lee et al. 2021), with d standing in for B-Pref's segment return:

- ``"mistake"``: noiseless, then the answer flipped with probability 0.1;
- ``"equal"``: noiseless, but "equal" when |f*| < 0.1 σ_r (the runs are about as close);
- ``"skip"``: noiseless, but "skip" when both runs are far from the target's behaviour
  (min(d_A, d_B) above the 90th percentile of what two runs of θ* itself differ by).

and a judge that ignores θ*, as a person who prefers what looks better:

- ``"reward"``: the run with the higher task reward over the query's K steps
  (:func:`core.rollout.trajectory_returns`; B-Pref's oracle), "equal" when both earn the same.
  The paper's learner still models answers as comparisons with a target policy's runs, so this
  is a misspecified expert for it.
- ``"progress"``: the run that does better over the K steps shown by what a person watching
  sees as progress (``Domain.progress``: the swing's energy, how upright, the foot's height),
  its mean over the shown states s_1..s_K; "equal" on a tie.
- ``"reward_ahead"``, ``"progress_ahead"``: the same judges looking past the K steps shown to
  where each run is heading: each run's own policy (the query's θ_A, θ_B) is continued from its
  last state to the episode's end (T steps in all, :data:`AHEAD_ROLLOUTS` continuations each),
  and the judge compares the whole episode's reward or mean progress. ``reward`` and
  ``progress`` are their myopic forms.

A preset may carry its parameter after a colon (:func:`parse_noise`): ``"probit:3"`` answers with
σ_r = 3 whatever the learner assumes, ``"mistake:0.2"`` flips 20 % of the answers,
``"equal:0.5"`` says "equal" below 0.5 σ_r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.domains.base import Domain
from core.likelihood import dissimilarity, expected_dissimilarity, response_probability
from core.model import LearnerConfig, Query
from core.rollout import rollout, trajectory_returns

__all__ = ["NOISE_PRESETS", "NOISE_PARAMETERS", "JUDGES", "AHEAD_ROLLOUTS", "AutomatedExpert",
           "parse_noise", "judged_values"]

NOISE_PRESETS = ("probit", "noiseless", "mistake", "equal", "skip", "reward", "progress",
                 "reward_ahead", "progress_ahead")
#: the judges that ignore θ* and prefer the run that does better by what they see
JUDGES = ("reward", "progress", "reward_ahead", "progress_ahead")
#: continuations of each run's policy an ``_ahead`` judge averages over
AHEAD_ROLLOUTS = 8
#: the presets that take a parameter (``"name:value"``): what it sets and its range (low, high]
#: (the flip rate from 0 inclusive)
NOISE_PARAMETERS: dict[str, tuple[str, float, float]] = {
    "probit": ("the expert's response noise σ_r", 0.0, 1e3),
    "mistake": ("the share of answers flipped", 0.0, 0.5),
    "equal": ("the margin |f*| / σ_r below which the answer is 'equal'", 0.0, 10.0),
}


def parse_noise(spec: str) -> tuple[str, float | None]:
    """``"name"`` or ``"name:value"`` -> (a name of :data:`NOISE_PRESETS`, the value or None).

    Raises ``ValueError`` naming the bad part: an unknown name, a parameter on a preset that
    takes none, a value that is not a number or is outside :data:`NOISE_PARAMETERS`' range."""
    name, colon, text = str(spec).partition(":")
    if name not in NOISE_PRESETS:
        raise ValueError(f"unknown expert noise {spec!r}; known: {', '.join(NOISE_PRESETS)} "
                         f"(with a parameter: {', '.join(p + ':VALUE' for p in NOISE_PARAMETERS)})")
    if not colon:
        return name, None
    if name not in NOISE_PARAMETERS:
        raise ValueError(f"expert noise {name!r} takes no parameter, got {spec!r}")
    what, low, high = NOISE_PARAMETERS[name]
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"expert noise {spec!r}: {text!r} is not a number ({what})") from None
    ok = (low <= value <= high) if name == "mistake" else (low < value <= high)
    if not (np.isfinite(value) and ok):
        raise ValueError(f"expert noise {spec!r}: {what} must be in "
                         f"{'[' if name == 'mistake' else '('}{low:g}, {high:g}], got {value:g}")
    return name, value


@dataclass(frozen=True)
class AutomatedExpert:
    domain: Domain
    config: LearnerConfig
    noise: str = "probit"
    mistake_rate: float = 0.1
    equal_margin: float = 0.1
    theta: np.ndarray | None = None  # defaults to the domain's target θ*

    def __post_init__(self) -> None:
        kind, _ = parse_noise(self.noise)
        if kind in ("progress", "progress_ahead"):
            try:
                self.domain.progress(self.domain.sample_start(1, np.random.default_rng(0)))
            except NotImplementedError:
                raise ValueError(f"the judge {kind!r} needs the visible progress of "
                                 f"{self.domain.name}, which declares none "
                                 "(Domain.progress)") from None
        if kind.endswith("_ahead") and self.domain.stateful:
            raise ValueError(f"the judge {kind!r} continues runs from their last state, which "
                             f"{self.domain.name} cannot be started from")

    @property
    def kind(self) -> str:
        """The preset's name, without its parameter."""
        return parse_noise(self.noise)[0]

    def _parameter(self, name: str, default: float) -> float:
        kind, value = parse_noise(self.noise)
        return value if kind == name and value is not None else default

    @property
    def sigma_r(self) -> float:
        """The expert's own response noise: ``"probit:σ"``'s, else the config's σ_r."""
        return self._parameter("probit", self.config.sigma_r)

    @property
    def target(self) -> np.ndarray:
        return self.domain.target_theta if self.theta is None else np.asarray(self.theta)

    def distances(self, query: Query, rng: np.random.Generator) -> np.ndarray:
        """(d(ξ_A, θ*), d(ξ_B, θ*)) estimated with ``config.expert_rollouts`` rollouts."""
        d = expected_dissimilarity(self.domain, self.target[None], query.start[None],
                                   query.states[None], query.actions[None],
                                   self.config.expert_rollouts, rng, self.config.scale(self.domain))
        return d[0, 0]

    def answer(self, query: Query, rng: np.random.Generator) -> str:
        """One of "A", "B", "equal", "skip"."""
        kind = self.kind
        if kind in JUDGES:
            v_a, v_b = judged_values(self.domain, kind, query, rng)
            return "A" if v_a > v_b else "B" if v_b > v_a else "equal"
        d_a, d_b = self.distances(query, rng)
        f_star = d_b - d_a
        if kind == "probit":
            return "A" if rng.random() < response_probability(d_a, d_b, self.sigma_r) else "B"
        choice = "A" if f_star > 0 else "B"
        if kind == "mistake" and rng.random() < self._parameter("mistake", self.mistake_rate):
            return "B" if choice == "A" else "A"
        margin = self._parameter("equal", self.equal_margin)
        if kind == "equal" and abs(f_star) < margin * self.config.sigma_r:
            return "equal"
        if kind == "skip" and min(d_a, d_b) > self._self_spread(query, rng):
            return "skip"
        return choice

    def _self_spread(self, query: Query, rng: np.random.Generator) -> float:
        """90th percentile of f between two runs of θ* from the query's start."""
        d, K = self.domain, query.states.shape[-2] - 1
        r = rollout(d, self.target, query.start[None], 2 * 16, K, rng)
        s, a = r.states[0, 0], r.actions[0, 0]
        f = dissimilarity(d, s[:16], a[:16], s[16:], a[16:], self.config.scale(d))
        return float(np.quantile(f, 0.9))


def judged_values(domain: Domain, judge: str, query: Query,
                  rng: np.random.Generator) -> np.ndarray:
    """What the judge ``judge`` (one of :data:`JUDGES`) sees in runs A and B of ``query`` ->
    ``(2,)``, higher better (module doc)."""
    K = query.states.shape[-2] - 1
    if judge == "reward":
        return trajectory_returns(domain, query.states, query.actions)
    if judge == "progress":
        return _mean_progress(domain, query.states[:, 1:])
    if judge not in ("reward_ahead", "progress_ahead"):
        raise ValueError(f"unknown judge {judge!r}; known: {', '.join(JUDGES)}")
    if domain.stateful:
        raise ValueError(f"the judge {judge!r} continues runs from their last state, which "
                         f"{domain.name} cannot be started from")
    rest = max(domain.T - K, 0)
    r = rollout(domain, query.thetas, query.states[:, -1][:, None], AHEAD_ROLLOUTS, rest, rng)
    states, actions = r.states[:, 0], r.actions[:, 0]  # (2, N, rest + 1, S), (2, N, rest)
    if judge == "reward_ahead":
        shown = trajectory_returns(domain, query.states, query.actions)
        return shown + trajectory_returns(domain, states, actions).mean(axis=1)
    shown = _mean_progress(domain, query.states[:, 1:]) * K
    later = _mean_progress(domain, states[:, :, 1:].reshape(2, -1, states.shape[-1])) * rest
    return (shown + later) / (K + rest)


def _mean_progress(domain: Domain, states: np.ndarray) -> np.ndarray:
    """``Domain.progress`` averaged over ``states (2, n, S)`` per run -> ``(2,)``."""
    S = states.shape[-1]
    return domain.progress(states.reshape(-1, S)).reshape(len(states), -1).mean(axis=1)

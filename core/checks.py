"""Pairs of runs whose answer the learner never sees: practice pairs and attention checks.

A study (``docs/studies.md``) shows each participant a few of these among the learner's own
queries. They are built here, from the domain alone and a random stream, and never reach the
likelihood.

- A *practice pair*: what the Random selector would ask (a start of P̂0, two policies drawn
  from the prior); no answer is expected.
- An *attention check* whose answer is known from the domain itself:

  - ``"target_vs_uniform"``: the domain's target policy against the uniform-random policy from
    the same start. Of ``candidates`` starts, the one where they differ most is taken: the
    largest margin of task reward over the K steps, ties (Mountain Car earns −1 a step either
    way) broken by how much farther the uniform run is from the target's behaviour (the
    dissimilarity d of the response model). Expected: the target's side.
  - ``"identical"``: one run of a prior policy shown on both sides. Expected: ``"equal"``.
    Needs no target policy.
  - ``"instructed"``: an instructed-response item: a practice pair shown with an instruction of
    the answer to give ("please answer *Can't tell* for this pair"), the answer drawn from
    A, B and "equal". Expected: that answer. Needs no target policy.

A study alternates the kinds it names (:func:`check_kind`); by default those the domain
allows of ``target_vs_uniform`` and ``identical`` (:func:`default_check_kinds`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.domains.base import Domain
from core.likelihood import expected_dissimilarity
from core.model import LearnerConfig, Query
from core.rollout import rollout, trajectory_returns
from core.vocabulary import TRIAL_KINDS

__all__ = ["CHECK_KINDS", "KnownPair", "practice_pair", "attention_check", "check_kind",
           "default_check_kinds", "INSTRUCTED_CHOICES", "instruction"]

#: target_vs_uniform, identical, instructed
CHECK_KINDS = tuple(k for k in TRIAL_KINDS if k not in ("practice", "calibration"))
#: the answers an instructed-response item may ask for
INSTRUCTED_CHOICES = ("A", "B", "equal")
_NAMES = {"A": "A is better", "B": "B is better", "equal": "Can't tell"}


def instruction(expected: str) -> str:
    """What the page shows with an instructed-response item asking for ``expected``."""
    return (f"Attention check: for this pair, please answer \u201c{_NAMES[expected]}\u201d, "
            "whatever you see.")


def default_check_kinds(has_target: bool) -> tuple[str, ...]:
    """The kinds a study alternates unless it names its own: both of the paper-free kinds'
    ``target_vs_uniform`` and ``identical`` where the domain has a target, else ``identical``
    alone."""
    return ("target_vs_uniform", "identical") if has_target else ("identical",)


@dataclass(frozen=True)
class KnownPair:
    """A pair of runs shown outside the learning: ``query`` as the learner's queries are (its
    ``thetas`` the policies that made the runs), ``expected`` the answer that passes a check
    (``None`` for practice), ``kind`` one of ``"practice"`` and :data:`CHECK_KINDS`."""

    query: Query
    kind: str
    expected: str | None


def check_kind(number: int, kinds: tuple[str, ...] = CHECK_KINDS[:2]) -> str:
    """The kind of a participant's check number ``number`` (0, 1, ...): ``kinds`` alternate."""
    return kinds[number % len(kinds)]


def practice_pair(domain: Domain, config: LearnerConfig, rng: np.random.Generator) -> KnownPair:
    """Two prior policies' runs from one start of P̂0."""
    start = domain.sample_query_start(1, rng)
    thetas = config.sample_prior(domain, 2, rng)
    r = rollout(domain, thetas, start, 1, domain.K, rng)
    query = Query(start[0], r.states[:, 0, 0], r.actions[:, 0, 0], thetas)
    return KnownPair(query, "practice", None)


def attention_check(domain: Domain, config: LearnerConfig, kind: str,
                    rng: np.random.Generator, candidates: int = 16) -> KnownPair:
    """An attention check of ``kind`` (one of :data:`CHECK_KINDS`)."""
    if kind not in CHECK_KINDS:
        raise ValueError(f"unknown check kind {kind!r}; expected one of {CHECK_KINDS}")
    if candidates < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates}")
    K = domain.K
    if kind == "instructed":
        pair = practice_pair(domain, config, rng).query
        return KnownPair(pair, kind, INSTRUCTED_CHOICES[int(rng.integers(3))])
    if kind == "target_vs_uniform" and not domain.has_target:
        raise ValueError("a target-vs-uniform check needs the domain's target policy")
    if kind == "identical":
        pair = practice_pair(domain, config, rng).query
        states = np.repeat(pair.states[:1], 2, axis=0)
        actions = np.repeat(pair.actions[:1], 2, axis=0)
        thetas = np.repeat(pair.thetas[:1], 2, axis=0)
        return KnownPair(Query(pair.start, states, actions, thetas), kind, "equal")
    starts = domain.sample_query_start(candidates, rng)  # (C, S)
    thetas = np.stack([domain.target_theta, np.zeros(domain.theta_shape)])  # target, uniform
    r = rollout(domain, thetas, starts, 1, K, rng, uniform=np.array([False, True]))
    states, actions = r.states[:, :, 0], r.actions[:, :, 0]  # (2, C, K+1, S), (2, C, K[, U])
    returns = trajectory_returns(domain, states, actions)  # (2, C)
    d = expected_dissimilarity(domain, domain.target_theta[None], starts,
                               states.transpose(1, 0, 2, 3), np.swapaxes(actions, 0, 1),
                               config.expert_rollouts, rng, config.scale(domain))[0]  # (C, 2)
    best = int(np.lexsort((-(d[:, 1] - d[:, 0]), -(returns[0] - returns[1])))[0])
    target_side = int(rng.integers(2))  # 0: the target's run is A
    order = [0, 1] if target_side == 0 else [1, 0]
    query = Query(starts[best], states[order, best], actions[order, best], thetas[order])
    return KnownPair(query, kind, "AB"[target_side])

"""The interface every benchmark domain implements.

A domain is a vectorised simulator of an MDP over a batch of states. Arrays are always laid out
batch-first: ``states`` is ``(n, S)`` float64, ``actions`` is ``(n,)`` int64 holding indices into
:attr:`Domain.action_values` (``(A, U)`` float64, the real vectors used for distances). A domain
with a Box action space (:attr:`Domain.action_box`) takes ``actions (n, U)`` float64 instead,
already clipped to the Box, and its policies are linear-Gaussian (:mod:`core.policy`).

Episodes end in an absorbing *terminal* state (a failure or a goal). :mod:`core.rollout` freezes a
terminal state and stops stepping it; the domain itself only says which states are terminal and
what a step from a live state does. A single system is a batch of one: there is exactly one
dynamics implementation per domain.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from core.policy import BoxActions

__all__ = ["Domain", "Simulator", "check_states", "check_actions", "polynomial_map"]


class Simulator(Protocol):
    """What :meth:`Domain.simulator` returns: a domain itself, or an object that steps the
    batch it was made for."""

    def step(self, states: np.ndarray, actions: np.ndarray,
             rng: np.random.Generator) -> np.ndarray: ...


class Domain(ABC):
    """Abstract base of the benchmark domains.

    Subclasses set the class attributes and implement the abstract methods. Instances hold only
    immutable parameters: they are safe to share between threads and processes.
    """

    # the attributes below are class attributes of the built-in domains; a Gymnasium domain
    # (core.domains.gym_adapter) sets them per instance, so they are not typed ClassVar
    #: registry name, e.g. ``"mountain_car"``
    name: str
    #: one name per state dimension, ``len == S``
    state_names: tuple[str, ...]
    #: one name per action, ``len == A``
    action_names: tuple[str, ...]
    #: query length K of the paper (steps per TPQ trajectory): the domain's own, which a
    #: session may change within :attr:`K_range` (:meth:`with_segment_length`)
    K: int
    #: evaluation horizon T (steps per episode)
    T: int
    #: the query lengths ``(low, high)`` a session may choose (``LearnerConfig.segment_length``),
    #: both included; ``None``: 1..T (a domain narrows it where its model holds only for some K)
    K_bounds: tuple[int, int] | None = None
    #: seconds of simulated time per step (used for real-time replay)
    dt: float
    #: steps a whole batch with array operations. False for a domain that steps its systems one
    #: by one (the pymunk domains, 65-70x slower per state-step, ``bench/results/rollouts.json``):
    #: the learner's defaults then keep HMC, whose likelihood reuses a few reference rollouts,
    #: where the SMC engine rolls out every candidate afresh (``LearnerConfig.for_domain``)
    vectorised: bool = True
    #: the systems of a batch live in objects that can only go on from where they are (a
    #: Gymnasium environment started from a reset seed): :mod:`core.rollout` then steps a batch
    #: through :meth:`simulator` from its starts, every row every step, and :meth:`step` on an
    #: arbitrary state may refuse
    stateful: bool = False
    #: names of the terms of the reward basis ψ(s, a, s') (:meth:`reward_basis`): what a person
    #: watching a run can see, on which the outcome response model (:mod:`core.outcome`) learns
    #: a reward r_w = w·ψ. ``()``: the domain declares none, and the outcome model refuses it.
    #: :mod:`core.outcome` adds one term, ``absorbed``, 1 for a step spent in a terminal state
    reward_basis_names: tuple[str, ...] = ()
    #: the Box of a continuous action space and its policies' fixed σ, or ``None`` for discrete
    #: actions (softmax policies). With a Box, :attr:`action_names` names its U dimensions, so
    #: :attr:`theta_shape` is ``(U, F)``; :attr:`action_values` is unused
    action_box: BoxActions | None = None

    # ---- what a person is told of it: the REST API (``GET /api/v1/domains``) and the page ------
    #: what the page calls it, e.g. ``"Mountain Car"`` (empty: its :attr:`name`)
    title: str = ""
    #: what the task is, one sentence (empty: the first line of the class's docstring)
    description: str = ""
    #: what to look for in a replay of its runs, shown beside each query
    replay_note: str = ""
    #: what the return of :meth:`reward` adds up, in words (shown with the learned policy's one)
    return_note: str = ""
    #: the name of the domain whose task this one simulates another way (the pymunk variants):
    #: the page offers it among that one's variants
    variant_of: str | None = None
    # a domain that draws its own replays also has ``replay_drawing(states (K+1, S), color) ->
    # core.drawing.Drawing`` (every built-in domain does; app.replay.poses.drawing has the rest)

    # ---- query length -------------------------------------------------------------------------
    @property
    def K_range(self) -> tuple[int, int]:
        """The query lengths ``(low, high)`` a session may choose, both included: the domain's
        :attr:`K_bounds`, else 1..T."""
        return self.K_bounds if self.K_bounds is not None else (1, int(self.T))

    def with_segment_length(self, k: int) -> Domain:
        """This domain as a session whose queries show ``k`` steps sees it: a copy whose
        :attr:`K` is ``k`` and whose every other parameter is this one's (0, or this domain's
        own K: the domain itself). Everything that reads K (the selectors' runs, attention
        checks, the outcome model's steps ahead T − K, cost estimates) then uses ``k``; what
        does not depend on K (P0, P̂0, the features and their scales) is unchanged. A
        declared :attr:`reward_basis_scale`, a measurement at the domain's own K, is measured
        again at ``k``. ``ValueError`` for a ``k`` outside :attr:`K_range`."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise ValueError(f"segment_length must be an integer number of steps, got {k!r}")
        k = int(k)
        if k == 0 or k == self.K:
            return self
        low, high = self.K_range
        if not low <= k <= high:
            raise ValueError(f"segment_length {k} is outside the range {low}..{high} of query "
                             f"lengths {self.name} allows (its own K is {self.K}; 0 keeps it)")
        view = copy.copy(self)
        # written to the instance's own dict: the built-in domains are frozen dataclasses, and
        # K is not one of their fields (== and hash ignore it)
        state = vars(view)
        state.setdefault("_own_K", self.K)  # a view of a view keeps the first domain's K
        state["K"] = k
        state.pop("reward_basis_scale", None)  # a cached measurement at the old K
        return view

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def continuous(self) -> bool:
        """Whether actions are vectors in :attr:`action_box` (linear-Gaussian policies) rather
        than indices of :attr:`action_values` (softmax policies)."""
        return self.action_box is not None

    @property
    def n_features(self) -> int:
        return int(self.features(np.zeros((1, self.state_dim))).shape[1])

    @property
    def theta_shape(self) -> tuple[int, int]:
        """Shape ``(A, F)`` of a softmax policy's parameters (``(U, F)``: a Gaussian's)."""
        return (self.n_actions, self.n_features)

    # ---- constants ---------------------------------------------------------------------------
    @property
    @abstractmethod
    def action_values(self) -> np.ndarray:
        """``(A, U)`` float64: the real vector of each action (for trajectory distances)."""

    @property
    @abstractmethod
    def state_scale(self) -> np.ndarray:
        """``(S,)`` float64: per-dimension scale so that position and velocity count alike."""

    @property
    def has_target(self) -> bool:
        """Whether :attr:`target_theta` exists. The automated expert, the normalised score and
        attention checks need it; a person teaching the domain does not."""
        return True

    @property
    @abstractmethod
    def target_theta(self) -> np.ndarray:
        """``(A, F)`` float64: the hand-designed target policy θ* as softmax parameters."""

    # ---- dynamics ----------------------------------------------------------------------------
    @abstractmethod
    def features(self, states: np.ndarray) -> np.ndarray:
        """φ(s): ``states (n, S)`` -> ``(n, F)`` float64."""

    @abstractmethod
    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One step from live states: ``states (n, S)``, ``actions (n,)`` int -> ``(n, S)``."""

    def simulator(self, starts: np.ndarray) -> Simulator:
        """What steps a batch that begins at ``starts (n, S)``: an object whose ``step(states,
        actions, rng)`` has :meth:`step`'s contract for exactly those ``n`` systems, in order,
        step after step. A domain that steps any state returns itself."""
        return self

    @abstractmethod
    def terminal(self, states: np.ndarray) -> np.ndarray:
        """``states (n, S)`` -> ``(n,)`` bool: absorbing (failed or goal reached)."""

    @abstractmethod
    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        """Reward of a step from live ``states (n, S)`` to ``next_states (n, S)`` -> ``(n,)``.

        Used for evaluation and by the automated expert's ``reward`` judge; never shown to
        the learner.
        """

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        """ψ of steps from ``states (n, S)`` by ``actions (n,)`` to ``next_states (n, S)`` ->
        ``(n, G)``, G = ``len(reward_basis_names)``, what one sees of each step. An action of
        ``-1`` is a step spent absorbed, whose ``next_states`` row is its frozen state
        (:func:`core.outcome.step_basis`)."""
        raise NotImplementedError(f"the domain {self.name!r} declares no reward basis")

    def progress(self, states: np.ndarray) -> np.ndarray:
        """How well a run is doing at ``states (n, S)`` as a person watching would see it ->
        ``(n,)``, higher better, a terminal state its own value (a goal the best, a fall the
        worst): the automated judges ``progress`` and ``progress_ahead``
        (:class:`core.expert.AutomatedExpert`) prefer the run that does better by it."""
        raise NotImplementedError(f"the domain {self.name!r} declares no visible progress")

    @cached_property
    def reward_basis_scale(self) -> np.ndarray:
        """``(G + 1,)``: the spread of each term of the run's partial return Ψ (the reward
        basis, then ``absorbed``) between the two runs of a query, what
        :mod:`core.outcome` divides Ψ by so that a reward weight of 1 moves a typical answer
        by one probit unit whatever the term's units. By default measured once on 256 queries
        of prior policies from P̂0 (:func:`core.outcome.measure_contrast_scale`, which rolls
        out); the built-in domains declare the rounded measurements at their own K
        (:attr:`declared_reward_basis_scale`, tests measure again), which a domain with
        another K (:meth:`with_segment_length`) measures again."""
        declared = self.declared_reward_basis_scale
        if declared is not None and self.K == vars(self).get("_own_K", self.K):
            return declared
        from core.outcome import measure_contrast_scale

        return measure_contrast_scale(self)

    @property
    def declared_reward_basis_scale(self) -> np.ndarray | None:
        """``(G + 1,)``: :attr:`reward_basis_scale` as measured at the domain's own K and
        written down, or ``None`` (measured when first needed)."""
        return None

    def terminal_reward(self, states: np.ndarray) -> np.ndarray:
        """Reward of each step spent in an absorbing state, ``(n, S)`` -> ``(n,)``."""
        return np.zeros(len(states))

    @abstractmethod
    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` episode start states from P0 -> ``(n, S)``."""

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` TPQ start states from P̂0 -> ``(n, S)``. Defaults to P0."""
        return self.sample_start(n, rng)

    def feature_map(self) -> dict[str, Any] | None:
        """:meth:`features` written out as data, for a policy file (``tpq_policy.py`` computes
        φ from it with numpy alone), or ``None`` if it cannot be (then a file's loader calls
        this domain's :meth:`features`). The one form, ``"polynomial"``: variables
        z_j = (t_j(x[index_j]) − offset_j) / scale_j of the observation x (a state row of a
        native domain), t_j the identity or a named ``transform``, and φ_f = Π_j z_j^e_fj with
        the integer exponents ``terms (F, Z)``; ``docs/domains.md``, "Policy files". Use
        :func:`polynomial_map`. A test checks it against :meth:`features` for every built-in
        domain."""
        return None

    @property
    def feature_scale(self) -> np.ndarray:
        """``(F,)`` float64: the standard deviation of each feature over P̂0's query starts (1
        for a feature that does not vary there, such as the constant).

        Measured on 4096 starts from a fixed seed, so it is a constant of the domain. A learner
        with ``feature_scaling`` puts its prior on the weights of φ_f / scale_f: in those units a
        weight of 1 moves a logit by one spread of its feature where queries start.
        """
        phi = self.features(self.sample_query_start(4096, np.random.default_rng(0)))
        sd = phi.std(axis=0)
        return np.where(sd > 0.0, sd, 1.0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def check_states(domain: Domain, states: np.ndarray, what: str = "states") -> np.ndarray:
    """Return ``states`` as a C-contiguous ``(n, S)`` float64 array or raise ``ValueError``."""
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != domain.state_dim:
        raise ValueError(
            f"{what} for {domain.name} must have shape (n, {domain.state_dim}), got {arr.shape}"
        )
    # one pass without a temporary: any inf or NaN makes the sum non-finite (a finite sum
    # that overflows only sends us to the exact test)
    if not np.isfinite(arr.sum()) and not np.all(np.isfinite(arr)):
        bad = arr[~np.all(np.isfinite(arr), axis=1)][0]
        raise ValueError(f"{what} for {domain.name} must be finite, got {bad.tolist()}")
    return np.ascontiguousarray(arr)


def check_actions(domain: Domain, actions: np.ndarray, n: int) -> np.ndarray:
    """Return ``actions`` as an ``(n,)`` int64 array of valid action indices or raise."""
    arr = np.asarray(actions)
    if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"actions for {domain.name} must be ({n},) integers, got {arr.shape} {arr.dtype}")
    if n and (arr.min() < 0 or arr.max() >= domain.n_actions):
        raise ValueError(
            f"actions for {domain.name} must lie in 0..{domain.n_actions - 1}, got {arr.min()}..{arr.max()}"
        )
    return arr.astype(np.int64, copy=False)


def polynomial_map(variables: list[tuple[str, int, float, float]], terms: list[list[int]],
                   names: list[str], *, source: str = "state",
                   transforms: dict[str, str] | None = None) -> dict[str, Any]:
    """A ``"polynomial"`` feature map (:meth:`Domain.feature_map`): ``variables`` as (name,
    index into the observation, offset, scale), one exponent row per feature in ``terms``,
    the features' ``names``; ``source``: what the observation is (``"state"``: a native
    domain's state row; ``"observation"``: a Gymnasium observation); ``transforms``: variable
    name -> transform applied before the offset (``"psi_hat"``: π − x, or −π − x when x > 0)."""
    transforms = transforms or {}
    if any(len(t) != len(variables) for t in terms) or len(terms) != len(names):
        raise ValueError("a polynomial feature map needs one exponent per variable per feature")
    return {"kind": "polynomial", "source": source,
            "variables": [{"name": n, "index": int(i), "offset": float(o), "scale": float(s),
                           "transform": transforms.get(n)} for n, i, o, s in variables],
            "terms": [[int(e) for e in t] for t in terms], "names": list(names)}

"""Any Gymnasium environment with a discrete or Box action space and a Box observation, as a
domain.

``GymnasiumDomain("CartPole-v1")`` is the domain ``gymnasium:CartPole-v1``. Gymnasium (and, for
Box2D tasks, ``box2d``) is an optional extra: ``pip install 'tpq[gymnasium]'``.

A tpq state must say everything a replay and the likelihood need, so a row of ``states`` is

=================  ====================================================================
columns            what
=================  ====================================================================
``obs_0..O-1``     the observation the environment returned
``reward``         the reward of the step that led here (0 at a start)
``terminated``     1 once the environment said ``terminated`` (absorbing, as in tpq)
``action``         the action that led here (-1 at a start); a Box's U entries as given to
                   the environment (``action_0..U-1`` when U > 1; 0 at a start)
``state_*``/seed   how to rebuild the environment: its own state vector where it has one
=================  ====================================================================

Two ways to start both runs of a query from the same state (:attr:`GymnasiumDomain.start_mode`):

- ``"state"``: the environment has a settable ``unwrapped.state`` array (the classic-control
  tasks). The last columns are that array; a step sets it and steps, so any stored state can be
  stepped again.
- ``"seed"``: no state setter (Box2D: LunarLander). The last columns are the ``reset`` seed and
  a number w of warm-up steps (below); a batch's environments are rebuilt from them and then
  stepped in order, so they are *stateful within a rollout* (:attr:`Domain.stateful`). A stored
  state after the start is only a record: a replay rebuilds it from the start and the ``action``
  column.

Episodes (P0) start at ``reset(seed=…)``. Queries (P̂0) start w ~ U{0..``warmup``} steps later,
the steps taken by uniformly random actions drawn from ``default_rng(seed)`` (a warm-up that
ends the episode stops one step before), so that queries also show the middle of an episode
(LunarLander's descent, not only its first second).

Observations: a Box of any shape that is not an image. A 1-D one is stored as it is; an N-D
one (highway-env's kinematics, ``(V, F)``) is flattened in C order, as
``gymnasium.spaces.utils.flatten`` flattens a Box, so ``obs_i`` is entry i of
``obs.reshape(-1)`` (for ``(V, F)``: vehicle ``i // F``, feature ``i % F``); everything below
(the features, ``obs_scale``, the reward basis, target weights) is on those O = prod(shape)
entries. Refused, with a message naming the space: an image (a ``uint8`` Box of shape ``(H, W)``
or ``(H, W, C)``, as Gymnasium's image wrappers take one), a Dict or Tuple space (tpq runs the
environment unwrapped, so it cannot be flattened by a wrapper; an environment class that
returns the flattened array, registered under its own id, is the way), and any other space.

Features are ``[1, obs / obs_scale]`` (``obs_scale``: the observation's spread over 256 query starts)
or a user function of the observation. Target weights are given on ``[1, obs]`` in the
environment's own units (``target_weights``) and converted; without them a domain has no target
(:attr:`has_target` false) and only a person can teach it. The episode horizon T is the
environment's ``max_episode_steps``; tpq owns it (the environments run unwrapped, without
Gymnasium's ``TimeLimit``).

A Box action space (finite bounds, one axis of U entries) has linear-Gaussian policies
(:mod:`core.policy`): a ~ N(θ φ(s), diag σ²) with the fixed σ = ``action_noise`` × (high − low),
given to the environment clipped to the Box. Its reward basis has the applied action divided
by the range in place of a discrete action's one-hot; its warm-up steps are uniform over the Box.
An environment whose own ``step`` broadcasts over a batch held in its ``state`` (Pendulum-v1,
:data:`BROADCAST_STEPS`) steps a whole batch at once in one environment.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from core.domains.base import Domain, polynomial_map
from core.policy import BoxActions

__all__ = ["GymnasiumDomain", "GYMNASIUM_PREFIX", "ACTION_NAMES", "BROADCAST_STEPS"]

GYMNASIUM_PREFIX = "gymnasium:"

#: action names of well-known environments (Gymnasium's docs); others are a0, a1, ...
ACTION_NAMES: dict[str, tuple[str, ...]] = {
    "CartPole-v1": ("push_left", "push_right"),
    "Acrobot-v1": ("torque_-1", "torque_0", "torque_+1"),
    "MountainCar-v0": ("accelerate_left", "none", "accelerate_right"),
    "LunarLander-v3": ("none", "fire_left", "fire_main", "fire_right"),
    "Pendulum-v1": ("torque",),
    "MountainCarContinuous-v0": ("force",),
    "InvertedPendulum-v5": ("force",),
}

#: environments whose own ``step`` computes a whole batch when their ``state`` holds one column
#: per system and the action one column per system (``state (D, n)``, ``action (U, n)``):
#: Gymnasium's Pendulum-v1 is array code throughout (a test checks it against one by one)
BROADCAST_STEPS = frozenset({"Pendulum-v1"})

#: σ of a Box's Gaussian policies as a share of its range, by default
ACTION_NOISE = 0.1

_META = ("reward", "terminated", "action")


def _gym() -> Any:
    try:
        import gymnasium
    except ModuleNotFoundError as exc:  # the optional extra
        raise ValueError("Gymnasium domains need the gymnasium package: "
                         "pip install 'tpq[gymnasium]' (and 'tpq[box2d]' for Box2D tasks)") from exc
    return gymnasium


class GymnasiumDomain(Domain):
    """A Gymnasium environment ``env_id`` as a tpq domain (see the module's docstring).

    - ``K``: steps per query (default 50); ``warmup``: the most warm-up steps of a query's
      start (default K).
    - ``features``: ``obs (n, O) -> (n, F)``; default ``[1, obs / obs_scale]``.
    - ``target_weights``: ``(A, 1 + O)`` softmax weights on ``[1, obs]`` in the environment's
      units (with the default features), or ``(A, F)`` on a user's ``features``.
    - ``name``: the registry name, default ``gymnasium:<env_id>``.
    - ``action_noise``: a Box's Gaussian σ as a share of its range (default 0.1).
    """

    def __init__(self, env_id: str, *, K: int = 50, warmup: int | None = None,
                 features: Callable[[np.ndarray], np.ndarray] | None = None,
                 target_weights: np.ndarray | None = None, name: str | None = None,
                 env_kwargs: dict[str, Any] | None = None,
                 action_noise: float = ACTION_NOISE) -> None:
        gym = _gym()
        try:
            if ":" in env_id:  # Gymnasium's "module:EnvId": import the module that registers it
                importlib.import_module(env_id.split(":")[0])
            spec = gym.spec(env_id.split(":")[-1])
        except Exception as exc:
            raise ValueError(f"no Gymnasium environment {env_id!r}: {exc}") from exc
        self.env_id, self.spec = env_id, spec
        self.env_kwargs = dict(env_kwargs or {})
        probe = self._make()
        space, obs_space = probe.action_space, probe.observation_space
        if isinstance(space, gym.spaces.Box):
            self.action_box: BoxActions | None = _box_actions(env_id, space, action_noise)
        elif isinstance(space, gym.spaces.Discrete):
            self.action_box = None
        else:
            raise ValueError(f"{env_id} has a {type(space).__name__} action space; tpq's "
                             "policies need a Discrete one (softmax) or a Box (Gaussian)")
        _check_observation(env_id, obs_space, gym)
        probe.reset(seed=0)
        own: Any = getattr(probe, "state", None)  # an environment's own attribute, if any
        self.start_mode = "state" if isinstance(own, np.ndarray) and own.ndim == 1 else "seed"
        #: the dtype the environment keeps its state in once stepped (MountainCarContinuous:
        #: float32, after a float64 reset): a state row that this dtype holds exactly is set
        #: in it (:meth:`_own_state`), so a step computes as the live environment's does
        self._state_dtype: Any = np.float64
        if self.start_mode == "state":
            probe.step(0 if self.action_box is None else np.asarray(
                np.clip(np.zeros(space.shape), space.low, space.high), dtype=np.float64))
            stepped: Any = getattr(probe, "state", None)
            if isinstance(stepped, np.ndarray):
                self._state_dtype = stepped.dtype
        how = ("its own state setter" if self.start_mode == "state"
               else "resetting from the same seed")
        self.description = f"Gymnasium's {env_id}; both runs of a query start by {how}"
        #: the observation's own shape; a row holds it flattened in C order (row-major, as
        #: ``gymnasium.spaces.utils.flatten`` flattens a Box): ``obs_i`` is entry i of that
        self.obs_shape: tuple[int, ...] = tuple(int(n) for n in obs_space.shape)
        self.n_obs = int(np.prod(self.obs_shape))
        hidden = ([f"state_{i}" for i in range(len(own))] if self.start_mode == "state"
                  else ["seed", "warmup"])
        self.name = name or GYMNASIUM_PREFIX + env_id
        n_act = int(space.n) if self.action_box is None else self.action_box.dim
        #: the action's columns in a row: one for a discrete action, U for a Box's
        self.n_action_columns = 1 if self.action_box is None else n_act
        acts = (("action",) if self.n_action_columns == 1
                else tuple(f"action_{i}" for i in range(n_act)))
        self.state_names = (tuple(f"obs_{i}" for i in range(self.n_obs)) + _META[:2] + acts
                            + tuple(hidden))
        names = ACTION_NAMES.get(env_id)
        self.action_names = names if names and len(names) == n_act else tuple(
            f"a{i}" for i in range(n_act))
        # the outcome model's reward basis (core.outcome): the scaled observation reached, a
        # bias and the action taken (one-hot; a Box's applied action divided by its range)
        self.reward_basis_names = (tuple(f"obs_{i}" for i in range(self.n_obs)) + ("bias",)
                                   + tuple(f"action_{a}" for a in self.action_names))
        self.K = int(K)
        self.warmup = self.K if warmup is None else int(warmup)
        self.T = int(spec.max_episode_steps or 1000)
        self.dt = 1.0 / float(probe.metadata.get("render_fps") or 50)
        # gymnasium's own array implementation (one NumPy op per step for the whole batch)
        # where there is one and the state can be set; else the live environments one by one
        self.broadcast = env_id in BROADCAST_STEPS and self.start_mode == "state"
        self.vectorised = ((bool(spec.vector_entry_point) or self.broadcast)
                           and self.start_mode == "state")
        self.stateful = self.start_mode == "seed"
        self._user_features = features
        self._feature_scale: np.ndarray | None = None
        self._local = threading.local()
        starts = self.sample_query_start(256, np.random.default_rng(0))
        sd = starts[:, : self.n_obs].std(axis=0)
        self.obs_scale = np.where(sd > 1e-12, sd, 1.0)
        self._target = None
        if target_weights is not None:
            w = np.asarray(target_weights, dtype=np.float64)
            if features is None:
                if w.shape != (n_act, 1 + self.n_obs):
                    raise ValueError(f"target weights for {self.name} must be (A, 1 + O) = "
                                     f"({n_act}, {1 + self.n_obs}) on [1, obs], got {w.shape}")
                w = w * np.concatenate([[1.0], self.obs_scale])
            if w.shape != self.theta_shape or not np.all(np.isfinite(w)):
                raise ValueError(f"target weights for {self.name} must be finite {self.theta_shape}"
                                 f", got {w.shape}")
            self._target = w

    # ---- environments --------------------------------------------------------------------
    def _make(self, render: bool = False) -> Any:
        kw = dict(self.env_kwargs, render_mode="rgb_array") if render else self.env_kwargs
        return _gym().make(self.env_id, disable_env_checker=True, **kw).unwrapped

    def _pool(self, n: int) -> list[Any]:
        """``n`` environments of this thread's pool (reused: a start fully resets one)."""
        pool = getattr(self._local, "envs", None)
        if pool is None:
            pool = self._local.envs = []
        while len(pool) < n:
            pool.append(self._make())
        return pool[:n]

    @property
    def _hidden(self) -> int:
        """The column where the environment's own state (or its seed) begins."""
        return self.n_obs + 2 + self.n_action_columns

    def _start(self, env: Any, row: np.ndarray) -> None:
        """Put ``env`` in the start state ``row (S,)``."""
        h = self._hidden
        if self.start_mode == "seed":
            self._warm_up(env, int(row[h]), int(row[h + 1]))
        else:
            env.reset(seed=0)
            env.state = self._own_state(row[h:])

    def _warm_up(self, env: Any, seed: int, steps: int) -> tuple[np.ndarray, int]:
        """Reset ``env`` from ``seed`` and take up to ``steps`` warm-up steps (stopping one
        before a step that would end the episode); returns the observation and the steps taken."""
        obs, _ = env.reset(seed=seed)
        if steps <= 0:
            return obs, 0
        gen = np.random.default_rng(seed)
        actions = (gen.integers(0, self.n_actions, steps) if self.action_box is None
                   else self.action_box.uniform(steps, gen))
        for k, a in enumerate(actions):
            nxt, _, term, _, _ = env.step(self._env_action(a))
            if term:  # replay the k steps before it
                return self._warm_up(env, seed, k)
            obs = nxt
        return obs, steps

    def _rows(self, seeds: np.ndarray, warmups: np.ndarray) -> np.ndarray:
        rows = np.zeros((len(seeds), self.state_dim))
        h = self._hidden
        for i, env in enumerate(self._pool(len(seeds))):
            obs, w = self._warm_up(env, int(seeds[i]), int(warmups[i]))
            rows[i, : self.n_obs] = _flat(obs)
            if self.action_box is None:
                rows[i, h - 1] = -1.0
            if self.start_mode == "state":
                rows[i, h:] = env.state
            else:
                rows[i, h:] = seeds[i], w
        return rows

    def _env_action(self, a: Any) -> Any:
        """One action as the environment takes it: an int, or a Box's ``(U,)`` float64 array."""
        if self.action_box is None:
            return int(np.asarray(a).item())
        return np.asarray(a, dtype=np.float64).reshape(self.action_box.dim)

    def _own_state(self, values: np.ndarray) -> np.ndarray:
        """A row's state ``(D,)`` as the environment holds it: in its stepped dtype where that
        holds the values exactly (a state it stepped to), else as float64 (a reset's)."""
        narrow = np.asarray(values).astype(self._state_dtype)
        return narrow if np.array_equal(narrow, values) else np.array(values, dtype=np.float64)

    # ---- the Domain contract -------------------------------------------------------------
    @property
    def has_target(self) -> bool:
        return self._target is not None

    @property
    def action_values(self) -> np.ndarray:
        # unordered actions: any two different ones are one apart
        return np.eye(self.n_actions) / np.sqrt(2.0)

    @property
    def state_scale(self) -> np.ndarray:
        # only the observation counts in trajectory distances
        scale = np.full(self.state_dim, np.inf)
        scale[: self.n_obs] = self.obs_scale
        return scale

    @property
    def target_theta(self) -> np.ndarray:
        if self._target is None:
            raise ValueError(f"{self.name} has no target policy: the automated expert, the "
                             "normalised score and attention checks need target weights "
                             "(TPQ_GYMNASIUM_TARGETS, docs/domains.md); a person can teach it "
                             "without one")
        return self._target

    @property
    def feature_scale(self) -> np.ndarray:
        if self._user_features is None:  # the default features are scaled already
            return np.ones(self.n_features)
        if self._feature_scale is None:  # measured once: 4096 starts cost seconds here
            self._feature_scale = super().feature_scale
        return self._feature_scale

    def features(self, states: np.ndarray) -> np.ndarray:
        obs = states[:, : self.n_obs]
        if self._user_features is not None:
            return np.asarray(self._user_features(obs), dtype=np.float64)
        out = np.empty((len(states), 1 + self.n_obs))
        out[:, 0] = 1.0
        np.divide(obs, self.obs_scale, out=out[:, 1:])
        return out

    def feature_map(self) -> dict[str, Any] | None:
        """``[1, obs / obs_scale]`` on the environment's observation; ``None`` for a user's
        feature function (a callable, which a file cannot hold)."""
        if self._user_features is not None:
            return None
        o = self.n_obs
        terms = [[0] * o] + np.eye(o, dtype=int).tolist()
        spec = polynomial_map([(f"obs_{i}", i, 0.0, float(self.obs_scale[i])) for i in range(o)],
                              terms, ["1"] + [f"obs_{i}" for i in range(o)], source="observation")
        if len(self.obs_shape) > 1:  # the loader flattens an observation of this shape first
            spec["observation_shape"] = list(self.obs_shape)
        return spec

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return states[:, self.n_obs + 1] > 0.5

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        out = np.zeros((len(states), self.n_obs + 1 + self.n_actions))
        np.divide(next_states[:, : self.n_obs], self.obs_scale, out=out[:, : self.n_obs])
        out[:, self.n_obs] = 1.0
        if self.action_box is not None:  # the applied action / range; NaN (absorbed): 0
            box = self.action_box
            out[:, self.n_obs + 1:] = np.nan_to_num(box.clip(np.asarray(actions)) / box.scale)
            return out
        acted = np.flatnonzero(np.asarray(actions) >= 0)  # -1: a step spent absorbed
        out[acted, self.n_obs + 1 + np.asarray(actions)[acted]] = 1.0
        return out

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        return next_states[:, self.n_obs].copy()

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self._rows(rng.integers(0, 2**31, n), np.zeros(n, dtype=np.int64))

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        seeds = rng.integers(0, 2**31, n)
        return self._rows(seeds, rng.integers(0, self.warmup + 1, n))

    def simulator(self, starts: np.ndarray) -> _Batch:
        """A batch of environments in the start states ``starts (n, S)``; its ``step`` advances
        exactly those systems, in order (see :attr:`Domain.stateful`)."""
        return _Batch(self, starts)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.stateful:
            raise ValueError(f"{self.name} starts from reset seeds: it steps only within a rollout "
                             "(core.rollout), from a start state")
        return _Batch(self, states).step(states, actions, rng)

    # ---- replays -------------------------------------------------------------------------
    def render_frames(self, states: np.ndarray, stride: int = 2) -> np.ndarray:
        """The environment's own ``rgb_array`` frames of a stored trajectory ``states (K+1, S)``
        -> ``(K+1, H / stride, W / stride, 3)`` uint8 (``stride × stride`` pixels averaged); a
        finished run keeps its last frame.

        ``"state"``: each state is set and drawn; ``"seed"``: the start is reset from its seed
        and the stored actions are replayed (``ValueError`` if the replay departs from the
        stored observations: the environment is not deterministic given its seed).
        """
        states = np.asarray(states, dtype=np.float64)
        o = self.n_obs
        env = self._make(render=True)
        try:
            frames: list[np.ndarray] = []
            self._start(env, states[0])
            for k, row in enumerate(states):
                if k and states[k - 1, o + 1] > 0.5:  # absorbed: frozen where it ended
                    frames.append(frames[-1])
                    continue
                if k and self.start_mode == "state":
                    env.state = self._own_state(row[self._hidden:])
                elif k:
                    obs = env.step(self._env_action(row[o + 2: self._hidden]))[0]
                    if not np.allclose(_flat(obs), row[:o], atol=1e-4):
                        raise ValueError(f"{self.name}: replaying the stored actions from seed "
                                         f"{int(row[-2])} departs from the stored run at "
                                         f"step {k}")
                frames.append(_shrink(np.asarray(env.render()), stride))
            return np.stack(frames)
        finally:
            env.close()

    def __repr__(self) -> str:
        return f"GymnasiumDomain({self.env_id!r})"


def _flat(obs: Any) -> np.ndarray:
    """An observation as the row's ``(O,)`` float64 entries (C order, as Gymnasium flattens a
    Box)."""
    return np.asarray(obs, dtype=np.float64).reshape(-1)


def _is_image(space: Any) -> bool:
    """Gymnasium's image observation: a ``uint8`` Box of shape ``(H, W)`` or ``(H, W, C)``
    (what ``gymnasium.wrappers.ResizeObservation`` and ``GrayscaleObservation`` take)."""
    return space.dtype == np.uint8 and len(space.shape) in (2, 3)


def _check_observation(env_id: str, space: Any, gym: Any) -> None:
    """``ValueError`` naming ``space`` and why, unless it is a non-image Box that tpq flattens."""
    spaces = gym.spaces
    if isinstance(space, spaces.Dict | spaces.Tuple):
        raise ValueError(
            f"{env_id} observes {space}, a {type(space).__name__} space; tpq needs one Box "
            "observation (its features are linear in named entries of a single array, and "
            "tpq runs the environment unwrapped, so a FlattenObservation wrapper would be "
            "dropped): give the environment a Box observation (for example an environment "
            "class that returns gymnasium.spaces.utils.flatten of its dict, registered under "
            "its own id)")
    if not isinstance(space, spaces.Box):
        raise ValueError(f"{env_id} observes {space}, a {type(space).__name__} space; tpq needs "
                         "a Box observation (a vector, or an array it flattens)")
    if _is_image(space):
        raise ValueError(
            f"{env_id} observes {space}, an image (a uint8 Box of shape (H, W) or (H, W, C), "
            "as Gymnasium's image wrappers take it); tpq's softmax policies are linear in the "
            "observation's entries and cannot learn from pixels: use the environment's vector "
            "observation (its state, RAM or kinematics) instead")
    if len(space.shape) == 0 or int(np.prod(space.shape)) == 0:
        raise ValueError(f"{env_id} observes {space}; tpq needs a Box with at least one entry")


def _box_actions(env_id: str, space: Any, noise: float) -> BoxActions:
    """A Box action ``space`` as the Gaussian policies' :class:`BoxActions` (σ = ``noise`` ×
    range), or ``ValueError`` naming what tpq cannot use."""
    if len(space.shape) != 1:
        raise ValueError(f"{env_id} acts in {space}; tpq's Gaussian policies need a Box of one "
                         "axis (U,)")
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"{env_id} acts in {space}, unbounded; tpq's Gaussian policies need "
                         "finite bounds (the uniform baseline and the action distance use them)")
    if not (np.isfinite(noise) and noise > 0.0):
        raise ValueError(f"action_noise must be a finite share > 0 of the action range, got "
                         f"{noise!r}")
    return BoxActions(low, high, noise * (high - low))


def _shrink(image: np.ndarray, f: int) -> np.ndarray:
    """``image (H, W, 3)`` uint8 made ``f`` times smaller by averaging ``f × f`` blocks (a
    one-pixel line, such as CartPole's track, stays visible, fainter)."""
    h, w = image.shape[0] // f * f, image.shape[1] // f * f
    blocks = image[:h, :w].reshape(h // f, f, w // f, f, 3)
    return blocks.mean(axis=(1, 3)).round().astype(np.uint8)


class _Batch:
    """``n`` environments in given start states, stepped together (live ones only)."""

    def __init__(self, domain: GymnasiumDomain, starts: np.ndarray) -> None:
        self.d = domain
        n = len(starts)
        o, h = domain.n_obs, domain._hidden
        if domain.broadcast:  # one environment holding the whole batch in its state
            self.env = domain._pool(1)[0]
        elif domain.vectorised:
            self.vec = _gym().make_vec(domain.env_id, num_envs=n,
                                       vectorization_mode="vector_entry_point",
                                       **domain.env_kwargs)
            self.vec.reset(seed=0)
            u = self.vec.unwrapped
            u.state = np.ascontiguousarray(starts[:, h:].T)
            u.max_episode_steps = np.iinfo(np.int64).max  # tpq owns the horizon
            u.steps[:] = 0
            u.prev_done[:] = False
        else:
            self.envs = domain._pool(n)
            for env, row in zip(self.envs, starts, strict=True):
                if row[o + 1] <= 0.5:
                    domain._start(env, row)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d, o, h = self.d, self.d.n_obs, self.d._hidden
        out = states.copy()
        out[:, o + 2: h] = np.asarray(actions, dtype=np.float64).reshape(len(out), -1)
        if d.broadcast:
            env = self.env
            env.state = np.ascontiguousarray(states[:, h:].T)  # (D, n)
            obs, r, term, _, _ = env.step(np.ascontiguousarray(np.asarray(actions).T))
            out[:, :o] = np.asarray(obs, dtype=np.float64).reshape(o, len(out)).T
            out[:, o] = r
            out[:, o + 1] = term
            out[:, h:] = np.asarray(env.state).T
            return out
        if d.vectorised:
            u = self.vec.unwrapped
            u.state = np.ascontiguousarray(states[:, h:].T)
            u.prev_done[:] = False
            obs, r, term, _, _ = self.vec.step(np.asarray(actions))
            out[:, :o] = np.asarray(obs, dtype=np.float64).reshape(len(out), o)
            out[:, o] = r
            out[:, o + 1] = term
            out[:, h:] = u.state.T
            return out
        for i in np.flatnonzero(states[:, o + 1] <= 0.5):
            env = self.envs[i]
            if d.start_mode == "state":
                env.state = d._own_state(states[i, h:])
            obs, r, term, _, _ = env.step(d._env_action(actions[i]))
            out[i, :o] = _flat(obs)
            out[i, o] = r
            out[i, o + 1] = bool(term)
            if d.start_mode == "state":
                out[i, h:] = env.state
        return out

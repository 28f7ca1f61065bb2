"""A tiny Gymnasium environment with a 2-D Box observation, for the adapter's flattening.

``Reach2D``: a point p in the plane moves 0.1 per step (none, left, right, down, up) towards a
goal g; reward −|p − g|. The observation is a ``(2, 2)`` Box, ``[[p_x, p_y], [g_x, g_y]]``
(one row per object, like highway-env's kinematics, whose rows are vehicles), so tpq's
flattened ``obs_0..3`` are ``p_x, p_y, g_x, g_y``. ``unwrapped.state`` is that vector, settable
(tpq's ``"state"`` start mode). Importing the module registers it (:func:`register`), so
``gymnasium:tests.gym_reach2d:Reach2D-v0`` names it too.

``Reach2DSeeded``: the same task with no ``state`` attribute, so that tpq starts its runs from
``reset`` seeds and warm-up steps (the ``"seed"`` start mode, stateful within a rollout, as
LunarLander's Box2D world is) at a small fraction of a Box2D step's cost.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

ENV_ID = "Reach2D-v0"
SEEDED_ID = "Reach2DSeeded-v0"
STEP = 0.1
MOVES = np.array([[0.0, 0.0], [-STEP, 0.0], [STEP, 0.0], [0.0, -STEP], [0.0, STEP]])


class Reach2DSeeded(gymnasium.Env):
    """Reach2D with its ``[p_x, p_y, g_x, g_y]`` in ``_where``, which tpq cannot set."""

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.observation_space = gymnasium.spaces.Box(-2.0, 2.0, (2, 2), np.float32)
        self.action_space = gymnasium.spaces.Discrete(5)
        self._where = np.zeros(4)

    def _obs(self) -> np.ndarray:
        return self._where.reshape(2, 2).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._where = self.np_random.uniform(-1.0, 1.0, 4)
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        p = np.clip(self._where[:2] + MOVES[int(action)], -1.5, 1.5)
        self._where = np.concatenate([p, self._where[2:]])
        return self._obs(), -float(np.linalg.norm(p - self._where[2:])), False, False, {}


class Reach2D(Reach2DSeeded):
    """Reach2D with a settable ``unwrapped.state`` (tpq's ``"state"`` start mode)."""

    @property
    def state(self) -> np.ndarray:
        return self._where

    @state.setter
    def state(self, value: np.ndarray) -> None:
        self._where = np.asarray(value, dtype=float)


def target_weights(beta: float = 10.0) -> np.ndarray:
    """Softmax weights ``(5, 1 + 4)`` on ``[1, p_x, p_y, g_x, g_y]``: each move's logit is β
    times how far the goal lies in its direction (none: 0)."""
    w = np.zeros((5, 5))
    w[1, [1, 3]] = beta, -beta   # left: p_x − g_x
    w[2, [1, 3]] = -beta, beta   # right: g_x − p_x
    w[3, [2, 4]] = beta, -beta   # down
    w[4, [2, 4]] = -beta, beta   # up
    return w


def register() -> None:
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=Reach2D, max_episode_steps=50)
    if SEEDED_ID not in gymnasium.registry:
        gymnasium.register(SEEDED_ID, entry_point=Reach2DSeeded, max_episode_steps=50)


register()

"""A tiny Gymnasium environment with a 2-D Box observation, for the adapter's flattening.

``Reach2D``: a point p in the plane moves 0.1 per step (none, left, right, down, up) towards a
goal g; reward −|p − g|. The observation is a ``(2, 2)`` Box, ``[[p_x, p_y], [g_x, g_y]]``
(one row per object, like highway-env's kinematics, whose rows are vehicles), so tpq's
flattened ``obs_0..3`` are ``p_x, p_y, g_x, g_y``. ``unwrapped.state`` is that vector, settable
(tpq's ``"state"`` start mode). Importing the module registers it (:func:`register`), so
``gymnasium:tests.gym_reach2d:Reach2D-v0`` names it too.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

ENV_ID = "Reach2D-v0"
STEP = 0.1
MOVES = np.array([[0.0, 0.0], [-STEP, 0.0], [STEP, 0.0], [0.0, -STEP], [0.0, STEP]])


class Reach2D(gymnasium.Env):
    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.observation_space = gymnasium.spaces.Box(-2.0, 2.0, (2, 2), np.float32)
        self.action_space = gymnasium.spaces.Discrete(5)
        self.state = np.zeros(4)

    def _obs(self) -> np.ndarray:
        return self.state.reshape(2, 2).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, 4)
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        p = np.clip(self.state[:2] + MOVES[int(action)], -1.5, 1.5)
        self.state = np.concatenate([p, self.state[2:]])
        return self._obs(), -float(np.linalg.norm(p - self.state[2:])), False, False, {}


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


register()

"""A small domain written as a built-in one is: everything tpq uses or shows of it in its one
module (``tests/app/test_new_builtin_domain.py`` registers it as ``core/domains/`` files are).

A mass on a spring, pushed left, not at all or right, to be brought to rest at x = 0:
state (x, v), x'' = −k x + push, explicit Euler; nothing is terminal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.domains.base import Domain
from core.drawing import DARK, GREEN, RGB, Drawing, Part, check_frames

__all__ = ["Spring"]


@dataclass(frozen=True)
class Spring(Domain):
    stiffness: float = 1.0
    push: float = 0.5
    tau: float = 0.1

    name = "spring"
    state_names = ("x", "v")
    action_names = ("push_left", "none", "push_right")
    K = 8
    T = 100
    dt = 0.1
    title = "Spring"
    description = "A mass on a spring, to be brought to rest at the mark."
    replay_note = "The block should come to rest on the green mark."
    return_note = "minus the block's distance from the mark, every step"

    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0], [0.0], [1.0]])

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([1.0, 1.0])

    @property
    def target_theta(self) -> np.ndarray:
        # push against x + v (features 1, x, v)
        return np.array([[0.0, 3.0, 3.0], [0.0, 0.0, 0.0], [0.0, -3.0, -3.0]])

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.column_stack([np.ones(len(states)), states[:, 0], states[:, 1]])

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x, v = states[:, 0], states[:, 1]
        acc = -self.stiffness * x + self.push * self.action_values[actions, 0]
        return np.column_stack([x + self.tau * v, v + self.tau * acc])

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return np.zeros(len(states), dtype=bool)

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        return -np.abs(next_states[:, 0])

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.column_stack([rng.uniform(-1.0, 1.0, n), np.zeros(n)])

    def replay_drawing(self, states: np.ndarray, color: RGB) -> Drawing:
        """The block at (x, 0.1) on the floor ``(K+1, 2)`` states -> its drawing, the mark at 0."""
        s = check_frames(states, self.state_dim, self.name)
        pos = np.column_stack([s[:, 0], np.full(len(s), 0.1)])
        floor = np.array([[-2.0, 0.0], [2.0, 0.0]])
        mark = np.array([[0.0, 0.0], [0.0, 0.5]])
        block = Part("block", "box", (0.3, 0.2), color, pos, np.zeros(len(s)))
        return Drawing([block], [(floor, DARK, 3.0), (mark, GREEN, 3.0)], [("rest", (0.05, 0.6))],
                       trail=pos, extent=(-2.2, 2.2, -0.5, 1.0))

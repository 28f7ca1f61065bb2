"""Mountain Car with two actions (Moore 1990; Sutton & Barto 2018, §10.1).

Dynamics follow Gymnasium's ``classic_control/mountain_car.py`` with its force 0.001 and gravity
0.0025, restricted to the paper's two actions (push left, push right; Gymnasium's 0 and 2).

=====  ========  ===============  ==========
index  name      bounds           unit
=====  ========  ===============  ==========
0      x         [-1.2, 0.6]      position
1      v         [-0.07, 0.07]    per step
=====  ========  ===============  ==========

- Actions: ``push_left`` (a = -1), ``push_right`` (a = +1).
- Step: v <- clip(v + 0.001 a - 0.0025 cos 3x, ±0.07); x <- clip(x + v, -1.2, 0.6) with the new
  v; at the left wall with v < 0, v <- 0.
- Episode ends (absorbing) at the goal x >= 0.5. Reward -1 per step until then, 0 after.
- P0: x ~ U[-0.6, -0.4], v = 0. P̂0 (query starts): uniform over the whole box, so queries
  cover every part of the valley.
- Features (8, ours): (x, v, x², x³, xv, x²v, x³v, v²) on normalised x̃ = (x + 0.3)/0.9 and
  ṽ = v/0.07, both in [-1, 1].
- Target θ*: push in the direction of v, a softmax with weight difference 10 on ṽ.
- Reward basis ψ (what a person watching sees; the outcome model's, ``core.outcome``): the car's
  position x̃ and height h̃ = (sin 3x + 1)/2 after the step, its speed ṽ, and their squares x̃²,
  ṽ², with the ``absorbed`` term core adds (here: the goal reached). The true reward (−1 per
  step until the goal) is −1 + the absorbed term, inside the span.
- Visible progress (the ``progress`` judges): the swing's energy, height plus kinetic energy,
  E = g/3 sin 3x + v²/2 (the valley's own conserved quantity), as a share of its value at the
  flag at rest; 1 once the goal is reached. A person watching sees the car swing higher.
- Replay: the car, a box tilted with the slope, on the hill y = sin 3x (whose slope the
  gravity term −0.0025 cos 3x follows), the flag at the goal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from core.domains.base import Domain, polynomial_map
from core.drawing import DARK, GREEN, RGB, Drawing, Part, check_frames

__all__ = ["MountainCar"]

#: the car's length and height in the replay, in the units of x
_CAR_L, _CAR_H = 0.26, 0.12


@dataclass(frozen=True)
class MountainCar(Domain):
    force: float = 0.001
    gravity: float = 0.0025
    min_position: float = -1.2
    max_position: float = 0.6
    max_speed: float = 0.07
    goal_position: float = 0.5
    #: weight on ṽ of each action in the target policy (difference = 2 × this)
    target_gain: float = 5.0

    name = "mountain_car"
    state_names = ("x", "v")
    reward_basis_names = ("position", "height", "speed", "position_sq", "speed_sq")
    action_names = ("push_left", "push_right")
    K = 10
    T = 500
    dt = 0.02  # Gymnasium renders at 30 fps; 0.02 s/step plays a 500-step episode in 10 s
    title = "Mountain Car"
    description = ("A car in a valley has to reach the flag on the right hill; its engine is "
                   "too weak to drive straight up.")
    replay_note = ("The car (box) should reach the green flag on the right hill. Its engine is "
                   "too weak to drive straight up: it has to rock back and forth. The faint line "
                   "is the path of the whole run.")
    return_note = ("−1 for every step before the car reaches the flag, so −500 means it never "
                   "got there within 500 steps")

    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0], [1.0]])

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([0.9, self.max_speed])

    @property
    def target_theta(self) -> np.ndarray:
        theta = np.zeros((2, 8))
        theta[0, 1] = -self.target_gain
        theta[1, 1] = self.target_gain
        return theta

    def features(self, states: np.ndarray) -> np.ndarray:
        x = (states[:, 0] + 0.3) / 0.9
        v = states[:, 1] / self.max_speed
        x2 = x * x
        x3 = x2 * x
        # feature-major then transposed: one contiguous write per feature (rollout reads it as is)
        return np.stack([x, v, x2, x3, x * v, x2 * v, x3 * v, v * v]).T

    def feature_map(self) -> dict[str, Any]:
        # x = (x + 0.3) / 0.9, v = v / max_speed; x, v, x², x³, xv, x²v, x³v, v²
        return polynomial_map([("x", 0, -0.3, 0.9), ("v", 1, 0.0, self.max_speed)],
                              [[1, 0], [0, 1], [2, 0], [3, 0], [1, 1], [2, 1], [3, 1], [0, 2]],
                              ["x", "v", "x^2", "x^3", "x*v", "x^2*v", "x^3*v", "v^2"])

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = states[:, 0]
        push = 2.0 * actions - 1.0  # action index 0 -> -1, 1 -> +1
        v = np.clip(states[:, 1] + self.force * push - self.gravity * np.cos(3.0 * x),
                    -self.max_speed, self.max_speed)
        x = np.clip(x + v, self.min_position, self.max_position)
        v = np.where((x <= self.min_position) & (v < 0.0), 0.0, v)
        return np.stack([x, v], axis=1)

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return states[:, 0] >= self.goal_position

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        return np.full(len(states), -1.0)

    @property
    def declared_reward_basis_scale(self) -> np.ndarray:
        # core.outcome.measure_contrast_scale (4096 queries; Bicycle 512), rounded;
        # tests/core/test_outcome.py measures again
        return np.array([0.021, 0.019, 0.067, 0.017, 0.059, 0.027])

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        x = (next_states[:, 0] + 0.3) / 0.9
        h = 0.5 * (np.sin(3.0 * next_states[:, 0]) + 1.0)
        v = next_states[:, 1] / self.max_speed
        return np.stack([x, h, v, x * x, v * v], axis=1)

    def progress(self, states: np.ndarray) -> np.ndarray:
        def energy(x: np.ndarray, v: np.ndarray | float) -> np.ndarray:
            return self.gravity / 3.0 * (np.sin(3.0 * x) + 1.0) + 0.5 * v * v

        e = energy(states[:, 0], states[:, 1]) / energy(np.array(self.goal_position), 0.0)
        return np.where(self.terminal(states), 1.0, e)

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.stack([rng.uniform(-0.6, -0.4, n), np.zeros(n)], axis=1)

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        x = rng.uniform(self.min_position, self.goal_position, n)
        v = rng.uniform(-self.max_speed, self.max_speed, n)
        return np.stack([x, v], axis=1)

    @staticmethod
    def height(x: np.ndarray) -> np.ndarray:
        """The hill y = sin(3x), ``(n,)`` -> ``(n,)``: the replay's ground."""
        return np.sin(3.0 * x)

    def replay_drawing(self, states: np.ndarray, color: RGB) -> Drawing:
        """The replay of ``(K+1, 2)`` states (x, v) on the hill y = sin(3x), x ∈ [−1.2, 0.6].

        The car's bottom touches the hill at (x, sin 3x); it is tilted with the slope, angle
        atan(3 cos 3x), so its centre is that point plus half its height along the normal.
        """
        s = check_frames(states, self.state_dim, self.name)
        x = s[:, 0]
        tilt = np.arctan(3.0 * np.cos(3.0 * x))
        ground = np.stack([x, self.height(x)], axis=1)
        normal = np.stack([-np.sin(tilt), np.cos(tilt)], axis=1)
        centre = ground + (_CAR_H / 2) * normal
        lo, hi = self.min_position, self.max_position
        xs = np.linspace(lo, hi, 120)
        hill = np.stack([xs, self.height(xs)], axis=1)
        g = self.goal_position
        gz = float(self.height(np.array(g)))
        lines = [
            (hill, DARK, 3.0),
            (np.array([[g, gz], [g, gz + 0.35]]), DARK, 2.0),
            (np.array([[g, gz + 0.35], [g + 0.12, gz + 0.30], [g, gz + 0.25]]), GREEN, 4.0),
        ]
        parts = [Part("car", "box", (_CAR_L, _CAR_H), color, centre, tilt)]
        return Drawing(parts, lines, [("goal", (g - 0.05, gz + 0.5))], trail=centre,
                       extent=(lo - 0.05, hi + 0.05, -1.1, 1.45))

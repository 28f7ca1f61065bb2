"""Cart-Pole with three actions (Barto, Sutton & Anderson 1983; Florian 2007 for the equations).

Dynamics follow Gymnasium's ``classic_control/cartpole.py`` (explicit Euler, τ = 0.02 s) with a
third action, no force, so that the softmax policy has the paper's 3 × 4 = 12 parameters.

=====  =======  ==========================  ======
index  name     bounds (failure)            unit
=====  =======  ==========================  ======
0      x        [-2.4, 2.4]                 m
1      x_dot    unbounded                   m/s
2      theta    [-12°, 12°] = ±0.2094       rad, 0 = upright, + = clockwise
3      theta_dot unbounded                  rad/s
=====  =======  ==========================  ======

- Actions: ``push_left`` (F = -10 N), ``none`` (F = 0), ``push_right`` (F = +10 N). Their vectors
  for trajectory distances are F / 10 N = (-1, 0, +1), so that one step of a different action
  weighs about as much as one scaled state dimension (raw newtons would swamp the states).
- Step (Florian 2007, eqs. 23-24, as in Gymnasium): with m = m_c + m_p,
  temp = (F + m_p l θ̇² sinθ) / m,
  θ̈ = (g sinθ - cosθ temp) / (l (4/3 - m_p cos²θ / m)),  ẍ = temp - m_p l θ̈ cosθ / m,
  then explicit Euler: x += τ ẋ, ẋ += τ ẍ, θ += τ θ̇, θ̇ += τ θ̈.
- Episode ends (absorbing failure) when |θ| > 12° or |x| > 2.4 m. 12° is Gymnasium's threshold
  ``12·2π/360 = 0.20944`` rad.
- Reward (ours): -[min((θ/θ_max)², 1) + min((x/x_max)², 1)] of the state reached, in [-2, 0].
  Each step spent failed earns the worst per-step penalty, -2, so falling early never pays.
  The terms are capped at 1 because the failing step itself overshoots the bounds slightly.
- P0: all four ~ U(-0.05, 0.05) (Gymnasium's reset).
- P̂0 (query starts, ours): uniform over x ∈ ±1.8 m, ẋ ∈ ±1.5 m/s, θ ∈ ±0.15 rad,
  θ̇ ∈ ±1.0 rad/s: inside the failure bounds, covering the states a balancing or slowly failing
  policy visits, while leaving most starts recoverable within a query (K = 20 steps = 0.4 s), so
  that two trajectories from one start can differ in more than how soon they fail.
- Features: the 4 state variables divided by ``state_scale`` (ours): in raw units the target
  needs weights like 30 on θ, some 20 prior standard deviations (σ² = 2) out; scaled, every
  weight of θ* is within a few. The policy class is unchanged (a rescaling of θ).
- State scale for distances: (2.4 m, 1.5 m/s, 0.2094 rad, 1.0 rad/s), the failure bounds for
  positions and the P̂0 half-widths for velocities.
- Target θ*: u = 0.5 x + 1.0 ẋ + 10 θ + 1.5 θ̇ and logits (-βu, 0, +βu), β = 3: a smoothed
  bang-bang controller (push towards the side the pole falls to).
- Reward basis ψ (what a person watching sees; the outcome model's, ``core.outcome``): of the
  state reached, the scaled state s/scale and its squares, with the ``absorbed`` term core adds
  (here: fallen). The true reward is −(θ/θ_max)² − (x/x_max)² alive and −2 fallen: in the span,
  but for the cap at 1 on the failing step.
- Visible progress (the ``progress`` judges): how upright and how central the pole stands,
  −(|θ|/θ_max + |x|/x_max)/2 in [−1, 0], and −2 once it has fallen.
- Replay: the cart on its track between red marks at ±x_max, the pole of length 2l standing on
  the cart's centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.domains.base import Domain, polynomial_map
from core.drawing import DARK, RED, RGB, Drawing, Part, check_frames, segment

__all__ = ["CartPole", "gymnasium_target_weights"]

#: the cart's width and height in the replay, m
_CART_W, _CART_H = 0.5, 0.3

#: gains of the target's linear control signal u on (x, ẋ, θ, θ̇)
TARGET_GAINS = (0.5, 1.0, 10.0, 1.5)


@dataclass(frozen=True)
class CartPole(Domain):
    gravity: float = 9.8  # m/s²
    masscart: float = 1.0  # kg
    masspole: float = 0.1  # kg
    length: float = 0.5  # m, half the pole's length
    force_mag: float = 10.0  # N
    tau: float = 0.02  # s per step
    theta_threshold: float = 12 * 2 * math.pi / 360  # rad, as Gymnasium
    x_threshold: float = 2.4  # m
    #: β, the inverse temperature of the target softmax
    target_gain: float = 3.0

    name = "cart_pole"
    state_names = ("x", "x_dot", "theta", "theta_dot")
    action_names = ("push_left", "none", "push_right")
    reward_basis_names = ("position", "speed", "angle", "angular_speed", "position_sq",
                          "speed_sq", "angle_sq", "angular_speed_sq")
    K = 20
    T = 500
    dt = 0.02
    title = "Cart-Pole"
    description = ("Push a cart left or right to keep the pole on it upright, without leaving "
                   "the track.")
    replay_note = ("The pole should stay upright on the cart, and the cart between the red "
                   "limits. The faint line is the path of the pole's tip.")
    return_note = ("a penalty every step for the pole's tilt and the cart's distance from the "
                   "centre, the largest once the pole has fallen")

    @property
    def total_mass(self) -> float:
        return self.masspole + self.masscart

    @property
    def polemass_length(self) -> float:
        return self.masspole * self.length

    @property
    def forces(self) -> np.ndarray:
        """``(A,)`` float64: the force in N of each action."""
        return np.array([-self.force_mag, 0.0, self.force_mag])

    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0], [0.0], [1.0]])

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([self.x_threshold, 1.5, self.theta_threshold, 1.0])

    @property
    def target_theta(self) -> np.ndarray:
        # logits (−βu, 0, βu) on scaled features: u = Σ gain_i s_i = Σ (gain_i scale_i) φ_i
        w = self.target_gain * np.array(TARGET_GAINS) * self.state_scale
        return np.stack([-w, np.zeros(4), w])

    def features(self, states: np.ndarray) -> np.ndarray:
        return states / self.state_scale

    def feature_map(self) -> dict[str, Any]:
        # each state variable divided by its state_scale
        scale = self.state_scale
        return polynomial_map([(n, i, 0.0, float(scale[i])) for i, n in enumerate(self.state_names)],
                              np.eye(4, dtype=int).tolist(), list(self.state_names))

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x, x_dot, theta, theta_dot = states.T
        force = self.forces[actions]
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        # the same operation order as Gymnasium, so that the reference test can ask for 1e-9
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        return np.stack(
            [
                x + self.tau * x_dot,
                x_dot + self.tau * xacc,
                theta + self.tau * theta_dot,
                theta_dot + self.tau * thetaacc,
            ],
            axis=1,
        )

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return (np.abs(states[:, 0]) > self.x_threshold) | (
            np.abs(states[:, 2]) > self.theta_threshold
        )

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        th = np.minimum(np.square(next_states[:, 2] / self.theta_threshold), 1.0)
        x = np.minimum(np.square(next_states[:, 0] / self.x_threshold), 1.0)
        return -(th + x)

    def terminal_reward(self, states: np.ndarray) -> np.ndarray:
        return np.full(len(states), -2.0)

    def progress(self, states: np.ndarray) -> np.ndarray:
        upright = np.abs(states[:, 2]) / self.theta_threshold
        central = np.abs(states[:, 0]) / self.x_threshold
        return np.where(self.terminal(states), -2.0, -0.5 * (upright + central))

    @property
    def declared_reward_basis_scale(self) -> np.ndarray:
        # core.outcome.measure_contrast_scale (4096 queries; Bicycle 512), rounded;
        # tests/core/test_outcome.py measures again
        return np.array([0.043, 0.67, 0.65, 1.2, 0.032, 0.75, 0.45, 1.1, 0.39])

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        z = np.minimum(np.abs(next_states / self.state_scale), 1.5) * np.sign(next_states)
        return np.concatenate([z, z * z], axis=1)

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-0.05, 0.05, (n, 4))

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        half = np.array([1.8, 1.5, 0.15, 1.0])
        return rng.uniform(-half, half, (n, 4))

    def replay_drawing(self, states: np.ndarray, color: RGB) -> Drawing:
        """The replay of ``(K+1, 4)`` states (x, ẋ, θ, θ̇), θ = 0 upright, θ > 0 leaning to +x.

        The cart's centre sits at (x, 0); the pole's pivot is the cart's centre and its tip is
        at (x + L sinθ, L cosθ), L = 2l = 1 m (Gymnasium's ``length`` is half the pole's).
        """
        s = check_frames(states, self.state_dim, self.name)
        x, theta = s[:, 0], s[:, 2]
        pole = 2 * self.length
        pivot = np.stack([x, np.zeros_like(x)], axis=1)
        tip = pivot + pole * np.stack([np.sin(theta), np.cos(theta)], axis=1)
        pole_c, pole_a = segment(pivot, tip)
        track_z = -_CART_H / 2 - 0.03
        lim = self.x_threshold
        lines = [
            (np.array([[-lim - 0.3, track_z], [lim + 0.3, track_z]]), DARK, 3.0),
            (np.array([[-lim, track_z - 0.1], [-lim, track_z + 0.5]]), RED, 3.0),
            (np.array([[lim, track_z - 0.1], [lim, track_z + 0.5]]), RED, 3.0),
        ]
        parts = [
            Part("cart", "box", (_CART_W, _CART_H), color, pivot, np.zeros_like(x)),
            Part("pole", "box", (pole, 0.06), (200, 140, 60), pole_c, pole_a),
        ]
        return Drawing(parts, lines, trail=tip,
                       extent=(-lim - 0.3, lim + 0.3, track_z - 0.2, 1.2))


def gymnasium_target_weights(domain: CartPole | None = None) -> np.ndarray:
    """θ* for Gymnasium's ``CartPole-v1`` (actions push left, push right; no "none"), as
    ``(2, 5)`` softmax weights on ``[1, x, ẋ, θ, θ̇]`` in its own units: the same control signal
    u = Σ gain_i s_i and logits (−βu, +βu). Gymnasium's observation is tpq's state, in the same
    order, units and signs."""
    d = domain or CartPole()
    w = d.target_gain * np.array(TARGET_GAINS)
    return np.stack([np.concatenate([[0.0], -w]), np.concatenate([[0.0], w])])

"""Acrobot, the handstand task (Sutton 1996; Sutton & Barto 1998, §11.3).

Dynamics follow Gymnasium's ``classic_control/acrobot.py`` (ported from RLPy) with its "book"
equations, which include the θ̇1² term that Sutton's 1996 NIPS paper left out, and no torque
noise.

=====  ==========  ===============  =====================================
index  name        bounds           unit
=====  ==========  ===============  =====================================
0      theta1      [-π, π]          rad, 0 = link 1 hanging down
1      theta2      [-π, π]          rad, link 2 relative to link 1
2      theta1_dot  [-4π, 4π]        rad/s
3      theta2_dot  [-9π, 9π]        rad/s
=====  ==========  ===============  =====================================

- Actions: torque τ ∈ {-1, 0, +1} N·m at the joint between the links; their vectors for
  trajectory distances are τ itself.
- Step: one 4th-order Runge-Kutta step of dt = 0.2 s on the book equations
  (m1 = m2 = 1 kg, l1 = 1 m, lc1 = lc2 = 0.5 m, I1 = I2 = 1 kg·m², g = 9.8 m/s²),
  then wrap both angles to [-π, π] and clip θ̇1 to ±4π, θ̇2 to ±9π. It runs as one compiled
  loop over the systems (:mod:`core.domains._acrobot_kernels`, as does the reward basis ψ),
  the arithmetic of :meth:`Acrobot.step_numpy` bit for bit.
- No termination (ours): the task is to reach and hold the handstand, not to touch a line.
- Reward (ours): -‖foot - (0, 2)‖ of the state reached, foot = (sinθ1 + sin(θ1+θ2),
  -cosθ1 - cos(θ1+θ2)) in m; 0 at the handstand, -4 hanging straight down.
- P0: all four ~ U(-0.1, 0.1) (Gymnasium's reset).
- P̂0 (query starts, ours): angles ~ U(-π, π), θ̇1 ~ U(-3π, 3π), θ̇2 ~ U(-5π, 5π). A swing-up
  passes through every pair of angles, and the velocity boxes hold what the target visits
  (measured over 200 episodes of 500 steps from P0: 97% of its steps have |θ̇1| ≤ 3π and 95%
  have |θ̇2| ≤ 5π), without spending queries on the fastest spins the clipping allows.
- Features: the 4 state variables, raw. Upright sits on the ±π wrap, so a linear policy on these
  features is discontinuous exactly at the handstand (docs/domains.md, "Acrobot").
- State scale for distances: (π, π, 3π, 5π), the P̂0 half-widths.
- Target θ*: the best 12-parameter softmax found by a cross-entropy search on the true reward,
  stored below as :data:`TARGET_THETA`. It pumps energy and swings the links round through the
  upright rather than holding a handstand (no linear policy on these features was found that
  holds one), reaching a mean foot distance of 2.36 m against 3.73 m for uniform random.
- Reward basis ψ (what a person watching sees; the outcome model's, ``core.outcome``): of the
  state reached, the foot's height and sideways position (halved, in [−1, 1]), the cosines of
  both links' angles to the vertical, both angular speeds scaled by the P̂0 half-widths, and
  their squares. The true reward −‖foot − (0, 2)‖ is not linear in ψ; the foot's height stands
  for it.
- Visible progress (the ``progress`` judges): the foot's height, in [−2, 2] m.
- Replay: both links hanging from the pivot, the foot red, a dashed green line at the
  handstand's height l1 + l2 above the pivot.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from core.domains.base import Domain, polynomial_map
from core.drawing import DARK, GREEN, RED, RGB, Drawing, Part, check_frames, segment

__all__ = ["Acrobot", "TARGET_THETA"]

# Found by `python scripts/search_acrobot_target.py --seed 0` (cross-entropy search on the true
# reward: 60 generations of 160 candidates x 20 episodes, about 70 s on one core). Re-scored on
# 1000 fresh episodes it returned -1180.7 +- 1.6 (s.e.) over 500 steps, a mean foot distance of
# 2.361 m (uniform random: 3.73, zero torque: 4.00). Seed 1 found a different θ of equal return
# (-1178.8): the optimum is a plateau, this is one point on it.
TARGET_THETA = np.array(
    [[2.6392, 2.6025, 9.9097, 2.3828],
     [-0.6990, 1.0938, 1.5950, 2.9777],
     [-1.9892, 1.6849, -10.0143, -1.2945]]
)
TARGET_THETA.setflags(write=False)

#: half-widths of the P̂0 box, also the state scale for trajectory distances
_QUERY_HALF_WIDTHS = np.array([np.pi, np.pi, 3.0 * np.pi, 5.0 * np.pi])
_QUERY_HALF_WIDTHS.setflags(write=False)


def _wrap(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """Wrap ``x`` into [low, high] by whole turns, exactly as Gymnasium's ``wrap`` (repeated
    subtraction, not a modulo, so that the reference test matches to the last bit)."""
    diff = high - low
    above = x > high
    while above.any():
        x = np.where(above, x - diff, x)
        above = x > high
    below = x < low
    while below.any():
        x = np.where(below, x + diff, x)
        below = x < low
    return x


def _kernel_input(states: np.ndarray) -> np.ndarray:
    """``states`` as the one array type the compiled kernels are built for: C-contiguous,
    writeable float64 (a copy only where it is not; a strided or read-only batch would
    otherwise have numba compile another version of each kernel, about a second, at run time)."""
    if type(states) is np.ndarray and states.dtype == np.float64 \
            and states.flags.c_contiguous and states.flags.writeable:
        return states  # the rollouts' batches: np.require's own checks cost a microsecond
    return np.require(states, dtype=np.float64, requirements=("C", "W"))


@dataclass(frozen=True)
class Acrobot(Domain):
    link_length_1: float = 1.0  # m
    link_length_2: float = 1.0  # m (the dynamics need only l1 and the centre lc2)
    link_mass_1: float = 1.0  # kg
    link_mass_2: float = 1.0  # kg
    link_com_pos_1: float = 0.5  # m
    link_com_pos_2: float = 0.5  # m
    link_moi: float = 1.0  # kg·m², both links
    gravity: float = 9.8  # m/s²
    max_vel_1: float = 4 * np.pi  # rad/s
    max_vel_2: float = 9 * np.pi  # rad/s
    step_time: float = 0.2  # s per RK4 step

    name = "acrobot"
    state_names = ("theta1", "theta2", "theta1_dot", "theta2_dot")
    action_names = ("torque_neg", "none", "torque_pos")
    reward_basis_names = ("foot_height", "foot_side", "link1_cos", "link2_cos",
                          "speed1", "speed2", "speed1_sq", "speed2_sq")
    K = 10
    T = 500
    dt = 0.2
    title = "Acrobot"
    description = ("A two-link pendulum with a motor only at the elbow; swing the foot up to the "
                   "target line.")
    replay_note = ("A two-link pendulum hangs from the dark pivot; only the elbow has a motor. "
                   "The red foot should swing up to the green target line. The faint line is "
                   "the foot's path.")
    return_note = "minus the foot's distance from the target point above the pivot, every step"

    @property
    def torques(self) -> np.ndarray:
        """``(A,)`` float64: the torque in N·m of each action."""
        return np.array([-1.0, 0.0, 1.0])

    @property
    def action_values(self) -> np.ndarray:
        return self.torques[:, None]

    @property
    def state_scale(self) -> np.ndarray:
        return _QUERY_HALF_WIDTHS.copy()

    @property
    def target_theta(self) -> np.ndarray:
        return np.array(TARGET_THETA)

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.array(states, dtype=np.float64, copy=True)

    def feature_map(self) -> dict[str, Any]:
        # the state itself
        return polynomial_map([(n, i, 0.0, 1.0) for i, n in enumerate(self.state_names)],
                              np.eye(4, dtype=int).tolist(), list(self.state_names))

    def _dsdt(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Book equations: the state by rows ``s (4, n)``, torque ``a (n,)`` -> ds/dt ``(4, n)``.

        Written in Gymnasium's operation order, so that results agree to the last bits (each
        cosine and sine of θ2 is computed once: the same numbers).
        """
        m1, m2 = self.link_mass_1, self.link_mass_2
        l1, lc1, lc2 = self.link_length_1, self.link_com_pos_1, self.link_com_pos_2
        I1 = I2 = self.link_moi
        g = self.gravity
        theta1, theta2, dtheta1, dtheta2 = s
        cos2, sin2 = np.cos(theta2), np.sin(theta2)
        d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos2) + I1 + I2
        d2 = m2 * (lc2**2 + l1 * lc2 * cos2) + I2
        phi2 = m2 * lc2 * g * np.cos(theta1 + theta2 - np.pi / 2.0)
        phi1 = (
            -m2 * l1 * lc2 * dtheta2**2 * sin2
            - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin2
            + (m1 * lc1 + m2 * l1) * g * np.cos(theta1 - np.pi / 2)
            + phi2
        )
        ddtheta2 = (
            a + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * sin2 - phi2
        ) / (m2 * lc2**2 + I2 - d2**2 / d1)
        ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
        return np.array([dtheta1, dtheta2, ddtheta1, ddtheta2])

    @cached_property
    def _constants(self) -> np.ndarray:
        """The constant factors of :meth:`_dsdt`, each folded as Python folds them there (left
        to right), in the order :func:`core.domains._acrobot_kernels.step` takes them."""
        m1, m2 = self.link_mass_1, self.link_mass_2
        l1, lc1, lc2 = self.link_length_1, self.link_com_pos_1, self.link_com_pos_2
        I1 = I2 = self.link_moi
        g = self.gravity
        return np.array([m1 * lc1**2, m2, l1**2 + lc2**2, 2 * l1 * lc2, I1, I2, lc2**2,
                         l1 * lc2, m2 * lc2 * g, np.pi / 2.0, -m2 * l1 * lc2,
                         2 * m2 * l1 * lc2, (m1 * lc1 + m2 * l1) * g, m2 * l1 * lc2,
                         m2 * lc2**2 + I2])

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        # one compiled pass per system, the arithmetic of step_numpy bit for bit
        from core.domains._acrobot_kernels import step

        torque = self.torques[np.asarray(actions)]
        return step(_kernel_input(states), torque, self._constants,
                    float(self.step_time), float(self.max_vel_1), float(self.max_vel_2))

    def step_numpy(self, states: np.ndarray, actions: np.ndarray,
                   rng: np.random.Generator | None = None) -> np.ndarray:
        """:meth:`step` as NumPy passes over the batch: the formulation the compiled kernel
        (:mod:`core.domains._acrobot_kernels`) reproduces bit for bit, kept as its reference
        (tests/core/test_domains_reference.py)."""
        a = self.torques[actions]
        h = self.step_time
        h2 = h / 2.0
        s = states.T  # by rows: each equation reads whole rows (a quarter fewer array calls)
        k1 = self._dsdt(s, a)
        k2 = self._dsdt(s + h2 * k1, a)
        k3 = self._dsdt(s + h2 * k2, a)
        k4 = self._dsdt(s + h * k3, a)
        ns = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out = np.empty_like(states, dtype=np.float64)
        out[:, 0] = _wrap(ns[0], -np.pi, np.pi)
        out[:, 1] = _wrap(ns[1], -np.pi, np.pi)
        out[:, 2] = np.clip(ns[2], -self.max_vel_1, self.max_vel_1)
        out[:, 3] = np.clip(ns[3], -self.max_vel_2, self.max_vel_2)
        return out

    def foot(self, states: np.ndarray) -> np.ndarray:
        """Position of the tip of link 2 in m, ``(n, S)`` -> ``(n, 2)``, y up, hip at 0."""
        t1, t12 = states[:, 0], states[:, 0] + states[:, 1]
        return np.stack(
            [self.link_length_1 * np.sin(t1) + self.link_length_2 * np.sin(t12),
             -self.link_length_1 * np.cos(t1) - self.link_length_2 * np.cos(t12)],
            axis=1,
        )

    @property
    def target_height(self) -> float:
        """Height of the handstand's foot above the pivot, m: l1 + l2."""
        return self.link_length_1 + self.link_length_2

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return np.zeros(len(states), dtype=bool)

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        f = self.foot(next_states)
        return -np.hypot(f[:, 0], f[:, 1] - 2.0)

    def progress(self, states: np.ndarray) -> np.ndarray:
        return self.foot(states)[:, 1]

    @property
    def declared_reward_basis_scale(self) -> np.ndarray:
        # core.outcome.measure_contrast_scale (4096 queries; Bicycle 512), rounded;
        # tests/core/test_outcome.py measures again (never absorbed: 1)
        return np.array([0.072, 0.067, 0.079, 0.091, 0.045, 0.073, 0.042, 0.053, 1.0])

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        # one compiled pass per system, reward_basis_numpy's arithmetic bit for bit
        from core.domains._acrobot_kernels import reward_basis

        return reward_basis(_kernel_input(next_states),
                            float(self.link_length_1), float(self.link_length_2),
                            float(_QUERY_HALF_WIDTHS[2]), float(_QUERY_HALF_WIDTHS[3]))

    def reward_basis_numpy(self, states: np.ndarray, actions: np.ndarray,
                           next_states: np.ndarray) -> np.ndarray:
        """:meth:`reward_basis` as NumPy passes, the compiled kernel's reference."""
        f = 0.5 * self.foot(next_states)
        w1 = next_states[:, 2] / _QUERY_HALF_WIDTHS[2]
        w2 = next_states[:, 3] / _QUERY_HALF_WIDTHS[3]
        return np.stack([f[:, 1], f[:, 0], -np.cos(next_states[:, 0]),
                         -np.cos(next_states[:, 0] + next_states[:, 1]), w1, w2, w1 * w1,
                         w2 * w2], axis=1)

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-0.1, 0.1, (n, 4))

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-_QUERY_HALF_WIDTHS, _QUERY_HALF_WIDTHS, (n, 4))

    def replay_drawing(self, states: np.ndarray, color: RGB) -> Drawing:
        """The replay of ``(K+1, 4)`` states (θ1, θ2, θ̇1, θ̇2), θ1 = 0 hanging down, θ2 relative.

        Pivot at the origin; elbow = l1 (sin θ1, −cos θ1); foot = :meth:`foot`. The dashed
        target line is at z = :attr:`target_height`, the foot's goal.
        """
        s = check_frames(states, self.state_dim, self.name)
        t1 = s[:, 0]
        pivot = np.zeros((len(s), 2))
        elbow = self.link_length_1 * np.stack([np.sin(t1), -np.cos(t1)], axis=1)
        foot = self.foot(s)
        c1, a1 = segment(pivot, elbow)
        c2, a2 = segment(elbow, foot)
        h = self.target_height
        dashes = [np.array([[u, h], [u + 0.15, h]]) for u in np.arange(-2.2, 2.2, 0.3)]
        lines = [(d, GREEN, 3.0) for d in dashes]
        parts = [
            Part("link1", "box", (self.link_length_1, 0.08), color, c1, a1),
            Part("link2", "box", (self.link_length_2, 0.08), (200, 140, 60), c2, a2),
            Part("elbow", "sphere", (0.07, 0.07), DARK, elbow, np.zeros(len(s))),
            Part("pivot", "sphere", (0.09, 0.09), DARK, pivot, np.zeros(len(s))),
            Part("foot", "sphere", (0.07, 0.07), RED, foot, np.zeros(len(s))),
        ]
        return Drawing(parts, lines, [("target", (1.85, h + 0.15))], trail=foot,
                       extent=(-2.2, 2.2, -2.2, 2.3))

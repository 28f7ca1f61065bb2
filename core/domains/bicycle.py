"""Bicycle balancing (Randløv & Alstrøm 1998), with the actions and 20 features of LSPI.

Dynamics are Randløv & Alstrøm's "Learning to drive a bicycle using reinforcement learning and
shaping" (ICML 1998) as used by Lagoudakis & Parr's LSPI code (JMLR 2003); the heading update is
the small-step form ψ̇ = sign(θ)·v/r_b of the back wheel's turn instead of tracking both tyre
positions.

=====  ======  =====================  ========================================
index  name    bounds                 meaning
=====  ======  =====================  ========================================
0      ω       [-π/15, π/15] alive    tilt of the bicycle from vertical (rad)
1      ω̇       unbounded              tilt rate (rad/s)
2      θ       [-1.3963, 1.3963]      handlebar angle from neutral (rad)
3      θ̇       unbounded              handlebar rate (rad/s)
4      ψ       [-π, π)                heading (rad), wrapped
=====  ======  =====================  ========================================

- Actions, in the paper's order, as (T, d) = (handlebar torque N·m, rider displacement m):
  (-1, 0), (1, 0), (0, -0.02), (0, 0.02), (0, 0).
- Step (dt = 0.01 s): the rider's displacement is perturbed by w ~ U[-0.02, 0.02] m, drawn from
  the ``rng`` passed to :meth:`Bicycle.step`; φ = ω + atan((d + w)/h);
  ω̈ = (h M g sin φ − cos φ (I_dc σ̇ θ̇ + sign θ v² (M_d R (1/r_f + 1/r_b) + M h / r_CM))) / I_bike;
  θ̈ = (T − I_dv σ̇ ω̇) / I_dl; semi-implicit Euler in the order ω̇, ω, θ̇, θ; clip |θ| ≤ 1.3963;
  ψ += dt sign(θ) v / r_b with the radii of the step's start, as Randløv & Alstrøm move the back
  tyre. Radii for θ ≠ 0: r_CM = √((l−c)² + l²/tan²θ), r_f = l/|sin θ|, r_b = l/|tan θ|; for
  θ = 0 all are 9999999 (straight ahead).
- The bicycle falls (absorbing) when |ω| > π/15. Reward (ours, in the paper's spirit): −|ω'|/(π/15)
  per step, ω' the tilt after the step, so at most 1 in size while alive; the step that falls
  adds the paper's fixed penalty, −1000, more than any K = 300 step sum of the per-step
  penalty. Every step after the fall earns −1, the worst a live step can earn (as Cart-Pole's
  failed steps do), so that over the horizon T = 30000 steps (5 min of riding, paper) the return
  measures mainly how long the bicycle stayed up: the target earns about −335, a fall at once
  about −31 000, and a policy that balances throughout while tilting three times as much as the
  target about −1000. (With 0 after the fall, that last policy would score like an immediate
  fall.)
- P0: the upright bicycle, all zeros. P̂0 (query starts, ours): close to balanced, as the paper
  asks: ω, ω̇, θ, θ̇ uniform in ±(π/150, 0.05, 0.05, 0.1), a tenth of the fall angle and rates
  from which the target recovered in 4000 of 4000 draws (at ±0.1 it fell in 3 %, so such
  queries would show two falls), and the heading uniform on [-π, π), which a 30000-step episode
  can reach and which no balancing policy should care about.
- Features (20, LSPI): 1, ω, ω̇, ω², ω̇², ωω̇, θ, θ̇, θ², θ̇², θθ̇, ωθ, ωθ², ω²θ, ψ, ψ², ψθ, ψ̂, ψ̂², ψ̂θ,
  raw units, with ψ̂ = π − ψ, or −π − ψ when ψ > 0 (the angle measured from the other side).
- Target θ*: steer into the fall, u = 30ω + 5ω̇ − 5θ − 0.5θ̇, as a softmax with logits
  (−βu, +βu, 0, 0, 0), β = 10 (T = +1 is likelier when u > 0).

Replay: two views side by side, the lean from behind and the handlebar from above
(:meth:`Bicycle.replay_drawing`).

The step, radii and features run as compiled loops (:mod:`core.domains._bicycle_kernels`),
bit for bit the NumPy formulation of these equations (tests/core/test_bicycle.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from core.domains.base import Domain, check_actions, check_states, polynomial_map
from core.drawing import DARK, GREY, RED, RGB, Drawing, Part, check_frames, segment

__all__ = ["Bicycle"]

#: how a fallen bicycle is drawn: lying almost flat (the stored lean stops at the fall angle,
#: a mere 12°, since a fall ends the run)
FALLEN_LEAN = np.deg2rad(80.0)
_TOP_VIEW_U = 1.6  # m, where the replay's top view sits to the right of the rear view
_FALL_LINE = 1.05  # m, length of the replay's fall-angle marks

#: feature index of ω, ω̇, θ, θ̇ in :meth:`Bicycle.features`
_LINEAR = (1, 2, 6, 7)


@dataclass(frozen=True)
class Bicycle(Domain):
    speed: float = 10.0 / 3.6  # v, m/s
    gravity: float = 9.82  # g, m/s²
    d_cm: float = 0.3  # vertical distance of the rider's centre of mass above the bike's, m
    c: float = 0.66  # horizontal distance front tyre contact to centre of mass, m
    h: float = 0.94  # height of the centre of mass over the ground, m
    mass_cycle: float = 15.0  # M_c, kg
    mass_tyre: float = 1.7  # M_d, kg
    mass_person: float = 60.0  # M_p, kg
    tyre_radius: float = 0.34  # R, m
    wheelbase: float = 1.11  # l, distance between the tyres' contact points, m
    max_handlebar: float = 1.3963  # rad (80°)
    fall_angle: float = np.pi / 15  # rad (12°)
    noise: float = 0.02  # half-width of the rider's displacement noise w, m
    fall_penalty: float = 1000.0
    #: β of the target policy's logits (−βu, +βu, 0, 0, 0)
    target_gain: float = 10.0
    #: half-widths of P̂0 for ω, ω̇, θ, θ̇
    query_box: tuple[float, float, float, float] = (np.pi / 150, 0.05, 0.05, 0.1)

    name = "bicycle"
    state_names = ("omega", "omega_dot", "theta", "theta_dot", "psi")
    #: the tilt, its rate and the handlebar angle scaled by ``state_scale``, and their squares;
    #: with the ``absorbed`` term (fallen) that :mod:`core.outcome` adds
    reward_basis_names = ("tilt", "tilt_rate", "handlebar", "tilt_sq", "tilt_rate_sq",
                          "handlebar_sq")
    action_names = ("torque_left", "torque_right", "lean_left", "lean_right", "none")
    K = 300
    T = 30000
    #: the fall's penalty, −1000, outweighs every sum of the per-step penalty (at most 1 a step)
    #: over a query's steps only while K < 1000: past that a run that falls late could earn
    #: less than one that tilts throughout, and the reward judge would prefer the fall
    K_bounds = (1, 999)
    dt = 0.01
    title = "Bicycle"
    description = ("Keep a bicycle riding at constant speed from falling over, by steering and "
                   "shifting the rider's weight.")
    replay_note = ("Each run shows the bicycle from behind (the lean; past a red line it falls, "
                   "and is then drawn lying on the ground) and from above (the front wheel and "
                   "handlebar turning). The bicycle should not fall.")
    return_note = "a penalty every step for the lean, and a large one for falling over"

    # ---- derived constants -------------------------------------------------------------------
    @property
    def mass(self) -> float:
        """M = M_c + M_p, kg."""
        return self.mass_cycle + self.mass_person

    @property
    def sigma_dot(self) -> float:
        """σ̇ = v/R, angular velocity of the tyres, rad/s."""
        return self.speed / self.tyre_radius

    @property
    def inertia_bike(self) -> float:
        """I_bike = (13/3) M_c h² + M_p (h + d_CM)², kg·m²."""
        return 13.0 / 3.0 * self.mass_cycle * self.h**2 + self.mass_person * (self.h + self.d_cm) ** 2

    @property
    def inertia_dc(self) -> float:
        """I_dc = M_d R², a tyre about its axle, kg·m²."""
        return self.mass_tyre * self.tyre_radius**2

    @property
    def inertia_dv(self) -> float:
        """I_dv = (3/2) M_d R², kg·m²."""
        return 1.5 * self.mass_tyre * self.tyre_radius**2

    @property
    def inertia_dl(self) -> float:
        """I_dl = (1/2) M_d R², a tyre about its diameter, kg·m²."""
        return 0.5 * self.mass_tyre * self.tyre_radius**2

    # ---- constants ---------------------------------------------------------------------------
    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -0.02], [0.0, 0.02], [0.0, 0.0]])

    @property
    def state_scale(self) -> np.ndarray:
        # Rounded 90th percentiles of |s_k − s_0| over K-step runs from P̂0, pooled over the
        # target and the uniform-random policy: (0.22, 1.1, 1.2, 5.5, 0.8) measured, and ω's is
        # the fall angle π/15 ≈ 0.21. The target alone moves each dimension about a tenth of
        # this, in the same proportions, so the weighting holds for good and bad policies alike
        # (tests/core/test_bicycle.py measures it again).
        return np.array([0.2, 1.0, 1.0, 5.0, 1.0])

    @property
    def feature_scale(self) -> np.ndarray:
        # The features linear in the state (1, ω, ω̇, θ, θ̇, ψ, ψ̂) by their spread over P̂0, as
        # Domain.feature_scale does; the products and squares by their spread over the states
        # the uniform policy visits within K steps from P̂0. At P̂0's starts the products are
        # tiny (ω²θ about 1e-5) while in a fall they reach 1e-2: scaled by P̂0 alone, a weight
        # of 1 on them moves a logit by thousands once the bicycle tilts, prior draws are ruled
        # by them, and the learner must learn ten weights to within 1e-4 of zero before any
        # answer speaks of balancing (measured in docs/learner.md). θ* uses only the linear
        # features, so its prior log density is the same −8.8 either way.
        # tests/core/test_bicycle.py measures every value again (rounded to two digits here).
        return np.array([1.0, 0.012, 0.029, 0.010, 0.25, 0.048, 0.029, 0.058, 0.30, 6.2,
                         1.4, 0.052, 0.059, 0.010, 1.8, 3.0, 0.71, 4.8, 8.7, 1.9])

    @property
    def target_theta(self) -> np.ndarray:
        u = np.zeros(20)
        u[list(_LINEAR)] = (30.0, 5.0, -5.0, -0.5)  # u = 30ω + 5ω̇ − 5θ − 0.5θ̇
        theta = np.zeros((5, 20))
        theta[0] = -self.target_gain * u
        theta[1] = self.target_gain * u
        return theta

    # ---- dynamics ----------------------------------------------------------------------------
    def radii(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Turning radii (r_CM, r_f, r_b) in m of the handlebar angles ``theta (n,)``.

        Each ``(n,)``; 9999999 where θ = 0 (the formulas divide by tan θ).
        """
        from core.domains._bicycle_kernels import radii_of

        return radii_of(np.asarray(theta, dtype=np.float64), *self._radius_constants)

    def features(self, states: np.ndarray) -> np.ndarray:
        # built feature-major, (20, n), and returned as its (n, 20) transpose: each feature is
        # one contiguous row, and the rollout reads (P, F, R) without a copy
        from core.domains._bicycle_kernels import features

        return features(check_states(self, states)).T

    def feature_map(self) -> dict[str, Any]:
        # LSPI's 20 features in raw units (the kernel's features, in its order)
        names = ["1", "w", "wd", "w^2", "wd^2", "w*wd", "t", "td", "t^2", "td^2", "t*td",
                 "w*t", "w*t^2", "w^2*t", "psi", "psi^2", "psi*t", "psih", "psih^2", "psih*t"]
        variables = ["w", "wd", "t", "td", "psi", "psih"]
        terms = []
        for name in names:
            e = [0] * 6
            for factor in ([] if name == "1" else name.split("*")):
                v, _, power = factor.partition("^")
                e[variables.index(v)] += int(power or 1)
            terms.append(e)
        return polynomial_map([(v, min(i, 4), 0.0, 1.0) for i, v in enumerate(variables)], terms,
                              names, transforms={"psih": "psi_hat"})

    @cached_property
    def _radius_constants(self) -> tuple[float, float, float]:
        """(l, (l − c)², l²): what the turning radii are computed from."""
        l = self.wheelbase  # noqa: E741
        return l, (l - self.c) ** 2, l**2

    @cached_property
    def _step_constants(self) -> tuple:
        """What :func:`core.domains._bicycle_kernels.step` takes after the states, actions and
        noise: the action tables ``torque (A,)`` and ``displacement (A,)``, then the constants
        and their products, each grouped as the formulas group them so the arithmetic is the
        same operation for operation, and last :attr:`_radius_constants`."""
        v = self.speed
        return (np.ascontiguousarray(self.action_values[:, 0]),
                np.ascontiguousarray(self.action_values[:, 1]),
                self.h * self.mass * self.gravity,  # h M g
                self.inertia_dc * self.sigma_dot,  # I_dc σ̇
                v**2,
                self.mass_tyre * self.tyre_radius,  # M_d R
                self.mass * self.h,  # M h
                self.inertia_dv * self.sigma_dot,  # I_dv σ̇
                v, self.h, self.inertia_bike, self.inertia_dl, self.dt, self.max_handlebar,
                *self._radius_constants)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        states = check_states(self, states)
        actions = check_actions(self, actions, len(states))
        w = rng.uniform(-self.noise, self.noise, len(states))
        from core.domains._bicycle_kernels import step

        return step(states, actions, w, *self._step_constants)

    def terminal(self, states: np.ndarray) -> np.ndarray:
        return np.abs(check_states(self, states)[:, 0]) > self.fall_angle

    def reward(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        check_states(self, states)
        tilt = np.abs(check_states(self, next_states, "next_states")[:, 0]) / self.fall_angle
        return -tilt - self.fall_penalty * (tilt > 1.0)

    def terminal_reward(self, states: np.ndarray) -> np.ndarray:
        return np.full(len(check_states(self, states)), -1.0)

    def progress(self, states: np.ndarray) -> np.ndarray:
        """How upright: −|ω|/(π/15) in [−1, 0], −2 once fallen (the ``progress`` judges)."""
        tilt = np.abs(check_states(self, states)[:, 0]) / self.fall_angle
        return np.where(tilt > 1.0, -2.0, -tilt)

    @property
    def declared_reward_basis_scale(self) -> np.ndarray:
        # core.outcome.measure_contrast_scale (4096 queries; Bicycle 512), rounded;
        # tests/core/test_outcome.py measures again
        return np.array([1.4, 1.7, 1.7, 0.15, 0.98, 0.79, 0.12])

    def reward_basis(self, states: np.ndarray, actions: np.ndarray,
                     next_states: np.ndarray) -> np.ndarray:
        z = np.clip(next_states[:, :3] / self.state_scale[:3], -1.5, 1.5)
        return np.concatenate([z, z * z], axis=1)

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((n, 5))

    def sample_query_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        box = np.asarray(self.query_box)
        return np.concatenate(
            [rng.uniform(-box, box, (n, 4)), rng.uniform(-np.pi, np.pi, (n, 1))], axis=1
        )

    def replay_drawing(self, states: np.ndarray, color: RGB) -> Drawing:
        """The replay of ``(K+1, 5)`` states (ω, ω̇, θ, θ̇, ψ): two views side by side.

        - Rear view (left, at u = 0): the bike is a bar from the ground contact (0, 0) to the
          centre of mass at height h = 0.94 m, leaning by ω: top at (h sin ω, h cos ω). Red
          lines mark the fall angle ±π/15. Once |ω| passes it the run has ended in a fall, and
          the bike is drawn lying on its side (lean ±80°), so that a fall cannot be missed.
        - Top view (right, at u = 1.6, forward = up): the frame is fixed, the front wheel is
          turned by the handlebar angle θ (θ > 0 turns left, counter-clockwise) about the head
          at the frame's front end. The heading ψ is not drawn (it changes little in a query).
        """
        s = check_frames(states, self.state_dim, self.name)
        omega, theta = s[:, 0], s[:, 2]
        fall = self.fall_angle
        omega = np.where(np.abs(omega) > fall, np.sign(omega) * FALLEN_LEAN, omega)
        n = len(s)
        base = np.zeros((n, 2))
        top = self.h * np.stack([np.sin(omega), np.cos(omega)], axis=1)
        bar_c, bar_a = segment(base, top)
        u0 = _TOP_VIEW_U
        rear_hub = np.tile([u0, 0.0], (n, 1))
        head = np.tile([u0, self.wheelbase], (n, 1))
        wheel_r = self.tyre_radius  # wheels drawn as boxes of length 2R
        # the front wheel points forward (+z, angle π/2) turned by θ
        front_a = np.pi / 2 + theta
        f = _FALL_LINE
        lines = [
            (np.array([[-0.9, 0.0], [0.9, 0.0]]), DARK, 3.0),
            (np.array([[0.0, 0.0], [f * np.sin(fall), f * np.cos(fall)]]), RED, 2.0),
            (np.array([[0.0, 0.0], [-f * np.sin(fall), f * np.cos(fall)]]), RED, 2.0),
            (np.array([[0.0, 0.0], [0.0, f]]), GREY, 1.0),
        ]
        parts = [
            Part("lean", "box", (self.h, 0.07), color, bar_c, bar_a),
            Part("rider", "sphere", (0.1, 0.1), color, top, np.zeros(n)),
            Part("frame", "box", (self.wheelbase, 0.05), DARK, (rear_hub + head) / 2,
                 np.full(n, np.pi / 2)),
            Part("rear_wheel", "box", (2 * wheel_r, 0.12), GREY, rear_hub, np.full(n, np.pi / 2)),
            Part("front_wheel", "box", (2 * wheel_r, 0.12), GREY, head, front_a),
            Part("handlebar", "box", (0.7, 0.05), color, head, front_a + np.pi / 2),
        ]
        labels = [("rear view: lean ω", (-0.45, -0.12)),
                  ("top view: handlebar θ", (u0 - 0.5, -0.42))]
        return Drawing(parts, lines, labels, trail=top, extent=(-0.95, u0 + 0.7, -0.6, 1.6))

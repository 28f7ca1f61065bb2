"""Cart-Pole simulated as rigid bodies and joints in pymunk (Chipmunk2D).

Everything but :meth:`PymunkCartPole.step` is inherited from :class:`core.domains.cart_pole.CartPole`:
the same state layout, actions, features, reward, failure test, P0, P̂0, K, T, dt, state scale
and target. See that module for the state table.

Mechanics (SI units, y up, the pivot at height 0):

- cart: mass m_c = 1 kg, infinite moment (it cannot rotate), its centre held on a horizontal
  groove joint (a slide along y = 0, ±1 km long) on the static ground;
- pole: a uniform rod of mass m_p = 0.1 kg and length 2l = 1 m, moment m_p (2l)²/12 = m_p l²/3
  about its centre (the 4/3 in Florian's equations), its lower end on a pivot joint at the
  cart's centre; gravity (0, -9.8) m/s² acts on both bodies, the action's force on the cart;
- no shapes, so the systems of a batch overlap without colliding (and without an O(N²) broad
  phase); all systems of a batch share one Space, built on the first call of a batch size and
  reused by later ones with nothing carried over (see :mod:`core.domains._pymunk_batch`).

State mapping: θ is clockwise from upright while pymunk angles are counter-clockwise, so the
pole's body angle is -θ; the pole's centre is at (x + l sinθ, l cosθ).

Integration: pymunk's semi-implicit Euler with iterative joint impulses, ``substeps`` sub-steps
of τ/substeps per step. The closed-form CartPole takes one explicit-Euler step of τ = 0.02 s, a
first-order method: the two differ by that method's error (see tests/core/test_pymunk_domains.py),
while pymunk with 20 sub-steps follows the exact ODE much more closely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from core.domains._pymunk_batch import BatchSpace, F, PooledSpaces
from core.domains.base import check_actions, check_states
from core.domains.cart_pole import CartPole

__all__ = ["PymunkCartPole"]

#: half-length of the cart's groove in m (far beyond the ±2.4 m failure bound)
GROOVE_HALF_LENGTH = 1000.0


@dataclass(frozen=True)
class PymunkCartPole(PooledSpaces, CartPole):
    #: pymunk steps per domain step of τ
    substeps: int = 20
    #: pymunk solver iterations per sub-step. Warm-started from the previous sub-step's
    #: impulses, 1 to 30 give the same error against the exact dynamics to 3 digits (measured
    #: from P0 and P̂0), while each iteration costs about as much as the rest of a sub-step.
    iterations: int = 2

    name = "cart_pole_pymunk"
    title = "Cart-Pole (pymunk)"
    description = ("The Cart-Pole task, simulated as rigid bodies and joints with the pymunk "
                   "physics engine.")
    variant_of = "cart_pole"

    @property
    def pole_moment(self) -> float:
        """Moment of inertia of the pole about its centre in kg·m²: m_p (2l)² / 12."""
        return self.masspole * self.length**2 / 3.0

    def build_space(self, n: int) -> BatchSpace:
        """A fresh Space with ``n`` carts and poles (roles 0 and 1), not yet placed.

        Loops over the systems in Python: pymunk can only create bodies and joints one by one.
        """
        ground = pymunk.Body(body_type=pymunk.Body.STATIC)
        carts = [pymunk.Body(self.masscart, math.inf) for _ in range(n)]
        poles = [pymunk.Body(self.masspole, self.pole_moment) for _ in range(n)]
        g = GROOVE_HALF_LENGTH
        joints = [
            j
            for cart, pole in zip(carts, poles, strict=True)
            for j in (
                pymunk.GrooveJoint(ground, cart, (-g, 0.0), (g, 0.0), (0.0, 0.0)),
                pymunk.PivotJoint(cart, pole, (0.0, 0.0), (0.0, -self.length)),
            )
        ]
        return BatchSpace([carts, poles], ground, joints, (0.0, -self.gravity), self.iterations)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One step of τ from ``states (n, 4)`` under ``actions (n,)`` -> ``(n, 4)``.

        A pure function of its inputs: in a Space kept for this batch size (impulses cleared, see
        :mod:`core.domains._pymunk_batch`), every body is placed from the input states through
        the batch API, stepped, and read back. ``rng`` is unused (deterministic).
        """
        states = check_states(self, states)
        actions = check_actions(self, actions, len(states))
        n = len(states)
        if n == 0:
            return states.copy()
        x, x_dot, theta, theta_dot = states.T
        s, c = np.sin(theta), np.cos(theta)
        half = self.length
        zero = np.zeros(n)
        force = np.zeros((2, n, 2))
        force[0, :, 0] = self.forces[actions]
        with self.spaces().space(n) as bs:
            bs.set_kinematics(
                angle=np.stack([zero, -theta]),
                position=np.stack(
                    [np.stack([x, zero], -1), np.stack([x + half * s, half * c], -1)]
                ),
                velocity=np.stack(
                    [np.stack([x_dot, zero], -1),
                     np.stack([x_dot + half * c * theta_dot, -half * s * theta_dot], -1)]
                ),
                angular_velocity=np.stack([zero, -theta_dot]),
            )
            bs.advance(self.tau, self.substeps, force=force)
            k = bs.get_kinematics()
        return np.stack(
            [
                k[F.POSITION][0, :, 0],
                k[F.VELOCITY][0, :, 0],
                -k[F.ANGLE][1],
                -k[F.ANGULAR_VELOCITY][1],
            ],
            axis=1,
        )

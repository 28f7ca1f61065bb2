"""Acrobot simulated as two rigid links on pivot joints in pymunk (Chipmunk2D).

Everything but :meth:`PymunkAcrobot.step` is inherited from :class:`core.domains.acrobot.Acrobot`:
the same state layout, actions, features, reward, P0, P̂0, K, T, dt, state scale and target.
See that module for the state table.

Mechanics (SI units, y up, the hip at the origin):

- link 1: mass m1 = 1 kg, moment I1 = 1 kg·m² about its centre of mass (set directly, as the
  reference's LINK_MOI, not derived from a shape), centre lc1 = 0.5 m from the hip, on a pivot
  joint to the static ground at the hip;
- link 2: mass m2 = 1 kg, moment I2 = 1 kg·m², centre lc2 = 0.5 m from the knee, on a pivot
  joint to link 1 at the knee, l1 = 1 m from the hip;
- gravity (0, -9.8) m/s²; the action's torque τ acts at the knee, +τ on link 2 and -τ on
  link 1 (equal and opposite), so that +τ increases θ2 as in the reference's equations;
- no shapes, so the systems of a batch overlap without colliding; all share one Space, built
  on the first call of a batch size and reused by later ones with nothing carried over (see
  :mod:`core.domains._pymunk_batch`).

State mapping: with θ1 = 0 hanging down and angles counter-clockwise, link 1's body angle is θ1
and link 2's is θ1 + θ2; each link's centre is placed from the joint positions.

Integration: pymunk has no Runge-Kutta; it takes ``substeps`` semi-implicit Euler sub-steps of
dt/substeps (first order) per step of dt = 0.2 s, with iterative joint impulses. The result is
then wrapped and clipped exactly as the closed-form Acrobot does after its RK4 step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk

from core.domains._pymunk_batch import BatchSpace, F, PooledSpaces
from core.domains.acrobot import Acrobot, _wrap
from core.domains.base import check_actions, check_states

__all__ = ["PymunkAcrobot"]


def _down(angle: np.ndarray) -> np.ndarray:
    """Unit vector of a link at ``angle (k, n)`` (0 = hanging down, counter-clockwise) -> ``(k, n, 2)``."""
    return np.stack([np.sin(angle), -np.cos(angle)], axis=-1)


def _perp(angle: np.ndarray) -> np.ndarray:
    """d/dangle of :func:`_down`: ``(k, n)`` -> ``(k, n, 2)``."""
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


@dataclass(frozen=True)
class PymunkAcrobot(PooledSpaces, Acrobot):
    #: pymunk steps per domain step of dt
    substeps: int = 100
    #: pymunk solver iterations per sub-step. Warm-started from the previous sub-step's
    #: impulses, 1 to 30 give the same error against the exact dynamics to 3 digits (measured
    #: from P0 and P̂0), while each iteration costs about as much as the rest of a sub-step.
    iterations: int = 2

    name = "acrobot_pymunk"
    title = "Acrobot (pymunk)"
    description = ("The Acrobot task, simulated as rigid bodies and joints with the pymunk "
                   "physics engine.")
    variant_of = "acrobot"

    def build_space(self, n: int) -> BatchSpace:
        """A fresh Space with ``n`` acrobots (roles 0 = link 1, 1 = link 2), not yet placed.

        Loops over the systems in Python: pymunk can only create bodies and joints one by one.
        Each body's local frame has its origin at the centre of mass and the link along -y.
        """
        ground = pymunk.Body(body_type=pymunk.Body.STATIC)
        link1 = [pymunk.Body(self.link_mass_1, self.link_moi) for _ in range(n)]
        link2 = [pymunk.Body(self.link_mass_2, self.link_moi) for _ in range(n)]
        hip = (0.0, self.link_com_pos_1)
        knee_on_1 = (0.0, self.link_com_pos_1 - self.link_length_1)
        knee_on_2 = (0.0, self.link_com_pos_2)
        joints = [
            j
            for a, b in zip(link1, link2, strict=True)
            for j in (
                pymunk.PivotJoint(ground, a, (0.0, 0.0), hip),
                pymunk.PivotJoint(a, b, knee_on_1, knee_on_2),
            )
        ]
        return BatchSpace([link1, link2], ground, joints, (0.0, -self.gravity), self.iterations)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One step of dt from ``states (n, 4)`` under ``actions (n,)`` -> ``(n, 4)``.

        A pure function of its inputs: in a Space kept for this batch size (impulses cleared, see
        :mod:`core.domains._pymunk_batch`), every body is placed from the input states through
        the batch API, stepped, and read back. ``rng`` is unused (deterministic).
        """
        states = check_states(self, states)
        actions = check_actions(self, actions, len(states))
        n = len(states)
        if n == 0:
            return states.copy()
        t1, t2, w1, w2 = states.T
        angle = np.stack([t1, t1 + t2])  # (2, n) absolute link angles
        omega = np.stack([w1, w1 + w2])
        down, perp = _down(angle), _perp(angle)
        l1, lc1, lc2 = self.link_length_1, self.link_com_pos_1, self.link_com_pos_2
        position = np.stack([lc1 * down[0], l1 * down[0] + lc2 * down[1]])
        velocity = np.stack(
            [lc1 * omega[0, :, None] * perp[0],
             l1 * omega[0, :, None] * perp[0] + lc2 * omega[1, :, None] * perp[1]]
        )
        tau = self.torques[actions]
        torque = np.stack([-tau, tau])
        with self.spaces().space(n) as bs:
            bs.set_kinematics(angle=angle, position=position, velocity=velocity,
                              angular_velocity=omega)
            bs.advance(self.step_time, self.substeps, torque=torque)
            k = bs.get_kinematics()
        a, w = k[F.ANGLE], k[F.ANGULAR_VELOCITY]
        return np.stack(
            [
                _wrap(a[0], -np.pi, np.pi),
                _wrap(a[1] - a[0], -np.pi, np.pi),
                np.clip(w[0], -self.max_vel_1, self.max_vel_1),
                np.clip(w[1] - w[0], -self.max_vel_2, self.max_vel_2),
            ],
            axis=1,
        )

"""The Acrobot's step (:mod:`core.domains.acrobot`) as one compiled loop over the systems.

NumPy's formulation makes about 170 passes over the batch per step (four evaluations of the
book equations, the Runge-Kutta sums, the wrap and the clip), each a call with its own
temporary; at the batch sizes the learner steps (8 to a few hundred systems) those calls, not
the arithmetic, are the step's cost. Every operation here is one that
:meth:`core.domains.acrobot.Acrobot._dsdt` and :meth:`~core.domains.acrobot.Acrobot.step`
name, in their order and grouping (numba contracts no multiply-add without ``fastmath``), and
the sines and cosines are the C library's, as NumPy calls them on a CPU without AVX-512:
tests/core/test_domains_reference.py checks the results bit for bit against the NumPy
formulation and to 1e-9 against Gymnasium's dynamics. A module of its own so that numba is
imported, and the kernel loaded from numba's cache, only by a process that steps an Acrobot.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["step", "reward_basis"]


@numba.njit(cache=True, nogil=True, inline="always")
def _accelerations(t1: float, t2: float, w1: float, w2: float, a: float,
                   c: np.ndarray) -> tuple[float, float]:  # pragma: no cover - compiled
    """(θ̈1, θ̈2) of one system by the book equations, each product and sum grouped as Python
    groups ``Acrobot._dsdt``'s (its constant factors folded first, left to right); ``c`` as
    :func:`step` lists it."""
    cos2 = np.cos(t2)
    sin2 = np.sin(t2)
    d1 = ((c[0] + c[1] * (c[2] + c[3] * cos2)) + c[4]) + c[5]
    d2 = c[1] * (c[6] + c[7] * cos2) + c[5]
    phi2 = c[8] * np.cos((t1 + t2) - c[9])
    phi1 = (((c[10] * (w2 * w2)) * sin2 - ((c[11] * w2) * w1) * sin2)
            + c[12] * np.cos(t1 - c[9])) + phi2
    ddtheta2 = (((a + (d2 / d1) * phi1) - (c[13] * (w1 * w1)) * sin2) - phi2) \
        / (c[14] - (d2 * d2) / d1)
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return ddtheta1, ddtheta2


@numba.njit(cache=True, nogil=True)
def step(states: np.ndarray, torque: np.ndarray, c: np.ndarray, h: float, max_vel_1: float,
         max_vel_2: float) -> np.ndarray:  # pragma: no cover - compiled
    """One RK4 step of ``h`` seconds, angles wrapped and speeds clipped, of every system
    ``states (n, 4)`` under its ``torque (n,)`` -> ``(n, 4)``. ``c`` (``Acrobot._constants``):
    m1·lc1², m2, l1² + lc2², 2·l1·lc2, I1, I2, lc2², l1·lc2, m2·lc2·g, π/2, −m2·l1·lc2,
    2·m2·l1·lc2, (m1·lc1 + m2·l1)·g, m2·l1·lc2, m2·lc2² + I2."""
    n = states.shape[0]
    out = np.empty((n, 4))
    h2 = h / 2.0
    h6 = h / 6.0
    pi = np.pi
    turn = pi - (-pi)
    for i in range(n):
        a = torque[i]
        s0, s1, s2, s3 = states[i, 0], states[i, 1], states[i, 2], states[i, 3]
        # k = (θ̇1, θ̇2, θ̈1, θ̈2) at each of the four stages
        a1, b1 = _accelerations(s0, s1, s2, s3, a, c)
        k1 = (s2, s3, a1, b1)
        a2, b2 = _accelerations(s0 + h2 * k1[0], s1 + h2 * k1[1], s2 + h2 * k1[2],
                                s3 + h2 * k1[3], a, c)
        k2 = (s2 + h2 * k1[2], s3 + h2 * k1[3], a2, b2)
        a3, b3 = _accelerations(s0 + h2 * k2[0], s1 + h2 * k2[1], s2 + h2 * k2[2],
                                s3 + h2 * k2[3], a, c)
        k3 = (s2 + h2 * k2[2], s3 + h2 * k2[3], a3, b3)
        a4, b4 = _accelerations(s0 + h * k3[0], s1 + h * k3[1], s2 + h * k3[2],
                                s3 + h * k3[3], a, c)
        k4 = (s2 + h * k3[2], s3 + h * k3[3], a4, b4)
        x0 = s0 + h6 * (((k1[0] + 2 * k2[0]) + 2 * k3[0]) + k4[0])
        x1 = s1 + h6 * (((k1[1] + 2 * k2[1]) + 2 * k3[1]) + k4[1])
        x2 = s2 + h6 * (((k1[2] + 2 * k2[2]) + 2 * k3[2]) + k4[2])
        x3 = s3 + h6 * (((k1[3] + 2 * k2[3]) + 2 * k3[3]) + k4[3])
        # the wrap by whole turns, repeated subtraction as in Gymnasium's ``wrap``
        while x0 > pi:
            x0 = x0 - turn
        while x0 < -pi:
            x0 = x0 + turn
        while x1 > pi:
            x1 = x1 - turn
        while x1 < -pi:
            x1 = x1 + turn
        out[i, 0] = x0
        out[i, 1] = x1
        out[i, 2] = -max_vel_1 if x2 < -max_vel_1 else (max_vel_1 if x2 > max_vel_1 else x2)
        out[i, 3] = -max_vel_2 if x3 < -max_vel_2 else (max_vel_2 if x3 > max_vel_2 else x3)
    return out


@numba.njit(cache=True, nogil=True)
def reward_basis(states: np.ndarray, l1: float, l2: float, speed_1: float,
                 speed_2: float) -> np.ndarray:  # pragma: no cover - compiled
    """``Acrobot.reward_basis`` of the states reached ``states (n, 4)`` -> ``(n, 8)``: the
    foot's height and side (halved), both links' −cos to the vertical, both speeds divided by
    ``speed_1``, ``speed_2`` (the P̂0 half-widths) and their squares, in ``Acrobot.foot``'s and
    ``reward_basis``'s arithmetic."""
    n = states.shape[0]
    out = np.empty((n, 8))
    for i in range(n):
        t1 = states[i, 0]
        t12 = t1 + states[i, 1]
        cos1 = np.cos(t1)
        cos12 = np.cos(t12)
        w1 = states[i, 2] / speed_1
        w2 = states[i, 3] / speed_2
        out[i, 0] = 0.5 * (-l1 * cos1 - l2 * cos12)
        out[i, 1] = 0.5 * (l1 * np.sin(t1) + l2 * np.sin(t12))
        out[i, 2] = -cos1
        out[i, 3] = -cos12
        out[i, 4] = w1
        out[i, 5] = w2
        out[i, 6] = w1 * w1
        out[i, 7] = w2 * w2
    return out

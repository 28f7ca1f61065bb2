"""The Bicycle's per-step work (:mod:`core.domains.bicycle`) as compiled loops.

One pass per system instead of NumPy's ~60 passes over the batch with their temporaries: the
Bicycle's rollouts are most of its posterior update's time. Every operation is the one the
formulas in :mod:`core.domains.bicycle` name, in their order and grouping, and the
transcendental functions are the C library's, as NumPy calls them on this CPU:
tests/core/test_bicycle.py checks the results bit for bit against the NumPy formulation, so every
documented Bicycle result reproduces. A module of its own so that numba is imported, and the
kernels loaded from numba's cache, only by a process that steps a bicycle (about a second).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["features", "radii_of", "step"]


@numba.njit(cache=True, nogil=True)
def features(states: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``states (n, 5)`` -> the 20 features feature-major, ``(20, n)``."""
    n = states.shape[0]
    out = np.empty((20, n))
    for i in range(n):
        w, wd, t, td, psi = states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4]
        psi_hat = -np.pi - psi if psi > 0.0 else np.pi - psi
        wt = w * t
        out[0, i] = 1.0
        out[1, i] = w
        out[2, i] = wd
        out[3, i] = w * w
        out[4, i] = wd * wd
        out[5, i] = w * wd
        out[6, i] = t
        out[7, i] = td
        out[8, i] = t * t
        out[9, i] = td * td
        out[10, i] = t * td
        out[11, i] = wt
        out[12, i] = wt * t
        out[13, i] = wt * w
        out[14, i] = psi
        out[15, i] = psi * psi
        out[16, i] = psi * t
        out[17, i] = psi_hat
        out[18, i] = psi_hat * psi_hat
        out[19, i] = psi_hat * t
    return out


@numba.njit(cache=True, nogil=True)
def _radii(theta: float, wheelbase: float, lc2: float,
           l2: float) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """(r_CM, r_f, r_b) of one handlebar angle; ``lc2`` = (l − c)², ``l2`` = l² of the
    ``wheelbase`` l."""
    if theta == 0.0:  # straight ahead: the formulas divide by tan θ
        return 9999999.0, 9999999.0, 9999999.0
    tan = np.tan(theta)
    return (np.sqrt(lc2 + l2 / (tan * tan)), wheelbase / abs(np.sin(theta)),
            wheelbase / abs(tan))


@numba.njit(cache=True, nogil=True)
def radii_of(theta, wheelbase, lc2, l2):  # pragma: no cover - compiled
    """:func:`_radii` of every angle of ``theta (n,)`` -> three ``(n,)``."""
    out = np.empty((3, len(theta)))
    for i in range(len(theta)):
        out[0, i], out[1, i], out[2, i] = _radii(theta[i], wheelbase, lc2, l2)
    return out[0], out[1], out[2]


@numba.njit(cache=True, nogil=True)
def step(states, actions, w, torques, disps, hmg, idc_sd, v2, md_r, m_h, idv_sd, v, h,
         inertia_bike, inertia_dl, dt, max_handlebar, wheelbase, lc2, l2):  # pragma: no cover
    """One step of every system: ``states (n, 5)``, ``actions (n,)``, the rider's noise
    ``w (n,)`` -> ``(n, 5)``; the constants as ``Bicycle._step_constants`` lists them
    (:mod:`core.domains.bicycle`)."""
    n = states.shape[0]
    out = np.empty((n, 5))
    two_pi = 2.0 * np.pi
    for i in range(n):
        omega, omega_d, theta, theta_d, psi = (states[i, 0], states[i, 1], states[i, 2],
                                               states[i, 3], states[i, 4])
        a = actions[i]
        r_cm, r_f, r_b = _radii(theta, wheelbase, lc2, l2)
        sign = 1.0 if theta > 0.0 else (-1.0 if theta < 0.0 else 0.0)
        phi = omega + np.arctan((disps[a] + w[i]) / h)
        omega_dd = (hmg * np.sin(phi) - np.cos(phi) * (
            idc_sd * theta_d + sign * v2 * (md_r * (1.0 / r_f + 1.0 / r_b) + m_h / r_cm))
        ) / inertia_bike
        theta_dd = (torques[a] - idv_sd * omega_d) / inertia_dl
        # semi-implicit Euler: each position moves with its freshly updated rate
        omega_d = omega_d + dt * omega_dd
        theta_d = theta_d + dt * theta_dd
        out[i, 0] = omega + dt * omega_d
        out[i, 1] = omega_d
        out[i, 2] = min(max(theta + dt * theta_d, -max_handlebar), max_handlebar)
        out[i, 3] = theta_d
        # wrap to [-π, π) as (ψ + π) mod 2π − π, with Python's (and NumPy's) floored modulo
        psi = psi + dt * sign * v / r_b + np.pi
        if psi < 0.0 or psi >= two_pi:
            psi %= two_pi
        out[i, 4] = psi - np.pi
    return out

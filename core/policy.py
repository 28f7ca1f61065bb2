"""The policy families: log-linear softmax policies π(a|s,θ) = exp(φ(s)·θ_a) / Σ_b exp(φ(s)·θ_b)
over discrete actions, and linear-Gaussian policies a ~ N(θ φ(s), diag σ²) over a Box (below).

θ has shape ``(A, F)``; a batch of policies is ``(P, A, F)``. Features are ``(n, F)`` or, for a
batch of policies each with its own states, ``(P, n, F)``.

The action axis is tiny (A = 2..5 in every domain). NumPy reduces a short *last* axis tens of
times slower than it combines A whole slices (≈300 µs against ≈8 µs for a max over 10⁴ × 2), so
:func:`softmax` and :func:`sample_actions` loop over the A slices of the action axis instead of
calling ``max``/``sum``/``cumsum`` along it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "logits",
    "log_probs",
    "probs",
    "softmax",
    "sample_actions",
    "score",
    "check_theta",
    "BoxActions",
    "gaussian_log_density",
    "gaussian_score",
    "live_steps",
]

# above this many actions the per-slice loops lose to NumPy's own reductions
_SLICE_LOOP_MAX_A = 32
_LOG_SQRT_2PI = 0.5 * float(np.log(2.0 * np.pi))


def check_theta(theta: np.ndarray, shape: tuple[int, int], what: str = "theta") -> np.ndarray:
    """Return ``theta`` as float64 of shape ``(..., A, F)`` == ``(..., *shape)`` or raise."""
    arr = np.asarray(theta, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != tuple(shape):
        raise ValueError(f"{what} must have shape (..., {shape[0]}, {shape[1]}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite")
    return arr


def logits(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """φ(s)·θ_a: ``features (..., n, F)``, ``theta (..., A, F)`` -> ``(..., n, A)``."""
    return features @ np.swapaxes(theta, -1, -2)


def _slices(z: np.ndarray, axis: int) -> list[np.ndarray]:
    """The ``z.shape[axis]`` slices of ``z`` along ``axis``, as views (plain indexing: a
    softmax over a few thousand systems is called every step, and np.moveaxis's checks
    cost as much as its arithmetic)."""
    pre = (slice(None),) * (axis % z.ndim)
    return [z[pre + (j,)] for j in range(z.shape[axis])]


def _keep_axis(m: np.ndarray, axis: int, ndim: int) -> np.ndarray:
    """``m`` with a length-1 ``axis`` put back (``np.expand_dims`` without its checks)."""
    return m[(slice(None),) * (axis % ndim) + (None,)]


def _max_over(z: np.ndarray, axis: int) -> np.ndarray:
    """``z.max(axis, keepdims=True)``, fast for a short axis."""
    if z.shape[axis] > _SLICE_LOOP_MAX_A:
        return z.max(axis=axis, keepdims=True)
    zs = _slices(z, axis)
    m = zs[0].copy()
    for j in range(1, len(zs)):
        np.maximum(m, zs[j], out=m)
    return _keep_axis(m, axis, z.ndim)


def _sum_over(z: np.ndarray, axis: int) -> np.ndarray:
    """``z.sum(axis, keepdims=True)``, fast for a short axis."""
    if z.shape[axis] > _SLICE_LOOP_MAX_A:
        return z.sum(axis=axis, keepdims=True)
    zs = _slices(z, axis)
    t = zs[0].copy()
    for j in range(1, len(zs)):
        t += zs[j]
    return _keep_axis(t, axis, z.ndim)


def softmax(z: np.ndarray, axis: int = -1, out: np.ndarray | None = None) -> np.ndarray:
    """exp(z) normalised along ``axis``, shifted by the maximum so large logits cannot overflow.

    ``z`` any shape; the result has ``z``'s shape and is written to ``out`` when given (``out``
    may be ``z`` itself).
    """
    z = np.asarray(z, dtype=np.float64)
    out = np.subtract(z, _max_over(z, axis), out=out)
    np.exp(out, out=out)
    out /= _sum_over(out, axis)
    return out


def log_probs(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """log π(·|s,θ): ``(..., n, F)``, ``(..., A, F)`` -> ``(..., n, A)``, stable in the logits."""
    z = logits(features, theta)
    z -= _max_over(z, -1)
    return z - np.log(_sum_over(np.exp(z), -1))


def probs(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """π(·|s,θ): ``(..., n, F)``, ``(..., A, F)`` -> ``(..., n, A)``."""
    z = logits(features, theta)
    return softmax(z, -1, out=z)


def sample_actions(p: np.ndarray, rng: np.random.Generator, *, axis: int = -1) -> np.ndarray:
    """Draw one action per row of probabilities along ``axis`` of ``p`` -> ``p``'s shape
    without that axis, int64.

    Inverse-CDF sampling with one uniform u per row: a = #{j < A−1 : u ≥ p_0 + … + p_j}. Only
    the A − 1 inner thresholds are compared, so rounding in the cumulative sum can never yield
    an index ≥ A.
    """
    A = p.shape[axis]
    if A > _SLICE_LOOP_MAX_A:
        ps = np.moveaxis(p, axis, 0)
        u = rng.random(ps.shape[1:])
        cdf = np.cumsum(ps[:-1], axis=0)
        return (u >= cdf).sum(axis=0, dtype=np.int64)
    cols = _slices(p, axis)
    u = rng.random(cols[0].shape)
    a = np.zeros(u.shape, dtype=np.int64)
    if A == 1:
        return a
    c = cols[0].copy()
    for j in range(A - 1):
        if j:
            c += cols[j]
        a += u >= c
    return a


def score(features: np.ndarray, actions: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """∇_θ log π(a|s,θ) = φ(s) (1[a=b] − π(b|s,θ)) for each row.

    ``features (n, F)``, ``actions (n,)``, ``theta (A, F)`` -> ``(n, A, F)``.
    """
    p = probs(features, theta)
    onehot = np.zeros_like(p)
    onehot[np.arange(len(actions)), actions] = 1.0
    return (onehot - p)[:, :, None] * features[:, None, :]


# ---- the linear-Gaussian family, for a Box action space ---------------------------------------
# A domain with ``action_box`` set (:attr:`core.domains.base.Domain.action_box`) has policies
# a = μ(s) + σ ε, μ(s) = θ φ(s), ε ~ N(0, I): θ is ``(U, F)`` (the softmax's ``(A, F)`` with one
# row per action dimension), σ ``(U,)`` is the domain's, fixed (docs/learner.md, "Continuous
# actions"). An action is the drawn vector a itself, ``(..., U)`` float64 (NaN once a system is
# terminal); the environment is given a clipped to the Box, as Gymnasium users clip. The density
# of the drawn a is the Gaussian one, so the likelihood's importance weights stay exact: the
# clipping is part of the dynamics, which do not depend on θ.


@dataclass(frozen=True)
class BoxActions:
    """A Box action space and the fixed spread of a linear-Gaussian policy on it.

    ``low``, ``high``: ``(U,)`` finite bounds; ``sd``: ``(U,)`` σ > 0 of each dimension.
    """

    low: np.ndarray
    high: np.ndarray
    sd: np.ndarray

    def __post_init__(self) -> None:
        for name in ("low", "high", "sd"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64)
                               .reshape(-1))
        if not (self.low.shape == self.high.shape == self.sd.shape) or not len(self.low):
            raise ValueError("a Box's low, high and sd must be (U,) each, U >= 1")
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))
                and np.all(self.high > self.low)):
            raise ValueError(f"a Box needs finite bounds low < high, got {self.low} {self.high}")
        if not (np.all(np.isfinite(self.sd)) and np.all(self.sd > 0.0)):
            raise ValueError(f"a Gaussian policy's sd must be finite and > 0, got {self.sd}")

    @property
    def dim(self) -> int:
        """U, the number of action dimensions."""
        return len(self.low)

    @property
    def scale(self) -> np.ndarray:
        """``(U,)``: the range high − low, the unit of a trajectory's action distance (the
        whole range counts one, as two different discrete actions do)."""
        return self.high - self.low

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """What the environment is given: ``actions (..., U)`` clipped to the Box."""
        return np.clip(actions, self.low, self.high)

    def uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` actions uniform over the Box -> ``(n, U)``: the uniform-random baseline."""
        return self.low + (self.high - self.low) * rng.random((n, self.dim))

    def sample(self, means: np.ndarray, rng: np.random.Generator,
               uniform: np.ndarray | None = None) -> np.ndarray:
        """Draws a = μ + σ ε about ``means (..., U)`` -> ``(n, U)``, the leading axes flattened
        in C order (one normal per system and dimension, in that order); the rows marked in
        ``uniform (n,)`` bool are then drawn uniform over the Box instead (:meth:`uniform`)."""
        a = (means + self.sd * rng.standard_normal(means.shape)).reshape(-1, self.dim)
        if uniform is not None:
            a[uniform] = self.uniform(int(uniform.sum()), rng)
        return a


def gaussian_log_density(features: np.ndarray, actions: np.ndarray, theta: np.ndarray,
                         sd: np.ndarray) -> np.ndarray:
    """log N(a; θ φ(s), diag σ²) summed over the U dimensions: ``features (..., n, F)``,
    ``actions (n, U)``, ``theta (..., U, F)``, ``sd (U,)`` -> ``(..., n)``."""
    z = (actions - logits(features, theta)) / sd
    return -0.5 * (z * z).sum(axis=-1) - float(np.log(sd).sum()) - len(sd) * _LOG_SQRT_2PI


def gaussian_score(features: np.ndarray, actions: np.ndarray, theta: np.ndarray,
                   sd: np.ndarray) -> np.ndarray:
    """∇_θ log N(a; θ φ(s), diag σ²) = ((a − θ φ) / σ²) φᵀ for each row: ``features (n, F)``,
    ``actions (n, U)``, ``theta (U, F)``, ``sd (U,)`` -> ``(n, U, F)``."""
    w = (actions - logits(features, theta)) / (sd * sd)
    return w[:, :, None] * features[:, None, :]


def live_steps(actions: np.ndarray) -> np.ndarray:
    """Which steps were taken from a live state: discrete ``actions (...)`` int (``-1`` once
    terminal) -> ``(...)``; continuous ``(..., U)`` float (NaN once terminal) -> ``(...)``."""
    actions = np.asarray(actions)
    if np.issubdtype(actions.dtype, np.integer):
        return actions >= 0
    return ~np.isnan(actions[..., 0])

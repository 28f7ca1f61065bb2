"""Log-linear softmax policies π(a|s,θ) = exp(φ(s)·θ_a) / Σ_b exp(φ(s)·θ_b).

θ has shape ``(A, F)``; a batch of policies is ``(P, A, F)``. Features are ``(n, F)`` or, for a
batch of policies each with its own states, ``(P, n, F)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["logits", "log_probs", "probs", "sample_actions", "score", "check_theta"]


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


def log_probs(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """log π(·|s,θ): ``(..., n, F)``, ``(..., A, F)`` -> ``(..., n, A)``, stable in the logits."""
    z = logits(features, theta)
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def probs(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """π(·|s,θ): ``(..., n, F)``, ``(..., A, F)`` -> ``(..., n, A)``."""
    z = logits(features, theta)
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def sample_actions(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one action per row of probabilities ``p (..., A)`` -> ``(...)`` int64.

    Inverse-CDF sampling with one uniform per row: vectorised, no Python loop.
    """
    u = rng.random(p.shape[:-1] + (1,))
    cdf = np.cumsum(p, axis=-1)
    a = (u > cdf).sum(axis=-1)
    return np.minimum(a, p.shape[-1] - 1).astype(np.int64)


def score(features: np.ndarray, actions: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """∇_θ log π(a|s,θ) = φ(s) (1[a=b] − π(b|s,θ)) for each row.

    ``features (n, F)``, ``actions (n,)``, ``theta (A, F)`` -> ``(n, A, F)``.
    """
    p = probs(features, theta)
    onehot = np.zeros_like(p)
    onehot[np.arange(len(actions)), actions] = 1.0
    return (onehot - p)[:, :, None] * features[:, None, :]

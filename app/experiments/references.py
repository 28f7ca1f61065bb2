"""The plot's scale of a domain: the mean returns of its target policy and of uniform random.

Imports neither :mod:`app.learner.compute` nor the job engine: the learner's processes compute the
references too (:func:`app.learner.compute.references`).
"""

from __future__ import annotations

from app.domains import get_domain
from core.protocol import target_and_uniform_returns
from core.seeding import session_rng

__all__ = ["reference_returns", "REFERENCE_EPISODES", "DEFAULT_REFERENCE_EPISODES"]

#: episodes for the target / uniform-random reference returns (Bicycle's are 30,000 steps)
REFERENCE_EPISODES = {"bicycle": 20}
DEFAULT_REFERENCE_EPISODES = 200


def reference_returns(domain_name: str, seed: int) -> dict[str, float]:
    """Mean returns of the target policy and of the uniform-random policy (θ = 0)."""
    n = REFERENCE_EPISODES.get(domain_name, DEFAULT_REFERENCE_EPISODES)
    r = target_and_uniform_returns(get_domain(domain_name), n, session_rng(seed, 0, "evaluate"))
    return {"target": float(r[0].mean()), "uniform": float(r[1].mean()), "episodes": n}

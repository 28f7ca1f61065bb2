"""How far an automated-expert session teaches a domain: the normalised return of its MAP
policy at chosen numbers of answers (the learning checks of the Gymnasium tests)."""

from __future__ import annotations

import numpy as np

from app.domains import get_domain, session_domain
from core.expert import AutomatedExpert
from core.model import LearnerConfig
from core.protocol import automated_session, target_and_uniform_returns
from core.rollout import episode_returns


def normalised_map_returns(name: str, selector: str, queries: int, seed: int,
                           at: tuple[int, ...], **settings) -> list[float]:
    """The MAP policy's mean return over 50 episodes after each of ``at`` answers of a session
    of ``queries`` (``core.protocol.automated_session``, as ``tpq run``), on the domain as the
    session sees it (``settings`` may set its ``segment_length``), scaled so that uniform random
    is 0 and the target 1 (both from 50 episodes)."""
    config = LearnerConfig.for_domain(get_domain(name), **settings)
    d = session_domain(name, config)
    target, uniform = target_and_uniform_returns(d, 50, np.random.default_rng(123)).mean(axis=1)
    out = []
    for n, posterior, _, _ in automated_session(d, config, selector, seed, queries,
                                                AutomatedExpert(d, config)):
        if n in at:
            r = episode_returns(d, posterior.map_theta, 50, np.random.default_rng(7))[0].mean()
            out.append(float((r - uniform) / (target - uniform)))
    return out

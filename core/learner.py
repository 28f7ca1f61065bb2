"""The learner's public surface, in one import for the service and the experiments.

    from core.learner import (LearnerConfig, Query, Posterior, prior_posterior,
                              update_posterior, select_query, AutomatedExpert, CHOICES)
"""

from __future__ import annotations

import numpy as np

from core.domains.base import Domain
from core.expert import NOISE_PRESETS, AutomatedExpert, parse_noise
from core.model import LearnerConfig, Posterior, Query
from core.posterior import (
    answer_log_likelihood,
    prior_posterior,
    reweight_posterior,
    update_posterior,
)
from core.selectors import SELECTOR_NAMES, make_selector
from core.vocabulary import CHOICES

__all__ = [
    "CHOICES",
    "NOISE_PRESETS",
    "parse_noise",
    "SELECTOR_NAMES",
    "make_selector",
    "AutomatedExpert",
    "answer_log_likelihood",
    "LearnerConfig",
    "Posterior",
    "Query",
    "prior_posterior",
    "reweight_posterior",
    "select_query",
    "update_posterior",
]



def select_query(
    domain: Domain, config: LearnerConfig, selector: str, posterior: Posterior,
    rng: np.random.Generator,
) -> Query:
    """The next query by the selector called ``selector`` (a name of ``core.selector_registry.SELECTORS``)."""
    return make_selector(selector, domain, config).select(posterior, rng)

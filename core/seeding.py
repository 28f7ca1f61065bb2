"""Deterministic random streams derived from one seed.

Every random choice of a learning run (posterior resample number n, query selection number n,
the automated expert's answer number n, evaluation) gets its own generator, derived from the
run's seed, the step number and the purpose. A run restarted from stored answers therefore
recomputes exactly what it computed before, and the web service, ``tpq run`` and
``tpq experiment`` agree for the same seed.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["PURPOSES", "session_rng"]

#: "assign" … "checks" serve studies, with a participant's enrolment number as the step: the
#: condition's tie-break, the participant's session seed and check positions, practice pairs,
#: check pairs; "calibrate" draws a calibration replicate's true parameters (step 0) and breaks
#: its rank ties (step n, the answers) (:mod:`app.experiments.calibration`); "predictive" the
#: outcome model's look-ahead rollouts when answer n's predictive probability is computed
#: (:mod:`core.predictive`); "shared" a study's calibration pairs (step: the pair's number),
#: the same for every participant
PURPOSES = ("posterior", "reweight", "select", "expert", "evaluate", "replay",
            "assign", "participant", "practice", "checks", "calibrate", "predictive", "shared")


def session_rng(seed: int, step: int, purpose: str) -> np.random.Generator:
    """The generator for ``purpose`` at ``step`` (number of answers so far) of run ``seed``."""
    if purpose not in PURPOSES:
        raise ValueError(f"unknown purpose {purpose!r}; expected one of {PURPOSES}")
    if seed < 0 or step < 0:
        raise ValueError(f"seed and step must be >= 0, got {seed}, {step}")
    code = zlib.crc32(purpose.encode())
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(step), code]))

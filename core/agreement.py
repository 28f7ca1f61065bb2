"""Agreement between raters: Krippendorff's α (Krippendorff, *Content Analysis*, 2004, ch. 11;
"Computing Krippendorff's Alpha-Reliability", 2011), for the calibration pairs every
participant of a study answers.

α = 1 − D_o / D_e, from the coincidence matrix o_ck = Σ_u Σ_{i≠j} [v_ui = c][v_uj = k] / (m_u − 1)
over the units u with m_u ≥ 2 values (the pairable values), n_c = Σ_k o_ck, n = Σ_c n_c:

    D_o = Σ_c Σ_k o_ck δ²_ck / n,   D_e = Σ_c Σ_k n_c n_k δ²_ck / (n (n − 1))

with δ²_ck = [c ≠ k] (nominal) or (c − k)² (interval). A missing value (a pair not answered,
or "skip") is NaN. The answers are coded A = 1, "Can't tell" = ½, B = 0: with the interval
metric a tie lies halfway between the two preferences (:data:`ANSWER_CODES`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = ["krippendorff_alpha", "ANSWER_CODES", "Metric"]

Metric = Literal["nominal", "interval"]
#: an answer's value for α: ties ("equal") halfway between A and B; "skip" is missing
ANSWER_CODES = {"A": 1.0, "equal": 0.5, "B": 0.0}


def krippendorff_alpha(values: np.ndarray, metric: Metric = "interval") -> float | None:
    """α of ``values (raters, units)`` (NaN: missing); ``None`` where it is undefined (fewer
    than two pairable values, or no variation among them: D_e = 0)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values must be (raters, units), got shape {v.shape}")
    if metric not in ("nominal", "interval"):
        raise ValueError(f"unknown metric {metric!r}; expected 'nominal' or 'interval'")
    present = ~np.isnan(v)
    m = present.sum(axis=0)  # values per unit
    pairable = m >= 2
    if not pairable.any():
        return None
    categories = np.unique(v[present][np.repeat(pairable[None], len(v), 0)[present]])
    index = {c: i for i, c in enumerate(categories)}
    o = np.zeros((len(categories), len(categories)))
    for u in np.flatnonzero(pairable):
        counts = np.zeros(len(categories))
        for x in v[present[:, u], u]:
            counts[index[x]] += 1
        # ordered pairs of values from different raters of unit u, each weighted 1/(m_u − 1)
        o += (np.outer(counts, counts) - np.diag(counts)) / (m[u] - 1)
    n_c = o.sum(axis=1)
    n = n_c.sum()
    if metric == "nominal":
        delta = 1.0 - np.eye(len(categories))
    else:
        delta = (categories[:, None] - categories[None, :]) ** 2
    d_e = float((np.outer(n_c, n_c) * delta).sum() / (n * (n - 1)))
    if d_e == 0.0:
        return None
    d_o = float((o * delta).sum() / n)
    return 1.0 - d_o / d_e

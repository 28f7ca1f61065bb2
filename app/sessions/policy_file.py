"""A session's learned policy as one JSON file that acts without tpq (``tpq_policy.py`` loads
it with numpy alone): ``GET /api/v1/sessions/{id}/policy/file`` and ``tpq policy export``.

The format (``docs/domains.md``, "Policy files"): ``format`` and ``version``; ``domain`` (its
name, where it comes from and its version; for Gymnasium the env id, its kwargs and the
gymnasium version); ``features`` (:meth:`core.domains.Domain.feature_map`, or ``{"kind":
"domain"}`` when the domain's features are not written out); ``theta`` (the MAP and
:data:`N_DRAWS` posterior draws); ``actions``; ``provenance``.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.domains import domain_source, get_domain
from app.sessions.views import session_segment_length
from core.domains.gym_adapter import GymnasiumDomain
from core.model import Posterior
from db import crud
from db.models import SessionRow, SnapshotRow

__all__ = ["FORMAT", "VERSION", "N_DRAWS", "policy_file", "session_policy_file", "PolicyFiles"]

FORMAT = "tpq-policy"
VERSION = 1
#: posterior draws a file carries beside the MAP (evenly spaced through the kept draws)
N_DRAWS = 8


def _version(dist: str) -> str | None:
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _domain(name: str) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """The file's ``domain`` and ``features`` of domain ``name``, and the domain."""
    d = get_domain(name)
    source = domain_source(name)
    info: dict[str, Any] = {"name": name, "origin": source.origin,
                            "entry_point": source.entry_point,
                            "state_names": list(d.state_names), "T": d.T, "dt": d.dt}
    if isinstance(d, GymnasiumDomain):
        info["version"] = _version("gymnasium")
        info["gymnasium"] = {"env_id": d.env_id, "env_kwargs": d.env_kwargs,
                             "gymnasium_version": _version("gymnasium"),
                             "max_episode_steps": d.T}
    elif source.origin == "built-in":
        info["version"] = _version("tpq")  # the simulator ships with tpq
    else:
        info["version"] = source.origin  # "<distribution> <version>" of a plugin
    features = d.feature_map()
    if features is None:
        features = {"kind": "domain", "source": "state", "n_features": d.n_features,
                    "note": "the domain's own feature function (tpq's core or the plugin)"}
    return info, features, d


def policy_file(row: SessionRow, snap: SnapshotRow, choices: Sequence[str]) -> dict[str, Any]:
    """The policy file of session ``row`` at its posterior ``snap``; ``choices``: its answers
    so far, in order."""
    info, features, d = _domain(row.domain)
    samples = Posterior.from_dict(snap.posterior).samples
    pick = np.unique(np.linspace(0, len(samples) - 1, min(N_DRAWS, len(samples))).round()
                     .astype(int))
    return {
        "format": FORMAT, "version": VERSION,
        "domain": info,
        "features": features,
        "theta": {"map": snap.map_theta, "draws": samples[pick].tolist(),
                  "shape": list(d.theta_shape),
                  "map_is": "the reported policy of the posterior (GET /sessions/{id}/policy)",
                  "estimated_return": snap.estimated_return, "return_std": snap.return_std},
        "actions": _actions(d),
        "policy": ("softmax: pi(a|x) = exp(phi(x).theta_a) / sum_b exp(phi(x).theta_b)"
                   if d.action_box is None else "gaussian: a = theta phi(x) + sd * eps, eps ~ "
                   "N(0, I), given to the environment clipped to [low, high]"),
        "provenance": {
            "session_id": row.id, "selector": row.selector, "expert": row.expert,
            "seed": row.seed, "segment_length": session_segment_length(row),
            "n_answers": snap.n_answers, "answers": list(choices[:snap.n_answers]),
            "session_created_at": row.created_at.isoformat(),
            "tpq_version": _version("tpq"),
            "created_at": datetime.now(UTC).isoformat(timespec="seconds")},
    }


def _actions(d: Any) -> dict[str, Any]:
    """The file's ``actions``: their number and names; a Box's also its bounds and the Gaussian
    policy's fixed ``sd`` (``kind`` ``"box"``; ``"discrete"`` otherwise)."""
    out: dict[str, Any] = {"n": d.n_actions, "names": list(d.action_names)}
    box = d.action_box
    if box is None:
        return out
    return out | {"kind": "box", "low": box.low.tolist(), "high": box.high.tolist(),
                  "sd": box.sd.tolist()}


def session_policy_file(db: Session, row: SessionRow) -> dict[str, Any] | None:
    """The policy file of the newest posterior of session ``row``; ``None`` before the first
    one exists. Reads only."""
    snap = crud.latest_snapshot(db, row.id)
    if snap is None:
        return None
    choices = [r.choice for _, r in crud.answered_history(db, row.id)]
    return policy_file(row, snap, choices)


class PolicyFiles:
    """The service's policy files (:class:`app.sessions.service.Service` has this method)."""

    def policy_file(self, db: Session, row: SessionRow) -> dict[str, Any] | None:
        """The policy file of the newest posterior of ``row``; ``None`` before the first."""
        view = session_policy_file(db, row)
        db.commit()
        return view

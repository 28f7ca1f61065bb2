"""The selector registry (``core.selector_registry``): each selector's class, words, settings
and cost in one entry, which the settings' ranges, the work and memory bounds, an experiment's
cost accounting, the commands, the REST API and the page read; a selector added to it is
offered everywhere."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pytest

from app.domains import get_domain
from app.experiments.tasks import ExperimentSpec, task_work
from app.sessions.schemas import SessionCreate
from core.domains import Domain
from core.learner import LearnerConfig, Posterior, Query, prior_posterior, select_query
from core.model import SETTING_RANGES
from core.rollout import rollout
from core.selector_registry import (
    SELECTOR_SETTING_RANGES,
    SELECTORS,
    SelectorEntry,
    StepUnits,
    selector_entry,
)
from core.selectors import make_selector
from tests.sessions_support import TINY, client

FIELDS = {f.name for f in fields(LearnerConfig)}


def test_every_setting_has_one_range_and_each_selector_setting_one_owner() -> None:
    assert set(SETTING_RANGES) == FIELDS
    owned = [n for e in SELECTORS.values() for n in e.settings]
    assert len(owned) == len(set(owned)) == len(SELECTOR_SETTING_RANGES)
    for e in SELECTORS.values():
        assert set(e.reads) <= FIELDS, e.name
        assert {n: SETTING_RANGES[n] for n in e.settings} == dict(e.settings)
        assert all(n in owned and n not in e.settings for n in e.shared), e.name
    assert SELECTORS["bald"].reads == ("bald_candidates", "bald_screen", "bald_split_pairs",
                                       "ebc_samples", "ebc_rollouts", "select_model_weight")
    assert "select_model_weight" in SELECTORS["ebc"].settings


def test_make_selector_builds_each_entrys_class() -> None:
    dom, cfg = get_domain("mountain_car"), LearnerConfig()
    for name, e in SELECTORS.items():
        assert type(make_selector(name, dom, cfg)).__name__ == e.cls.split(":")[1]
    with pytest.raises(ValueError, match="unknown selector 'best'; known selectors: random, qbd, "
                                         "ebc, bald"):
        make_selector("best", dom, cfg)


def test_the_work_bound_charges_each_selector_its_own_settings() -> None:
    dom = get_domain("cart_pole")
    base = LearnerConfig.for_domain(dom)
    work, sizes = base.step_work(dom, 10), base.array_sizes(dom, 10)
    assert {e.work_part for e in SELECTORS.values()} <= set(work)
    assert {e.memory_part for e in SELECTORS.values()} <= set(sizes)
    fresh = work["QBD's selection"] // (base.n_candidates * 2 * base.qbd_rollouts * dom.K)
    assert work["Random's selection"] == 2 * dom.K * fresh  # two runs of K fresh steps
    more = LearnerConfig.for_domain(dom, qbd_rollouts=2 * base.qbd_rollouts,
                                    bald_candidates=3 * base.bald_candidates)
    again = more.step_work(dom, 10)
    assert again["QBD's selection"] == 2 * work["QBD's selection"]
    assert again["BALD's selection"] == 3 * work["BALD's selection"]
    assert again["EBC's selection"] == work["EBC's selection"]
    assert more.array_sizes(dom, 10)["QBD's rollouts"] == 2 * sizes["QBD's rollouts"]


def test_an_experiment_charges_each_task_its_selectors_part() -> None:
    spec = ExperimentSpec(domains=("mountain_car",), selectors=tuple(SELECTORS), n_queries=6,
                          runs=1, seed=0)
    dom = get_domain("mountain_car")
    work = LearnerConfig.for_domain(dom).step_work(dom, spec.n_queries)
    for name, e in SELECTORS.items():
        extra = task_work("mountain_car", name, spec) - task_work("mountain_car", "random", spec)
        assert extra == pytest.approx(spec.n_queries * (work[e.work_part]
                                                        - work["Random's selection"]))


def test_the_api_lists_the_registry(tmp_path: Path) -> None:
    with client(tmp_path) as c:
        listing = c.get("/api/v1/selectors").json()
        bad = c.post("/api/v1/sessions", json={"domain": "cart_pole", "selector": "best"})
    assert [s["name"] for s in listing["selectors"]] == list(SELECTORS)
    assert listing["default"] == "qbd" and set(listing["study_default"]) <= set(SELECTORS)
    by_name = {s["name"]: s for s in listing["selectors"]}
    assert by_name["qbd"]["title"] == SELECTORS["qbd"].title
    ebc = {s["name"]: s for s in by_name["ebc"]["settings"]}
    assert list(ebc) == ["ebc_samples", "ebc_rollouts", "select_model_weight", "n_candidates"]
    assert (ebc["n_candidates"]["minimum"], ebc["n_candidates"]["maximum"]) == (1, 2000)
    assert bad.status_code == 422 and "known selectors: random, qbd, ebc, bald" in bad.text


@dataclass(frozen=True)
class FirstDraws:
    """A selector for the test: the runs of the posterior's first two draws from P̂0."""

    domain: Domain
    config: LearnerConfig

    def select(self, posterior: Posterior, rng: np.random.Generator) -> Query:
        d = self.domain
        start = d.sample_query_start(1, rng)
        thetas = posterior.samples[:2]
        r = rollout(d, thetas, start, 1, d.K, rng)
        return Query(start[0], r.states[:, 0, 0], r.actions[:, 0, 0], thetas)


def _first_work(config: LearnerConfig, domain: Domain, units: StepUnits) -> int:
    return 7


def test_a_selector_added_to_the_registry_is_offered_everywhere(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    entry = SelectorEntry("first", f"{__name__}:FirstDraws", "First", "First draws",
                          "The runs of the first two draws.", work=_first_work)
    monkeypatch.setitem(SELECTORS, "first", entry)
    assert selector_entry("first") is entry
    dom = get_domain("mountain_car")
    cfg = LearnerConfig.for_domain(dom, **TINY)
    post = prior_posterior(dom, cfg, np.random.default_rng(0))
    q = select_query(dom, cfg, "first", post, np.random.default_rng(1))
    np.testing.assert_array_equal(q.thetas, post.samples[:2])
    assert cfg.step_work(dom, 3)["First's selection"] == 7
    assert SessionCreate(domain="mountain_car", selector="first").selector == "first"
    with client(tmp_path) as c:
        listing = c.get("/api/v1/selectors").json()
    assert listing["selectors"][-1]["name"] == "first"

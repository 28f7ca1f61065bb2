"""Posteriors stored before the engine interface (format 1) load, and continue exactly.

``posterior_format1.json`` holds dicts that the code before it wrote (``Posterior.to_dict`` of
commit 0278c9d, on the tiny domain, seeds 1-5): for HMC and SMC (with the inferred noise and the
mode search) the prior, the posterior after two answers and a provisional reweighting of the one
after one answer, with the answers and the draws that code computed after a third; and a
posterior of both models of a person. Should an engine's numbers change on purpose, ``next``
is rewritten from the current code (the dicts themselves stay as they are: they are what the
database holds).
"""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.engine import Engine
from core.learner import LearnerConfig, Posterior, Query
from core.model import HMCEngineState, SMCEngineState
from core.posterior import HMC, engine_for, prior_posterior, update_posterior
from tests.tiny_domain import LineWalk

DOM = LineWalk()
STORED = json.loads((Path(__file__).parent / "posterior_format1.json").read_text())


@pytest.mark.parametrize("engine", ["hmc", "smc"])
def test_format_1_posteriors_load_with_their_engine_state_and_provenance(engine):
    case = STORED[engine]
    state_type = HMCEngineState if engine == "hmc" else SMCEngineState
    prior, sampled, reweighted = (Posterior.from_dict(case[k])
                                  for k in ("prior", "sampled", "reweighted"))
    for post, d in ((prior, case["prior"]), (sampled, case["sampled"]),
                    (reweighted, case["reweighted"])):
        assert isinstance(post.state, state_type)
        assert post.state.step_size == d["step_size"]
        np.testing.assert_array_equal(post.samples, d["samples"])
        np.testing.assert_array_equal(post.log_post, d["log_post"])
        # the control data left diagnostics for fields; the rest stayed
        assert not {"n_answers", "warm_start", "reweighted_from"} & set(post.diagnostics)
        np.testing.assert_array_equal(post.diagnostics["ess"], d["diagnostics"]["ess"])
    assert (prior.n_answers, prior.provenance, prior.based_on) == (0, "prior", 0)
    assert (sampled.n_answers, sampled.provenance, sampled.based_on) == (2, "sampled", 1)
    assert (reweighted.n_answers, reweighted.provenance, reweighted.based_on) == (2, "reweighted", 1)
    if engine == "hmc":
        assert isinstance(sampled.state, HMCEngineState)
        np.testing.assert_array_equal(sampled.state.chain_positions,
                                      case["sampled"]["chain_positions"])
        np.testing.assert_array_equal(sampled.state.inv_mass, case["sampled"]["inv_mass"])
        assert sampled.diagnostics["divergences"] == 0
    else:  # SMC's whitened particles, their variances and its divergences (always 0) dropped
        np.testing.assert_array_equal(sampled.noise, case["sampled"]["noise"])
        np.testing.assert_array_equal(sampled.search, case["sampled"]["search"])
        assert sampled.log_evidence == case["sampled"]["log_evidence"]
        assert "divergences" not in sampled.diagnostics
    # written again, in the new format, it is the same posterior
    again = Posterior.from_dict(json.loads(json.dumps(sampled.to_dict())))
    assert again.to_dict() == sampled.to_dict() and "state" in sampled.to_dict()


@pytest.mark.parametrize("engine", ["hmc", "smc"])
def test_a_session_stored_in_format_1_continues_with_the_numbers_it_would_have(engine):
    case = STORED[engine]
    config = LearnerConfig(**case["config"])
    queries = [Query.from_dict(q) for q in case["queries"]]
    sampled = Posterior.from_dict(case["sampled"])
    nxt = update_posterior(DOM, config, queries, case["choices"], sampled,
                           np.random.default_rng(4))
    np.testing.assert_array_equal(nxt.samples, case["next"]["samples"])
    np.testing.assert_array_equal(nxt.log_post, case["next"]["log_post"])
    assert (nxt.n_answers, nxt.provenance, nxt.based_on) == (3, "sampled", 2)


def test_a_format_1_posterior_of_both_models_loads_its_outcome_model():
    d = STORED["mixture"]["sampled"]
    post = Posterior.from_dict(d)
    assert isinstance(post.state, SMCEngineState) and post.outcome is not None
    assert post.outcome_log_odds == d["outcome_log_odds"]
    np.testing.assert_array_equal(post.outcome.weights, d["outcome"]["weights"])
    assert (post.n_answers, post.provenance, post.based_on) == (2, "sampled", 1)


def test_each_config_picks_its_engine_and_inits_with_its_state():
    assert engine_for(LearnerConfig()) is HMC
    for kw, name, state in ((dict(), "hmc", HMCEngineState), (dict(smc=True), "smc", SMCEngineState),
                            (dict(smc=True, outcome_prior=0.5), "mixture", SMCEngineState)):
        config = LearnerConfig(n_particles=4, n_chains=2, n_samples=2, outcome_particles=8,
                               plan_candidates=2, plan_elites=1, plan_iterations=1, **kw)
        engine = engine_for(config)
        assert isinstance(engine, Engine) and engine.name == name
        post = prior_posterior(DOM, config, np.random.default_rng(0))
        assert isinstance(post.state, state) and post.provenance == "prior"
        assert len(post.samples) == config.n_draws
        # the engine's own init is what the entry point returns
        same = engine.init(DOM, config, np.random.default_rng(0))
        np.testing.assert_array_equal(same.samples, post.samples)


def test_a_posterior_refuses_an_inconsistent_provenance():
    post = prior_posterior(DOM, LearnerConfig(n_chains=2, n_samples=2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="provenance"):
        replace(post, provenance="guessed")
    with pytest.raises(ValueError, match="inconsistent provenance"):
        replace(post, n_answers=2, provenance="sampled", based_on=3)
    with pytest.raises(ValueError, match="inconsistent provenance"):
        replace(post, n_answers=1)  # a prior conditions on no answer

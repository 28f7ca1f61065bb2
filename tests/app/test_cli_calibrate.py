"""``tpq calibrate`` end to end on a tiny configuration: files, determinism, resume, refusals."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from app.cli import main
from app.domains import get_domain
from core.calibration import identified_differences, ranks
from core.learner import AutomatedExpert, LearnerConfig
from core.protocol import automated_session
from core.seeding import session_rng

#: small enough for seconds: 8 particles, an expert of 4 rollouts, 2 answers, 2 replicates
TINY = ["--domain", "mountain_car", "--selector", "random", "--answers", "2", "--replicates", "2",
        "--seed", "3", "--set", "n_particles=8", "--set", "expert_rollouts=4", "--no-progress"]


def _calibrate(out, capsys, *extra: str) -> str:
    assert main(["calibrate", *TINY, "--out", str(out), *extra]) == 0
    return capsys.readouterr().out


@pytest.mark.slow
def test_calibrate_writes_ranks_summary_and_plot_and_repeats_itself(tmp_path, capsys):
    printed = _calibrate(tmp_path / "a", capsys)
    assert "mountain_car random, 2 answers, 2 replicates x 8 coordinates, 8 draws" in printed
    assert "50% interval covers" in printed and "90% interval covers" in printed
    rows = list(csv.DictReader((tmp_path / "a" / "ranks.csv").read_text().splitlines()))
    assert len(rows) == 2 * 8  # replicates x identified coordinates (θ_1 − θ_0, 8 features)
    assert {r["n_draws"] for r in rows} == {"8"}
    assert all(0 <= int(r["rank"]) <= 8 for r in rows)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["replicates"] == 2 and summary["coordinates"] == 8
    assert sum(summary["histogram"]) == 16 and summary["bins"] == 9
    assert set(summary["coverage"]) == {"0.5", "0.9"}
    assert (tmp_path / "a" / "ranks.png").stat().st_size > 1000

    # replicate r: truth from the prior by its own stream, a normal session answered by an
    # expert with that target, the truth ranked among the final draws
    domain = get_domain("mountain_car")
    config = LearnerConfig.for_domain(domain, n_particles=8, expert_rollouts=4)
    seed = 3 + 1
    truth = config.sample_prior(domain, 1, session_rng(seed, 0, "calibrate"))[0]
    *_, (_, posterior, _, _) = automated_session(
        domain, config, "random", seed, 2, AutomatedExpert(domain, config, theta=truth))
    want = ranks(identified_differences(posterior.samples), identified_differences(truth),
                 session_rng(seed, 2, "calibrate"))
    got = [int(r["rank"]) for r in rows if r["replicate"] == "1"]
    assert got == want.tolist()
    np.testing.assert_allclose([float(r["truth"]) for r in rows if r["replicate"] == "1"],
                               identified_differences(truth), rtol=1e-5)

    # the same seed in a fresh folder, on two processes: the same ranks
    _calibrate(tmp_path / "b", capsys, "--jobs", "2")
    assert (tmp_path / "b" / "ranks.csv").read_text() == (tmp_path / "a" / "ranks.csv").read_text()
    # a half-done folder resumes to the same result
    (tmp_path / "a" / "replicates" / "0.json").unlink()
    _calibrate(tmp_path / "a", capsys)
    assert (tmp_path / "b" / "ranks.csv").read_text() == (tmp_path / "a" / "ranks.csv").read_text()
    # more replicates extend a finished folder: its first rows stay as they were
    _calibrate(tmp_path / "a", capsys, "--replicates", "3")
    extended = (tmp_path / "a" / "ranks.csv").read_text()
    assert extended.startswith((tmp_path / "b" / "ranks.csv").read_text())
    assert len(extended.splitlines()) == 1 + 3 * 8


def test_calibrate_refuses_bad_values_before_any_work(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", *TINY, "--out", str(tmp_path / "x"), "--set", "n_particle=8"])
    assert exc.value.code == 2 and "n_particle" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--domain", "mountain_car", "--selector", "best", "--out",
              str(tmp_path / "y")])
    assert exc.value.code == 2 and "best" in capsys.readouterr().err
    _calibrate(tmp_path / "z", capsys)
    with pytest.raises(SystemExit) as exc:  # a folder holding another calibration
        main(["calibrate", *TINY, "--out", str(tmp_path / "z"), "--answers", "3"])
    assert exc.value.code == 2 and "different experiment" in capsys.readouterr().err


#: the outcome model's learner, small: 32 particles, one short plan per answer
TINY_OUTCOME = ["--model", "outcome", "--set", "outcome_particles=32", "--set", "plan_draws=1",
                "--set", "plan_candidates=4", "--set", "plan_elites=2", "--set",
                "plan_iterations=1", "--set", "plan_episodes=1"]


def test_calibrate_the_outcome_model_ranks_the_true_reward_weights(tmp_path, capsys):
    from core.outcome import OutcomePerson, basis_names

    printed = _calibrate(tmp_path / "o", capsys, *TINY_OUTCOME)
    domain = get_domain("mountain_car")
    G = len(basis_names(domain))
    assert f"2 replicates x {G} coordinates, 32 draws" in printed
    rows = list(csv.DictReader((tmp_path / "o" / "ranks.csv").read_text().splitlines()))
    assert [r["coordinate"] for r in rows[:G]] == list(basis_names(domain))

    # replicate 1 by hand: w from N(0, σ_w² I), the outcome model's own person, the learner
    # keeping the outcome model alone
    config = LearnerConfig.for_domain(
        domain, outcome_prior=1.0, outcome_particles=32, plan_draws=1, plan_candidates=4,
        plan_elites=2, plan_iterations=1, plan_episodes=1, n_particles=8, expert_rollouts=4)
    seed = 3 + 1
    truth = config.outcome_prior_sd * session_rng(seed, 0, "calibrate").standard_normal(G)
    *_, (_, posterior, _, _) = automated_session(
        domain, config, "random", seed, 2, OutcomePerson(domain, config, truth))
    want = ranks(posterior.outcome.weights, truth, session_rng(seed, 2, "calibrate"))
    assert [int(r["rank"]) for r in rows if r["replicate"] == "1"] == want.tolist()


@pytest.mark.parametrize("setting, needed", [("outcome_prior=0.5", "outcome_prior=1.0"),
                                             ("outcome_ahead_prior=0.5",
                                              "outcome_ahead_prior=0.0")])
def test_calibrate_refuses_a_setting_its_model_cannot_have(tmp_path, capsys, setting, needed):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", *TINY, "--out", str(tmp_path / "x"), *TINY_OUTCOME,
              "--set", setting])
    assert exc.value.code == 2 and needed in capsys.readouterr().err
    assert not (tmp_path / "x").exists()

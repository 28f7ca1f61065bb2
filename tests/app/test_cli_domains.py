"""``tpq domains``: every domain listed, figures equal to core.rollout's, bad values refused."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import numpy as np
import pytest

from app.commands import domains as cmd
from app.domains import domain_names, get_domain
from core.rollout import episode_returns
from core.seeding import session_rng


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tpq")
    cmd.register(p.add_subparsers(dest="command", required=True))
    return p


def call(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    args = parser().parse_args(argv)
    assert args.func(args) == 0
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    """One ``--json`` run shared by the tests (the bicycle's episodes are 30000 steps)."""
    args = parser().parse_args(["domains", "--json", "--episodes", "2", "--seed", "3"])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert args.func(args) == 0
    return json.loads(buf.getvalue())


@pytest.mark.slow
def test_json_lists_every_domain_with_exactly_the_keys(rows: list[dict]) -> None:
    assert [r["name"] for r in rows] == list(domain_names())  # the plugins' too (examples/tpq-line-world)
    for r in rows:
        assert tuple(r) == cmd.KEYS
        d = get_domain(r["name"])
        assert (r["state_dim"], r["n_actions"], r["n_features"], r["K"], r["T"]) == (
            d.state_dim, d.n_actions, d.n_features, d.K, d.T)
        assert np.isfinite(r["target_return"]) and np.isfinite(r["uniform_return"])
    bike = rows[domain_names().index("bicycle")]
    assert (bike["state_dim"], bike["n_actions"], bike["n_features"], bike["K"], bike["T"]) == (
        5, 5, 20, 300, 30000)
    # the balancing target rides on; uniform random falls (−1000) within a few hundred steps
    assert bike["uniform_return"] < -1000 < bike["target_return"]


@pytest.mark.slow
def test_returns_are_core_rollouts_episode_returns(rows: list[dict]) -> None:
    for name in ("mountain_car", "cart_pole"):  # cheap ones: the wiring is the same for all
        d = get_domain(name)
        thetas = np.stack([d.target_theta, np.zeros(d.theta_shape)])
        ref = episode_returns(d, thetas, 2, session_rng(3, 0, "evaluate")).mean(axis=1)
        row = rows[domain_names().index(name)]
        assert [row["target_return"], row["uniform_return"]] == ref.tolist()


def test_seed_and_episodes_matter() -> None:
    a, se_a = cmd.summarise("mountain_car", 20, seed=0)
    b, _ = cmd.summarise("mountain_car", 20, seed=0)
    c, _ = cmd.summarise("mountain_car", 20, seed=1)
    assert a == b and a["target_return"] != c["target_return"]
    assert a["uniform_return"] == -500.0  # uniform random never reaches the goal in 500 steps
    assert se_a["uniform_se"] == 0.0 < se_a["target_se"]


def test_table_is_readable(capsys: pytest.CaptureFixture[str]) -> None:
    out = call(["domains", "--episodes", "1", "--domain", "mountain_car", "--domain", "acrobot"],
               capsys)
    lines = out.splitlines()
    assert "target return" in lines[0] and "uniform return" in lines[0]
    assert [line.split()[0] for line in lines[2:-1]] == ["mountain_car", "acrobot"]
    assert "-500.00 ± 0.00" in lines[2]  # one episode: no spread
    assert "1 episodes from P0, seed 0" in lines[-1]


def test_unknown_domain_is_named(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        parser().parse_args(["domains", "--domain", "unicycle"])
    assert exc.value.code == 2 and "'unicycle'" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-3", "many"])
def test_bad_episode_count_names_the_value(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        parser().parse_args(["domains", "--episodes", bad])
    assert exc.value.code == 2
    assert "--episodes: " in (err := capsys.readouterr().err) and bad in err


def test_run_refuses_bad_values_given_in_code() -> None:
    with pytest.raises(ValueError, match="got 0"):
        cmd.run(argparse.Namespace(episodes=0, seed=0, json=True, domain=["mountain_car"]))
    with pytest.raises(ValueError, match="-1"):
        cmd.summarise("mountain_car", 2, seed=-1)


def test_through_the_tpq_dispatcher(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main

    assert main(["domains", "--json", "--episodes", "1", "--domain", "cart_pole"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["name"] == "cart_pole" and tuple(row) == cmd.KEYS
    with pytest.raises(SystemExit) as exc:
        main(["domains", "--episodes", "0"])
    assert exc.value.code == 2 and "got 0" in capsys.readouterr().err

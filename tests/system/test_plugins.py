"""Domain plugins (``app.domains``): the worked example package ``examples/tpq-line-world``,
installed by the test command, is found through its entry point and used like a built-in
domain by ``tpq domains``, ``tpq experiment``, the REST API and the replays; broken plugins are
errors that name them, without breaking the others."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from app import domains
from app.experiments.references import reference_returns
from app.experiments.tasks import ExperimentSpec, run_task
from tests.sessions_support import TINY, client, current_query

EXAMPLE = "line_world"


@pytest.fixture(autouse=True)
def fresh_discovery():
    """Each test sees the entry points as they are now (the discovery is cached per process)."""
    domains._plugins.cache_clear()
    domains._load.cache_clear()
    yield
    domains._plugins.cache_clear()
    domains._load.cache_clear()


def test_the_example_plugin_is_a_domain_like_the_built_in_ones():
    assert EXAMPLE in domains.domain_names() and domains.is_plugin(EXAMPLE)
    assert domains.domain_names()[:4] == ("mountain_car", "cart_pole", "acrobot", "bicycle")
    src = domains.domain_source(EXAMPLE)
    assert src.origin == "tpq-line-world 0.1.0" and src.entry_point == "tpq_line_world:LineWorld"
    assert domains.domain_source("cart_pole").origin == "built-in"
    d = domains.get_domain(EXAMPLE)
    assert d.name == EXAMPLE and d.theta_shape == (3, 3) and d.vectorised
    assert domains.plugin_errors() == {}


def test_the_automated_expert_teaches_the_example_plugin():
    """EBC with the SMC engine (the default of a vectorised domain) on the plugin: the MAP's
    normalised score after 15 answers is far above the prior's, in both runs."""
    spec = ExperimentSpec((EXAMPLE,), ("ebc",), n_queries=15, runs=2, seed=0, eval_every=15)
    ref = reference_returns(EXAMPLE, 0)
    assert ref["target"] > ref["uniform"] + 100
    for run in range(2):
        curve = {n: r for n, r, _ in run_task(EXAMPLE, "ebc", run, spec)}
        score = {n: (r - ref["uniform"]) / (ref["target"] - ref["uniform"]) for n, r in curve.items()}
        assert score[15] > 0.8 and score[15] > score[0] + 0.3, score


def test_the_cli_lists_and_simulates_the_plugin(tmp_path):
    out = subprocess.run([sys.executable, "-m", "app.cli", "domains", "--domain", EXAMPLE,
                          "--episodes", "20"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith(EXAMPLE))
    assert row.split()[1:4] == ["2", "3", "3"]  # S, A, F
    bad = subprocess.run([sys.executable, "-m", "app.cli", "run", "--domain", "line_wrld",
                          "--selector", "ebc", "--queries", "1", "--seed", "0"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "line_world" in bad.stderr  # the choices name the plugin


def test_the_api_lists_the_plugin_and_runs_a_session_on_it_with_its_replay(tmp_path):
    with client(tmp_path) as c:
        listing = c.get("/api/v1/domains").json()
        by_name = {d["name"]: d for d in listing["domains"]}
        assert by_name[EXAMPLE]["origin"] == "tpq-line-world 0.1.0"
        assert by_name[EXAMPLE]["action_names"] == ["push left", "coast", "push right"]
        assert by_name["cart_pole"]["origin"] == "built-in" and listing["unusable"] == {}
        r = c.post("/api/v1/sessions", json={"domain": EXAMPLE, "selector": "ebc", "seed": 3,
                                             "max_queries": 2, "settings": TINY})
        assert r.status_code == 201, r.text
        sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        q = current_query(c, sid, h)
        assert np.asarray(q["trajectories"][0]["states"]).shape == (13, 2)
        replay = c.get(q["replay_url"])
        assert replay.status_code == 200 and len(replay.content) > 100


def _fake_plugin(root: Path, dist: str, entry_points: dict[str, str], module: str) -> None:
    """A distribution ``dist`` on ``root`` (a dist-info with the entry points, and a module)."""
    info = root / f"{dist}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[tpq.domains]\n" + "".join(f"{k} = {v}\n" for k, v in entry_points.items()))
    (root / f"{dist}.py").write_text(textwrap.dedent(module))


def test_broken_plugins_are_errors_that_name_them_and_leave_the_others_usable(tmp_path,
                                                                             monkeypatch, capsys):
    _fake_plugin(tmp_path, "tpq_bad", {
        "boom": "tpq_bad:Missing",
        "not_a_domain": "tpq_bad:NotADomain",
        "misnamed": "tpq_bad:Misnamed",
        "cart_pole": "tpq_bad:Misnamed",
    }, """
        from tpq_line_world import LineWorld

        class NotADomain:
            pass

        class Misnamed(LineWorld):
            name = "something_else"
    """)
    monkeypatch.syspath_prepend(str(tmp_path))
    domains._plugins.cache_clear()
    errors = domains.plugin_errors()
    assert "failed to load" in errors["boom"] and "tpq_bad 1.0" in errors["boom"]
    assert "is not a core.domains.Domain but NotADomain" in errors["not_a_domain"]
    assert "calls itself 'something_else'" in errors["misnamed"]
    assert "a built-in domain has that name" in errors["cart_pole"]
    assert domains.get_domain("cart_pole").name == "cart_pole"  # the built-in one is kept
    with pytest.raises(ValueError, match="'boom' .*failed to load"):
        domains.get_domain("boom")
    assert domains.get_domain(EXAMPLE).name == EXAMPLE  # the good plugin still works
    # tpq domains lists the usable ones and says what is wrong with the others
    from app.cli import main

    assert main(["domains", "--episodes", "1"]) == 0
    out, err = capsys.readouterr()
    assert EXAMPLE in out and "boom" not in out and "failed to load" in err
    assert "a built-in domain has that name" in err
    with client(tmp_path / "srv") as c:
        listing = c.get("/api/v1/domains").json()
        names = {d["name"] for d in listing["domains"]}
        assert EXAMPLE in names and "cart_pole" in names and "boom" not in names
        assert set(listing["unusable"]) == {"boom", "not_a_domain", "misnamed", "cart_pole"}
        r = c.post("/api/v1/sessions", json={"domain": "not_a_domain"})
        assert r.status_code == 422 and "is not a core.domains.Domain" in r.text, r.text

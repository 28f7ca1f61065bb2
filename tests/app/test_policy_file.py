"""Policy files (``app/sessions/policy_file.py``, ``tpq_policy.py``, ``tpq policy``): the loader's
probabilities are core's softmax policy's on every built-in domain and a Gymnasium one; a file
taken from a CartPole-v1 session returns in Gymnasium itself what tpq's evaluation of the same
policy returns; the route is authorised as the other session routes; the CLI names what is
wrong with a bad file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tpq_policy
from app.cli import main
from app.commands.policy import native_returns
from app.domains import get_domain, is_plugin
from app.sessions.policy_file import _domain
from core.domains import BUILTIN_DOMAINS, builtin_domain
from core.policy import probs
from core.rollout import episode_returns
from tests.sessions_support import TINY, client, db_url, new_session, poll

ROOT = Path(__file__).resolve().parents[2]
ADMIN = "admin-" + "p" * 30
API = "/api/v1/sessions"


def _file(domain, theta) -> dict:
    """A policy file for ``domain`` with MAP ``theta``: its domain and features as the exporter
    writes them (``app.sessions.policy_file``), without a session's provenance."""
    info, features, _ = _domain(domain.name)
    return {"format": "tpq-policy", "version": 1, "domain": info, "features": features,
            "theta": {"map": np.asarray(theta).tolist()},
            "actions": {"n": domain.n_actions, "names": list(domain.action_names)}}


def _observations(domain, rng, n=300):
    """``n`` random observations around P̂0's starts (spread by the state scale, so that
    policies are far from uniform) and the tpq state rows they belong to."""
    if domain.name.startswith("gymnasium:"):
        obs = domain.sample_query_start(n, rng)[:, : domain.n_obs]
        obs = obs + rng.normal(size=obs.shape) * domain.obs_scale
        rows = np.zeros((n, domain.state_dim))
        rows[:, : domain.n_obs] = obs
        return obs, rows
    s = domain.sample_query_start(n, rng)
    s = s + rng.normal(size=s.shape) * domain.state_scale
    return s, s


@pytest.mark.parametrize("name", [*BUILTIN_DOMAINS, "gymnasium:CartPole-v1", "line_world"])
def test_the_loaders_probabilities_are_cores_softmax_policys(name):
    """Every built-in domain's features written out, CartPole-v1's ``[1, obs / obs_scale]``,
    and a plugin's own feature function (``examples/tpq-line-world``: ``"kind": "domain"``)."""
    if name.startswith("gymnasium:"):
        pytest.importorskip("gymnasium")
    if name == "line_world" and not is_plugin(name):
        pytest.skip("examples/tpq-line-world is not installed")
    d = get_domain(name)
    rng = np.random.default_rng(5)
    theta = rng.normal(size=d.theta_shape) * 2.0
    policy = tpq_policy.from_dict(json.loads(json.dumps(_file(d, theta))))  # through JSON
    obs, rows = _observations(d, rng)
    want = probs(d.features(rows), theta)
    np.testing.assert_allclose(policy.probs(obs), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(policy.probs(obs[0]), want[0], rtol=0, atol=1e-12)
    assert policy.probs(obs).min() < 0.05  # far from uniform: the comparison means something
    assert _file(d, theta)["features"]["kind"] == ("domain" if name == "line_world"
                                                   else "polynomial")


def test_the_loader_imports_neither_the_web_nor_the_database_nor_tpqs_core():
    code = ("import sys, tpq_policy; bad = [m for m in ('app', 'db', 'core', 'fastapi', "
            "'sqlalchemy', 'gymnasium') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True, env={"PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "[]", out


def test_a_native_file_runs_in_tpqs_simulator_as_tpqs_evaluation(tmp_path, capsys):
    """Mountain Car's target policy through a file: episode i of ``tpq policy run --seed 4`` is
    ``core.rollout.episode_returns(domain, θ, 1, default_rng([4, i]))``, return for return."""
    d = builtin_domain("mountain_car")
    path = tmp_path / "mc.json"
    path.write_text(json.dumps(_file(d, d.target_theta)))
    policy = tpq_policy.load(path)
    got = native_returns(policy, d, 6, 4)
    want = [episode_returns(d, d.target_theta, 1, np.random.default_rng([4, i]))[0, 0]
            for i in range(6)]
    assert got == want
    assert main(["policy", "run", str(path), "--episodes", "6", "--seed", "4"]) == 0
    assert f"mean return {np.mean(want):.4f}" in capsys.readouterr().out


@pytest.mark.slow
def test_a_cart_pole_v1_sessions_file_returns_in_gymnasium_what_tpq_evaluates(tmp_path, capsys):
    """A 5-query automated session (``tpq run``, in this process), its file (``tpq policy
    export``), then: (1) exactly: Gymnasium's own ``CartPole-v1`` (``gym.make``, its time
    limit), stepped with the loader's ``act``, gives episode for episode the return of tpq's
    evaluation ``episode_returns(domain, θ_MAP, 1, default_rng([3, i]))`` (20 episodes; the
    same reset seed and the same uniform per step); (2) statistically: the mean of 200 such
    episodes is within 4 standard errors of the session's own estimated return (tpq's batched
    evaluation of the same MAP, 20 episodes, another random stream)."""
    pytest.importorskip("gymnasium")
    url = db_url(tmp_path)
    assert main(["run", "--domain", "gymnasium:CartPole-v1", "--selector", "random",
                 "--queries", "5", "--seed", "1", "--db", url]) == 0
    sid = capsys.readouterr().out.split("session ", 1)[1].split()[0]
    out = tmp_path / "policy.json"
    assert main(["policy", "export", "--session", sid, "--db", url, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["domain"]["gymnasium"]["env_id"] == "CartPole-v1"
    assert data["provenance"]["session_id"] == sid and len(data["provenance"]["answers"]) == 5
    assert data["provenance"]["tpq_version"] and data["actions"]["names"] == ["push_left",
                                                                            "push_right"]
    policy = tpq_policy.load(out)
    assert policy.draws.shape == (8, 2, 5)
    d = get_domain("gymnasium:CartPole-v1")
    gym = tpq_policy.gymnasium_returns(policy, 20, 3)
    tpq = [episode_returns(d, policy.theta, 1, np.random.default_rng([3, i]))[0, 0]
           for i in range(20)]
    assert gym == tpq
    assert len(set(gym)) > 3  # not one return over and over
    assert main(["policy", "run", str(out), "--episodes", "20", "--seed", "3"]) == 0
    assert f"mean return {np.mean(tpq):.4f}" in capsys.readouterr().out
    many = np.array(tpq_policy.gymnasium_returns(policy, 200, 11))
    est, sd = data["theta"]["estimated_return"], data["theta"]["return_std"]
    se = np.sqrt(many.var(ddof=1) / 200 + sd**2 / 20)
    assert abs(many.mean() - est) < 4 * se, (many.mean(), est, se)


def test_the_route_is_the_sessions_own_or_the_admins(tmp_path):
    with client(tmp_path, admin_token=ADMIN) as c:
        sid, h, _ = new_session(c, settings=TINY)
        url = f"{API}/{sid}/policy/file"
        r = c.get(url)
        assert r.status_code == 401 and "bearer token" in r.json()["detail"]
        r = c.get(url, headers={"Authorization": "Bearer not-its-token"})
        assert r.status_code == 403 and sid in r.json()["detail"]
        r = c.get(f"{API}/0123456789abcdef/policy/file", headers=h)
        assert r.status_code == 404 and "0123456789abcdef" in r.json()["detail"]
        r = c.get(f"{API}/0123456789abcdef/policy/file",
                  headers={"Authorization": f"Bearer {ADMIN}"})
        assert r.status_code == 404
        # until the posterior's return is estimated too (written after it, in the background),
        # so that the admin's read below sees the same file
        r = poll(c, url, h, lambda r: r.status_code != 202
                 and r.json()["theta"]["estimated_return"] is not None)
        assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
        mine = r.json()
        r = c.get(url, headers={"Authorization": f"Bearer {ADMIN}"})
        assert r.status_code == 200
        assert r.json()["theta"] == mine["theta"]
        assert mine["format"] == "tpq-policy" and mine["version"] == 1
        assert mine["domain"]["name"] == "mountain_car" and mine["domain"]["version"]
        assert mine["features"]["kind"] == "polynomial"
        assert mine["provenance"]["session_id"] == sid
        policy = tpq_policy.from_dict(mine)
        d = builtin_domain("mountain_car")
        s = d.sample_query_start(20, np.random.default_rng(0))
        policy_map = np.asarray(c.get(f"{API}/{sid}/policy", headers=h).json()["theta"])
        np.testing.assert_array_equal(policy.theta, policy_map)
        np.testing.assert_allclose(policy.probs(s), probs(d.features(s), policy_map),
                                   rtol=0, atol=1e-12)


def _bad(tmp_path, capsys, text: str) -> str:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(SystemExit) as exc:
        main(["policy", "run", str(path), "--episodes", "1"])
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_a_bad_file_is_named_with_what_is_wrong(tmp_path, capsys):
    d = builtin_domain("cart_pole")
    good = _file(d, d.target_theta)
    assert "is not JSON" in _bad(tmp_path, capsys, "{nope")
    assert "not a tpq policy file" in _bad(tmp_path, capsys, json.dumps({"format": "x"}))
    assert "version 7 is not one" in _bad(tmp_path, capsys, json.dumps(good | {"version": 7}))
    err = _bad(tmp_path, capsys, json.dumps(good | {"theta": {"map": [[1.0, 2.0]]}}))
    assert "theta.map must have shape (3, 4), got (1, 2)" in err
    err = _bad(tmp_path, capsys, json.dumps(good | {"theta": {"map": [[np.nan] * 4] * 3}}))
    assert "theta.map must be finite" in err
    no_actions = {k: v for k, v in good.items() if k != "actions"}
    assert "file: missing 'actions'" in _bad(tmp_path, capsys, json.dumps(no_actions))
    features = dict(good["features"], kind="onnx")
    assert "features.kind 'onnx' is unknown" in _bad(tmp_path, capsys,
                                                      json.dumps(good | {"features": features}))
    variables = [dict(v, scale=0.0) for v in good["features"]["variables"]]
    err = _bad(tmp_path, capsys, json.dumps(good | {"features": dict(good["features"],
                                                                     variables=variables)}))
    assert "features.variables[0].scale must be finite and non-zero" in err
    with pytest.raises(SystemExit) as exc:
        main(["policy", "run", str(tmp_path / "missing.json")])
    assert exc.value.code == 2 and "cannot read" in capsys.readouterr().err


def test_export_names_an_unknown_session(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["policy", "export", "--session", "nope", "--db", db_url(tmp_path)])
    assert exc.value.code == 1 and "no session 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["gymnasium:CartPole-v1", "cart_pole", "acrobot"])
def test_an_onnx_export_of_linear_features_gives_the_numpy_policys_probabilities(
        name, tmp_path, capsys):
    """``tpq policy onnx`` on a file with features linear in the observation; onnxruntime's
    probabilities equal the loader's to 1e-12 (the affine map reorders the sums)."""
    ort = pytest.importorskip("onnxruntime")
    if name.startswith("gymnasium:"):
        pytest.importorskip("gymnasium")
    d = get_domain(name)
    rng = np.random.default_rng(2)
    path, model = tmp_path / "p.json", tmp_path / "p.onnx"
    path.write_text(json.dumps(_file(d, rng.normal(size=d.theta_shape) * 2.0)))
    assert main(["policy", "onnx", str(path), "--out", str(model)]) == 0
    assert "tpq policy onnx" in capsys.readouterr().out
    policy = tpq_policy.load(path)
    obs, _ = _observations(d, rng)
    run = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    got = run.run(["probs"], {"obs": np.ascontiguousarray(obs)})[0]
    np.testing.assert_allclose(got, policy.probs(obs), rtol=0, atol=1e-12)


def test_an_onnx_export_of_nonlinear_features_is_refused_by_name(tmp_path, capsys):
    d = builtin_domain("mountain_car")
    path = tmp_path / "mc.json"
    path.write_text(json.dumps(_file(d, d.target_theta)))
    with pytest.raises(SystemExit) as exc:
        main(["policy", "onnx", str(path), "--out", str(tmp_path / "mc.onnx")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "feature 'x^2' is not linear in the observation" in err

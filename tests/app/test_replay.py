"""Replays: poses against closed forms, recordings decoded back, the disk cache."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zstandard
from msgspec import msgpack

from app.domains import get_domain
from app.replay import poses
from app.replay.record import (
    COLOR_A,
    HOLD_SECONDS,
    Recorder,
    ReplayCache,
    episode_frames,
    policy_episode,
    record_pair,
)
from core.domains import BUILTIN_DOMAINS
from core.seeding import session_rng

RNG = np.random.default_rng(12345)


def _end(part: poses.Part, sign: float) -> np.ndarray:
    """One end of a box part, ``(n, 2)``: centre ± half its length along its angle."""
    d = np.stack([np.cos(part.angle), np.sin(part.angle)], axis=1)
    return part.position + sign * part.size[0] / 2 * d


def _parts(d: poses.Drawing) -> dict[str, poses.Part]:
    return {p.name: p for p in d.parts}


# ---- poses ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["acrobot", "acrobot_pymunk"])
def test_acrobot_foot_and_links_follow_the_closed_form(name: str) -> None:
    s = np.column_stack([RNG.uniform(-np.pi, np.pi, (50, 2)), RNG.normal(size=(50, 2))])
    p = _parts(poses.drawing(name, s))
    t1, t12 = s[:, 0], s[:, 0] + s[:, 1]
    foot = np.column_stack([np.sin(t1) + np.sin(t12), -np.cos(t1) - np.cos(t12)])
    np.testing.assert_allclose(p["foot"].position, foot, atol=1e-12)
    np.testing.assert_allclose(_end(p["link1"], -1), 0.0, atol=1e-12)  # hangs from the pivot
    np.testing.assert_allclose(_end(p["link1"], +1), p["elbow"].position, atol=1e-12)
    np.testing.assert_allclose(_end(p["link2"], -1), p["elbow"].position, atol=1e-12)
    np.testing.assert_allclose(_end(p["link2"], +1), foot, atol=1e-12)
    np.testing.assert_allclose(foot, get_domain("acrobot").foot(s), atol=1e-12)


def test_acrobot_handstand_touches_the_target_line_and_hanging_is_straight_down() -> None:
    d = poses.drawing("acrobot", np.array([[np.pi, 0.0, 0, 0], [0.0, 0.0, 0, 0]]))
    foot = _parts(d)["foot"].position
    height = get_domain("acrobot").target_height
    np.testing.assert_allclose(foot, [[0.0, height], [0.0, -2.0]], atol=1e-12)
    target_z = {float(z) for pts, _, _ in d.lines for z in pts[:, 1]}
    assert target_z == {height} == {2.0}


@pytest.mark.parametrize("name", ["cart_pole", "cart_pole_pymunk"])
def test_cart_pole_pole_stands_on_the_cart(name: str) -> None:
    s = np.column_stack([RNG.uniform(-2.4, 2.4, 40), RNG.normal(size=40),
                         RNG.uniform(-0.5, 0.5, 40), RNG.normal(size=40)])
    d = poses.drawing(name, s)
    p = _parts(d)
    x, th = s[:, 0], s[:, 2]
    np.testing.assert_allclose(p["cart"].position, np.column_stack([x, 0 * x]), atol=1e-12)
    np.testing.assert_allclose(_end(p["pole"], -1), p["cart"].position, atol=1e-12)
    tip = np.column_stack([x + np.sin(th), np.cos(th)])  # pole length 1 = 2 x half-length 0.5
    np.testing.assert_allclose(_end(p["pole"], +1), tip, atol=1e-12)
    np.testing.assert_allclose(d.trail, tip, atol=1e-12)
    # upright is vertical; leaning right (theta > 0) puts the tip to the right of the cart
    up = _parts(poses.drawing(name, np.array([[0.0, 0, 0, 0], [0.0, 0, 0.1, 0]])))["pole"]
    assert up.angle[0] == pytest.approx(np.pi / 2) and _end(up, 1)[1, 0] > 0
    limits = sorted({float(pts[0, 0]) for pts, _, _ in d.lines if pts[0, 0] == pts[1, 0]})
    assert limits == [-2.4, 2.4]


def test_mountain_car_sits_on_the_hill_tilted_with_the_slope() -> None:
    x = np.concatenate([RNG.uniform(-1.2, 0.6, 60), [-np.pi / 6, 0.0]])
    d = poses.drawing("mountain_car", np.column_stack([x, RNG.uniform(-0.07, 0.07, len(x))]))
    car = _parts(d)["car"]
    tilt = car.angle
    np.testing.assert_allclose(np.tan(tilt), 3 * np.cos(3 * x), rtol=1e-10, atol=1e-12)
    # the middle of the car's bottom edge is on y = sin(3x)
    half_h = car.size[1] / 2
    bottom = car.position - half_h * np.column_stack([-np.sin(tilt), np.cos(tilt)])
    np.testing.assert_allclose(bottom, np.column_stack([x, np.sin(3 * x)]), atol=1e-12)
    assert tilt[-2] == pytest.approx(0.0, abs=1e-12)  # level at the valley's bottom x = -π/6
    assert tilt[-1] == pytest.approx(np.arctan(3.0))  # nose up on the right slope at x = 0
    hill = d.lines[0][0]
    np.testing.assert_allclose(hill[[0, -1], 0], [-1.2, 0.6])
    np.testing.assert_allclose(hill[:, 1], np.sin(3 * hill[:, 0]))
    assert any(np.allclose(pts[:, 0], 0.5) for pts, _, _ in d.lines)  # the flag pole at the goal


def test_bicycle_shows_lean_from_behind_and_handlebar_from_above() -> None:
    s = np.column_stack([RNG.uniform(-0.2, 0.2, 30), RNG.normal(size=30),
                         RNG.uniform(-1.3, 1.3, 30), RNG.normal(size=30), RNG.normal(size=30)])
    p = _parts(poses.drawing("bicycle", s))
    omega, theta = s[:, 0], s[:, 2]
    np.testing.assert_allclose(_end(p["lean"], -1), 0.0, atol=1e-12)  # touches the ground
    top = 0.94 * np.column_stack([np.sin(omega), np.cos(omega)])
    np.testing.assert_allclose(_end(p["lean"], +1), top, atol=1e-12)
    np.testing.assert_allclose(p["rider"].position, top, atol=1e-12)
    np.testing.assert_allclose(p["front_wheel"].angle, np.pi / 2 + theta)
    np.testing.assert_allclose(np.cos(p["handlebar"].angle - p["front_wheel"].angle), 0.0, atol=1e-12)
    np.testing.assert_allclose(p["frame"].angle, np.pi / 2)  # the frame stays put: θ is relative


def test_a_fallen_bicycle_is_drawn_lying_on_its_side() -> None:
    omega = np.array([0.0, 0.1, 0.2, np.pi / 15 + 1e-3, -0.25])  # the last two: fallen
    s = np.column_stack([omega, np.zeros((5, 4))])
    top = _parts(poses.drawing("bicycle", s))["rider"].position
    lean = np.arctan2(top[:, 0], top[:, 1])
    np.testing.assert_allclose(lean[:3], omega[:3], atol=1e-12)
    np.testing.assert_allclose(lean[3:], np.deg2rad([80.0, -80.0]), atol=1e-12)
    # the domain's own test of a fall is the drawing's
    assert list(get_domain("bicycle").terminal(s)) == [False, False, False, True, True]


def test_bad_states_and_domains_are_named() -> None:
    with pytest.raises(ValueError, match=r"mountain_car.*\(K\+1, 2\).*\(3, 4\)"):
        poses.drawing("mountain_car", np.zeros((3, 4)))
    with pytest.raises(ValueError, match="finite"):
        poses.drawing("cart_pole", np.full((2, 4), np.nan))
    with pytest.raises(ValueError, match="'pong'"):
        poses.drawing("pong", np.zeros((2, 2)))
    # every built-in domain draws itself (no state-plane dot for them)
    assert all(callable(getattr(get_domain(n), "replay_drawing", None)) for n in BUILTIN_DOMAINS)


def test_shift_moves_everything_but_the_angles() -> None:
    d = poses.drawing("acrobot", RNG.normal(size=(5, 4)))
    s = poses.shift(d, 3.0)
    for a, b in zip(d.parts, s.parts, strict=True):
        np.testing.assert_allclose(b.position - a.position, [[3.0, 0.0]] * 5)
        np.testing.assert_array_equal(a.angle, b.angle)
    assert s.extent[0] - d.extent[0] == pytest.approx(3.0)


# ---- recordings -------------------------------------------------------------------------------
def _decode(data: bytes) -> dict:
    """A ``.viser`` file: 8-byte size, zstd(8-byte msgpack length, msgpack, binary buffers)."""
    inner = zstandard.ZstdDecompressor().decompress(
        data[8:], max_output_size=int.from_bytes(data[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    return msgpack.decode(inner[8:8 + n])


@pytest.fixture(scope="module")
def recorder():
    r = Recorder()
    yield r
    r.close()


def test_pair_recording_plays_a_and_b_in_step_at_real_time(recorder: Recorder) -> None:
    dom = get_domain("mountain_car")
    K = dom.K
    a = np.column_stack([np.linspace(-0.9, -0.3, K + 1), np.full(K + 1, 0.05)])
    b = np.column_stack([np.linspace(-0.5, -0.8, K + 1), np.full(K + 1, -0.03)])
    rec = _decode(record_pair(recorder, "mountain_car", dom.dt, a, b))
    assert rec["durationSeconds"] == pytest.approx((K + 1) * dom.dt + HOLD_SECONDS)
    moves = {}
    for t, m in rec["messages"]:
        if m["type"] == "SetPositionMessage":
            moves.setdefault(m["name"], []).append((t, m["position"]))
    ta, pa = zip(*moves["/p0/car"], strict=True)
    tb, pb = zip(*moves["/p1/car"], strict=True)
    # one pose per step, both runs at the same times k * dt
    np.testing.assert_allclose(ta[-K:], np.arange(1, K + 1) * dom.dt, atol=1e-9)
    np.testing.assert_allclose(ta, tb, atol=1e-9)
    # A is drawn on the left, B on the right, each exactly as its poses say (shifted)
    pa, pb = np.array(pa)[-K - 1:], np.array(pb)[-K - 1:]
    assert pa[:, 0].max() < 0 < pb[:, 0].min()
    car_a = _parts(poses.drawing("mountain_car", a, COLOR_A))["car"].position
    np.testing.assert_allclose(pa[:, 2], car_a[:, 1], atol=1e-9)  # z up
    np.testing.assert_allclose(np.diff(pa[:, 0]), np.diff(car_a[:, 0]), atol=1e-9)
    labels = {m["props"]["text"] for _, m in rec["messages"] if m["type"] == "LabelMessage"}
    assert {"A", "B", "goal"} <= labels
    assert rec["viserVersion"]


def test_bicycle_query_lasts_three_seconds(recorder: Recorder) -> None:
    dom = get_domain("bicycle")
    s = np.zeros((dom.K + 1, 5))
    s[:, 0] = np.linspace(0, 0.1, dom.K + 1)
    rec = _decode(record_pair(recorder, "bicycle", dom.dt, s, s[::-1]))
    assert rec["durationSeconds"] - HOLD_SECONDS == pytest.approx(3.01)


def test_episode_is_cut_after_the_goal_and_thinned_to_a_frame_rate() -> None:
    states = np.arange(101.0)[:, None]
    term = states[:, 0] >= 40
    frames, fdt = episode_frames(states, term, dt=0.01, min_frame_seconds=0.03)
    assert fdt == pytest.approx(0.03)
    np.testing.assert_array_equal(frames[:, 0], [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39, 40])
    frames, fdt = episode_frames(states, np.zeros(101, bool), dt=0.02, max_seconds=1.0)
    assert fdt == 0.04 and frames[-1, 0] == 50


def test_policy_episode_uses_the_policy_and_the_rng() -> None:
    dom = get_domain("mountain_car")
    f1, fdt, secs = policy_episode(dom, dom.target_theta, session_rng(3, 4, "replay"))
    f2, _, _ = policy_episode(dom, dom.target_theta, session_rng(3, 4, "replay"))
    np.testing.assert_array_equal(f1, f2)
    assert f1[-1, 0] >= dom.goal_position  # the target policy reaches the goal...
    assert secs < 0.5 * dom.T * dom.dt  # ... well within the horizon, and the replay stops there
    assert fdt == pytest.approx(dom.dt * 2)  # 0.02 s steps thinned to >= 1/30 s frames


def test_a_recording_finished_after_its_session_was_removed_is_not_stored(tmp_path) -> None:
    cache = ReplayCache(tmp_path)
    started, release = threading.Event(), threading.Event()

    def slow_build() -> bytes:
        started.set()
        release.wait(10)
        return b"late"

    path = cache.path("sess", "q1")
    out: list[bytes] = []
    t = threading.Thread(target=lambda: out.append(cache.get_or_build(path, slow_build)))
    t.start()
    assert started.wait(10)
    cache.remove("sess")  # the session is deleted while its replay is being recorded
    release.set()
    t.join(10)
    assert out == [b"late"]  # the caller still gets its bytes...
    assert not path.parent.exists()  # ...but the deleted session's folder is not re-created
    # a later session under the same id caches again
    assert cache.get_or_build(path, lambda: b"new") == b"new" and path.read_bytes() == b"new"


def test_cache_builds_once_and_rejects_bad_keys(tmp_path) -> None:
    cache = ReplayCache(tmp_path)
    calls = []

    def build() -> bytes:
        calls.append(1)
        return b"xyz"

    path = cache.path("sess", "q7")
    assert cache.get_or_build(path, build) == b"xyz"
    assert ReplayCache(tmp_path).get_or_build(path, build) == b"xyz"
    assert len(calls) == 1 and path.read_bytes() == b"xyz"
    assert "viser-" in str(path)
    with pytest.raises(ValueError, match="'../x'"):
        cache.path("sess", "../x")

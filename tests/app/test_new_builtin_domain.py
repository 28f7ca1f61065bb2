"""A new built-in domain is one module and its line in the registry, nothing else: the
registry, ``tpq domains``, the REST API, the page's lists and the replays read everything from
the domain. ``tests/spring_domain.py`` is written as a ``core/domains/`` module is, and
registered here as a built-in one is (an entry of ``core.domains.BUILTIN_DOMAINS``); the pages
in ``static/`` name no domain and no selector of their own."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import zstandard
from msgspec import msgpack

from app.cli import main
from app.domains import domain_names, domain_source, get_domain
from app.replay import poses
from app.replay.record import Recorder, record_pair
from core.domains import BUILTIN_DOMAINS
from core.selector_registry import SELECTORS
from tests.sessions_support import client
from tests.spring_domain import Spring

STATIC = Path(__file__).resolve().parents[2] / "static"


@pytest.fixture()
def spring(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setitem(BUILTIN_DOMAINS, "spring", "tests.spring_domain:Spring")
    return "spring"


def test_the_registry_offers_it_as_a_built_in_domain(spring: str) -> None:
    names = domain_names()
    assert names[:len(BUILTIN_DOMAINS)] == tuple(BUILTIN_DOMAINS) and spring in names
    assert names.index(spring) == len(BUILTIN_DOMAINS) - 1  # after the others, before plugins
    assert domain_source(spring).origin == "built-in"
    d = get_domain(spring)
    assert isinstance(d, Spring) and get_domain(spring) is not d  # a fresh instance each time


def test_tpq_domains_lists_it(spring: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["domains", "--json", "--episodes", "4", "--domain", spring]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["name"], row["state_dim"], row["n_actions"], row["n_features"]) == (spring, 2, 3, 3)
    assert row["target_return"] > row["uniform_return"]  # the target brings the mass to rest


def test_the_api_says_of_it_what_its_module_declares(spring: str, tmp_path: Path) -> None:
    with client(tmp_path) as c:
        listing = c.get("/api/v1/domains").json()
        by_name = {d["name"]: d for d in listing["domains"]}
        one = c.get(f"/api/v1/domains/{spring}").json()
    assert one == by_name[spring]
    assert {k: one[k] for k in ("origin", "title", "description", "replay_note", "return_note",
                                "variant_of", "K", "T")} == {
        "origin": "built-in", "title": Spring.title, "description": Spring.description,
        "replay_note": Spring.replay_note, "return_note": Spring.return_note,
        "variant_of": None, "K": 8, "T": 100}
    # the page lists every domain from this listing, the built-in ones by their own words
    assert by_name["cart_pole_pymunk"]["variant_of"] == "cart_pole"
    assert by_name["mountain_car"]["title"] == "Mountain Car"
    assert all(by_name[n]["description"] and by_name[n]["replay_note"]
               and by_name[n]["return_note"] for n in BUILTIN_DOMAINS)


def test_its_replay_is_its_own_drawing(spring: str) -> None:
    x = np.linspace(-1.0, 0.5, 9)
    states = np.column_stack([x, np.gradient(x)])
    d = poses.drawing(spring, states, (1, 2, 3))
    (block,) = d.parts
    assert block.name == "block" and block.color == (1, 2, 3)
    np.testing.assert_allclose(block.position, np.column_stack([x, np.full(9, 0.1)]))
    assert [label for label, _ in d.labels] == ["rest"]
    with pytest.raises(ValueError, match=r"spring.*\(K\+1, 2\)"):
        poses.drawing(spring, np.zeros((3, 4)))
    recorder = Recorder()
    try:
        recording = record_pair(recorder, spring, Spring.dt, states, states[::-1])
    finally:
        recorder.close()
    inner = zstandard.ZstdDecompressor().decompress(  # a .viser file (tests/app/test_replay.py)
        recording[8:], max_output_size=int.from_bytes(recording[:8], "little"))
    messages = msgpack.decode(inner[8:8 + int.from_bytes(inner[:8], "little")])["messages"]
    moved = {m["name"] for _, m in messages if m["type"] == "SetPositionMessage"}
    assert {"/p0/block", "/p1/block"} <= moved


def _words(path: Path) -> set[str]:
    return set(re.findall(r"[A-Za-z_]+", path.read_text()))


def test_the_pages_name_no_domain_and_no_selector_of_their_own() -> None:
    """Every list, name, note and return text on the pages comes from the API."""
    files = sorted(STATIC.glob("*.js")) + sorted(STATIC.glob("*.html"))
    assert files
    for path in files:
        text = path.read_text()
        assert not _words(path) & set(BUILTIN_DOMAINS), path.name
        # "random" is also an English word (a random seed): as a selector, a quoted value
        assert not _words(path) & (set(SELECTORS) - {"random"}), path.name
        assert not re.search(r"""(?<!placeholder=)["'`]random["'`]""", text), path.name

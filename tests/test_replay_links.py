"""Signed replay links (:mod:`app.api.signing`) as pure functions: what a signature covers, and
when it expires. Their use by the replay routes: ``tests/test_replay_api.py``."""

from __future__ import annotations

import hashlib
import hmac
from urllib.parse import parse_qs, urlsplit

import pytest

from app.api.signing import LINK_SECONDS, BadSignature, LinkExpired, sign, signed_url, verify

KEY = hashlib.sha256(b"a session token").hexdigest()
PATH = "/api/v1/sessions/abc/queries/7/replay.viser"
NOW = 1_800_000_000.0


def _parts(url: str) -> tuple[str, int, str]:
    q = parse_qs(urlsplit(url).query)
    return urlsplit(url).path, int(q["exp"][0]), q["sig"][0]


def test_the_signature_is_hmac_sha256_of_path_and_expiry() -> None:
    expected = hmac.new(KEY.encode(), f"{PATH}|123".encode(), hashlib.sha256).hexdigest()
    assert sign(KEY, PATH, 123) == expected


def test_a_link_opens_its_path_until_it_expires() -> None:
    path, exp, sig = _parts(signed_url(KEY, PATH, now=NOW))
    assert path == PATH and exp == NOW + LINK_SECONDS
    verify(KEY, PATH, exp, sig, now=NOW)
    verify(KEY, PATH, exp, sig, now=exp)  # the last second it opens
    with pytest.raises(LinkExpired, match="expired"):
        verify(KEY, PATH, exp, sig, now=exp + 1)


@pytest.mark.parametrize("change", ["path", "exp", "key", "sig", "non-ascii"])
def test_anything_else_is_a_bad_signature(change: str) -> None:
    _, exp, sig = _parts(signed_url(KEY, PATH, now=NOW))
    key, path = KEY, PATH
    if change == "path":
        path = PATH.replace("/7/", "/8/")
    elif change == "exp":
        exp += 1
    elif change == "key":
        key = hashlib.sha256(b"another session's token").hexdigest()
    elif change == "sig":
        sig = sig[:-1] + ("0" if sig[-1] != "0" else "1")
    else:
        sig = "é" * len(sig)
    with pytest.raises(BadSignature):
        verify(key, path, exp, sig, now=NOW)


def test_extra_parameters_are_kept_and_unsigned() -> None:
    url = signed_url(KEY, PATH, now=NOW, extra={"n": "5"})
    assert parse_qs(urlsplit(url).query)["n"] == ["5"]
    _, exp, sig = _parts(url)
    assert sig == sign(KEY, PATH, exp)

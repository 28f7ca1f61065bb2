"""Signed replay links (:mod:`app.replay.signing`) without a server: what a signature covers, when
it expires, how far ahead it may claim to last, and which keys verify after a rotation. Their
use by the replay routes, over one database and several app instances:
``tests/app/test_replay_api.py`` and ``tests/app/test_link_keys.py``."""

from __future__ import annotations

import hashlib
import hmac
from urllib.parse import parse_qs, urlsplit

import pytest

from app.replay.signing import (
    CLOCK_SKEW_S,
    KEY_GRACE_S,
    LINK_SECONDS,
    BadSignature,
    LinkExpired,
    LinkKey,
    LinkKeys,
    LinkTooLong,
    parse_secrets,
    sign,
)
from app.settings import Settings

SECRET = bytes(range(32))
HOLDER = hashlib.sha256(b"a session token").hexdigest()
PATH = "/api/v1/sessions/abc/queries/7/replay.viser"
NOW = 1_800_000_000.0
KEYS = LinkKeys.fixed([SECRET])


def _parts(url: str) -> tuple[str, int, str, str]:
    q = parse_qs(urlsplit(url).query)
    return urlsplit(url).path, int(q["exp"][0]), q["kid"][0], q["sig"][0]


def test_the_signature_is_hmac_sha256_of_key_id_path_expiry_and_holder() -> None:
    expected = hmac.new(SECRET, f"k1|{PATH}|123|{HOLDER}".encode(), hashlib.sha256).hexdigest()
    assert sign(SECRET, "k1", PATH, 123, HOLDER) == expected


def test_a_link_opens_its_path_until_it_expires() -> None:
    path, exp, kid, sig = _parts(KEYS.signed_url(PATH, HOLDER, now=NOW))
    assert path == PATH and exp == NOW + LINK_SECONDS and kid == KEYS.signing_kid
    KEYS.verify(PATH, HOLDER, exp, kid, sig, now=NOW)
    KEYS.verify(PATH, HOLDER, exp, kid, sig, now=exp)  # the last second it opens
    with pytest.raises(LinkExpired, match="expired"):
        KEYS.verify(PATH, HOLDER, exp, kid, sig, now=exp + 1)


@pytest.mark.parametrize("change", ["path", "exp", "holder", "secret", "kid", "no kid", "sig",
                                    "non-ascii", "the token hash as key"])
def test_anything_else_is_a_bad_signature(change: str) -> None:
    _, exp, kid, sig = _parts(KEYS.signed_url(PATH, HOLDER, now=NOW))
    keys, path, holder, kid_ = KEYS, PATH, HOLDER, kid
    if change == "path":
        path = PATH.replace("/7/", "/8/")
    elif change == "exp":
        exp += 1
    elif change == "holder":  # a participant's new token, after a return through the join link
        holder = hashlib.sha256(b"another token").hexdigest()
    elif change == "secret":
        keys = LinkKeys.fixed([bytes(32)])
    elif change == "kid":
        kid_ = "e000000000000"
    elif change == "no kid":
        kid_ = None
    elif change == "sig":
        sig = sig[:-1] + ("0" if sig[-1] != "0" else "1")
    elif change == "non-ascii":
        sig = "é" * len(sig)
    else:  # what the token holder can compute: a key of sha256(token)
        sig = sign(HOLDER.encode(), kid, PATH, exp, HOLDER)
    with pytest.raises(BadSignature, match="signature is not valid"):
        keys.verify(path, holder, exp, kid_, sig, now=NOW)


def test_a_link_may_not_claim_to_last_longer_than_links_do() -> None:
    """Even with a genuine signature (a key that leaked, a replica's clock far ahead)."""
    ok = KEYS.signed_url(PATH, HOLDER, now=NOW, seconds=LINK_SECONDS + CLOCK_SKEW_S)
    KEYS.verify(PATH, HOLDER, *_parts(ok)[1:], now=NOW)  # within the clock-skew allowance
    for seconds in (LINK_SECONDS + CLOCK_SKEW_S + 1, 2**62 - int(NOW)):
        _, exp, kid, sig = _parts(KEYS.signed_url(PATH, HOLDER, now=NOW, seconds=seconds))
        with pytest.raises(LinkTooLong, match="links last 10 minutes"):
            KEYS.verify(PATH, HOLDER, exp, kid, sig, now=NOW)


def test_extra_parameters_are_kept_and_unsigned() -> None:
    url = KEYS.signed_url(PATH, HOLDER, now=NOW, extra={"n": "5"})
    assert parse_qs(urlsplit(url).query)["n"] == ["5"]
    _, exp, kid, sig = _parts(url)
    assert sig == sign(SECRET, kid, PATH, exp, HOLDER)


def test_a_retired_key_verifies_for_the_grace_period_only_and_new_keys_are_read() -> None:
    """The keyring as a replica holds it: the newest key signs; a key the replica has not read
    yet is looked up (re-read) when a link names it; an older one verifies until
    :data:`KEY_GRACE_S` after the next one was made, enough for its last link to expire."""
    stored = [LinkKey("1", b"a" * 32, NOW - 100)]
    reads: list[int] = []

    def load() -> list[LinkKey]:
        reads.append(1)
        return list(stored)

    keys = LinkKeys(load)
    old = keys.signed_url(PATH, HOLDER, now=NOW)
    assert _parts(old)[2] == "1"
    # another process rotates: key 2, made at NOW + 10; key 1 is retired from then on
    stored[:] = [LinkKey("2", b"b" * 32, NOW + 10), LinkKey("1", b"a" * 32, NOW - 100, NOW + 10)]
    other = LinkKeys(lambda: list(stored))
    new = other.signed_url(PATH, HOLDER, now=NOW + 20)
    assert _parts(new)[2] == "2"
    n = len(reads)
    keys.verify(PATH, HOLDER, *_parts(new)[1:], now=NOW + 20)  # unknown kid: read again
    assert len(reads) == n + 1 and keys.signing_kid == "2"
    _, exp, _, sig = _parts(new)
    for made_up in ("0", "x", "2" * 40 + "x"):  # older, or no database kid: no read
        with pytest.raises(BadSignature, match="does not hold"):
            keys.verify(PATH, HOLDER, exp, made_up, sig, now=NOW + 20)
    assert len(reads) == n + 1
    keys.verify(PATH, HOLDER, *_parts(old)[1:], now=NOW + 20)  # still open until it expires
    # a link made with key 1 at the very end of its grace opens; one second later none does
    last = LinkKeys(lambda: [stored[1]]).signed_url(PATH, HOLDER, now=NOW + 10 + KEY_GRACE_S)
    keys.verify(PATH, HOLDER, *_parts(last)[1:], now=NOW + 10 + KEY_GRACE_S)
    with pytest.raises(BadSignature, match="retired by a rotation"):
        keys.verify(PATH, HOLDER, *_parts(last)[1:], now=NOW + 11 + KEY_GRACE_S)
    assert KEY_GRACE_S >= LINK_SECONDS + CLOCK_SKEW_S  # no genuine link outlives its key


def test_secrets_from_the_environment_are_checked_and_never_shown() -> None:
    good = "ab" * 32
    assert parse_secrets(f" {good} , {'cd' * 40}") == (bytes.fromhex(good),
                                                       bytes.fromhex("cd" * 40))
    for bad in ("ab" * 31, "zz" * 32, f"{good},", "secret-that-is-not-hex-" * 4):
        with pytest.raises(ValueError, match="TPQ_LINK_SECRET must be") as err:
            parse_secrets(bad)
        for part in bad.split(","):
            assert not part.strip() or part.strip() not in str(err.value)
    settings = Settings(link_secrets=(bytes.fromhex(good),))
    assert good not in repr(settings) and repr(bytes.fromhex(good)) not in repr(settings)
    with pytest.raises(ValueError, match="at least 32 bytes"):
        Settings(link_secrets=(b"short",))
    # the kid names the secret, whatever its place in the list, and shows nothing of it
    a, b = bytes.fromhex(good), bytes.fromhex("cd" * 32)
    assert LinkKeys.fixed([a, b]).signing_kid == LinkKeys.fixed([a]).signing_kid
    assert good[:8] not in LinkKeys.fixed([a]).signing_kid

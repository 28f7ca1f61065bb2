"""Short-lived, single-purpose signed links, so that no long-lived secret is ever put in a URL.

The viser client fetches its recording itself (``?playbackPath=<url>``) and cannot send an
``Authorization`` header, and URLs end up in access logs, proxies and browser history. So a
replay URL carries no token but a signature over exactly what it opens and until when::

    sig = HMAC-SHA256(key = the session's token_hash, message = f"{path}|{exp}")   (hex)
    url = f"{path}?exp={exp}&sig={sig}"

- ``path`` is the URL path of one replay (a query's, the one after a query, the policy's), so
  a signature opens that replay and nothing else (not another query, not the session's JSON).
- ``exp`` is a Unix time in seconds, :data:`LINK_SECONDS` after signing; later the link is
  refused and the page fetches a fresh one with the JSON it already reads (``replay_url``).
- The key is the sha256 of the session's token as stored in the database
  (``SessionRow.token_hash``): only the server knows it (the token holder knows the token, not
  this digest, and the digest never leaves the server), it is different for every session, and
  every API replica that shares the database verifies every other replica's links without any
  shared state or extra secret. Deleting the session revokes all of its links.

Parameters other than ``exp`` and ``sig`` (``max_wait``, the page's cache-busting ``n``) are
not signed: they open nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from urllib.parse import urlencode

__all__ = ["LINK_SECONDS", "BadSignature", "LinkExpired", "sign", "signed_url", "verify"]

#: how long a signed link opens its replay, in seconds (the page fetches a new one per query)
LINK_SECONDS = 600


class BadSignature(PermissionError):
    """The signature does not match the path and expiry (tampered, or made for another path)."""


class LinkExpired(PermissionError):
    """A genuine link whose expiry has passed."""


def sign(key: str, path: str, exp: int) -> str:
    """The hex HMAC-SHA256 of ``f"{path}|{exp}"`` under ``key`` (a session's token hash)."""
    return hmac.new(key.encode(), f"{path}|{exp}".encode(), hashlib.sha256).hexdigest()


def signed_url(key: str, path: str, *, now: float | None = None,
               seconds: int = LINK_SECONDS, extra: dict[str, str] | None = None) -> str:
    """``path?[extra&]exp=…&sig=…``: opens ``path`` for ``seconds`` from ``now`` (default: the
    clock). ``extra`` parameters are added unsigned (cache-busting only)."""
    exp = int(time.time() if now is None else now) + seconds
    params = dict(extra or {}) | {"exp": str(exp), "sig": sign(key, path, exp)}
    return f"{path}?{urlencode(params)}"


def verify(key: str, path: str, exp: int, sig: str, *, now: float | None = None) -> None:
    """Return if ``sig`` signs ``path`` until ``exp`` under ``key`` and ``exp`` has not passed.

    Raises :class:`BadSignature` (checked first, in constant time) or :class:`LinkExpired`.
    """
    expected = sign(key, path, exp)
    # as bytes: compare_digest refuses non-ASCII str, and sig comes from the URL as typed
    if not hmac.compare_digest(expected.encode(), sig.encode()):
        raise BadSignature(f"the link's signature is not valid for {path}")
    if (time.time() if now is None else now) > exp:
        raise LinkExpired(
            f"this replay link expired at {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime(exp))} "
            f"(links last {LINK_SECONDS // 60} minutes); the page should fetch a new one "
            "(replay_url of GET .../query or .../policy)")

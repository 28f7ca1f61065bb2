"""What the service refuses, as exceptions the HTTP layer maps to status codes
(:mod:`app.api.errors`), and the bearer tokens' digests."""

from __future__ import annotations

import hashlib
import hmac

__all__ = ["ServiceError", "NotFound", "Conflict", "CannotStore", "hash_token", "token_matches"]


class ServiceError(Exception):
    """A request the service refuses; ``str(exc)`` is the message for the client."""


class NotFound(ServiceError):
    pass


class Conflict(ServiceError):
    pass


class CannotStore(ServiceError):
    """The storage refuses the learner's writes for the session, so what the request waits for
    cannot come yet (503 with ``Retry-After``, :mod:`app.api.errors`)."""


def hash_token(token: str) -> str:
    """sha256 hex digest of a bearer token (only the digest is stored)."""
    return hashlib.sha256(token.encode()).hexdigest()


def token_matches(token: str, digest: str) -> bool:
    """Whether ``token`` hashes to the stored ``digest`` (a constant-time comparison)."""
    return hmac.compare_digest(hash_token(token), digest)

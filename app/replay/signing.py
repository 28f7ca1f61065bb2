"""Short-lived, single-purpose signed links, so that no long-lived secret is ever put in a URL.

The viser client fetches its recording itself (``?playbackPath=<url>``) and cannot send an
``Authorization`` header, and URLs end up in access logs, proxies and browser history. So a
replay URL carries no token but a signature over exactly what it opens, for whom and until
when::

    sig = HMAC-SHA256(key = the secret of key `kid`,
                      message = f"{kid}|{path}|{exp}|{holder}")              (hex)
    url = f"{path}?exp={exp}&kid={kid}&sig={sig}"

- ``path`` is the URL path of one replay (a query's, the one after a query, the policy's, a
  participant's trial), so a signature opens that replay and nothing else.
- ``exp`` is a Unix time in seconds, :data:`LINK_SECONDS` after signing; later the link is
  refused and the page fetches a fresh one with the JSON it already reads (``replay_url``). An
  ``exp`` more than :data:`LINK_SECONDS` + :data:`CLOCK_SKEW_S` ahead is refused as well: the
  server makes no such link.
- ``holder`` is the stored hash of the credential the replay's owner opens it with: the
  session's token hash, or for a study participant's session and trials the participant's
  (:func:`app.replay.links.link_holder`). It is part of the message, not the key: a
  participant's new token (a return through the join link) ends every link made for the old
  one, and deleting the session ends all of its links.
- The key is a secret only the server knows: 32 random bytes (:func:`secrets.token_bytes`) in
  the database's ``link_keys`` table, made at the first start and shared by every API replica
  over that database; or, for operators who keep secrets outside the database, the secrets in
  ``TPQ_LINK_SECRET`` (:func:`parse_secrets`). It is never logged, never returned by an API,
  never exported. (A token's stored sha256 would be no secret: the token holder computes it,
  and could mint links of any path and expiry.)
- ``kid`` names the key. The newest key signs; an older one still verifies for
  :data:`KEY_GRACE_S` after the next one was made, long enough for every link it signed to
  expire, and not a second longer. So a rotation (``tpq secrets rotate``) needs no downtime, and
  a retired key, leaked or not, opens nothing after that. Each process re-reads the keys every
  :data:`REFRESH_S` seconds (:meth:`LinkKeys.start`) and whenever a link names a newer key
  than it knows, so replicas take up a rotation without a restart.

Parameters other than ``exp``, ``kid`` and ``sig`` (``max_wait``, the page's cache-busting
``n``) are not signed: they open nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from urllib.parse import urlencode

from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.sessions.storage import is_storage_error
from db import link_keys as store
from db.engine import make_sessionmaker, read_only

__all__ = ["LINK_SECONDS", "CLOCK_SKEW_S", "REFRESH_S", "KEY_GRACE_S", "SECRET_BYTES",
           "BadSignature", "LinkExpired", "LinkTooLong", "LinkKey", "LinkKeys", "sign",
           "parse_secrets", "new_secret", "database_keys", "ensure_key", "rotate"]

log = logging.getLogger(__name__)

#: how long a signed link opens its replay, in seconds (the page fetches a new one per query)
LINK_SECONDS = 600
#: how far ahead of this server's clock another replica's clock may be, in seconds
CLOCK_SKEW_S = 60
#: how often a process re-reads the keys from the database, in seconds
REFRESH_S = 30
#: how long a key verifies after the next one was made: the last link it signed (by a replica
#: that had not yet re-read the keys) expires within this
KEY_GRACE_S = LINK_SECONDS + CLOCK_SKEW_S + REFRESH_S
#: the size of a new secret, and the least a secret from the environment must have
SECRET_BYTES = 32


class BadSignature(PermissionError):
    """The signature does not match (tampered, made for another path or holder, or by a key the
    server does not hold or no longer accepts)."""


class LinkExpired(PermissionError):
    """A genuine link whose expiry has passed."""


class LinkTooLong(PermissionError):
    """A link whose expiry lies further ahead than any link the server makes."""


@dataclass(frozen=True)
class LinkKey:
    """One signing key: its id in links, its secret, when it was made and when it was retired
    (the time the next key was made; ``None``: the newest), in Unix seconds."""

    kid: str
    secret: bytes = field(repr=False)
    created: float | None = None
    retired: float | None = None

    def accepted(self, now: float) -> bool:
        """Whether links signed with this key still open at ``now``."""
        return self.retired is None or now - self.retired <= KEY_GRACE_S


def sign(secret: bytes, kid: str, path: str, exp: int, holder: str) -> str:
    """The hex HMAC-SHA256 of ``f"{kid}|{path}|{exp}|{holder}"`` under ``secret``."""
    message = f"{kid}|{path}|{exp}|{holder}".encode()
    return hmac.new(secret, message, hashlib.sha256).hexdigest()


def new_secret() -> bytes:
    return secrets.token_bytes(SECRET_BYTES)


def parse_secrets(text: str) -> tuple[bytes, ...]:
    """The secrets of ``TPQ_LINK_SECRET``: comma-separated hex strings of at least
    :data:`SECRET_BYTES` bytes each (``tpq secrets new`` prints one), the first signing.

    A ``ValueError`` names the bad entry by its position, never by its value."""
    entries = [e.strip() for e in text.split(",")]
    out: list[bytes] = []
    for i, entry in enumerate(entries, 1):
        try:
            secret = bytes.fromhex(entry)
        except ValueError:
            secret = b""
        if len(secret) < SECRET_BYTES:
            raise ValueError(
                f"TPQ_LINK_SECRET must be comma-separated hex secrets of at least "
                f"{SECRET_BYTES} bytes ({2 * SECRET_BYTES} hex digits) each, the first signing "
                f"(`tpq secrets new` prints one); entry {i} of {len(entries)} is not")
        out.append(secret)
    return tuple(out)


def _env_kid(secret: bytes) -> str:
    # names the secret without revealing anything of it, and stays the same whatever the
    # order of the list (a rotation moves the new secret to the front)
    return "e" + hashlib.sha256(b"tpq link key id|" + secret).hexdigest()[:12]


def _unix(value: datetime) -> float:
    return (value if value.tzinfo is not None else value.replace(tzinfo=UTC)).timestamp()


def database_keys(db: Session) -> list[LinkKey]:
    """The keys stored in the database, newest first, each retired when the next was made."""
    keys, retired = [], None
    for row in store.list_link_keys(db):
        created = _unix(row.created_at)
        keys.append(LinkKey(str(row.id), bytes(row.secret), created, retired))
        retired = created
    return keys


def ensure_key(maker: sessionmaker[Session]) -> None:
    """Make the first key if the database has none (every process starting together on one
    database agrees on it: the keys' lock)."""
    with maker() as db:
        store.lock_link_keys(db)
        if not store.list_link_keys(db):
            store.add_link_key(db, new_secret())
        db.commit()


def rotate(maker: sessionmaker[Session], *, revoke: bool = False,
           now: float | None = None) -> tuple[str, list[str]]:
    """Make a new key that signs from now on; remove the keys that no longer verify anything
    (retired more than :data:`KEY_GRACE_S` ago), or with ``revoke`` every older key at once
    (every link made so far stops opening). Returns the new kid and the removed ones."""
    now = time.time() if now is None else now
    with maker() as db:
        store.lock_link_keys(db)
        before = database_keys(db)
        row = store.add_link_key(db, new_secret())
        kid = str(row.id)
        # the newest key before this one is retired now; the others were already
        gone = [k.kid for k in before
                if revoke or (k.retired is not None and not k.accepted(now))]
        store.delete_link_keys(db, [int(k) for k in gone])
        db.commit()
    return kid, gone


class LinkKeys:
    """The keys that sign and verify the links of one process, re-read from ``load``.

    ``load`` returns the keys newest first (:func:`database_keys`, or the fixed keys of
    :meth:`fixed`); ``reloads`` says whether reading it again can find new ones.
    """

    def __init__(self, load: Callable[[], Sequence[LinkKey]], *, reloads: bool = True) -> None:
        self._load, self._reloads = load, reloads
        self._lock = threading.Lock()
        self._keys: dict[str, LinkKey] = {}
        self._newest: LinkKey | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.reload()

    @classmethod
    def fixed(cls, secrets_: Sequence[bytes]) -> LinkKeys:
        """Keys that never change while the process runs (``TPQ_LINK_SECRET``): the first signs,
        all of them verify."""
        if not secrets_:
            raise ValueError("at least one secret is needed")
        keys = tuple(LinkKey(_env_kid(s), s) for s in secrets_)
        return cls(lambda: keys, reloads=False)

    @classmethod
    def from_database(cls, engine: Engine) -> LinkKeys:
        """The keys in ``engine``'s database (the first one made if there is none yet).

        A database that cannot store the first key (a full disk) does not stop the start: the
        process signs with a key of its own, which only it verifies, and stores one at the next
        re-read that can (logged either way)."""
        writer = make_sessionmaker(engine)
        reader = make_sessionmaker(read_only(engine))  # never waits for a writer
        own = LinkKey("t" + secrets.token_hex(6), new_secret())

        def load() -> list[LinkKey]:
            with reader() as db:
                keys = database_keys(db)
                db.commit()
            if keys:
                return keys
            try:
                ensure_key(writer)
            except SQLAlchemyError as exc:
                if not is_storage_error(exc):
                    raise
                log.warning("the first key of the replay links cannot be stored (%s); this "
                            "process signs with a key of its own until it can",
                            type(exc).__name__)
                return [own]
            return load()

        return cls(load)

    def reload(self) -> None:
        """Read the keys again."""
        keys = list(self._load())
        if not keys:
            raise RuntimeError("no key signs replay links: the link_keys table is empty "
                               "(`tpq secrets rotate` makes one)")
        with self._lock:
            self._keys = {k.kid: k for k in keys}
            self._newest = keys[0]

    # ---- the refresh thread ----------------------------------------------------------------
    def start(self, every: float = REFRESH_S) -> None:
        """Re-read the keys every ``every`` seconds in a thread of their own, until :meth:`stop`
        (keys that never change need none)."""
        if not self._reloads or self._thread is not None:
            return
        self._stop.clear()

        def run() -> None:
            while not self._stop.wait(every):
                try:
                    self.reload()
                except Exception as exc:  # a database restart: keep the keys read last
                    log.warning("could not re-read the link keys (%s); using the last read",
                                type(exc).__name__)

        self._thread = threading.Thread(target=run, name="tpq-link-keys", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    # ---- links ---------------------------------------------------------------------------
    @property
    def signing_kid(self) -> str:
        """The id of the key that signs new links."""
        assert self._newest is not None
        return self._newest.kid

    def signed_url(self, path: str, holder: str, *, now: float | None = None,
                   seconds: int = LINK_SECONDS, extra: dict[str, str] | None = None) -> str:
        """``path?[extra&]exp=…&kid=…&sig=…``: opens ``path`` for ``seconds`` from ``now``
        (default: the clock) while ``holder`` is the owner's credential hash. ``extra``
        parameters are added unsigned (cache-busting only)."""
        key = self._newest
        assert key is not None
        exp = int(time.time() if now is None else now) + seconds
        params = dict(extra or {}) | {"exp": str(exp), "kid": key.kid,
                                      "sig": sign(key.secret, key.kid, path, exp, holder)}
        return f"{path}?{urlencode(params)}"

    def _key(self, kid: str) -> LinkKey | None:
        with self._lock:
            key, newest = self._keys.get(kid), self._newest
        # made by another process since the last read? (database kids count up; a made-up or
        # an older one is not worth a read)
        if key is None and self._reloads and newest is not None and kid.isdigit() \
                and (not newest.kid.isdigit() or int(kid) > int(newest.kid)):
            self.reload()
            with self._lock:
                key = self._keys.get(kid)
        return key

    def verify(self, path: str, holder: str, exp: int, kid: str | None, sig: str, *,
               now: float | None = None) -> None:
        """Return if ``sig`` signs ``path`` until ``exp`` for ``holder`` under the accepted key
        ``kid``, and ``exp`` is neither past nor further ahead than a link lasts.

        Raises :class:`BadSignature` (checked first, in constant time), :class:`LinkTooLong` or
        :class:`LinkExpired`, each with a message that says why and what to do.
        """
        now = time.time() if now is None else now
        fetch = "the page should fetch a new one (replay_url of GET .../query or .../policy)"
        key = self._key(kid) if kid else None
        if key is None or not key.accepted(now):
            why = ("names no signing key" if not kid else
                   "was signed with a key this server does not hold" if key is None else
                   "was signed with a key retired by a rotation")
            raise BadSignature(f"the link's signature is not valid for {path}: it {why}; {fetch}")
        expected = sign(key.secret, key.kid, path, exp, holder)
        # as bytes: compare_digest refuses non-ASCII str, and sig comes from the URL as typed
        if not hmac.compare_digest(expected.encode(), sig.encode()):
            raise BadSignature(f"the link's signature is not valid for {path}")
        if exp > now + LINK_SECONDS + CLOCK_SKEW_S:
            raise LinkTooLong(
                f"this replay link's expiry lies {int(exp - now)} s ahead, but links last "
                f"{LINK_SECONDS // 60} minutes and this server makes none that lasts longer; "
                + fetch)
        if now > exp:
            raise LinkExpired(
                f"this replay link expired at "
                f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime(exp))} "
                f"(links last {LINK_SECONDS // 60} minutes); " + fetch)

"""An ASGI middleware that adds the security headers to every HTTP response.

Every response (pages, the viser client, the API, errors, the docs) gets
``X-Content-Type-Options: nosniff``, ``X-Frame-Options: SAMEORIGIN``, ``Referrer-Policy:
no-referrer``, ``Cross-Origin-Opener-Policy: same-origin``, ``Cross-Origin-Resource-Policy:
same-origin``, a ``Permissions-Policy`` that turns off every browser feature the app never uses,
and a ``Content-Security-Policy``: :data:`BASE_POLICY` unless the path starts with one of the
prefixes given a policy of their own (the viser client, the docs page: see
:mod:`app.api.inline`). A page that some other origins may frame (a study's participant pages
with its ``frame_origins``: :mod:`app.studies.framing`) has them added to its ``frame-ancestors``
and ``form-action`` and no ``X-Frame-Options`` (which cannot name them). A header the response
already carries is left as it is. Why each source of each policy is there: ``docs/security.md``.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Mapping, MutableMapping, Sequence
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.datastructures import MutableHeaders

from app.api.inline import source_hash

__all__ = ["SecurityHeaders", "BASE_POLICY", "policy", "STATIC_HEADERS", "REPLAY_FRAME_STYLE"]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
#: (path, query string) -> the origins besides the app's own that may frame that page
Framing = Callable[[str, str], Sequence[str]]

#: the one style the page (``static/app.js``, ``quiet()``) puts into each replay frame, which
#: hides the viser client's software-WebGL warning; a frame still blank (about:blank) has the
#: page's own policy, so that policy allows this text (by its hash) and no other inline style
REPLAY_FRAME_STYLE = "#webgl-software-rendering { display: none !important; }"

#: directive -> sources of the policy every response gets unless its path has its own
BASE_POLICY: dict[str, tuple[str, ...]] = {
    "default-src": ("'self'",),
    "base-uri": ("'self'",),
    "form-action": ("'self'",),
    # the page frames /viser-client/ from its own origin; no other site may frame anything
    "frame-ancestors": ("'self'",),
    "object-src": ("'none'",),
    # the page's favicon is an empty data: URL (static/index.html)
    "img-src": ("'self'", "data:"),
    "style-src": ("'self'", source_hash(REPLAY_FRAME_STYLE)),
}

#: browser features the app never uses, turned off for it and every frame it embeds
_UNUSED_FEATURES = (
    "accelerometer", "autoplay", "camera", "display-capture", "encrypted-media", "geolocation",
    "gyroscope", "hid", "idle-detection", "magnetometer", "microphone", "midi", "payment",
    "publickey-credentials-get", "screen-wake-lock", "serial", "usb", "xr-spatial-tracking",
)

#: the headers every response gets besides its Content-Security-Policy
STATIC_HEADERS: tuple[tuple[str, str], ...] = (
    ("x-content-type-options", "nosniff"),
    ("x-frame-options", "SAMEORIGIN"),  # frame-ancestors 'self' for browsers without CSP 2
    ("referrer-policy", "no-referrer"),
    ("cross-origin-opener-policy", "same-origin"),
    ("cross-origin-resource-policy", "same-origin"),
    ("permissions-policy", ", ".join(f"{f}=()" for f in _UNUSED_FEATURES)),
)


def policy(extra: Mapping[str, Sequence[str]] | None = None,
           base: Mapping[str, Sequence[str]] = BASE_POLICY) -> str:
    """The header value of ``base`` with the sources of ``extra`` added, directive by directive
    (a directive that ``base`` lacks starts from ``base``'s ``default-src``). Where the result
    has ``'unsafe-inline'``, its hashes are dropped: a browser that sees a hash ignores
    ``'unsafe-inline'``."""
    directives = {name: list(sources) for name, sources in base.items()}
    for name, sources in (extra or {}).items():
        have = directives.setdefault(name, list(base.get("default-src", ())))
        have.extend(s for s in sources if s not in have)
        if "'unsafe-inline'" in have:
            have[:] = [s for s in have if not s.startswith(("'sha256-", "'sha384-", "'sha512-"))]
    return "; ".join(f"{name} {' '.join(sources)}" for name, sources in directives.items())


class SecurityHeaders:
    """Wraps ``app``: every HTTP response gets :data:`STATIC_HEADERS` and a
    Content-Security-Policy: :func:`policy` of ``by_prefix[p]`` for the longest prefix ``p`` of
    its path, else of nothing. Where ``may_frame(path)`` holds, ``framing(path, query)`` (run
    in a thread: it may read the database) names origins that may frame the page: they join its
    ``frame-ancestors`` and ``form-action``, and ``X-Frame-Options`` is left out."""

    def __init__(self, app: ASGIApp,
                 by_prefix: Mapping[str, Mapping[str, Sequence[str]]] | None = None,
                 framing: Framing | None = None,
                 may_frame: Callable[[str], bool] = lambda path: False) -> None:
        self.app, self.framing, self.may_frame = app, framing, may_frame
        self.by_prefix = sorted((by_prefix or {}).items(), key=lambda kv: -len(kv[0]))
        self.default = policy()
        self._policies = {prefix: policy(extra) for prefix, extra in self.by_prefix}
        self._framed: dict[tuple[str, tuple[str, ...]], str] = {}

    def _prefix(self, path: str) -> str:
        return next((prefix for prefix, _ in self.by_prefix if path.startswith(prefix)), "")

    def csp_for(self, path: str, framers: Sequence[str] = ()) -> str:
        """The policy of ``path``, with ``framers`` allowed to frame it and take its forms."""
        prefix = self._prefix(path)
        if not framers:
            return self._policies.get(prefix, self.default)
        key = (prefix, tuple(framers))
        if key not in self._framed:
            extra = {k: list(v) for k, v in dict(self.by_prefix).get(prefix, {}).items()}
            for name in ("frame-ancestors", "form-action"):
                extra[name] = [*extra.get(name, ()), *framers]
            if len(self._framed) > 1000:
                self._framed.clear()
            self._framed[key] = policy(extra)
        return self._framed[key]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        framers: Sequence[str] = ()
        if self.framing is not None and self.may_frame(path):
            query = scope.get("query_string", b"").decode("latin-1")
            framers = await run_in_threadpool(self.framing, path, query)
        csp = self.csp_for(path, framers)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in STATIC_HEADERS:
                    if not (framers and name == "x-frame-options"):
                        headers.setdefault(name, value)
                headers.setdefault("content-security-policy", csp)
            await send(message)

        await self.app(scope, receive, send_with_headers)

"""An ASGI middleware that refuses, before any route runs, a request whose URL or headers hold
a value that cannot be read or stored (:mod:`app.sessions.storable`).

The server hands the app the path and query string percent-decoded with every byte that is not
UTF-8 replaced by U+FFFD, so that ``?pid=%FF%FE`` and ``?pid=%FE%FF`` read alike; and a NUL
(``%00``) reaches the database, where PostgreSQL refuses it (a 500) and SQLite stores it. So
this reads the raw bytes (``scope["raw_path"]``, ``scope["query_string"]``): every path segment
and every query parameter's name and value, percent-decoded, must be UTF-8 without NUL; every
header value must be free of NUL, CR and LF, which RFC 9110 (§5.5) says a recipient must
refuse or replace. Anything else gets a 422 before the body is read by any route, shaped as
FastAPI's own validation errors (``{"detail": [{"type", "loc", "msg", "input"}]}``) and naming
the parameter (``["query", "pid"]``, ``["path", "session_id"]``, ``["header", "authorization"]``);
a browser that opens a page's link (not ``/api/``) gets the same as a short HTML page
(:func:`notice_page`). The connection stays open for the next request.
"""

from __future__ import annotations

import html
import re
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from typing import Any
from urllib.parse import quote, unquote_to_bytes

from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import compile_path

from app.api.errors import safe_text
from app.sessions.storable import text_problem

__all__ = ["StorableRequests", "url_problems", "notice_page", "NOT_UTF8", "UNSTORABLE"]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: a header value may not hold these (RFC 9110 §5.5)
_BAD_HEADER_BYTES = (b"\x00", b"\r", b"\n")


def notice_page(title: str, text: str, code: int, safe_html: str = "") -> HTMLResponse:
    """A short HTML page saying ``title`` and ``text`` with status ``code`` (for a person who
    opened a link, such as a study's join link), then ``safe_html`` (HTML that is safe to
    insert as it is: rendered by :func:`app.studies.plan.render_markdown`)."""
    more = f'<div class="prose">{safe_html}</div>' if safe_html else ""
    body = (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}'
            '</title><link rel="stylesheet" href="/style.css"></head><body><main class="notice">'
            f"<h1>{html.escape(title)}</h1><p>{html.escape(text)}</p>{more}</main></body></html>")
    return HTMLResponse(body, status_code=code)


#: an error's ``type``: the text is not UTF-8 (pydantic's name for it), or cannot be stored
NOT_UTF8, UNSTORABLE = "string_unicode", "unstorable"


def _decoded(raw: bytes) -> tuple[str, str, str] | None:
    """Why ``raw``, percent-decoded, cannot be read or stored, as ``(type, shown value, why)``;
    ``None`` if it can."""
    data = unquote_to_bytes(raw)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        return (NOT_UTF8, data.decode("utf-8", "backslashreplace"),
                f"is not UTF-8 text once percent-decoded ({exc.reason} at byte {exc.start})")
    problem = text_problem(text)
    return None if problem is None else (UNSTORABLE, text, problem)


def url_problems(raw_path: bytes, query_string: bytes) -> list[tuple[str, int | str, str, str, str]]:
    """Every path segment and query parameter that cannot be read or stored, as ``(where,
    which, type, shown value, why)``: ``where`` is ``"path"`` (``which``: the segment's index
    in ``raw_path.split(b"/")``) or ``"query"`` (``which``: the parameter's name)."""
    found: list[tuple[str, int | str, str, str, str]] = []
    for i, segment in enumerate(raw_path.split(b"/")):
        if (bad := _decoded(segment)) is not None:
            found.append(("path", i, *bad))
    for pair in query_string.split(b"&"):  # as Starlette splits it (parse_qsl)
        if not pair:
            continue
        name, _, value = pair.replace(b"+", b" ").partition(b"=")
        if (bad := _decoded(name)) is not None:
            kind, shown, problem = bad
            found.append(("query", shown, kind, shown, f"(its name) {problem}"))
        elif (bad := _decoded(value)) is not None:
            found.append(("query", unquote_to_bytes(name).decode("utf-8"), *bad))
    return found


class StorableRequests:
    """Wraps ``app``: a request whose path, query string or headers cannot be read or stored
    gets a 422 naming the parameter. ``paths`` (the app's path templates, such as its OpenAPI
    document's) name a bad path segment by its route's parameter (``session_id``)."""

    def __init__(self, app: ASGIApp,
                 paths: Callable[[], Iterable[str]] = lambda: ()) -> None:
        self.app, self._paths = app, paths
        self._templates: list[tuple[re.Pattern[str], list[str]]] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        # a server that does not give raw_path (it is optional in ASGI): the decoded path,
        # encoded again
        raw_path = scope.get("raw_path") or quote(scope["path"], safe="/",
                                                  errors="surrogatepass").encode("ascii")
        n_segments = raw_path.count(b"/") + 1
        errors = [_error(where, self._param_name(scope, which, n_segments)
                         if isinstance(which, int) else which, kind, text, problem)
                  for where, which, kind, text, problem in url_problems(
                      raw_path, scope.get("query_string", b""))]
        for name, value in scope.get("headers", ()):
            if any(b in value for b in _BAD_HEADER_BYTES):
                errors.append(_error(
                    "header", name.decode("latin-1"), UNSTORABLE, value.decode("latin-1"),
                    "contains a NUL, CR or LF character, which no header value may hold"))
        if not errors:
            await self.app(scope, receive, send)
            return
        await _drain(receive)  # so that the connection serves the next request
        if _wants_page(scope):
            where, which = errors[0]["loc"]
            response: Response = notice_page(
                "This link is not valid",
                f"The {where} parameter {which} of this link {errors[0]['msg']}. "
                "Please check the link you were given.", 422)
        else:
            response = JSONResponse({"detail": errors}, status_code=422)
        await response(scope, receive, send)

    def _param_name(self, scope: Scope, index: int, n_segments: int) -> str:
        """The name of the route parameter at path segment ``index`` (``session_id``) where the
        path matches one of ``paths`` (read once, on the first refusal), else
        ``segment <index>``."""
        if self._templates is None:
            self._templates = [(compile_path(p)[0], p.split("/")) for p in self._paths()]
        for regex, parts in self._templates:
            if (len(parts) == n_segments and regex.match(scope["path"])
                    and parts[index].startswith("{")):
                return parts[index][1:-1].split(":")[0]
        return f"segment {index}"


def _error(where: str, which: str, kind: str, text: str, problem: str) -> dict[str, Any]:
    return {"type": kind, "loc": [where, safe_text(which)], "msg": problem,
            "input": safe_text(text)}


def _wants_page(scope: Scope) -> bool:
    """A browser opening a page (a join link), not a call to the API."""
    if scope["path"].startswith("/api/"):
        return False
    accept = dict(scope.get("headers", ())).get(b"accept", b"")
    return b"text/html" in accept


async def _drain(receive: Receive) -> None:
    """Read the request's body to its end (the limit on body size wraps this middleware)."""
    while True:
        message = await receive()
        if message["type"] != "http.request" or not message.get("more_body", False):
            return

"""Error responses that are always JSON and always encodable, however bad the request was.

A 4xx message may echo what the client sent (a 422 names the bad value; a 404 names the id).
:func:`safe_echo` makes any such value safe to send back: lone surrogates (``"\\ud800"``, valid
JSON but not encodable as UTF-8) are written as the escape ``\\ud800``, non-finite floats as
strings, bytes decoded with escapes, exceptions as their message; strings and keys longer than
:data:`ECHO_CHARS` are cut with a marker saying how long they were, containers beyond
:data:`ECHO_ITEMS` items or :data:`ECHO_DEPTH` levels likewise. :func:`safe_message` does the
same to a message that embeds such values.

:func:`install_error_handlers` puts this in front of every error the app answers: 422
(validation), the service's :class:`~app.sessions.service.NotFound` (404) and
:class:`~app.sessions.service.Conflict` (409), and every ``HTTPException``.

When the storage cannot take or give data (a full disk, an I/O error, a lost database
connection: :func:`app.sessions.storage.is_storage_error`), or a long poll waits for a write the storage
refuses (:class:`~app.sessions.service.CannotStore`), the answer is 503 with ``Retry-After`` and
:data:`app.sessions.storage.CANNOT_STORE`. Any other exception is a JSON 500 that names nothing of it;
Starlette's ``ServerErrorMiddleware`` still raises it on, so the server logs its traceback.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator, Mapping
from enum import Enum
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.headers import STATIC_HEADERS, policy
from app.sessions.errors import CannotStore, Conflict, NotFound
from app.sessions.storage import CANNOT_STORE, RETRY_AFTER_S, is_storage_error
from app.studies.questionnaire import Invalid

__all__ = ["ECHO_CHARS", "MESSAGE_CHARS", "ECHO_ITEMS", "ECHO_DEPTH", "safe_echo", "safe_text",
           "safe_message", "install_error_handlers", "INTERNAL_ERROR"]

log = logging.getLogger(__name__)

#: the longest string (value, key, id) echoed whole
ECHO_CHARS = 200
#: the longest message sent whole (the app's own messages are far shorter)
MESSAGE_CHARS = 2000
#: items of a list or keys of an object echoed; the rest are counted
ECHO_ITEMS = 20
#: levels of nesting echoed; deeper ones are replaced by a marker
ECHO_DEPTH = 6
#: the message of a 500: what went wrong is in the server's log, not in the answer
INTERNAL_ERROR = "internal server error: the server's log says what went wrong"


def safe_text(text: str, limit: int = ECHO_CHARS, length: int | None = None) -> str:
    """``text`` with lone surrogates escaped, cut to ``limit`` characters followed by a marker
    naming its length (``length`` if given: that of the value ``text`` stands for)."""
    n = len(text) if length is None else length
    if len(text) > limit:
        text = f"{text[:limit]}…[{n} characters, cut]"
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def safe_echo(value: Any, depth: int = 0) -> Any:
    """``value`` as JSON that always encodes (see the module docstring)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, int):
        digits = str(value)
        return value if len(digits) <= ECHO_CHARS else safe_text(digits)
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return safe_text(value)
    if isinstance(value, bytes | bytearray):
        return safe_text(bytes(value).decode("utf-8", "backslashreplace"))
    if isinstance(value, BaseException):
        return safe_text(str(value), MESSAGE_CHARS)
    if depth >= ECHO_DEPTH and isinstance(value, Mapping | list | tuple | set | frozenset):
        return f"…[{len(value)} items nested deeper, cut]"
    if isinstance(value, Mapping):
        out = {safe_text(str(k)): safe_echo(v, depth + 1)
               for k, v in list(value.items())[:ECHO_ITEMS]}
        if len(value) > ECHO_ITEMS:
            out["…"] = f"{len(value) - ECHO_ITEMS} more keys, cut"
        return out
    if isinstance(value, list | tuple | set | frozenset):
        items = list(value)
        out_list = [safe_echo(v, depth + 1) for v in items[:ECHO_ITEMS]]
        if len(items) > ECHO_ITEMS:
            out_list.append(f"…[{len(items) - ECHO_ITEMS} more items, cut]")
        return out_list
    return safe_text(str(value))


def _long_strings(value: Any, depth: int = 0) -> Iterator[str]:
    """Strings (values and keys) in ``value`` longer than :data:`ECHO_CHARS`."""
    if isinstance(value, str):
        if len(value) > ECHO_CHARS:
            yield value
    elif depth < ECHO_DEPTH and isinstance(value, Mapping):
        for k, v in value.items():
            yield from _long_strings(k, depth + 1)
            yield from _long_strings(v, depth + 1)
    elif depth < ECHO_DEPTH and isinstance(value, list | tuple):
        for v in value:
            yield from _long_strings(v, depth + 1)


def safe_message(message: str, echoed: Iterable[Any] = ()) -> str:
    """``message`` with every long string of ``echoed`` that it quotes (as is or as its
    ``repr``) cut as :func:`safe_text` cuts it, then the whole bounded by :data:`MESSAGE_CHARS`."""
    for s in sorted({s for v in echoed for s in _long_strings(v)}, key=len, reverse=True):
        for form in (repr(s)[1:-1], s):
            if form in message:
                message = message.replace(form, safe_text(form, length=len(s)))
    return safe_text(message, MESSAGE_CHARS)


def _detail(request: Request, detail: Any) -> Any:
    if isinstance(detail, str):
        echoed = [*request.path_params.values(), *request.query_params.values()]
        return safe_message(detail, echoed)
    return safe_echo(detail)


def _validation_error(error: Mapping[str, Any]) -> dict[str, Any]:
    """One of pydantic's error dicts, safe: its message and its context's exceptions (the
    ``ValueError`` of a validator) with the long strings of its input cut inside them."""
    echoed = [error.get("input")]
    out: dict[str, Any] = {}
    for key, value in error.items():
        if key == "msg":
            out[key] = safe_message(str(value), echoed)
        elif key == "ctx" and isinstance(value, Mapping):
            out[key] = {safe_text(str(k)): safe_message(str(v), echoed)
                        if isinstance(v, BaseException) else safe_echo(v)
                        for k, v in value.items()}
        else:
            out[key] = safe_echo(value)
    return out


def _cannot_store(detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
                        headers={"Retry-After": str(RETRY_AFTER_S)})


def _storage_refused(request: Request, exc: BaseException) -> JSONResponse:
    """The 503 of a request the storage refused, logged in one line."""
    said = str(getattr(exc, "orig", None) or exc).strip()
    said = said.splitlines()[0] if said else repr(exc)
    log.warning("%s %s: the storage refused it (%s: %s)", request.method, request.url.path,
                type(exc).__name__, said)
    return _cannot_store(f"{CANNOT_STORE}; try again in a few seconds (answering a query again "
                         "is safe: an answer is stored once)")


def install_error_handlers(app: FastAPI) -> None:
    """JSON error bodies ``{"detail": ...}`` that always encode, for every error of ``app``."""

    @app.exception_handler(CannotStore)
    async def _waits_for_storage(request: Request, exc: CannotStore) -> JSONResponse:
        return _cannot_store(str(exc))

    @app.exception_handler(DBAPIError)
    @app.exception_handler(OSError)
    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        if not is_storage_error(exc):
            raise exc  # a bug: the 500 below, with its traceback in the log
        return _storage_refused(request, exc)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        # outside every middleware (ServerErrorMiddleware): the security headers are added here
        if is_storage_error(exc):
            response = _storage_refused(request, exc)
        else:
            response = JSONResponse({"detail": INTERNAL_ERROR},
                                    status_code=status.HTTP_500_INTERNAL_SERVER_ERROR)
        for name, value in STATIC_HEADERS:
            response.headers.setdefault(name, value)
        response.headers.setdefault("content-security-policy", policy())
        return response

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse({"detail": _detail(request, str(exc))},
                            status_code=status.HTTP_404_NOT_FOUND)

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse({"detail": _detail(request, str(exc))},
                            status_code=status.HTTP_409_CONFLICT)

    @app.exception_handler(Invalid)
    async def _invalid_answer(request: Request, exc: Invalid) -> JSONResponse:
        return JSONResponse({"detail": _detail(request, str(exc))},
                            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code in (204, 304):  # no body allowed (as FastAPI's own handler)
            return Response(status_code=exc.status_code, headers=exc.headers)
        return JSONResponse({"detail": _detail(request, exc.detail)},
                            status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = [_validation_error(error) for error in exc.errors()]
        return JSONResponse({"detail": detail},
                            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)

"""`BodyGuard`: what a POST, PUT, PATCH or DELETE must pass before the app reads its body.

In this order:

1. the bearer token (`deps.check_token`: 401, 403 or 503), before a byte of the body is read, so
   that a client without the token cannot make the API buffer and parse anything;
2. the size: 413 at once if `Content-Length` declares more than `Settings.max_body_bytes`, and as
   soon as the bytes received exceed it (a chunked body declares no length);
3. strict JSON, for a body FastAPI parses as JSON: 422 for `NaN`, `Infinity`, `-Infinity`, a
   number that overflows to infinity (`1e999`), or nesting deeper than
   `bounded_json.MAX_JSON_DEPTH` (the controller's own rules).
   Python's `json` accepts the first four, and FastAPI's 422 would then echo the value, which
   its JSON response cannot encode (a 500); a `[[[[…` bomb makes it raise RecursionError.
   A task body is the exception: a task checker, a process of its own, applies these rules
   with the schema (`routes.tasks`), so that 8 MiB of JSON never costs the event loop a parse.

A plain ASGI middleware, not Starlette's `BaseHTTPMiddleware` (which reads the body first). The
body, at most `max_body_bytes`, is then replayed to the app, which parses it again.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import HTTPException, status
from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from pds.protocol.bounded_json import BoundedJSONError, loads_bounded
from pds.server.api.deps import bearer_token, check_token
from pds.server.api.settings import Settings

GUARDED_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


class BodyGuard:
    """Token, size and strict-JSON checks of every mutating request, before the app runs.

    Args:
        checked_elsewhere: Whether the body of a request (method, path) is parsed by a task
            checker, which applies the strict-JSON rules itself.
    """

    def __init__(
        self,
        app: ASGIApp,
        settings: Settings,
        checked_elsewhere: Callable[[str, str], bool] = lambda _method, _path: False,
    ) -> None:
        self._app = app
        self._settings = settings
        self._checked_elsewhere = checked_elsewhere

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in GUARDED_METHODS:
            await self._app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        try:
            check_token(self._settings, bearer_token(headers.get("authorization")))
            body = await _read_body(
                receive, headers.get("content-length", ""), self._settings.max_body_bytes
            )
            if body is None:
                return  # the client left before sending all of it: nobody to answer
            if _parsed_as_json(headers.get("content-type", "")) and not self._checked_elsewhere(
                scope["method"], scope["path"]
            ):
                _check_strict_json(body, self._settings.max_body_bytes)
        except HTTPException as err:
            # Closing the connection stops the server reading (and dropping) an unread rest of
            # the body, which a keep-alive connection would otherwise make it do.
            response_headers = {**(err.headers or {}), "Connection": "close"}
            response = JSONResponse({"detail": err.detail}, err.status_code, response_headers)
            await response(scope, receive, send)
            return
        await self._app(scope, _replay(body, receive), send)


async def _read_body(receive: Receive, content_length: str, limit: int) -> bytes | None:
    """The whole body, or None if the client disconnected first; 413 if it is longer than
    `limit` bytes, before reading any if `content_length` says so."""
    # A malformed Content-Length never gets here (the server refuses it), and bytes are counted.
    if content_length.isdecimal() and int(content_length) > limit:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"body: Content-Length {content_length} is more than the {limit} bytes accepted",
        )
    chunks: list[bytes] = []
    received = 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunk: bytes = message.get("body", b"")
        received += len(chunk)
        if received > limit:
            raise HTTPException(
                status.HTTP_413_CONTENT_TOO_LARGE,
                f"body: more than the {limit} bytes accepted",
            )
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """The app's `receive`: the whole body in one message, then the client's next (its
    disconnect)."""
    pending = True

    async def replayed() -> Message:
        nonlocal pending
        if pending:
            pending = False
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replayed


def _parsed_as_json(content_type: str) -> bool:
    """Whether FastAPI parses a body of this type as JSON: `application/json` or
    `application/*+json`."""
    media_type = content_type.partition(";")[0].strip().lower()
    return media_type == "application/json" or (
        media_type.startswith("application/") and media_type.endswith("+json")
    )


def _check_strict_json(body: bytes, limit: int) -> None:
    """422 if `body` has a non-finite number or nests too deep (`protocol.bounded_json`, the
    controller's own rules); invalid JSON is left to FastAPI, whose 422 (`json_invalid`) gives
    the position of the error."""
    try:
        loads_bounded(body, limit)
    except BoundedJSONError as err:
        if err.reason != "not_json":
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"body: {err}") from err

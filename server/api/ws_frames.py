"""Frames a client sends over the API's WebSockets, read within bounds: every frame is a JSON
object in a text frame, or the socket closes with an error message and a close code.

Starlette's `receive_text` raises `KeyError` on a binary frame, and `json.loads` raises
`RecursionError` on 4 KB of `[`: either dropped the socket without a close frame, with a
traceback in the log. Here a frame is parsed with the controller's own rules
(`protocol.bounded_json`), and a bad one is a `BadFrameError` whose close code says what was
wrong (RFC 6455, section 7.4.1):

- 1003 (unsupported data): a binary frame;
- 1009 (message too big): more than the socket's limit;
- 1007 (invalid payload): not JSON, nested too deep, a non-finite number, or JSON that is not
  an object.

A route decides what a well-formed object that it does not accept means (the browser master
answers an error and goes on; the state stream takes no messages at all).
"""

from __future__ import annotations

import contextlib
import json
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect
from starlette.types import Message

from pds.protocol.bounded_json import BoundedJSONError, loads_bounded

UNSUPPORTED_DATA = 1003
INVALID_PAYLOAD = 1007
POLICY_VIOLATION = 1008
MESSAGE_TOO_BIG = 1009
WEBSOCKET_MAX_FRAME_BYTES = 64 * 1024
"""The largest frame `pds api`'s server reads at all (uvicorn's `ws_max_size`): a larger one
closes the socket (1009) before it is buffered. The routes' own limits are lower (4 KiB), and
refused with an error message first."""
MAX_FRAME_DEPTH = 8
"""Deepest nesting of a frame's JSON (the browser master's messages nest 2)."""
MAX_REASON_BYTES = 123
"""A close frame's reason is at most 123 bytes of UTF-8 (125 minus the code)."""


class BadFrameError(Exception):
    """A frame refused; `code` is the close code, `str(err)` says why."""

    def __init__(self, code: int, detail: str) -> None:
        super().__init__(detail)
        self.code = code


def parse_frame(message: Message, max_bytes: int) -> dict[str, Any]:
    """The JSON object in one ASGI `websocket.receive` message; BadFrameError otherwise."""
    text = message.get("text")
    if text is None:
        raise BadFrameError(
            UNSUPPORTED_DATA, "binary frames are not accepted: send JSON text frames"
        )
    too_big = BadFrameError(
        MESSAGE_TOO_BIG, f"a frame of more than {max_bytes} bytes; at most {max_bytes}"
    )
    if len(text) > max_bytes:  # a character is at least a byte: known before encoding
        raise too_big
    payload = text.encode("utf-8", errors="surrogatepass")
    if len(payload) > max_bytes:
        raise too_big
    try:
        value = loads_bounded(payload, max_bytes, max_depth=MAX_FRAME_DEPTH, root="message")
    except BoundedJSONError as err:
        raise BadFrameError(INVALID_PAYLOAD, f"not a valid JSON message: {err}") from None
    if not isinstance(value, dict):
        raise BadFrameError(INVALID_PAYLOAD, "expected a JSON object")
    return value


async def receive_object(websocket: WebSocket, max_bytes: int) -> dict[str, Any]:
    """The next frame's JSON object; WebSocketDisconnect when the client has gone,
    BadFrameError for a bad frame."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000), message.get("reason"))
    return parse_frame(message, max_bytes)


async def close_with_error(websocket: WebSocket, code: int, detail: str) -> None:
    """Say why, then close with `code`; nothing if the client has gone already."""
    reason = detail.encode()[:MAX_REASON_BYTES].decode(errors="ignore")
    with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):
        # RuntimeError: Starlette's and uvicorn's word for a socket the client closed first.
        await websocket.send_json({"type": "error", "detail": detail})
        await websocket.close(code=code, reason=reason)


async def send_json(websocket: WebSocket, message: dict[str, Any]) -> bool:
    """Send a message as JSON text (as Starlette's `send_json` writes it); False if the client
    has gone."""
    return await send_text(
        websocket, json.dumps(message, separators=(",", ":"), ensure_ascii=False)
    )


async def send_text(websocket: WebSocket, text: str) -> bool:
    """Send a message; False if the client has gone (closed it, or the connection broke)."""
    try:
        await websocket.send_text(text)
    except (WebSocketDisconnect, OSError):
        return False
    except RuntimeError:
        # uvicorn answers a client's close frame itself, and refuses a send after it with a
        # RuntimeError ("Unexpected ASGI message 'websocket.send'") until the app has read
        # the close: a tab that left, not a fault.
        return False
    return True

"""`python -m pds.server.runtime.task_checks`: a task checker, one of the API's worker processes
(`pds.server.api.task_checks.TaskCheckPool`). The API's own process never loads the control
core (docs/architecture.md) and never spends its event loop on a task body; a checker does
both.

A request is a task body exactly as the client sent it, or a stored task. For a body it does
what the API would: the strict-JSON rules (`protocol.bounded_json`, the controller's own; a
number that overflows to infinity is found by the schema, whose numbers are all finite, and
then named by those rules), then the schema (`TaskSubmission`: the bounds of protocol/ds*.py and
protocol/task.py refuse a 1000 × 1000 matrix before any linear algebra), then the model-sanity
warnings
(`pds.server.control.ds_sanity`, which builds the task's DS with the control core's
evaluators). Errors come back as the API's 422 `detail`, shaped as FastAPI's own.

Framing, on stdin and stdout: each message is a 4-byte big-endian length and that many bytes.
A request's first byte is its kind:

- `C` + the body's bytes → `{"ok": true, "name": …, "spec": <the task>, "warnings": [...]}`
  or `{"ok": false, "detail": <422 detail>}`;
- `W` + a stored task as JSON → `{"ok": true, "warnings": [...]}` or `{"ok": false, "detail":
  "..."}`.

The checker first sends `{"ready": true}`, once its imports are done, so that the API's time
limit counts checking only. It ends at the end of stdin.
"""

from __future__ import annotations

import json
import signal
import struct
import sys
from collections.abc import Mapping
from typing import Any, BinaryIO

from pydantic import ValidationError

from pds.protocol.bounded_json import BoundedJSONError, loads_bounded
from pds.protocol.errors import format_validation_error
from pds.protocol.task import TaskSpec, TaskSubmission
from pds.server.control.ds_sanity import sanity_warnings

LENGTH = struct.Struct(">I")
CHECK_BODY = b"C"
STORED_WARNINGS = b"W"
MAX_ERRORS_SHOWN = 20
"""Validation errors listed in a 422; the rest are counted in one last entry."""
MAX_ECHO_BYTES = 512
"""Largest offending value a 422 quotes back as its `input`; a larger one is described."""
MAX_ECHO_ITEMS = 64
"""A list or object with more items is described without being serialised."""


def check_body(body: bytes, max_bytes: int) -> dict[str, Any]:
    """What the API answers for a task body: the task with its warnings, or the 422 detail."""
    try:
        # Every number of a task is finite by its schema: a number that overflowed (1e999) is
        # left to it, and then named by the strict rules below.
        document = loads_bounded(body, max_bytes, root="body", find_overflow=False)
    except BoundedJSONError as err:
        return {"ok": False, "detail": _strict_json_detail(err, body)}
    try:
        # from_attributes: as FastAPI validates a body, so errors have its types.
        submission = TaskSubmission.model_validate(document, from_attributes=True)
    except ValidationError as err:
        if any(_overflowed(error) for error in err.errors()):
            try:
                loads_bounded(body, max_bytes, root="body")
            except BoundedJSONError as strict:
                return {"ok": False, "detail": _strict_json_detail(strict, body)}
        return {"ok": False, "detail": request_errors(err, ("body",))}
    return {
        "ok": True,
        "name": submission.name,
        "spec": submission.spec.model_dump(mode="json"),
        "warnings": sanity_warnings(submission.spec),
    }


def _overflowed(error: Mapping[str, Any]) -> bool:
    """Whether a validation error is about a number that overflowed to infinity: a float field
    refused it, or another field's (small) value holds one."""
    if error["type"] == "finite_number":
        return True
    value = error.get("input")
    if isinstance(value, list | dict) and len(value) > MAX_ECHO_ITEMS:
        return False  # refused for its size, whatever it holds
    try:
        json.dumps(value, allow_nan=False)
    except ValueError:  # a non-finite number (or, defensively, what JSON cannot hold)
        return True
    except TypeError:
        return False
    return False


def _strict_json_detail(err: BoundedJSONError, body: bytes) -> str | list[dict[str, Any]]:
    """The 422 detail of a body the strict-JSON rules refuse, as `BodyGuard` gives it (and,
    for a body that is not JSON, as FastAPI does)."""
    return [_json_invalid(body)] if err.reason == "not_json" else f"body: {err}"


def stored_warnings(stored: bytes) -> dict[str, Any]:
    """The model-sanity warnings of a task the API stored (valid when it was stored)."""
    try:
        task = TaskSpec.model_validate_json(stored)
    except ValidationError as err:
        return {"ok": False, "detail": format_validation_error(err)}
    return {"ok": True, "warnings": sanity_warnings(task)}


def request_errors(err: ValidationError, prefix: tuple[str | int, ...]) -> list[dict[str, Any]]:
    """pydantic's errors as FastAPI's 422 lists them, `loc` under `prefix`; an offending value
    too large to quote is described instead (a 1000 × 1000 matrix is not echoed back), and
    errors past `MAX_ERRORS_SHOWN` are counted."""
    errors = err.errors(include_url=False)
    shown: list[dict[str, Any]] = []
    for error in errors[:MAX_ERRORS_SHOWN]:
        entry: dict[str, Any] = {
            "type": error["type"],
            "loc": [*prefix, *error["loc"]],
            "msg": error["msg"],
            "input": _echo(error.get("input")),
        }
        if "ctx" in error:
            entry["ctx"] = {key: _plain(value) for key, value in error["ctx"].items()}
        shown.append(entry)
    if len(errors) > MAX_ERRORS_SHOWN:
        more = len(errors) - MAX_ERRORS_SHOWN
        shown.append(
            {
                "type": "too_many_errors",
                "loc": list(prefix),
                "msg": f"{more} more errors not shown (the first {MAX_ERRORS_SHOWN} are)",
                "input": None,
            }
        )
    return shown


def _echo(value: Any) -> Any:
    """The offending value as a 422 quotes it, or a description of it if it is large."""
    if isinstance(value, list | dict) and len(value) > MAX_ECHO_ITEMS:
        return _summary(value)
    try:
        text = json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):  # not JSON, or not finite: described, never sent
        return _summary(value)
    return value if len(text) <= MAX_ECHO_BYTES else _summary(value)


def _summary(value: Any) -> str:
    if isinstance(value, list):
        return f"<a list of {len(value)} items, not quoted>"
    if isinstance(value, dict):
        return f"<an object of {len(value)} keys, not quoted>"
    return f"<a {type(value).__name__} too large to quote>"


def _plain(value: Any) -> Any:
    """A JSON-ready ctx value (a validator's ValueError becomes its message)."""
    return value if isinstance(value, str | int | float | bool | None) else str(value)


def _json_invalid(body: bytes) -> dict[str, Any]:
    """FastAPI's error for a body that is not JSON, with Python's position and reason."""
    position, reason = 0, "not JSON"
    try:
        json.loads(body)
    except json.JSONDecodeError as err:
        position, reason = err.pos, err.msg
    except (ValueError, RecursionError) as err:  # UnicodeDecodeError, too many int digits
        reason = (str(err).splitlines() or [type(err).__name__])[0]
    return {
        "type": "json_invalid",
        "loc": ["body", position],
        "msg": "JSON decode error",
        "input": {},
        "ctx": {"error": reason},
    }


def answer(request: bytes, max_bytes: int) -> dict[str, Any]:
    """The answer to one request (kind byte and payload); a kind it does not know, or a check
    that raised, is an error answer, never a dead checker."""
    kind, payload = request[:1], request[1:]
    try:
        if kind == CHECK_BODY:
            return check_body(payload, max_bytes)
        if kind == STORED_WARNINGS:
            return stored_warnings(payload)
        return {"ok": False, "detail": f"unknown request kind {kind!r} (expected C or W)"}
    except Exception as err:  # a bug in a check must cost one answer, not the checker
        return {"ok": False, "detail": f"the check failed: {type(err).__name__}: {err}"}


def read_message(stream: BinaryIO) -> bytes | None:
    """The next framed message, None at the end of the stream."""
    header = stream.read(LENGTH.size)
    if len(header) < LENGTH.size:
        return None
    (length,) = LENGTH.unpack(header)
    message = stream.read(length)
    return message if len(message) == length else None


def write_message(stream: BinaryIO, message: bytes) -> None:
    stream.write(LENGTH.pack(len(message)) + message)
    stream.flush()


def serve(requests: BinaryIO, answers: BinaryIO, max_bytes: int) -> None:
    write_message(answers, b'{"ready": true}')
    while (request := read_message(requests)) is not None:
        write_message(answers, json.dumps(answer(request, max_bytes)).encode())


if __name__ == "__main__":
    # Ctrl-C in the terminal reaches every process of its group, this worker too; the API
    # that owns it stops it by closing its stdin, so the interrupt is not for it (it printed
    # a KeyboardInterrupt traceback on every Ctrl-C of `make up`).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    serve(sys.stdin.buffer, sys.stdout.buffer, int(sys.argv[1]) if len(sys.argv) > 1 else 1 << 23)

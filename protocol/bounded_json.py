"""JSON from the network, parsed only within bounds: size, nesting depth, and finite numbers.

Python's `json.loads` accepts what JSON does not (NaN, Infinity, numbers that overflow to inf)
and recurses once per nesting level, so 2 KB of `[` raises a RecursionError from inside the
parser. Here the size is checked first, then the nesting depth by a linear scan that builds
nothing, and only then is the document parsed; a non-finite number is refused with where it
is. The controller parses every request this way, and the REST API every JSON body.

Fast and exact: the document is parsed by pydantic's Rust parser, which refuses NaN and
±Infinity, and written back by its serialiser to see whether a number overflowed to infinity
(together 90 ms for 6 MB of numbers, against 800 ms for Python's parser with a hook on every
number). Only when the fast parser refuses a document, or finds an infinity, does Python's
run, to give the same answer and error as it always did, with where the number is.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from pydantic_core import from_json, to_json

__all__ = ["MAX_JSON_DEPTH", "BoundedJSONError", "loads_bounded", "nesting_depth"]

MAX_JSON_DEPTH = 32
"""Deepest nesting of arrays and objects accepted; a REST body with an LPV-DS task nests 7."""

# A string (escapes included, possibly unterminated) or a bracket: strings are skipped so that
# brackets inside them do not count.
_STRING_OR_BRACKET = re.compile(rb'"(?:[^"\\]|\\.)*"?|[\[\]{}]', re.DOTALL)
_OPENING = frozenset(b"[{")
_NOT_STRUCTURE = bytes(byte for byte in range(256) if byte not in b'[]{}"')
"""Every byte but brackets and quotes: what the depth scan deletes first."""
_INFINITY = b"Infinity"


class BoundedJSONError(ValueError):
    """A document refused before or while parsing; `str(err)` says why.

    Attributes:
        reason: A short label for counters: "oversized", "too_deep", "non_finite" or
            "not_json".
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def nesting_depth(payload: bytes, limit: int) -> int:
    """The deepest nesting in `payload`, counted up to `limit + 1` (then the scan stops)."""
    # Escaped backslashes, then escaped quotes, then everything but brackets and quotes go
    # first (C speed): what is left is short for a document of numbers, and strings in it are
    # plain quote pairs.
    if b"\\" in payload:
        payload = payload.replace(b"\\\\", b"").replace(b'\\"', b"")
    structure = payload.translate(None, _NOT_STRUCTURE)
    depth = deepest = 0
    for match in _STRING_OR_BRACKET.finditer(structure):
        first = match.group()[0]
        if first in _OPENING:
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    break
        elif first != ord('"'):
            depth -= 1
    return deepest


class _NonFinite:
    """What the parser gives for a number that is not finite, so that it can be located."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


def _float(text: str) -> float | _NonFinite:
    value = float(text)
    return value if math.isfinite(value) else _NonFinite(text)


def _first_non_finite(document: Any) -> tuple[str, list[str | int]] | None:
    """The first non-finite number in `document` and the keys leading to it (iteratively: the
    depth is already bounded, but a walk needs no recursion)."""
    stack: list[tuple[Any, list[str | int]]] = [(document, [])]
    while stack:
        value, path = stack.pop()
        if isinstance(value, _NonFinite):
            return value.text, path
        if isinstance(value, dict):
            stack.extend((item, [*path, key]) for key, item in reversed(value.items()))
        elif isinstance(value, list):
            stack.extend((item, [*path, i]) for i, item in reversed(list(enumerate(value))))
    return None


def loads_bounded(
    payload: bytes,
    max_bytes: int,
    max_depth: int = MAX_JSON_DEPTH,
    root: str = "body",
    find_overflow: bool = True,
) -> Any:
    """The JSON value in `payload`; BoundedJSONError if it is larger than `max_bytes`, nests
    deeper than `max_depth`, has a non-finite number (located from `root`, e.g.
    "body.limits.max_force_N"), or is not JSON (UTF-8).

    `find_overflow=False` leaves a number that overflowed (1e999) in the value as ±inf, for a
    caller whose schema refuses every non-finite number anyway (NaN and ±Infinity are refused
    all the same); it saves a third of the time on a document of numbers."""
    if len(payload) > max_bytes:
        raise BoundedJSONError(
            "oversized", f"{len(payload)} bytes, more than the {max_bytes} accepted"
        )
    if nesting_depth(payload, max_depth) > max_depth:
        raise BoundedJSONError(
            "too_deep",
            f"arrays and objects nested deeper than {max_depth} levels; at most {max_depth} "
            "are accepted",
        )
    try:
        document = from_json(payload, allow_inf_nan=False)
    except ValueError:
        pass  # Python's parser says what is wrong, and where, as it always did
    else:
        # NaN and ±Infinity were refused; a number that overflowed is inf now, which the
        # serialiser writes as Infinity (a string "Infinity" is a false alarm: the slow path).
        if not find_overflow or _INFINITY not in to_json(document, inf_nan_mode="constants"):
            return document
    try:
        document = json.loads(payload, parse_constant=_NonFinite, parse_float=_float)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        # ValueError covers JSONDecodeError and Python's limit on the digits of an integer.
        raise BoundedJSONError("not_json", f"not JSON ({err})") from err
    found = _first_non_finite(document)
    if found is not None:
        text, path = found
        where = root + "".join(f"[{key}]" if isinstance(key, int) else f".{key}" for key in path)
        raise BoundedJSONError(
            "non_finite", f"non-finite number {text} at {where}; JSON numbers must be finite"
        )
    return document

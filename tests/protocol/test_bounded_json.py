"""`loads_bounded`'s fast path (pydantic's Rust parser, and a depth scan of the brackets and
quotes alone) gives the answer of Python's parser with the strict rules: on any JSON text the
same value, or the same refusal with the same reason; on text that is not JSON, a refusal."""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from pds.protocol.bounded_json import BoundedJSONError, loads_bounded, nesting_depth

MAX_BYTES = 1 << 16
DEPTH = 6
_REFERENCE_SCAN = re.compile(rb'"(?:[^"\\]|\\.)*"?|[\[\]{}]', re.DOTALL)


class _NonFinite:
    def __init__(self, text: str) -> None:
        self.text = text


def _reference_depth(payload: bytes, limit: int) -> int:
    """The depth scan as it was: one regex over the whole text."""
    depth = deepest = 0
    for match in _REFERENCE_SCAN.finditer(payload):
        first = match.group()[0]
        if first in b"[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > limit:
                break
        elif first != ord('"'):
            depth -= 1
    return deepest


def _has_non_finite(value: Any) -> bool:
    if isinstance(value, _NonFinite):
        return True
    if isinstance(value, float):
        return not np.isfinite(value)
    if isinstance(value, dict):
        return any(_has_non_finite(item) for item in value.values())
    if isinstance(value, list):
        return any(_has_non_finite(item) for item in value)
    return False


def _reference(payload: bytes) -> tuple[str, Any]:
    """("ok", value) or ("refused", reason), by Python's parser alone."""
    if _reference_depth(payload, DEPTH) > DEPTH:
        return "refused", "too_deep"
    try:
        value = json.loads(
            payload,
            parse_constant=_NonFinite,
            parse_float=lambda text: float(text) if np.isfinite(float(text)) else _NonFinite(text),
        )
    except (ValueError, RecursionError):
        return "refused", "not_json"
    return ("refused", "non_finite") if _has_non_finite(value) else ("ok", value)


def _fast(payload: bytes) -> tuple[str, Any]:
    try:
        return "ok", loads_bounded(payload, MAX_BYTES, max_depth=DEPTH)
    except BoundedJSONError as err:
        return "refused", err.reason


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=8),
)
_documents = st.recursive(
    _scalars,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=4)
    ),
    max_leaves=20,
)
_mutations = st.sampled_from(
    [
        "NaN",
        "Infinity",
        "-Infinity",
        "1e999",
        "-1E400",
        "1e308",
        "12345678901234567890",
        '"\\ud800"',
        '"\\\\"',
        '"\\"',
        "[",
        "]",
        "{",
        "}",
        ",",
        "\ufeff",
        " ",
        '"["',
    ]
)


@seed(20261223)
@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(_documents, st.lists(st.tuples(st.integers(min_value=0), _mutations), max_size=3))
def test_the_fast_parser_answers_as_pythons_with_the_strict_rules(
    document: Any, mutations: list[tuple[int, str]]
) -> None:
    text = json.dumps(document)
    for position, piece in mutations:
        at = position % (len(text) + 1)
        text = text[:at] + piece + text[at:]
    payload = text.encode("utf-8", errors="surrogatepass")
    fast, reference = _fast(payload), _reference(payload)
    if not _parses(payload):
        # Refused either way; outside a string a backslash is not an escape, so which of the
        # depth and the parser speaks first may differ.
        assert fast[0] == reference[0] == "refused"
        return
    assert nesting_depth(payload, DEPTH) == _reference_depth(payload, DEPTH)
    assert fast == reference


def _parses(payload: bytes) -> bool:
    try:
        json.loads(payload)
    except (ValueError, RecursionError):
        return False
    return True

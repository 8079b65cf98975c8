"""One-line error messages for spec files (perturbation, task, ... documents).

Every spec loader raises `SpecError`, whose message is a single line of the form

    <file>: <field path>: <what was wrong>, got <value>

e.g. ``push.yaml: profiles.0.force: expected 3 finite numbers [N], got 2``. The field path is
pydantic's error location with list indices as numbers and with the tags of discriminated
unions removed (pydantic inserts the selected member's tag, e.g. ``profiles.0.step.end_s``; the
user never wrote ``step`` as a key, so it is dropped when the raw document is available).

Custom validators should raise `pydantic_core.PydanticCustomError` (no "Value error, " prefix)
with a message that names what is accepted and what was given; `format_validation_error` keeps
such messages and rewrites pydantic's built-in ones into the same shape.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import ValidationError
from pydantic_core import ErrorDetails

__all__ = ["SpecError", "describe_value", "format_validation_error", "spec_error_from_validation"]

_MISSING = object()
"""Sentinel: the walk through the raw document left the document."""

_TOP_LEVEL = "(top level)"
"""Location printed for errors about the whole document."""

_NAMED_MESSAGE = re.compile(r"([A-Za-z_][\w.]*): ")
"""A validator message that starts by naming its field, e.g. ``"initial_J: must ..."``."""

_MAX_REPR = 60
"""Longest repr of an offending value quoted in a message [characters]."""


class SpecError(ValueError):
    """A spec document that cannot be used; `str(err)` is one line.

    Attributes:
        detail: The message without the source, e.g. ``"profiles.0.force: expected ..."``.
        source: Where the document came from (a file path), or None.
    """

    def __init__(self, detail: str, source: str | os.PathLike[str] | None = None) -> None:
        self.detail = detail
        self.source = None if source is None else os.fspath(source)
        super().__init__(detail if self.source is None else f"{self.source}: {detail}")


def spec_error_from_validation(
    err: ValidationError, data: object = None, source: str | os.PathLike[str] | None = None
) -> SpecError:
    """A `SpecError` carrying `format_validation_error(err, data)`; raise it `from err`."""
    return SpecError(format_validation_error(err, data), source)


def format_validation_error(err: ValidationError, data: object = None) -> str:
    """One line naming the first invalid field and what is accepted there.

    Args:
        err: The pydantic error.
        data: The raw document that was validated (as parsed from YAML/JSON). With it, tags that
            pydantic inserts into locations for discriminated unions are removed from the path;
            without it the path is pydantic's location verbatim.

    Returns:
        ``"<path>: <message>"``, plus ``" (and N more errors)"`` when there were several.
    """
    errors = err.errors(include_url=False)
    if not errors:  # pragma: no cover - pydantic never raises an empty error
        return str(err).replace("\n", " ")
    line = _format_one(errors[0], data)
    more = len(errors) - 1
    if more:
        line += f" (and {more} more error{'s' if more > 1 else ''})"
    return line


def _format_one(error: ErrorDetails, data: object) -> str:
    """``"<path>: <message>"`` for one pydantic error."""
    path = _visible_path(error["loc"], data)
    kind = error["type"]
    ctx: dict[str, Any] = dict(error.get("ctx") or {})
    value = error.get("input", _MISSING)
    message = error["msg"]

    if "discriminator" in ctx:
        # A discriminated union whose tag is missing or unknown: point at the tag field.
        key = str(ctx["discriminator"]).strip("'\"")
        if kind == "union_tag_invalid":
            message = f"expected one of {ctx.get('expected_tags', '?')}"
        elif kind == "union_tag_not_found":
            message = "a value is required here to tell what kind of entry this is"
        if not isinstance(value, Mapping):
            return f"{path}: expected a mapping with a {key!r} field, got {describe_value(value)}"
        path = f"{path}.{key}" if path != _TOP_LEVEL else key
        if key not in value:
            return f"{path}: required field is missing; {message}"
        return f"{path}: {message}, got {describe_value(value[key])}"
    if kind == "missing":
        return f"{path}: required field is missing"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"{path}: expected a mapping of field names to values, got {describe_value(value)}"
    if kind == "extra_forbidden":
        name = str(error["loc"][-1]) if error["loc"] else ""
        guess = did_you_mean(name)
        hint = f"did you mean {guess!r}? " if guess else "check the spelling; "
        return f"{path}: unknown field ({hint}extra fields are not accepted)"
    if kind in ("value_error", "assertion_error") and "error" in ctx:
        message = " ".join(str(ctx["error"]).split())
        named = _NAMED_MESSAGE.match(message)
        if named:
            # The validator already named its field ("gain: must be > 0"): don't repeat it.
            path, message = _join_named(path, named.group(1)), message[named.end() :]
    message = _lower_first(message.replace("\n", " "))
    if "got " not in message and _is_scalar(value):
        message += f", got {describe_value(value)}"
    return f"{path}: {message}"


def syntax_error_detail(exc: Exception) -> str:
    """Where and why a YAML or JSON document does not parse, on one line: "line 2, column 2:
    expected ',' or ']', but got ':'" (1-based, as editors count)."""
    import json

    import yaml

    if isinstance(exc, json.JSONDecodeError):
        return f"line {exc.lineno}, column {exc.colno}: {_lower_first(exc.msg)}"
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        mark = exc.problem_mark
        problem = exc.problem or exc.context or type(exc).__name__
        return f"line {mark.line + 1}, column {mark.column + 1}: {problem}"
    first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return first_line


def did_you_mean(name: str) -> str | None:
    """The field name of pds's protocol models closest to the unknown `name`, if one is close
    (a misspelling: "controler" → "controller"); None otherwise."""
    matches = difflib.get_close_matches(name, sorted(_field_names()), n=1, cutoff=0.75)
    return matches[0] if matches and matches[0] != name else None


def _field_names() -> set[str]:
    """Every field name of the pydantic models of `pds.protocol` loaded so far."""
    from pydantic import BaseModel

    names: set[str] = set()
    pending = list(BaseModel.__subclasses__())
    seen: set[type] = set()
    while pending:
        model = pending.pop()
        if model in seen:
            continue
        seen.add(model)
        pending.extend(model.__subclasses__())
        if model.__module__.startswith("pds.protocol"):
            names.update(model.model_fields)
    return names


def _join_named(path: str, name: str) -> str:
    """The location of a message that names its own field `name` (relative or a refinement).

    ``("(top level)", "ds.attractor")`` → ``ds.attractor``; ``("limits", "limits.1")`` →
    ``limits.1``; ``("profiles.0.gain", "gain")`` → ``profiles.0.gain``; ``("ds", "attractor")``
    → ``ds.attractor``.
    """
    if path == _TOP_LEVEL:
        return name
    head, _, last = path.rpartition(".")
    if name == last or name.startswith(last + "."):
        return f"{head}.{name}" if head else name
    if path.endswith("." + name):
        return path
    return f"{path}.{name}"


def _visible_path(loc: tuple[int | str, ...], data: object) -> str:
    """Dotted path of `loc` with union tags (segments that are no key of `data`) removed.

    A string segment is dropped when, walking the raw document, the current node is a mapping
    that has no such key but has it as a value (pydantic's tag for the selected union member).
    """
    parts: list[str] = []
    node: object = data if data is not None else _MISSING
    for segment in loc:
        if isinstance(node, Mapping):
            if segment in node:
                node = node[segment]
            elif isinstance(segment, str) and segment in _string_values(node):
                continue
            else:
                node = _MISSING
        elif (
            isinstance(node, Sequence)
            and not isinstance(node, str | bytes)
            and isinstance(segment, int)
            and 0 <= segment < len(node)
        ):
            node = node[segment]
        else:
            node = _MISSING
        parts.append(str(segment))
    return ".".join(parts) if parts else _TOP_LEVEL


def _string_values(node: Mapping[Any, Any]) -> set[str]:
    """The string values of a mapping (candidate union tags)."""
    return {v for v in node.values() if isinstance(v, str)}


def _is_scalar(value: object) -> bool:
    """Whether `value` is short enough to quote after "got"."""
    return value is None or isinstance(value, bool | int | float | str)


def describe_value(value: object) -> str:
    """A short rendering of an offending value for "got ...": nan/inf bare, long reprs cut."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    text = repr(value)
    return text if len(text) <= _MAX_REPR else text[: _MAX_REPR - 3] + "..."


def _lower_first(message: str) -> str:
    """pydantic's "Input should ..." as "input should ..." to read after a colon."""
    return message[:1].lower() + message[1:] if message[:2].istitle() else message

"""Zenoh sessions: where the configuration that `pds.protocol.transport.session_config` states
as plain data becomes a `zenoh.Config` and an open session, and the query every client makes
of a controller (the first valid reply).

The controller (`pds controller`), the API's gateway, the visualiser, `RobotLink`, the
benchmarks and the tests all open their sessions here. Base install only: zenoh, no simulator.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import zenoh

from pds.protocol.transport import CREDENTIALS_ENV, ZenohCredentials, session_config

T = TypeVar("T")


class ConnectError(RuntimeError):
    """A client could not join Zenoh; `str(err)` says where and what to check."""


def zenoh_config(entries: Mapping[str, Any]) -> zenoh.Config:
    """A `zenoh.Config` with each of `entries` (configuration path → JSON value) set."""
    config = zenoh.Config()
    for path, value in entries.items():
        config.insert_json5(path, json.dumps(value))
    return config


def open_session(
    listen: list[str],
    connect: list[str],
    credentials: ZenohCredentials | None = None,
    client: bool = False,
) -> zenoh.Session:
    """A Zenoh peer session (see `session_config`); ConnectError if a client cannot join."""
    config = zenoh_config(session_config(listen, connect, credentials, client))
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        who = "without credentials" if credentials is None else f"as {credentials.user!r}"
        raise ConnectError(
            f"cannot join Zenoh at {', '.join(connect) or '(no endpoint)'} {who}: nothing "
            "listens there, or it refused these credentials (a deployment with authentication "
            f"needs --zenoh-credentials FILE or ${CREDENTIALS_ENV}) ({err})"
        ) from err


def query_first(
    session: zenoh.Session,
    key: str,
    parse: Callable[[bytes], T],
    payload: bytes | None = None,
    timeout_s: float = 10.0,
) -> tuple[T | None, list[str]]:
    """The first reply to a query on `key` that `parse` accepts, and the errors seen before it.

    The query goes to every matching queryable and replies are taken as they arrive
    (consolidation off): one valid answer ends the wait, whatever peers that left, or that
    answer nonsense, still owe. `parse` raises ValueError (pydantic's ValidationError is one)
    for a reply it does not accept. (None, errors) when no reply was accepted.
    """
    replies = session.get(
        key,
        payload=payload,
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    errors: list[str] = []
    for reply in replies:
        if reply.ok is None:
            error = reply.err
            errors.append("error reply" if error is None else error.payload.to_string())
            continue
        try:
            return parse(reply.ok.payload.to_bytes()), errors
        except ValueError as err:
            errors.append(f"invalid reply: {str(err).splitlines()[0]}")
    return None, errors

"""Zenoh sessions: where the configuration that `pds.protocol.transport.session_config` states
as plain data becomes a `zenoh.Config` and an open session, and the query every client makes
of a controller (the first valid reply).

The controller (`pds controller`), the API's gateway, the visualiser, `RobotLink`, the
benchmarks and the tests all open their sessions here. Base install only: zenoh, no simulator.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import zenoh

from pds.protocol.transport import (
    CREDENTIALS_ENV,
    ZenohCredentials,
    ZenohMode,
    ZenohTls,
    session_config,
)

T = TypeVar("T")


class ConnectError(RuntimeError):
    """A client could not join Zenoh; `str(err)` says where and what to check."""


def zenoh_config(entries: Mapping[str, Any]) -> zenoh.Config:
    """A `zenoh.Config` with each of `entries` (configuration path → JSON value) set."""
    config = zenoh.Config()
    for path, value in entries.items():
        config.insert_json5(path, json.dumps(value))
    return config


WAIT_REPORT_EVERY_S = 30.0
"""How often a process waiting for its router says it still does [s]."""
RETRY_PAUSE_S = 0.5
"""Pause between two tries of a waiting process [s] (each try lasts up to `ROUTER_TRY_S`)."""


def open_session(
    listen: list[str],
    connect: list[str],
    credentials: ZenohCredentials | None = None,
    client: bool = False,
    mode: ZenohMode = "peer",
    tls: ZenohTls | None = None,
) -> zenoh.Session:
    """A Zenoh session (see `session_config`); ConnectError if a client cannot join.

    A peer opens at once and reaches its endpoints in the background; a client (`client`, or
    `mode="client"`) opens only once an endpoint takes it."""
    config = zenoh_config(session_config(listen, connect, credentials, client, mode, tls))
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        who = "without credentials" if credentials is None else f"as {credentials.user!r}"
        raise ConnectError(
            f"cannot join Zenoh at {', '.join(connect) or '(no endpoint)'} {who}: nothing "
            "listens there, or it refused these credentials (a deployment with authentication "
            f"needs --zenoh-credentials FILE or ${CREDENTIALS_ENV}) ({zenoh_reason(err)})"
        ) from err


_RUST_LOCATION = re.compile(r"\s*(?:at\s+)?/\S+\.rs:\d+(?::\d+)?\.?")


def zenoh_reason(err: BaseException) -> str:
    """Zenoh's error without the Rust source location it carries ("at
    /root/.cargo/git/checkouts/…/orchestrator.rs:388"), which means nothing to a user."""
    return _RUST_LOCATION.sub("", str(err)).strip() or type(err).__name__


def wait_for_session(
    connect: list[str],
    credentials: ZenohCredentials | None,
    mode: ZenohMode,
    stop: threading.Event,
    say: Callable[[str], None],
    tls: ZenohTls | None = None,
) -> zenoh.Session | None:
    """The session of a long-running process that only connects (the API, the visualiser, a
    controller behind a router), once it is open; None if `stop` is set first.

    A peer opens at once (Zenoh keeps trying its endpoints behind it). A client cannot open
    before an endpoint takes it, and a process started before its router must not exit (a
    deployment's parts start in any order): it tries again until one does, saying so on the
    first failure and every `WAIT_REPORT_EVERY_S` after it. Once open, Zenoh itself reconnects
    a client whose router went away (`connect/retry`), and declares again what it had declared.
    """
    if mode == "peer":
        return open_session([], connect, credentials, mode=mode, tls=tls)
    reported_s: float | None = None
    while not stop.is_set():
        try:
            session = open_session([], connect, credentials, mode=mode, tls=tls)
        except ConnectError as err:
            now = time.monotonic()
            if reported_s is None or now - reported_s >= WAIT_REPORT_EVERY_S:
                reported_s = now
                say(f"waiting for the Zenoh router: {str(err).split(' (')[0]}; trying again")
            stop.wait(RETRY_PAUSE_S)
            continue
        if reported_s is not None:
            say(f"joined Zenoh at {', '.join(connect)}")
        return session
    return None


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

"""Zenoh key expressions of the service, in one place.

pds/<robot>/alive               liveliness token of a running controller
pds/<robot>/state               state frame every tick (binary, see state_wire)
pds/<robot>/state/viz           the same frames decimated for visualisers
pds/<robot>/events              events (task switch, limit hit, fault), JSON
pds/<robot>/control/<verb>      queryables: status, hold, resume, task, gains
pds/<robot>/control/session/<identity>   the session verb, asked as that identity (the Zenoh
                                user; the access rules let each user ask only as itself)
pds/<robot>/wrench/<session>    virtual human forces of one perturbation session (binary)
pds/<robot>/teleop/<session>/master   a teleoperation session's master packets (binary)
pds/<robot>/teleop/<session>/slave    the robot's packets back to that master (binary)
pds/@relay/status, …/config     queryables of `pds relay` (a verbatim chunk: never a robot's)
"""

from __future__ import annotations

import re

PREFIX = "pds"
# \Z, not $: `$` also matches before a trailing newline, so "arm1\n" would pass. Anchored at both
# ends, the pattern checks the whole id under `match`, `search` and `fullmatch` alike.
ROBOT_ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}\Z")
SESSION_ID_PATTERN = ROBOT_ID_PATTERN
CONTROL_VERBS = ("status", "hold", "resume", "task", "gains", "session")
IDENTITY_PATTERN = ROBOT_ID_PATTERN
"""An identity (a Zenoh user name, or `REST_IDENTITY`) as a key chunk."""
OPERATOR_IDENTITY = "operator"
"""The identity that may list and revoke every session, and takes the slot kept for it."""
REST_IDENTITY = "rest"
"""The identity of the sessions the API opens for its REST clients."""
ANONYMOUS_IDENTITY = "anonymous"
"""The identity a client without credentials asks as (a trusted bench: unchecked there)."""

ALL_ALIVE = f"{PREFIX}/*/alive"


def check_robot_id(robot: str) -> str:
    """`robot` if it is a valid robot id, else ValueError saying what is accepted."""
    if not ROBOT_ID_PATTERN.fullmatch(robot):
        raise ValueError(f"robot id: expected 1-64 characters from A-Z a-z 0-9 _ -, got {robot!r}")
    return robot


def alive(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/alive"


def state(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/state"


def state_decimated(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/state/viz"


def events(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/events"


def active_task(robot: str) -> str:
    """The queryable answering the task a controller runs now (JSON, `ActiveTask`)."""
    return f"{PREFIX}/{check_robot_id(robot)}/active_task"


def control(robot: str, verb: str, identity: str | None = None) -> str:
    """The key of a control verb; the `session` verb's carries the asking `identity`."""
    if verb not in CONTROL_VERBS:
        raise ValueError(f"control verb: expected one of {', '.join(CONTROL_VERBS)}, got {verb!r}")
    base = f"{PREFIX}/{check_robot_id(robot)}/control/{verb}"
    if verb != "session":
        return base
    if identity is None or not IDENTITY_PATTERN.fullmatch(identity):
        raise ValueError(
            f"the session verb is asked as an identity (1-64 characters from A-Z a-z 0-9 _ -), "
            f"got {identity!r}"
        )
    return f"{base}/{identity}"


def session_control_all(robot: str) -> str:
    """The session verb's queryable: every identity's key."""
    return f"{PREFIX}/{check_robot_id(robot)}/control/session/*"


def identity_of(key: str) -> str | None:
    """The identity in a `pds/<robot>/control/session/<identity>` key, or None."""
    parts = key.split("/")
    if (
        len(parts) == 5
        and parts[0] == PREFIX
        and parts[2:4] == ["control", "session"]
        and IDENTITY_PATTERN.fullmatch(parts[4])
    ):
        return parts[4]
    return None


def _check_session_id(session: str) -> str:
    if not SESSION_ID_PATTERN.fullmatch(session):
        raise ValueError(
            f"session id: expected 1-64 characters from A-Z a-z 0-9 _ -, got {session!r}"
        )
    return session


def wrench(robot: str, session: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/wrench/{_check_session_id(session)}"


def wrench_all(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/wrench/*"


def teleop_master(robot: str, session: str) -> str:
    """Where a teleoperation session's master puts its wave packets."""
    return f"{PREFIX}/{check_robot_id(robot)}/teleop/{_check_session_id(session)}/master"


def teleop_slave(robot: str, session: str) -> str:
    """Where the robot puts its wave packets back to the session's master."""
    return f"{PREFIX}/{check_robot_id(robot)}/teleop/{_check_session_id(session)}/slave"


def teleop_master_all(robot: str) -> str:
    return f"{PREFIX}/{check_robot_id(robot)}/teleop/*/master"


def teleop_session_of(key: str) -> str | None:
    """The session id in a `pds/<robot>/teleop/<session>/master` key, or None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[2] != "teleop" or parts[4] != "master":
        return None
    return parts[3] if SESSION_ID_PATTERN.fullmatch(parts[3]) else None


def robot_of(key: str) -> str | None:
    """The robot id in a `pds/<robot>/...` key, or None (also for an id a controller could not
    have: anyone on the network may publish under made-up keys)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or not ROBOT_ID_PATTERN.fullmatch(parts[1]):
        return None
    return parts[1]


def session_of(key: str) -> str | None:
    """The session id in a `pds/<robot>/wrench/<session>` key, or None (also for an id no
    session could have)."""
    parts = key.split("/")
    if (
        len(parts) == 4
        and parts[0] == PREFIX
        and parts[2] == "wrench"
        and SESSION_ID_PATTERN.fullmatch(parts[3])
    ):
        return parts[3]
    return None


# -- pds relay ------------------------------------------------------------------------------
# The relay's own keys sit under a verbatim chunk: Zenoh matches `@relay` only by itself, never
# by `*` or `**`, so no robot id can collide with it and no `pds/*/...` subscription of a
# fleet client sees it (a robot id has no `@`).
RELAY_PREFIX = f"{PREFIX}/@relay"
RELAY_STATUS = f"{RELAY_PREFIX}/status"
"""Query: the relay's status (JSON `RelayReply` with a `RelayStatus`); empty body or `{}`."""
RELAY_CONFIG = f"{RELAY_PREFIX}/config"
"""Query: change the relay's impairment (JSON `NetworkUpdate`) → `RelayReply`."""

RELAY_DOWNSTREAM_PUTS = (
    f"{PREFIX}/*/state",
    f"{PREFIX}/*/state/viz",
    f"{PREFIX}/*/events",
    f"{PREFIX}/*/teleop/*/slave",
)
"""What `pds relay` takes from the controllers and puts to its clients. The teleop keys are
each direction's exactly, as the access rules grant them: a subscription to `teleop/**` is
broader than the operator's grant, and a controller refuses it."""
RELAY_UPSTREAM_PUTS = (f"{PREFIX}/*/wrench/*", f"{PREFIX}/*/teleop/*/master")
"""What `pds relay` takes from its clients and puts to the controllers."""
RELAY_QUERIES = (
    f"{PREFIX}/*/control/*",
    f"{PREFIX}/*/control/session/*",
    f"{PREFIX}/*/active_task",
)
"""Queries `pds relay` takes from its clients and asks the controllers; replies go back."""
RELAY_LIVELINESS = ALL_ALIVE
"""Liveliness tokens `pds relay` mirrors from the controllers to its clients."""


def relayed_query(key: str) -> bool:
    """Whether `key` is a query the relay forwards: a known control verb or `active_task` of a
    valid robot id (anything else that matches the relay's queryables is refused)."""
    parts = key.split("/")
    if robot_of(key) is None:
        return False
    if len(parts) == 4 and parts[2] == "control":
        return parts[3] in CONTROL_VERBS and parts[3] != "session"
    if len(parts) == 5 and parts[2] == "control":
        return identity_of(key) is not None
    return len(parts) == 3 and parts[2] == "active_task"

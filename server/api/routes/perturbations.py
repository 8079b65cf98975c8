"""Perturbation sessions: a remote "virtual human" gets a session, then pushes over Zenoh.

A session is a capability: the controller makes its id and a secret key and the API returns
them to the opener only. Pushing (pulses), inspecting and closing it take the key in the
`X-Session-Key` header, besides the API token for what changes something; a wrong key and an
unknown session are the same 404, so an answer tells nothing about other clients' sessions.

The API only opens, inspects and closes sessions and plays pulses for clients without Zenoh;
a Zenoh client puts its signed forces straight on the session's wrench key. The sessions it
opens belong to the identity `rest`, whose bounds all REST clients share.

Revocation: the token's holder is the operator. `GET …/perturbations` lists every open session
of the robot with its id (never its key), and `DELETE …/{session}` without `X-Session-Key`
closes any of them.
"""

from __future__ import annotations

import math
import re
from typing import Annotated

from fastapi import APIRouter, Body, Header, HTTPException, Path, status

from pds.protocol.commands import (
    SESSION_ID_PATTERN,
    SESSION_KEY_PATTERN,
    CloseSession,
    InspectSession,
    ListSessions,
    OpenSession,
    RevokeSession,
    SessionStatus,
)
from pds.protocol.keys import OPERATOR_IDENTITY, REST_IDENTITY
from pds.protocol.sealing import KeyOpener, SealError
from pds.server.api.deps import (
    AUTH_ERRORS,
    CONTROLLER_ERRORS,
    NOT_FOUND,
    Authorized,
    ControllerDep,
    GatewayDep,
    PulsesDep,
    RobotController,
)
from pds.server.api.pulses import PULSE_INTERVAL_S
from pds.server.api.schemas import (
    PerturbationCreate,
    PerturbationPublic,
    PulseCreate,
    PulsePublic,
    SessionsPublic,
)

router = APIRouter(prefix="/v1/robots/{robot}/perturbations", tags=["perturbations"])

_NOT_OWNED = "session: no open session"
"""How a controller's refusal begins when the session is not open or the key is not its key."""
_NO_SUCH_SESSION = "no open session"
"""What a controller's refusal of a revoke says when no session has that id."""

SessionPath = Annotated[str, Path(description="Session id from the POST")]
SessionKeyHeader = Annotated[
    str,
    Header(
        alias="X-Session-Key",
        description="The session's key from the POST that opened it",
        pattern=SESSION_KEY_PATTERN,
    ),
]
OptionalSessionKeyHeader = Annotated[
    str | None,
    Header(
        alias="X-Session-Key",
        description="The session's key, to close it as its owner; without it, the token's "
        "holder revokes it as the operator",
        pattern=SESSION_KEY_PATTERN,
    ),
]


def _check_session_id(session: str) -> None:
    if not re.fullmatch(SESSION_ID_PATTERN, session):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"session id: expected the 16 hex digits the POST returned, got {session!r}",
        )


def _not_found(session: str, robot: str) -> HTTPException:
    return HTTPException(
        status.HTTP_404_NOT_FOUND, f"no open session {session!r} with that key on robot {robot!r}"
    )


async def _owned_request(
    controller: RobotController, request: CloseSession | InspectSession
) -> SessionStatus | None:
    """Send a keyed session request; 404 if the session is not open or not the key's."""
    try:
        reply = await controller.reply("session", request.model_dump(mode="json"))
    except HTTPException as err:
        refused = err.status_code == status.HTTP_409_CONFLICT
        if refused and str(err.detail).startswith(_NOT_OWNED):
            raise _not_found(request.session, controller.robot) from err
        raise
    return reply.session


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **CONTROLLER_ERRORS},
)
async def open_perturbation(
    controller: ControllerDep,
    body: Annotated[PerturbationCreate | None, Body()] = None,
) -> PerturbationPublic:
    """Open a session with its limits (force, torque, energy budget, lifetime); no body =
    defaults. The reply's `key` is the session's capability: keep it."""
    body = body or PerturbationCreate()
    # The controller seals the key to the API (nothing between them reads it); the API hands
    # it to its client over HTTP, as it does the token (docs/security.md, "Keys in transit").
    opener = KeyOpener()
    request = OpenSession(limits=body.limits, label=body.label, seal_to=opener.public_key)
    reply = await controller.reply("session", request.model_dump(mode="json"), REST_IDENTITY)
    sealed = reply.grant
    if sealed is None:
        raise HTTPException(
            status.HTTP_502_BAD_GATEWAY,
            f"controller {controller.robot!r} accepted the session but sent no grant",
        )
    try:
        grant = sealed.open(opener, controller.robot)
    except SealError as err:
        raise HTTPException(
            status.HTTP_502_BAD_GATEWAY, f"controller {controller.robot!r}: {err}"
        ) from err
    return PerturbationPublic(**grant.model_dump())


@router.get("/{session}", responses={**CONTROLLER_ERRORS, **NOT_FOUND})
async def read_perturbation(
    controller: ControllerDep, session: SessionPath, key: SessionKeyHeader
) -> SessionStatus:
    """One's own session: work done, budget left, the wrench applied, its state."""
    _check_session_id(session)
    found = await _owned_request(controller, InspectSession.proving(key, controller.robot, session))
    if found is None:
        raise HTTPException(
            status.HTTP_502_BAD_GATEWAY,
            f"controller {controller.robot!r} sent no status of session {session!r}",
        )
    return found


@router.get(
    "",
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **CONTROLLER_ERRORS},
)
async def list_perturbations(controller: ControllerDep) -> SessionsPublic:
    """Every open session of the robot, whoever opened it, with its id (never its key): what
    the operator may revoke."""
    reply = await controller.reply(
        "session", ListSessions().model_dump(mode="json"), OPERATOR_IDENTITY
    )
    entries = reply.sessions or []
    return SessionsPublic(data=entries, count=len(entries))


@router.delete(
    "/{session}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **CONTROLLER_ERRORS, **NOT_FOUND},
)
async def close_perturbation(
    controller: ControllerDep,
    pulses: PulsesDep,
    session: SessionPath,
    key: OptionalSessionKeyHeader = None,
) -> None:
    """Close a session: its force stops at once. With its key, as its owner; without, any
    session, as the operator (revocation)."""
    _check_session_id(session)
    if key is not None:
        await _owned_request(controller, CloseSession.proving(key, controller.robot, session))
    else:
        try:
            await controller.reply(
                "session",
                RevokeSession(session=session).model_dump(mode="json"),
                OPERATOR_IDENTITY,
            )
        except HTTPException as err:
            refused = err.status_code == status.HTTP_409_CONFLICT
            if refused and _NO_SUCH_SESSION in str(err.detail):
                raise HTTPException(
                    status.HTTP_404_NOT_FOUND,
                    f"no open session {session!r} on robot {controller.robot!r}",
                ) from err
            raise
    pulses.stop(controller.robot, session)


@router.post(
    "/{session}/pulses",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **CONTROLLER_ERRORS, **NOT_FOUND},
)
async def push(
    controller: ControllerDep,
    gateway: GatewayDep,
    pulses: PulsesDep,
    session: SessionPath,
    key: SessionKeyHeader,
    body: PulseCreate,
) -> PulsePublic:
    """Hold a wrench on the robot through an open session for `duration_s` (then it stops).

    For clients without Zenoh (the dashboard). The API sends the wrench every 10 ms, signed
    with the session's key; a new pulse replaces the one playing. A force or torque above the
    session's limits is refused here (422); the session's energy budget still applies in the
    controller, where it is a hard bound.
    """
    _check_session_id(session)
    found = await _owned_request(controller, InspectSession.proving(key, controller.robot, session))
    if found is None:
        raise _not_found(session, controller.robot)
    if found.state == "exhausted":
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {session!r} has spent its energy budget "
            f"({found.limits.energy_budget_J:g} J); open a new one",
        )
    if found.limits.passivity != "off":
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {session!r} was opened with passivity {found.limits.passivity!r}: its "
            "wrench messages must report the energy its client put in, which a pulse cannot; "
            "push through a session with passivity 'off'",
        )
    for name, values, limit, unit in (
        ("force_N", body.force_N, found.limits.max_force_N, "N"),
        ("torque_Nm", body.torque_Nm, found.limits.max_torque_Nm, "N m"),
    ):
        norm = math.sqrt(sum(component**2 for component in values))
        if norm > limit:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"{name}: norm {norm:.3g} {unit} above the session's limit {limit:g} {unit}",
            )
    pulses.play(
        gateway, controller.robot, session, key, (*body.force_N, *body.torque_Nm), body.duration_s
    )
    return PulsePublic(
        session=session,
        force_N=body.force_N,
        torque_Nm=body.torque_Nm,
        duration_s=body.duration_s,
        message_rate_hz=1.0 / PULSE_INTERVAL_S,
    )

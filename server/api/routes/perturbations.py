"""Perturbation sessions: a remote "virtual human" gets a session, then pushes over Zenoh.

The API only opens and closes sessions; the forces themselves go straight to the controller on
the session's wrench key, never through HTTP.
"""

from __future__ import annotations

import math
import uuid
from typing import Annotated

from fastapi import APIRouter, Body, HTTPException, Path, status

from pds.protocol import keys
from pds.protocol.commands import CloseSession, OpenSession
from pds.server.api.deps import (
    AUTH_ERRORS,
    CONTROLLER_ERRORS,
    NOT_FOUND,
    Authorized,
    ControllerDep,
    GatewayDep,
    PulsesDep,
)
from pds.server.api.pulses import PULSE_INTERVAL_S
from pds.server.api.schemas import PerturbationCreate, PerturbationPublic, PulseCreate, PulsePublic

router = APIRouter(prefix="/v1/robots/{robot}/perturbations", tags=["perturbations"])

_NO_SUCH_SESSION = "session: no open session"
"""How a controller's refusal to close begins when the session is not open."""

SessionPath = Annotated[str, Path(description="Session id from the POST")]


def _check_session_id(session: str) -> None:
    if not keys.SESSION_ID_PATTERN.match(session):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"session id: expected 1-64 characters from A-Z a-z 0-9 _ -, got {session!r}",
        )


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
    """Open a session with its limits (force, energy budget, lifetime); no body = defaults."""
    limits = (body or PerturbationCreate()).limits
    request = OpenSession(session=uuid.uuid4().hex, limits=limits)
    controller_status = await controller.request("session", request.model_dump(mode="json"))
    expires_in_s = next(
        (s.expires_in_s for s in controller_status.sessions if s.session == request.session),
        limits.ttl_s,
    )
    return PerturbationPublic(
        session=request.session,
        limits=limits,
        wrench_key=keys.wrench(controller.robot, request.session),
        expires_in_s=expires_in_s,
    )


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
) -> None:
    """Close a session: its force ramps to zero."""
    _check_session_id(session)
    pulses.stop(controller.robot, session)
    request = CloseSession(session=session)
    reply = await controller.reply("session", request.model_dump(mode="json"))
    if not reply.ok and (reply.detail or "").startswith(_NO_SUCH_SESSION):
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"no open session {session!r} on robot {controller.robot!r}"
        )
    controller.accepted("session", reply)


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
    body: PulseCreate,
) -> PulsePublic:
    """Hold a force on the robot through an open session for `duration_s` (then it stops).

    For clients without Zenoh (the dashboard). The API sends the wrench every 10 ms; a new pulse
    replaces the one playing. A force above the session's limit is refused here (422); the
    session's energy budget still applies in the controller.
    """
    _check_session_id(session)
    controller_status = await controller.request("status")
    open_session = next((s for s in controller_status.sessions if s.session == session), None)
    if open_session is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"no open session {session!r} on robot {controller.robot!r}"
        )
    if open_session.state == "exhausted":
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {session!r} has spent its energy budget "
            f"({open_session.limits.energy_budget_J:g} J); open a new one",
        )
    force = math.sqrt(sum(component**2 for component in body.force_N))
    if force > open_session.limits.max_force_N:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"force_N: norm {force:.1f} N above the session's limit "
            f"{open_session.limits.max_force_N:g} N",
        )
    pulses.play(
        gateway, controller.robot, session, (*body.force_N, *body.torque_Nm), body.duration_s
    )
    return PulsePublic(
        session=session,
        force_N=body.force_N,
        torque_Nm=body.torque_Nm,
        duration_s=body.duration_s,
        message_rate_hz=1.0 / PULSE_INTERVAL_S,
    )

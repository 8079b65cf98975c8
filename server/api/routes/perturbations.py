"""Perturbation sessions: a remote "virtual human" gets a session, then pushes over Zenoh.

The API only opens and closes sessions; the forces themselves go straight to the controller on
the session's wrench key, never through HTTP.
"""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import APIRouter, Body, HTTPException, Path, status

from pds.protocol import keys
from pds.protocol.commands import CloseSession, OpenSession
from pds.server.api.deps import AUTH_ERRORS, CONTROLLER_ERRORS, NOT_FOUND, Authorized, ControllerDep
from pds.server.api.schemas import PerturbationCreate, PerturbationPublic

router = APIRouter(prefix="/v1/robots/{robot}/perturbations", tags=["perturbations"])

_NO_SUCH_SESSION = "session: no open session"
"""How a controller's refusal to close begins when the session is not open."""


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
    session: Annotated[str, Path(description="Session id from the POST")],
) -> None:
    """Close a session: its force ramps to zero."""
    if not keys.SESSION_ID_PATTERN.match(session):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"session id: expected 1-64 characters from A-Z a-z 0-9 _ -, got {session!r}",
        )
    request = CloseSession(session=session)
    reply = await controller.reply("session", request.model_dump(mode="json"))
    if not reply.ok and (reply.detail or "").startswith(_NO_SUCH_SESSION):
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"no open session {session!r} on robot {controller.robot!r}"
        )
    controller.accepted("session", reply)

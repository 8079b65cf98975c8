"""Dependencies of the routes: the app's services, authentication, and one robot's controller.

This is where gateway errors and controller refusals become HTTP errors, by one rule:

- no usable answer from the controller → 503 (nothing answers, or no reply in time), 502 (an
  answer that is not a `ControlReply`), 501 (a verb this install's protocol lacks);
- an answer with `ok: false` → 409 Conflict with the controller's `detail`. The API validates
  every request body with the protocol's own models before forwarding it, so what a controller
  still refuses is refused because of its state (an unaffordable switch, a gain that does not
  fit the running task, a fault), not because of the request's shape. The one exception is a
  session that is not open, which is 404 like any other unknown resource.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel
from starlette.requests import HTTPConnection

from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerStatus, ControlReply
from pds.server.api.gateway import (
    ControllerUnreachableError,
    Gateway,
    GatewayError,
    ReceivedFrame,
    UnsupportedVerbError,
)
from pds.server.api.metrics import ApiMetrics
from pds.server.api.pulses import PulsePlayer
from pds.server.api.settings import Settings
from pds.server.api.store import TaskStore


class ErrorDetail(BaseModel):
    """Body of every error response except request validation (422), which is FastAPI's."""

    detail: str


def _documented(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorDetail, "description": _DESCRIPTIONS[code]} for code in codes}


_DESCRIPTIONS = {
    401: "No bearer token (send `Authorization: Bearer <token>`)",
    403: "Wrong token",
    404: "No such resource",
    409: "The controller refused the request in its current state (its `detail` says why)",
    502: "The controller's answer was not a valid reply",
    503: "No controller answered in time, or no API token is configured",
}
AUTH_ERRORS = _documented(401, 403, 503)
CONTROLLER_ERRORS = _documented(409, 502, 503)
NOT_FOUND = _documented(404)
UNAVAILABLE = _documented(503)


@dataclass(frozen=True)
class Services:
    """What the app owns; built by `create_app`, reached by the routes through dependencies."""

    settings: Settings
    store: TaskStore
    gateway: Gateway
    metrics: ApiMetrics
    pulses: PulsePlayer


def _services(connection: HTTPConnection) -> Services:
    services: Services = connection.app.state.services
    return services


# HTTPConnection: the same dependencies serve HTTP routes and WebSockets.
# async: FastAPI runs plain-def dependencies in the thread pool, a needless hop for a lookup.
async def get_settings(connection: HTTPConnection) -> Settings:
    return _services(connection).settings


async def get_store(connection: HTTPConnection) -> TaskStore:
    return _services(connection).store


async def get_gateway(connection: HTTPConnection) -> Gateway:
    return _services(connection).gateway


async def get_metrics(connection: HTTPConnection) -> ApiMetrics:
    return _services(connection).metrics


async def get_pulses(connection: HTTPConnection) -> PulsePlayer:
    return _services(connection).pulses


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[TaskStore, Depends(get_store)]
GatewayDep = Annotated[Gateway, Depends(get_gateway)]
MetricsDep = Annotated[ApiMetrics, Depends(get_metrics)]
PulsesDep = Annotated[PulsePlayer, Depends(get_pulses)]

# auto_error=False: a missing token is 401 and a wrong one 403, told apart below.
_bearer = HTTPBearer(auto_error=False, description="The token `pds api` printed or was given")
CredentialsDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


async def require_token(settings: SettingsDep, credentials: CredentialsDep) -> None:
    """Admit a request only with the configured bearer token."""
    if settings.token is None:
        # Without a token nothing could be authorised: refuse instead of leaving routes open.
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no API token configured")
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not secrets.compare_digest(credentials.credentials.encode(), settings.token.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "invalid API token")


Authorized = Depends(require_token)
"""For `dependencies=[Authorized]` on every mutating route."""


async def robot_id(
    robot: Annotated[str, Path(description="Robot id: 1-64 characters from A-Z a-z 0-9 _ -")],
) -> str:
    try:
        return keys.check_robot_id(robot)
    except ValueError as err:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(err)) from err


RobotIdDep = Annotated[str, Depends(robot_id)]


def _gateway_error_status(err: GatewayError) -> int:
    if isinstance(err, ControllerUnreachableError):
        return status.HTTP_503_SERVICE_UNAVAILABLE
    if isinstance(err, UnsupportedVerbError):
        return status.HTTP_501_NOT_IMPLEMENTED
    return status.HTTP_502_BAD_GATEWAY


class RobotController:
    """One robot's controller as the routes see it: failed queries become HTTP errors."""

    def __init__(self, robot: str, gateway: Gateway, metrics: ApiMetrics) -> None:
        self.robot = robot
        self._gateway = gateway
        self._metrics = metrics

    async def reply(self, verb: str, body: dict[str, Any] | None = None) -> ControlReply:
        """The controller's reply, refusals included; HTTP 5xx without a usable one."""
        try:
            return await self._gateway.query(self.robot, verb, body)
        except GatewayError as err:
            self._metrics.gateway_errors.labels(verb, err.kind).inc()
            raise HTTPException(_gateway_error_status(err), str(err)) from err

    async def active_task(self) -> ActiveTask:
        """The task the controller runs now; HTTP 5xx without a usable answer."""
        try:
            return await self._gateway.active_task(self.robot)
        except GatewayError as err:
            self._metrics.gateway_errors.labels("active_task", err.kind).inc()
            raise HTTPException(_gateway_error_status(err), str(err)) from err

    async def request(self, verb: str, body: dict[str, Any] | None = None) -> ControllerStatus:
        """The controller's status after an accepted request; 409 if it refused."""
        return self.accepted(verb, await self.reply(verb, body))

    def accepted(self, verb: str, reply: ControlReply) -> ControllerStatus:
        """The status of an accepted reply; 409 with the controller's detail if refused."""
        if not reply.ok:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                reply.detail or f"controller {self.robot!r} refused {verb!r} without a reason",
            )
        if reply.status is None:
            self._metrics.gateway_errors.labels(verb, "invalid_reply").inc()
            raise HTTPException(
                status.HTTP_502_BAD_GATEWAY,
                f"controller {self.robot!r} accepted {verb!r} but sent no status",
            )
        return reply.status

    def latest_frame(self) -> ReceivedFrame:
        """The newest state frame from this robot; 404 if none arrived yet."""
        received = self._gateway.latest_frame(self.robot)
        if received is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, f"no state frame received from robot {self.robot!r}"
            )
        return received


async def get_controller(
    robot: RobotIdDep, gateway: GatewayDep, metrics: MetricsDep
) -> RobotController:
    return RobotController(robot, gateway, metrics)


ControllerDep = Annotated[RobotController, Depends(get_controller)]

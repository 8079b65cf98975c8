"""Dependencies of the routes: the app's services, authentication, the stream's origin check,
and one robot's controller.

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
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Path, WebSocket, WebSocketException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from pydantic import BaseModel
from starlette.requests import HTTPConnection

from pds.clients.sdk.fleet import (
    ControllerRefusedError,
    LinkError,
    QueryTimeoutError,
    ReceivedFrame,
    RobotUnreachableError,
    UnsupportedVerbError,
)
from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerStatus, ControlReply
from pds.server.api.gateway import Gateway
from pds.server.api.latest_status import StatusCache
from pds.server.api.learning_jobs import LearningJobs
from pds.server.api.metrics import ApiMetrics
from pds.server.api.pulses import PulsePlayer
from pds.server.api.recordings import Recordings
from pds.server.api.settings import Settings, parse_origin
from pds.server.api.state_streams import StateStreams
from pds.server.api.store import TaskStore
from pds.server.api.task_checks import TaskCheckPool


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
    429: "Too many requests of this kind wait already (its `detail` says which); try later",
    502: "The controller's answer was not a valid reply",
    503: "No controller answered in time, or no API token is configured",
}
AUTH_ERRORS = _documented(401, 403, 503)
CONTROLLER_ERRORS = _documented(409, 502, 503)
NOT_FOUND = _documented(404)
UNAVAILABLE = _documented(503)
QUEUE_FULL = _documented(429)
STATE_CONFLICT: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorDetail, "description": "Not in a state that allows it (`detail` says why)"}
}
UNPROCESSABLE: dict[int | str, dict[str, Any]] = {
    422: {"model": ErrorDetail, "description": "Invalid request (`detail` says what and why)"}
}


@dataclass(frozen=True)
class Services:
    """What the app owns; built by `create_app`, reached by the routes through dependencies."""

    settings: Settings
    store: TaskStore
    gateway: Gateway
    metrics: ApiMetrics
    pulses: PulsePlayer
    checker: TaskCheckPool
    statuses: StatusCache
    streams: StateStreams
    learning: LearningJobs
    recordings: Recordings


def _services(connection: HTTPConnection) -> Services:
    services: Services = connection.app.state.services
    return services


T = TypeVar("T")


def _service(pick: Callable[[Services], T]) -> Callable[[HTTPConnection], Awaitable[T]]:
    """The dependency that gives what `pick` takes from the app's services. HTTPConnection: the
    same dependencies serve HTTP routes and WebSockets. async: FastAPI runs plain-def
    dependencies in the thread pool, a needless hop for a lookup."""

    async def dependency(connection: HTTPConnection) -> T:
        return pick(_services(connection))

    return dependency


get_settings = _service(lambda services: services.settings)
get_store = _service(lambda services: services.store)
get_gateway = _service(lambda services: services.gateway)
get_metrics = _service(lambda services: services.metrics)
get_pulses = _service(lambda services: services.pulses)
get_checker = _service(lambda services: services.checker)
get_statuses = _service(lambda services: services.statuses)
get_streams = _service(lambda services: services.streams)
get_learning = _service(lambda services: services.learning)
get_recordings = _service(lambda services: services.recordings)

SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[TaskStore, Depends(get_store)]
GatewayDep = Annotated[Gateway, Depends(get_gateway)]
MetricsDep = Annotated[ApiMetrics, Depends(get_metrics)]
PulsesDep = Annotated[PulsePlayer, Depends(get_pulses)]
CheckerDep = Annotated[TaskCheckPool, Depends(get_checker)]
StatusesDep = Annotated[StatusCache, Depends(get_statuses)]
StreamsDep = Annotated[StateStreams, Depends(get_streams)]
LearningDep = Annotated[LearningJobs, Depends(get_learning)]
RecordingsDep = Annotated[Recordings, Depends(get_recordings)]

# auto_error=False: a missing token is 401 and a wrong one 403, told apart below.
_bearer = HTTPBearer(auto_error=False, description="The token `pds api` printed or was given")
CredentialsDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def bearer_token(authorization: str | None) -> str | None:
    """The token in an `Authorization: Bearer <token>` header, read as `HTTPBearer` reads it;
    None without one."""
    scheme, token = get_authorization_scheme_param(authorization)
    return token if scheme.lower() == "bearer" and token else None


def check_token(settings: Settings, token: str | None) -> None:
    """Raise the HTTP error for a request that sent `token` (None: no bearer token), unless it
    is the configured one."""
    if settings.token is None:
        # Without a token nothing could be authorised: refuse instead of leaving routes open.
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no API token configured")
    if token is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not secrets.compare_digest(token.encode(), settings.token.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "invalid API token")


async def require_token(settings: SettingsDep, credentials: CredentialsDep) -> None:
    """Admit a request only with the configured bearer token.

    `BodyGuard` made the same check before the body was read; this one keeps every route safe
    by itself, and documents the security scheme in the OpenAPI schema.
    """
    check_token(settings, credentials.credentials if credentials is not None else None)


Authorized = Depends(require_token)
"""For `dependencies=[Authorized]` on every mutating route."""


def _same_origin(origin: str, other: str) -> bool:
    try:
        return parse_origin(origin) == parse_origin(other)
    except ValueError:
        return False


async def require_allowed_origin(websocket: WebSocket, settings: SettingsDep) -> None:
    """Refuse a WebSocket that a page from another origin opens: browsers let any page open one
    to any host, and the stream needs no token.

    Admitted: no `Origin` (not a browser), the API's own (scheme, host and port of the `Host`
    the client connected to), and `Settings.allowed_origins`. Refused before the handshake
    completes: close code 1008, which the server sends as HTTP 403.
    """
    origin = websocket.headers.get("origin")
    if origin is None:
        return
    page_scheme = "https" if websocket.url.scheme == "wss" else "http"
    own = f"{page_scheme}://{websocket.headers.get('host', '')}"
    if not any(_same_origin(origin, allowed) for allowed in (own, *settings.allowed_origins)):
        raise WebSocketException(
            status.WS_1008_POLICY_VIOLATION,
            "origin not allowed: open the page from this API, or add its origin with "
            "pds api --allow-origin",
        )


AllowedOrigin = Depends(require_allowed_origin)
"""For `dependencies=[AllowedOrigin]` on every WebSocket route."""


async def robot_id(
    robot: Annotated[str, Path(description="Robot id: 1-64 characters from A-Z a-z 0-9 _ -")],
) -> str:
    try:
        return keys.check_robot_id(robot)
    except ValueError as err:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(err)) from err


RobotIdDep = Annotated[str, Depends(robot_id)]


def link_error_status(err: LinkError) -> int:
    """The HTTP status of a failed controller query (the rule in the module docstring)."""
    if isinstance(err, ControllerRefusedError):
        return status.HTTP_409_CONFLICT
    if isinstance(err, RobotUnreachableError | QueryTimeoutError):
        return status.HTTP_503_SERVICE_UNAVAILABLE
    if isinstance(err, UnsupportedVerbError):
        return status.HTTP_501_NOT_IMPLEMENTED
    return status.HTTP_502_BAD_GATEWAY


class RobotController:
    """One robot's controller as the routes see it: failed queries become HTTP errors, and
    the status every reply carries is the cached status (`latest_status`)."""

    def __init__(
        self, robot: str, gateway: Gateway, metrics: ApiMetrics, statuses: StatusCache
    ) -> None:
        self.robot = robot
        self._gateway = gateway
        self._metrics = metrics
        self._statuses = statuses

    async def status(self) -> ControllerStatus:
        """The controller's status, at most `STATUS_MAX_AGE_S` old, shared by every reader
        (`StatusCache`); HTTP 5xx without a usable answer."""
        try:
            return await self._statuses.status(self._gateway, self.robot)
        except LinkError as err:
            raise self._http_error("status", err) from err

    async def reply(
        self, verb: str, body: dict[str, Any] | None = None, identity: str | None = None
    ) -> ControlReply:
        """The controller's accepted reply; 409 with the controller's detail if it refused,
        5xx without a usable answer. The session verb asks as `identity`."""
        try:
            reply = await self._gateway.query(self.robot, verb, body, identity)
        except LinkError as err:
            if isinstance(err, ControllerRefusedError) and err.reply and err.reply.status:
                self._statuses.update(self.robot, err.reply.status)
            raise self._http_error(verb, err) from err
        if reply.status is not None:
            self._statuses.update(self.robot, reply.status)
        return reply

    async def active_task(self) -> ActiveTask:
        """The task the controller runs now; HTTP 5xx without a usable answer."""
        try:
            return await self._gateway.active_task(self.robot)
        except LinkError as err:
            raise self._http_error("active_task", err) from err

    async def request(self, verb: str, body: dict[str, Any] | None = None) -> ControllerStatus:
        """The controller's status after an accepted request; 409 if it refused."""
        reply = await self.reply(verb, body)
        if reply.status is None:
            self._metrics.gateway_errors.labels(verb, "invalid_reply").inc()
            raise HTTPException(
                status.HTTP_502_BAD_GATEWAY,
                f"controller {self.robot!r} accepted {verb!r} but sent no status",
            )
        return reply.status

    def _http_error(self, verb: str, err: LinkError) -> HTTPException:
        if isinstance(err, ControllerRefusedError):
            return HTTPException(status.HTTP_409_CONFLICT, err.detail)
        self._metrics.gateway_errors.labels(verb, err.kind).inc()
        return HTTPException(link_error_status(err), str(err))

    def latest_frame(self) -> ReceivedFrame:
        """The newest state frame from this robot; 404 if none arrived yet."""
        received = self._gateway.latest_frame(self.robot)
        if received is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, f"no state frame received from robot {self.robot!r}"
            )
        return received


async def get_controller(
    robot: RobotIdDep, gateway: GatewayDep, metrics: MetricsDep, statuses: StatusesDep
) -> RobotController:
    return RobotController(robot, gateway, metrics, statuses)


ControllerDep = Annotated[RobotController, Depends(get_controller)]

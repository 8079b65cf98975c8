"""Configuration of `pds api`: one `Settings`, from the command line and the environment."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated
from urllib.parse import urlsplit

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from pds.protocol.transport import ZenohCredentials, ZenohMode, ZenohTls

TOKEN_ENV = "PDS_API_TOKEN"
"""Environment variable holding the bearer token of the mutating routes."""

_DEFAULT_PORTS = {"http": 80, "https": 443}


def _default_database() -> Path:
    return Path.cwd() / ".pds" / "api.sqlite3"


def parse_origin(origin: str) -> tuple[str, str, int]:
    """(scheme, host, port) of a web origin `http[s]://host[:port]`, with the scheme's default
    port if none is given; ValueError if `origin` is not one."""
    error = ValueError(
        f"origin: expected http://host[:port] or https://host[:port] (no path), got {origin!r}"
    )
    try:
        parts = urlsplit(origin)
        port = parts.port  # ValueError unless a number in 0-65535
    except ValueError:
        raise error from None
    if (
        parts.scheme not in _DEFAULT_PORTS
        or not parts.hostname
        or parts.username is not None
        or parts.path
        or parts.query
        or parts.fragment
    ):
        raise error
    return parts.scheme, parts.hostname, _DEFAULT_PORTS[parts.scheme] if port is None else port


def _check_origin(origin: str) -> str:
    parse_origin(origin)
    return origin


class Settings(BaseModel):
    """Everything the API process is configured with.

    A plain pydantic model, not pydantic-settings' `BaseSettings`: the only value that comes from
    the environment is the token (`from_env`), and the CLI's flags cover the rest.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field("127.0.0.1", description="Address the HTTP server binds to")
    port: Annotated[int, Field(ge=1, le=65535)] = Field(8000, description="HTTP port")
    database_path: Path = Field(
        default_factory=_default_database, description="SQLite file of the stored tasks"
    )
    connect: list[str] = Field(
        default_factory=list,
        description="Zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7447 (a controller or "
        "a router)",
    )
    token: Annotated[str, Field(min_length=1)] | None = Field(
        None,
        description="Bearer token that POST/PUT/DELETE routes require; None refuses them all "
        "(503) rather than leaving them open",
    )
    query_timeout_s: Annotated[float, Field(gt=0.0, le=60.0)] = Field(
        6.0,
        description="How long a controller query may take [s]; a task switch may wait up to "
        "5 s in the controller until the tank can pay for it",
    )
    status_max_age_s: Annotated[float, Field(ge=0.0, le=10.0)] = Field(
        0.1,
        description="How long one status answer serves every reader of the status and energy "
        "routes [s] (0: a query per read; queries out at once are shared anyway)",
    )
    meshcat_url: str | None = Field(
        None,
        description="URL of the meshcat view `pds viz` serves, shown in the dashboard (None: "
        "no 3-D view)",
    )
    zenoh_credentials: ZenohCredentials | None = Field(
        None,
        description="Who the API is on Zenoh (the operator role's credentials); None: no "
        "authentication, for a trusted bench",
    )
    zenoh_mode: ZenohMode = Field(
        "peer",
        description="peer: connect to controllers (or a relay) as a peer of their mesh; "
        "client: of a pds router, waited for while it is unreachable (503 meanwhile)",
    )
    zenoh_tls: ZenohTls | None = Field(None, description="TLS files, for tls/ endpoints")
    max_robots: Annotated[int, Field(ge=1)] = Field(
        1024,
        description="Most robots whose latest state frame is kept; bounds memory against a "
        "peer publishing under many made-up robot ids",
    )
    max_body_bytes: Annotated[int, Field(ge=1)] = Field(
        8 * 1024 * 1024,
        description="Largest request body [bytes]; larger ones are 413. A task with the "
        "largest public LPV-DS model (11 components) is 6.3 kB of JSON, 11.5 kB indented",
    )
    learning_time_limit_s: Annotated[float, Field(gt=0.0, le=3600.0)] = Field(
        120.0,
        description="Longest a learning job may take [s], its worker's start included; a LASA "
        "shape learns in 0.1-15 s on a 2-core machine (docs/learning/README.md)",
    )
    allowed_origins: list[Annotated[str, AfterValidator(_check_origin)]] = Field(
        default_factory=list,
        description="Web origins (http[s]://host[:port]) whose pages may open the state stream, "
        "besides the API's own; a page from any other origin is refused",
    )

    @classmethod
    def from_env(cls, **values: object) -> Settings:
        """Settings from `values`, with the token from PDS_API_TOKEN unless given."""
        if values.get("token") is None:
            values["token"] = os.environ.get(TOKEN_ENV) or None
        return cls.model_validate(values)

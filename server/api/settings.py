"""Configuration of `pds api`: one `Settings`, from the command line and the environment."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

TOKEN_ENV = "PDS_API_TOKEN"
"""Environment variable holding the bearer token of the mutating routes."""


def _default_database() -> Path:
    return Path.cwd() / ".pds" / "api.sqlite3"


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
    meshcat_url: str | None = Field(
        None,
        description="URL of the meshcat view `pds viz` serves, shown in the dashboard (None: "
        "no 3-D view)",
    )
    max_robots: Annotated[int, Field(ge=1)] = Field(
        1024,
        description="Most robots whose latest state frame is kept; bounds memory against a "
        "peer publishing under many made-up robot ids",
    )

    @classmethod
    def from_env(cls, **values: object) -> Settings:
        """Settings from `values`, with the token from PDS_API_TOKEN unless given."""
        if values.get("token") is None:
            values["token"] = os.environ.get(TOKEN_ENV) or None
        return cls.model_validate(values)

"""Property-based: no request the OpenAPI schema allows (or nearly allows) makes a 5xx.

Every operation of the app's own schema, with bounded and seeded examples, in-process over
ASGI. The controllers are the fake gateway, which accepts everything, so that a 503 can only
be the API's own fault.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, seed, settings
from schemathesis.checks import not_a_server_error
from schemathesis.python import asgi

from pds.server.api.deps import get_gateway
from pds.server.api.main import create_app
from pds.server.api.settings import Settings
from tests.api.fakes import AUTH, TOKEN, FakeGateway

# The schema must exist when pytest collects (schemathesis makes one test per operation), so
# the app is built at import. Its lifespan (database, Zenoh peer without endpoints) starts only
# with the first request, and the fixture below ends it.
_DATABASE = tempfile.TemporaryDirectory(prefix="pds-api-fuzz-")
_GATEWAY = FakeGateway()
_APP = create_app(Settings(database_path=Path(_DATABASE.name) / "api.sqlite3", token=TOKEN))
_APP.dependency_overrides[get_gateway] = lambda: _GATEWAY
schema = schemathesis.openapi.from_dict(_APP.openapi())


@pytest.fixture(scope="module", autouse=True)
def _stop_the_app() -> Iterator[None]:
    yield
    asgi.shutdown_lifespans()
    _DATABASE.cleanup()


@schema.parametrize()
@seed(20240611)
@settings(
    max_examples=30,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
def test_no_request_makes_a_server_error(case: schemathesis.Case) -> None:
    case.call_and_validate(headers=AUTH, checks=[not_a_server_error], app=_APP)

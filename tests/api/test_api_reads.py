"""Reads ask the controller nothing per request: state and energies come from the newest frame
the API received, the status from one query shared by every reader while it is fresh (tested
on a real server, with a controller that takes 200 ms to answer a status), and a control
reply's status is served at once."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import anyio
import httpx
import pytest

from pds.protocol.commands import ControlReply
from pds.server.api.deps import get_gateway
from tests.api.conftest import MakeApp, Serve
from tests.api.fakes import AUTH, FakeGateway, received, state_frame

STATUS_ANSWER_S = 0.2


class _SlowStatusGateway(FakeGateway):
    """A controller that takes `STATUS_ANSWER_S` to answer a status query."""

    async def query(
        self,
        robot: str,
        verb: str,
        body: dict[str, Any] | None = None,
        identity: str | None = None,
    ) -> ControlReply:
        if verb == "status":
            await anyio.sleep(STATUS_ANSWER_S)
        return await super().query(robot, verb, body, identity)


def _status_queries(gateway: FakeGateway) -> int:
    return sum(1 for _robot, verb, _body in gateway.calls if verb == "status")


def _served(make_app: MakeApp, serve: Serve, gateway: FakeGateway, max_age_s: float) -> str:
    app = make_app(status_max_age_s=max_age_s)
    app.dependency_overrides[get_gateway] = lambda: gateway
    host, port = serve(app)
    return f"http://{host}:{port}"


@pytest.fixture
def http() -> Iterator[httpx.Client]:
    """One client for the test's threads (each new one builds a TLS context: slow on a loaded
    machine)."""
    with httpx.Client(
        trust_env=False, timeout=10.0, limits=httpx.Limits(max_connections=20)
    ) as client:
        yield client


def _read(http: httpx.Client, base: str, route: str) -> int:
    return http.get(f"{base}/v1/robots/arm1/{route}").status_code


def test_concurrent_readers_share_one_status_query(
    make_app: MakeApp, serve: Serve, http: httpx.Client
) -> None:
    gateway = _SlowStatusGateway()
    gateway.frames["arm1"] = received(state_frame())
    base = _served(make_app, serve, gateway, max_age_s=10.0)
    with ThreadPoolExecutor(max_workers=20) as pool:
        statuses = list(pool.map(lambda route: _read(http, base, route), ["status", "energy"] * 10))
    assert statuses == [200] * 20
    assert _status_queries(gateway) == 1  # twenty readers, one query
    assert [_read(http, base, route) for route in ("state", "status", "energy")] == [200] * 3
    assert _status_queries(gateway) == 1  # fresh: asked of nobody


def test_a_status_is_asked_again_once_it_is_too_old(
    make_app: MakeApp, serve: Serve, http: httpx.Client
) -> None:
    gateway = FakeGateway()
    base = _served(make_app, serve, gateway, max_age_s=0.0)
    assert [_read(http, base, "status") for _ in range(3)] == [200] * 3
    assert _status_queries(gateway) == 3


def test_a_control_reply_is_the_status_the_next_read_gets(make_app: MakeApp, serve: Serve) -> None:
    gateway = FakeGateway()
    base = _served(make_app, serve, gateway, max_age_s=10.0)
    with httpx.Client(base_url=base, trust_env=False, timeout=10.0) as client:
        assert client.post("/v1/robots/arm1/hold", headers=AUTH).status_code == 200
        assert client.get("/v1/robots/arm1/status").status_code == 200
    assert [verb for _robot, verb, _body in gateway.calls] == ["hold"]

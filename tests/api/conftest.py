"""Fixtures of the API tests: apps on a temporary database, with the fake gateway, and a real
server for what only HTTP over a socket shows."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient

from pds.server.api.deps import get_gateway
from pds.server.api.main import create_app
from pds.server.api.settings import Settings
from tests.api.fakes import TOKEN, FakeGateway

MakeApp = Callable[..., FastAPI]
Serve = Callable[[FastAPI], tuple[str, int]]


@pytest.fixture
def make_app(tmp_path: Path) -> MakeApp:
    """make_app(**settings) → an app on tmp_path's database, with the test token."""

    def make(**values: Any) -> FastAPI:
        values.setdefault("database_path", tmp_path / "api.sqlite3")
        values.setdefault("token", TOKEN)
        return create_app(Settings(**values))

    return make


@pytest.fixture
def fake_gateway() -> FakeGateway:
    return FakeGateway()


@pytest.fixture
def client(make_app: MakeApp, fake_gateway: FakeGateway) -> Iterator[TestClient]:
    """A client of an app whose controllers are the fake gateway."""
    app = make_app()
    app.dependency_overrides[get_gateway] = lambda: fake_gateway
    with TestClient(app) as test_client:
        yield test_client


@pytest.fixture
def serve() -> Iterator[Serve]:
    """serve(app) → (host, port) of a uvicorn server running `app` on loopback in a thread, until
    the test ends."""
    running: list[tuple[uvicorn.Server, threading.Thread]] = []

    def start(app: FastAPI) -> tuple[str, int]:
        # Bound here, so the port is known and no other process can take it before uvicorn.
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        thread = threading.Thread(target=server.run, kwargs={"sockets": [listener]}, daemon=True)
        thread.start()
        running.append((server, thread))
        deadline = time.monotonic() + 30.0
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.01)
        host, port = listener.getsockname()
        return str(host), int(port)

    yield start
    for server, thread in running:
        server.should_exit = True
        thread.join(timeout=10.0)

"""Fixtures of the API tests: apps on a temporary database, with the fake gateway."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from pds.server.api.deps import get_gateway
from pds.server.api.main import create_app
from pds.server.api.settings import Settings
from tests.api.fakes import TOKEN, FakeGateway

MakeApp = Callable[..., FastAPI]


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

"""What a hostile or careless client cannot do: make a 500, make the API read an unauthorised or
oversized body, or open the state stream from another site's page (`body_guard`, the id
patterns of `protocol.keys`, `deps.require_allowed_origin`)."""

from __future__ import annotations

import asyncio
import http.client
import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.types import Message, Receive, Scope, Send
from starlette.websockets import WebSocketDisconnect

from pds.clients.cli import main
from pds.protocol.bounded_json import MAX_JSON_DEPTH
from pds.protocol.ds import LPVDSSpec
from pds.server.api.body_guard import BodyGuard
from pds.server.api.deps import get_gateway
from pds.server.api.settings import Settings
from tests.api.conftest import MakeApp, Serve
from tests.api.fakes import AUTH, TASK, TOKEN, FakeGateway
from tests.conftest import SHARED_DATA, needs_shared_data

JSON = {**AUTH, "Content-Type": "application/json"}
NO_TOKEN = "missing bearer token: send 'Authorization: Bearer <token>'"
REFUSED_ORIGIN = (
    "origin not allowed: open the page from this API, or add its origin with pds api --allow-origin"
)


def _task_with(placeholder: str, text: str) -> str:
    """The body of POST /v1/tasks with `text` put where TASK has `placeholder` (first one)."""
    return json.dumps({"spec": TASK}).replace(placeholder, text, 1)


# --- Strict JSON: non-finite numbers and deep nesting are 422, never 500 -----------------------


@pytest.mark.parametrize(
    ("method", "path", "body", "where"),
    [
        ("POST", "/v1/tasks", _task_with("-1.5, 0.0", "-1.5, NaN"), "NaN at body.spec.ds.A[0][1]"),
        (
            "PUT",
            "/v1/tasks/0123",
            _task_with("0.35]", "-Infinity]"),
            "-Infinity at body.spec.ds.attractor[2]",
        ),
        ("PUT", "/v1/robots/arm1/gains", '{"capacity_J": Infinity}', "Infinity at body.capacity_J"),
        ("PUT", "/v1/robots/arm1/task", '{"task_id": NaN}', "NaN at body.task_id"),
        (
            "POST",
            "/v1/robots/arm1/perturbations",
            '{"limits": {"max_force_N": 1e999}}',
            "1e999 at body.limits.max_force_N",
        ),
        (
            "POST",
            "/v1/robots/arm1/perturbations/s1/pulses",
            '{"force_N": [1.0, -1E400, 0.0], "duration_s": 1.0}',
            "-1E400 at body.force_N[1]",
        ),
    ],
)
def test_a_non_finite_number_in_a_body_is_422_naming_it_and_where(
    client: TestClient, method: str, path: str, body: str, where: str
) -> None:
    response = client.request(method, path, content=body, headers=JSON)
    assert response.status_code == 422, response.text
    assert response.json() == {
        "detail": f"body: non-finite number {where}; JSON numbers must be finite"
    }


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH + 1, 100_000])
def test_a_body_nested_too_deep_is_422(client: TestClient, depth: int) -> None:
    response = client.post("/v1/tasks", content="[" * depth + "]" * depth, headers=JSON)
    assert response.status_code == 422, response.text
    assert response.json() == {
        "detail": f"body: arrays and objects nested deeper than {MAX_JSON_DEPTH} levels; at "
        f"most {MAX_JSON_DEPTH} are accepted"
    }


def test_a_body_nested_as_deep_as_accepted_reaches_the_app(client: TestClient) -> None:
    depth = MAX_JSON_DEPTH
    response = client.post("/v1/tasks", content="[" * depth + "]" * depth, headers=JSON)
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "model_attributes_type"  # FastAPI's own


# --- Ids end where the string ends ------------------------------------------------------------


def test_a_robot_id_ending_in_a_newline_is_422(client: TestClient) -> None:
    response = client.get("/v1/robots/a%0A/status")
    assert response.status_code == 422, response.text
    assert response.json() == {
        "detail": "robot id: expected 1-64 characters from A-Z a-z 0-9 _ -, got 'a\\n'"
    }


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("DELETE", "/v1/robots/arm1/perturbations/a%0A"),
        ("POST", "/v1/robots/arm1/perturbations/a%0A/pulses"),
    ],
)
def test_a_session_id_ending_in_a_newline_is_422(
    client: TestClient, method: str, path: str
) -> None:
    pulse = {"force_N": [1.0, 0.0, 0.0], "duration_s": 1.0} if method == "POST" else None
    # A well-formed session key, for the routes that take one: only the id is wrong.
    headers = {**AUTH, "X-Session-Key": "k" * 43}
    response = client.request(method, path, json=pulse, headers=headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith("session id: expected ") and detail.endswith(", got 'a\\n'"), detail


def test_the_stream_refuses_a_robot_id_ending_in_a_newline(client: TestClient) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        client.websocket_connect("/v1/robots/arm1%0A/stream") as socket_,
    ):
        socket_.receive_json()
    assert closed.value.code == 1008


# --- The token and the size, before the body is read ------------------------------------------


def _exchange(address: tuple[str, int], request: bytes) -> tuple[int, dict[str, str], Any]:
    """Send `request` (a head, and maybe part of a body) on a new connection, leave it open, and
    read the response: a server that waited for the rest would time out here."""
    with socket.create_connection(address, timeout=5.0) as connection:
        connection.sendall(request)
        response = http.client.HTTPResponse(connection)
        response.begin()
        headers = {name.lower(): value for name, value in response.getheaders()}
        return response.status, headers, json.loads(response.read())


def _head(method: str, path: str, *lines: str) -> bytes:
    return "\r\n".join([f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", *lines, "", ""]).encode()


def test_without_the_token_a_200_MB_body_is_refused_before_it_is_sent(
    make_app: MakeApp, serve: Serve
) -> None:
    address = serve(make_app())
    status, headers, body = _exchange(
        address,
        _head("POST", "/v1/tasks", "Content-Type: application/json", "Content-Length: 200000000"),
    )
    assert status == 401
    assert headers["www-authenticate"] == "Bearer"
    assert headers["connection"] == "close"  # the server reads none of what may still come
    assert body == {"detail": NO_TOKEN}


def test_a_declared_oversized_body_is_413_before_it_is_sent(
    make_app: MakeApp, serve: Serve
) -> None:
    address = serve(make_app())
    status, _headers, body = _exchange(
        address,
        _head(
            "PUT",
            "/v1/tasks/0123",
            f"Authorization: Bearer {TOKEN}",
            "Content-Type: application/json",
            "Content-Length: 200000000",
        ),
    )
    assert status == 413
    assert body == {
        "detail": "body: Content-Length 200000000 is more than the 8388608 bytes accepted"
    }


def test_a_chunked_body_is_413_as_soon_as_it_exceeds_the_limit(
    make_app: MakeApp, serve: Serve
) -> None:
    address = serve(make_app(max_body_bytes=1000))
    chunk = b"258\r\n" + b" " * 600 + b"\r\n"  # 0x258 = 600 bytes; the last chunk is never sent
    status, _headers, body = _exchange(
        address,
        _head(
            "POST",
            "/v1/tasks",
            f"Authorization: Bearer {TOKEN}",
            "Content-Type: application/json",
            "Transfer-Encoding: chunked",
        )
        + chunk
        + chunk,
    )
    assert status == 413
    assert body == {"detail": "body: more than the 1000 bytes accepted"}


def test_a_body_of_max_body_bytes_reaches_the_app(make_app: MakeApp) -> None:
    body = json.dumps({"spec": TASK}).encode()
    for limit, expected in ((len(body), 201), (len(body) - 1, 413)):
        with TestClient(make_app(max_body_bytes=limit)) as client:
            assert client.post("/v1/tasks", content=body, headers=JSON).status_code == expected


def _guard(settings: Settings, headers: list[tuple[bytes, bytes]]) -> tuple[list[Message], int]:
    """The messages `BodyGuard` sends for a POST with `headers`, and how often it called
    `receive`; its app must not run."""
    sent: list[Message] = []
    receives = 0

    async def receive() -> Message:
        nonlocal receives
        receives += 1
        return {"type": "http.request", "body": b"{}", "more_body": False}

    async def send(message: Message) -> None:
        sent.append(message)

    async def app(_scope: Scope, _receive: Receive, _send: Send) -> None:
        raise AssertionError("the app ran")

    scope = {"type": "http", "method": "POST", "path": "/v1/tasks", "headers": headers}
    asyncio.run(BodyGuard(app, settings)(scope, receive, send))
    return sent, receives


@pytest.mark.parametrize(
    ("token", "authorization", "status", "detail"),
    [
        (TOKEN, None, 401, NO_TOKEN),
        (TOKEN, f"Basic {TOKEN}", 401, NO_TOKEN),
        (TOKEN, "Bearer wrong", 403, "invalid API token"),
        (None, f"Bearer {TOKEN}", 503, "no API token configured"),
    ],
)
def test_the_guard_refuses_a_token_as_require_token_does_without_receiving(
    tmp_path: Path, token: str | None, authorization: str | None, status: int, detail: str
) -> None:
    headers = [(b"content-type", b"application/json"), (b"content-length", b"2")]
    if authorization is not None:
        headers.append((b"authorization", authorization.encode()))
    settings = Settings(database_path=tmp_path / "api.sqlite3", token=token)
    sent, receives = _guard(settings, headers)
    assert receives == 0
    assert sent[0]["status"] == status
    assert ((b"www-authenticate", b"Bearer") in sent[0]["headers"]) == (status == 401)
    assert json.loads(sent[1]["body"]) == {"detail": detail}


@needs_shared_data
def test_the_default_limit_holds_the_largest_public_ds_models_with_a_wide_margin(
    client: TestClient,
) -> None:
    paths = sorted((SHARED_DATA / "lpvDS").glob("*.yml"))
    assert paths, f"no LPV-DS models in {SHARED_DATA}"
    for path in paths:
        spec = {"name": path.stem, "ds": LPVDSSpec.from_lpvds_file(path).model_dump(mode="json")}
        body = json.dumps({"spec": spec}, indent=2).encode()
        assert 100 * len(body) < Settings().max_body_bytes, path.name
        assert client.post("/v1/tasks", content=body, headers=JSON).status_code == 201, path.name


# --- The Origin of the state stream ------------------------------------------------------------


@pytest.fixture
def origin_client(make_app: MakeApp, fake_gateway: FakeGateway) -> Iterator[TestClient]:
    """A client of an app that also admits the origin http://dash.example:8080."""
    app = make_app(allowed_origins=["http://dash.example:8080"])
    app.dependency_overrides[get_gateway] = lambda: fake_gateway
    with TestClient(app) as client:
        yield client


@pytest.mark.parametrize(
    "origin",
    [None, "http://testserver", "HTTP://TestServer:80", "http://dash.example:8080"],
)
def test_the_stream_admits_no_origin_its_own_and_the_allowed_ones(
    origin_client: TestClient, origin: str | None
) -> None:
    headers = {} if origin is None else {"Origin": origin}
    with origin_client.websocket_connect("/v1/robots/arm1/stream", headers=headers) as socket_:
        assert socket_.receive_json()["type"] == "waiting"


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "http://testserver:8080",
        "https://testserver",
        "http://dash.example",
        "null",
    ],
)
def test_the_stream_refuses_other_origins_before_accepting(
    origin_client: TestClient, origin: str
) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        origin_client.websocket_connect("/v1/robots/arm1/stream", headers={"Origin": origin}),
    ):
        pass
    assert (closed.value.code, closed.value.reason) == (1008, REFUSED_ORIGIN)


def test_a_refused_origin_is_http_403_on_a_real_server(make_app: MakeApp, serve: Serve) -> None:
    host, port = serve(make_app())
    handshake = _head(
        "GET",
        "/v1/robots/arm1/stream",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
        "Origin: http://evil.example",
    )
    with socket.create_connection((host, port), timeout=5.0) as connection:
        connection.sendall(handshake)
        status_line = connection.recv(1024).split(b"\r\n", 1)[0]
    assert status_line == b"HTTP/1.1 403 Forbidden"


@pytest.mark.parametrize("origin", ["dash.example", "http://dash.example/ui", "ftp://dash.example"])
def test_an_allowed_origin_must_be_an_origin(tmp_path: Path, origin: str) -> None:
    with pytest.raises(ValidationError, match=r"origin: expected http://host\[:port\]"):
        Settings(database_path=tmp_path / "api.sqlite3", allowed_origins=[origin])


def test_pds_api_takes_the_origins_and_the_body_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    served: list[FastAPI] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **_options: served.append(app))
    argv = ["api", "--db", str(tmp_path / "api.sqlite3"), "--token", TOKEN, "--no-zenoh-auth"]
    argv += ["--max-body-bytes"]
    argv += ["1000", "--allow-origin", "http://a.example", "--allow-origin", "https://b.example"]
    assert main(argv) == 0
    settings: Settings = served[0].state.services.settings
    assert settings.max_body_bytes == 1000
    assert settings.allowed_origins == ["http://a.example", "https://b.example"]

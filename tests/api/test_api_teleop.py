"""The browser master's WebSocket against the fake gateway: the token, the start, and hostile
messages, which get an error and change nothing while the master keeps running."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from starlette.websockets import WebSocketDisconnect

from tests.api.fakes import TOKEN, FakeGateway

PATH = "/v1/robots/arm1/teleop"


def test_a_wrong_or_missing_token_closes_the_socket_with_the_reason(client: TestClient) -> None:
    for start in ({"type": "start", "token": "wrong"}, {"type": "start"}, {"type": "handle"}):
        with client.websocket_connect(PATH) as socket:
            socket.send_text(json.dumps(start))
            message = socket.receive_json()
            assert message["type"] == "error", message
            with pytest.raises(WebSocketDisconnect) as closed:
                socket.receive_json()
            assert closed.value.code == 1008
    assert "invalid API token" in _first_error(client, {"type": "start", "token": "wrong"})


def _first_error(client: TestClient, start: dict[str, object]) -> str:
    with client.websocket_connect(PATH) as socket:
        socket.send_text(json.dumps(start))
        return str(socket.receive_json()["detail"])


def test_a_start_opens_a_teleoperation_session_and_a_stop_closes_it(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    with client.websocket_connect(PATH) as socket:
        socket.send_text(json.dumps({"type": "start", "token": TOKEN}))
        started = socket.receive_json()
        assert started["type"] == "started" and started["limits"]["teleop"]["axes"] == 3
        socket.send_text(json.dumps({"type": "handle", "position_m": [0.0, 0.05, 0.0]}))
        update = socket.receive_json()
        assert update["type"] == "teleop" and update["slave_m"] is None  # no robot answers
        socket.send_text(json.dumps({"type": "stop"}))
    (channel,) = fake_gateway.teleop_channels
    assert channel.grant.limits.teleop is not None and channel.sent
    # The API closed its session with the controller when the socket ended.
    assert fake_gateway.calls[-1][1] == "session"
    assert fake_gateway.calls[-1][2] is not None and fake_gateway.calls[-1][2]["action"] == "close"
    assert len(fake_gateway.sessions) == 0 and channel.closed


_messages = st.dictionaries(
    st.sampled_from(["type", "position_m", "token", "teleop", "extra"]),
    st.one_of(
        st.sampled_from(["handle", "start", "stop", "nope"]),
        st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=5),
        st.integers(),
        st.none(),
    ),
    max_size=4,
).map(json.dumps)
"""JSON objects: a frame that is not one closes the socket (tests/api/test_websocket_frames.py)."""


def test_hostile_messages_get_errors_and_the_master_keeps_running(client: TestClient) -> None:
    """A JSON object that is not a valid message is answered by an error, and changes
    nothing."""
    with client.websocket_connect(PATH) as socket:
        socket.send_text(json.dumps({"type": "start", "token": TOKEN}))
        assert socket.receive_json()["type"] == "started"

        @seed(20261216)
        @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
        @given(_messages)
        def refused(text: str) -> None:
            message = json.loads(text)
            if message.get("type") == "stop":
                return  # would end the session: not hostile
            socket.send_text(text)
            # A bad message is answered by an error, a valid one by nothing; the master's
            # updates go on meanwhile (20 a second).
            valid = _is_valid_handle(message)
            for _ in range(50):
                reply = socket.receive_json()
                if reply["type"] == "error":
                    assert not valid, (text, reply)
                    break
                assert reply["type"] == "teleop"
                if valid:
                    break
            else:
                pytest.fail(f"no error for {text!r}")

        refused()
        socket.send_text(json.dumps({"type": "handle", "position_m": [0.0, 0.01, 0.0]}))
        assert socket.receive_json()["type"] == "teleop"


def _is_valid_handle(message: object) -> bool:
    if not isinstance(message, dict) or set(message) != {"type", "position_m"}:
        return False
    values = message["position_m"]
    return (
        message["type"] == "handle"
        and isinstance(values, list)
        and len(values) == 3
        and all(isinstance(v, float) and abs(v) <= 0.3 for v in values)
    )

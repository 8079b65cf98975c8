"""Live routes against the fake gateway: the active task, the WebSocket state stream, pulses
through a perturbation session, the dashboard's static files and its config."""

from __future__ import annotations

import re
import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from pds.clients.sdk.rest import SESSION_KEY_HEADER as SESSION_KEY
from pds.protocol.commands import ControllerEvent
from pds.protocol.task import parse_task
from pds.server.api.deps import get_gateway
from pds.server.api.state_streams import stream_message
from tests.api.conftest import MakeApp
from tests.api.fakes import AUTH, TASK, FakeGateway, received, state_frame


def test_the_active_task_is_the_controllers(client: TestClient, fake_gateway: FakeGateway) -> None:
    response = client.get("/v1/robots/arm1/task")
    assert response.status_code == 200
    assert response.json()["task"]["ds"]["attractor"] == TASK["ds"]["attractor"]
    fake_gateway.absent.add("arm2")
    unreachable = client.get("/v1/robots/arm2/task")
    assert unreachable.status_code == 503
    assert unreachable.json()["detail"] == "controller 'arm2' unreachable"


def test_a_stream_message_carries_the_frame_and_its_tracking() -> None:
    frame = state_frame()
    frame.ee_twist[:3] = [0.1, 0.0, 0.0]
    frame.external_wrench[:3] = [3.0, 4.0, 0.0]
    frame.ds_velocity[:] = [-0.15, 0.0, 0.0]  # what the controller computed: f(x)
    message = stream_message("arm1", received(frame), "reach")
    assert message["type"] == "state" and message["task"] == "reach"
    assert message["external_force_N"] == pytest.approx(5.0)
    assert message["attractor"] == [0.55, 0.0, 0.35]
    assert message["distance_to_attractor_m"] == 0.0
    # ẋ = (0.1, 0, 0), f(x) = (−0.15, 0, 0): ‖ẋ − f‖ = 0.25.
    assert message["velocity_error_m_s"] == pytest.approx(0.25)
    assert message["passive"] is True and message["task_revision"] == 0
    assert set(message["energy"]) >= {"tank_J", "storage_J", "residual_J", "tolerance_J"}
    # The frame's own dict, with the stream's additions: one conversion of a frame.
    assert (
        message
        == {"type": "state", "robot": "arm1", "age_s": message["age_s"]}
        | {"task": "reach"}
        | frame.as_dict()
    )


def test_a_non_finite_figure_goes_out_as_null() -> None:
    frame = state_frame()
    frame.ds_velocity[0] = float("nan")
    message = stream_message("arm1", received(frame), None)
    assert message["task"] is None and message["ds_velocity"][0] is None
    assert message["velocity_error_m_s"] is None


def test_the_stream_asks_for_the_task_only_when_its_revision_changes(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    with client.websocket_connect("/v1/robots/arm1/stream") as socket:
        names = []
        for sequence in range(1, 13):
            revision = 0 if sequence <= 6 else 1
            fake_gateway.frames["arm1"] = received(state_frame(sequence, task_revision=revision))
            if sequence == 7:
                fake_gateway.tasks["arm1"] = parse_task({**TASK, "name": "other"})
            message = socket.receive_json()
            while message["type"] != "state" or message["sequence"] != sequence:
                message = socket.receive_json()
            names.append(message["task"])
    assert names == ["reach"] * 6 + ["other"] * 6
    assert fake_gateway.task_queries == 2


def test_the_stream_says_which_wire_version_the_robot_speaks(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    fake_gateway.wire_errors["arm1"] = "state frame: wire version 2; this reader reads version 3"
    with client.websocket_connect("/v1/robots/arm1/stream") as socket:
        message = socket.receive_json()
    assert message["type"] == "waiting" and "wire version 2" in message["detail"]


def test_the_stream_sends_new_frames(client: TestClient, fake_gateway: FakeGateway) -> None:
    with client.websocket_connect("/v1/robots/arm1/stream") as socket:
        assert socket.receive_json()["type"] == "waiting"
        fake_gateway.frames["arm1"] = received(state_frame(sequence=7))
        message = socket.receive_json()
        while message["type"] == "waiting":
            message = socket.receive_json()
        assert message["type"] == "state" and message["sequence"] == 7
        assert message["task"] == "reach"
        fake_gateway.frames["arm1"] = received(state_frame(sequence=8))
        message = socket.receive_json()
        assert message["sequence"] == 8  # a frame is sent once: the next message is the new one


def test_the_stream_says_when_frames_stop(client: TestClient, fake_gateway: FakeGateway) -> None:
    old = received(state_frame())
    fake_gateway.frames["arm1"] = type(old)(old.frame, time.monotonic() - 2.0)
    with client.websocket_connect("/v1/robots/arm1/stream") as socket:
        message = socket.receive_json()
        assert message["type"] == "stale" and message["age_s"] >= 2.0


def test_the_stream_refuses_an_invalid_robot_id(client: TestClient) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        client.websocket_connect("/v1/robots/bad!id/stream") as socket,
    ):
        socket.receive_json()
    assert closed.value.code == 1008


def _open_session(
    client: TestClient, max_force_N: float = 30.0, passivity: str = "off"
) -> tuple[str, dict[str, str]]:
    """A new session's id, and the headers that push through it (the token and its key)."""
    response = client.post(
        "/v1/robots/arm1/perturbations",
        json={"limits": {"max_force_N": max_force_N, "passivity": passivity}},
        headers=AUTH,
    )
    assert response.status_code == 201, response.text
    opened = response.json()
    return str(opened["session"]), {**AUTH, SESSION_KEY: opened["key"]}


def test_a_pulse_holds_the_force_then_stops(client: TestClient, fake_gateway: FakeGateway) -> None:
    session, headers = _open_session(client)
    response = client.post(
        f"/v1/robots/arm1/perturbations/{session}/pulses",
        json={"force_N": [0.0, 10.0, 0.0], "duration_s": 0.1},
        headers=headers,
    )
    assert response.status_code == 202, response.text
    assert response.json()["message_rate_hz"] == 100.0
    deadline = time.monotonic() + 2.0
    while not fake_gateway.wrenches or fake_gateway.wrenches[-1][3] != (0.0,) * 6:
        assert time.monotonic() < deadline, fake_gateway.wrenches[-3:]
        client.get("/healthz")  # lets the app's event loop run the pulse
        time.sleep(0.02)
    pushed = [w for _robot, s, key, w in fake_gateway.wrenches if s == session and any(w)]
    assert {key for _r, _s, key, _w in fake_gateway.wrenches} == {headers[SESSION_KEY]}
    assert pushed and all(w == (0.0, 10.0, 0.0, 0.0, 0.0, 0.0) for w in pushed)
    # 0.1 s at 100 Hz: about 10 messages (the loop may run a little late, never early).
    assert 3 <= len(pushed) <= 12


@pytest.mark.parametrize(
    ("body", "code", "detail"),
    [
        ({"force_N": [0.0, 40.0, 0.0], "duration_s": 1.0}, 422, "above the session's limit 30 N"),
        (
            {"force_N": [0.0, 1.0, 0.0], "torque_Nm": [0.0, 0.0, 6.0], "duration_s": 1.0},
            422,
            "torque_Nm: norm 6 N m above the session's limit 5 N m",
        ),
        ({"force_N": [0.0, 1.0], "duration_s": 1.0}, 422, None),
        ({"force_N": [0.0, 1.0, 0.0], "duration_s": 0.0}, 422, None),
        ({"force_N": [0.0, 1.0, 0.0], "duration_s": 11.0}, 422, None),
        ({"force_N": [0.0, 1.0, 0.0], "duration_s": 1.0, "extra": 1}, 422, None),
    ],
)
def test_invalid_pulses_are_refused_and_send_nothing(
    client: TestClient, fake_gateway: FakeGateway, body: dict, code: int, detail: str | None
) -> None:
    session, headers = _open_session(client)
    response = client.post(
        f"/v1/robots/arm1/perturbations/{session}/pulses", json=body, headers=headers
    )
    assert response.status_code == code, response.text
    if detail is not None:
        assert detail in response.json()["detail"]
    assert fake_gateway.wrenches == []


def test_a_pulse_on_a_two_port_session_is_refused_saying_why(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    """A pulse reports no input energy, so the controller would reject every message of it."""
    session, headers = _open_session(client, passivity="enforce")
    response = client.post(
        f"/v1/robots/arm1/perturbations/{session}/pulses",
        json={"force_N": [0.0, 1.0, 0.0], "duration_s": 1.0},
        headers=headers,
    )
    assert response.status_code == 409
    assert "opened with passivity 'enforce'" in response.json()["detail"]
    assert fake_gateway.wrenches == []


def test_a_pulse_needs_an_open_session_its_key_and_the_token(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    body = {"force_N": [0.0, 1.0, 0.0], "duration_s": 1.0}
    session, headers = _open_session(client)
    _other, others = _open_session(client)
    missing = client.post(
        "/v1/robots/arm1/perturbations/0123456789abcdef/pulses", json=body, headers=headers
    )
    assert missing.status_code == 404
    assert missing.json()["detail"] == (
        "no open session '0123456789abcdef' with that key on robot 'arm1'"
    )
    path = f"/v1/robots/arm1/perturbations/{session}/pulses"
    assert client.post(path, json=body, headers=others).status_code == 404
    assert client.post(path, json=body, headers=AUTH).status_code == 422
    unauthorised = client.post(path, json=body, headers={SESSION_KEY: headers[SESSION_KEY]})
    assert unauthorised.status_code == 401
    assert fake_gateway.wrenches == []


def test_closing_a_session_stops_its_pulse(client: TestClient, fake_gateway: FakeGateway) -> None:
    session, headers = _open_session(client)
    client.post(
        f"/v1/robots/arm1/perturbations/{session}/pulses",
        json={"force_N": [5.0, 0.0, 0.0], "duration_s": 5.0},
        headers=headers,
    )
    assert (
        client.delete(f"/v1/robots/arm1/perturbations/{session}", headers=headers).status_code
        == 204
    )
    time.sleep(0.05)
    client.get("/healthz")
    count = len(fake_gateway.wrenches)
    assert fake_gateway.wrenches[-1][3] == (0.0,) * 6
    time.sleep(0.1)
    client.get("/healthz")
    assert len(fake_gateway.wrenches) == count


def test_the_dashboard_and_its_config_are_served(make_app: MakeApp) -> None:
    app = make_app(meshcat_url="http://127.0.0.1:7000/static/")
    app.dependency_overrides[get_gateway] = FakeGateway
    with TestClient(app) as client:
        assert client.get("/", follow_redirects=False).headers["location"] == "/ui/"
        page = client.get("/ui/")
        assert page.status_code == 200 and "pds dashboard" in page.text
        scripts = re.findall(r'<script src="([^"]+)"', page.text)
        assert scripts == ["plots.js", "app.js", "teleop.js", "teach.js"]
        for script in scripts:
            assert client.get(f"/ui/{script}").status_code == 200, script
        assert client.get("/v1/config").json()["meshcat_url"] == "http://127.0.0.1:7000/static/"


def _event(index: int, kind: str) -> tuple[int, ControllerEvent]:
    return index, ControllerEvent(type=kind, robot="arm1", time_s=float(index), detail=kind)


def test_recent_events_are_listed_newest_last(
    client: TestClient, fake_gateway: FakeGateway
) -> None:
    fake_gateway.events["arm1"] = [_event(i, f"e{i}") for i in range(1, 6)]
    response = client.get("/v1/robots/arm1/events", params={"limit": 2})
    assert response.status_code == 200
    assert [e["type"] for e in response.json()["data"]] == ["e4", "e5"]
    assert client.get("/v1/robots/arm2/events").json() == {"robot": "arm2", "data": [], "count": 0}
    assert client.get("/v1/robots/arm1/events", params={"limit": 0}).status_code == 422


def test_the_stream_forwards_new_events(client: TestClient, fake_gateway: FakeGateway) -> None:
    fake_gateway.events["arm1"] = [_event(1, "old")]
    fake_gateway.frames["arm1"] = received(state_frame())
    with client.websocket_connect("/v1/robots/arm1/stream") as socket:
        assert socket.receive_json()["type"] == "state"
        fake_gateway.events["arm1"].append(_event(2, "task_switched"))
        message = socket.receive_json()
        while message["type"] != "event":
            message = socket.receive_json()
        # Only the new one: the old is the REST route's.
        assert message == {
            "type": "event",
            "event": "task_switched",
            "robot": "arm1",
            "time_s": 2.0,
            "detail": "task_switched",
            "source": "controller",
        }

"""Learning over REST, on the real app (its job runner starts real learning workers): uploads,
jobs, cancellation, the time limit, a restart, and teach mode's recordings from state frames.
The whole loop with real processes (a controller, `pds api`, a taught stroke, the learned task
run on the arm) is test_api_learning_end_to_end.py."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from pds.server.api.deps import get_gateway
from pds.server.api.learning_jobs import WORKER_MODULE
from tests.api.conftest import MakeApp
from tests.api.fakes import TOKEN, FakeGateway, received, state_frame
from tests.conftest import eventually

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def spiral_strokes(dim: int = 2, samples: int = 301) -> list[list[list[float]]]:
    """Three strokes of ẋ = A x, A = [[−1.5, −1], [1, −1.5]] (a stable spiral into the
    origin), from three starts, over 3 s: x(t) = e^{−1.5 t} R(t) x₀, in closed form."""
    strokes = []
    for k, (x0, y0) in enumerate([(0.3, 0.2), (0.25, -0.15), (-0.2, 0.3)]):
        rows = []
        for t in np.linspace(0.0, 3.0, samples):
            c, s, decay = math.cos(t), math.sin(t), math.exp(-1.5 * t)
            point = [decay * (c * x0 - s * y0), decay * (s * x0 + c * y0)]
            if dim == 3:
                point.append(0.05 * (k + 1) * math.exp(-2.0 * t))
            rows.append([round(float(t), 6), *(round(v, 7) for v in point)])
        strokes.append(rows)
    return strokes


def upload(client: TestClient, name: str = "spiral", **body: Any) -> dict[str, Any]:
    response = client.post(
        "/v1/demonstrations", json={"name": name, "strokes": spiral_strokes()} | body, headers=AUTH
    )
    assert response.status_code in (200, 201), response.text
    result: dict[str, Any] = response.json()
    return result


def finished(client: TestClient, job_id: str, timeout_s: float = 90.0) -> dict[str, Any]:
    def ended() -> dict[str, Any] | None:
        job: dict[str, Any] = client.get(f"/v1/learning/jobs/{job_id}").json()
        return job if job["state"] not in ("queued", "running") else None

    found: dict[str, Any] = eventually(ended, f"job {job_id} to end", timeout_s, poll_s=0.1)
    return found


def workers(folder: Path) -> list[int]:
    """The process ids of the learning workers running now on jobs under `folder`."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            words = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue  # it ended meanwhile
        if WORKER_MODULE.encode() in words and any(str(folder).encode() in w for w in words):
            found.append(int(cmdline.parent.name))
    return found


def test_an_upload_is_stored_once_whatever_its_name(client: TestClient) -> None:
    first = client.post(
        "/v1/demonstrations", json={"name": "spiral", "strokes": spiral_strokes()}, headers=AUTH
    )
    assert first.status_code == 201, first.text
    again = client.post(
        "/v1/demonstrations", json={"name": "other", "strokes": spiral_strokes()}, headers=AUTH
    )
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    summary = first.json()
    assert (summary["strokes"], summary["samples"], summary["dim"]) == (3, 903, 2)
    listed = client.get("/v1/demonstrations").json()
    assert listed["count"] == 1 and "body" not in listed["data"][0]
    stored = client.get(f"/v1/demonstrations/{summary['id']}").json()
    assert stored["body"]["strokes"] == spiral_strokes()


@pytest.mark.parametrize(
    ("change", "detail"),
    [
        (lambda s: s[0][5].append(0.1), "stroke 1, sample 5: 4 numbers where stroke 1 has 3"),
        (lambda s: s[1].__setitem__(7, [0.0, 0.1, 0.1]), "stroke 2, sample 7: time 0 s"),
        (lambda s: s.__setitem__(2, s[2][:9]), "at least 10 items"),
        (lambda s: s[0].__setitem__(0, [0.0, 0.1]), "at least 3 items"),
    ],
)
def test_a_bad_upload_is_refused_precisely_and_stores_nothing(
    client: TestClient, change: Callable[[list[Any]], None], detail: str
) -> None:
    strokes = spiral_strokes()
    change(strokes)
    response = client.post(
        "/v1/demonstrations", json={"name": "bad", "strokes": strokes}, headers=AUTH
    )
    assert response.status_code == 422
    assert detail in response.text, response.text
    assert client.get("/v1/demonstrations").json()["count"] == 0


def test_bad_attractors_names_fields_and_tokens_are_refused(client: TestClient) -> None:
    strokes = spiral_strokes()
    for body, detail in (
        ({"attractor": [0.0, 0.0, 0.0]}, "attractor: 3 coordinates for 2-D strokes"),
        ({"name": "../etc"}, "name"),
        ({"speed": 1.0}, "speed"),
        ({"units": "inch"}, "units"),
    ):
        response = client.post(
            "/v1/demonstrations", json={"name": "s", "strokes": strokes} | body, headers=AUTH
        )
        assert response.status_code == 422 and detail in response.text, (body, response.text)
    nan = client.post(
        "/v1/demonstrations",
        content=b'{"name": "s", "strokes": [[[0, NaN, 0]]]}',
        headers=AUTH | {"Content-Type": "application/json"},
    )
    assert nan.status_code == 422 and "NaN" in nan.text
    anonymous = client.post("/v1/demonstrations", json={"name": "s", "strokes": strokes})
    assert anonymous.status_code == 401
    assert client.get("/v1/demonstrations").json()["count"] == 0


def test_a_job_learns_stores_its_task_and_is_found_again(client: TestClient) -> None:
    stored = upload(client)
    request = {"demonstrations": stored["id"], "method": "linear", "task_name": "spiral reach"}
    started = client.post("/v1/learning/jobs", json=request, headers=AUTH)
    assert started.status_code == 202, started.text
    job = finished(client, started.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["progress"] == 1.0 and job["report"]["certificate"]["holds"] is True
    assert job["report"]["metrics"]["rollouts_reach"] is True
    task = client.get(f"/v1/tasks/{job['task_id']}")
    assert task.status_code == 200 and task.json()["name"] == "spiral reach"
    assert task.json()["spec"]["ds"]["type"] == "linear"
    figure = client.get(f"/v1/learning/jobs/{job['id']}/figure")
    assert figure.status_code == 200 and figure.content.startswith(b"\x89PNG")
    again = client.post("/v1/learning/jobs", json=request | {"task_name": "x"}, headers=AUTH)
    assert again.status_code == 200 and again.json()["id"] == job["id"]
    assert client.get("/v1/tasks").json()["count"] == 1
    other_seed = client.post("/v1/learning/jobs", json=request | {"seed": 1}, headers=AUTH)
    assert other_seed.status_code == 202 and other_seed.json()["id"] != job["id"]
    finished(client, other_seed.json()["id"])


def test_a_set_that_cannot_be_learned_fails_the_job_and_stores_nothing(
    client: TestClient,
) -> None:
    strokes = spiral_strokes()
    strokes[2] = [[row[0], row[1] + 0.4, row[2]] for row in strokes[2]]  # ends 0.4 m away
    stored = upload(client, strokes=strokes)
    started = client.post(
        "/v1/learning/jobs", json={"demonstrations": stored["id"], "method": "linear"}, headers=AUTH
    )
    job = finished(client, started.json()["id"])
    assert job["state"] == "failed" and job["task_id"] is None
    assert "the strokes do not end at one point" in job["detail"], job["detail"]
    assert client.get("/v1/tasks").json()["count"] == 0
    assert client.get(f"/v1/learning/jobs/{job['id']}/figure").status_code == 404


def test_jobs_refuse_an_unknown_set_method_or_job(client: TestClient) -> None:
    unknown = client.post(
        "/v1/learning/jobs", json={"demonstrations": "0" * 32, "method": "linear"}, headers=AUTH
    )
    assert unknown.status_code == 404 and "no demonstration set" in unknown.text
    stored = upload(client)
    method = client.post(
        "/v1/learning/jobs", json={"demonstrations": stored["id"], "method": "gpr"}, headers=AUTH
    )
    assert method.status_code == 422 and "method" in method.text
    assert client.get(f"/v1/learning/jobs/{'1' * 32}").status_code == 404
    assert client.post(f"/v1/learning/jobs/{'1' * 32}/cancel", headers=AUTH).status_code == 404
    assert client.get("/v1/learning/jobs/nothex").status_code == 422
    assert client.get("/v1/learning/jobs").json()["count"] == 0


def test_a_cancelled_job_stores_nothing_kills_its_worker_and_runs_again_when_asked(
    client: TestClient, tmp_path: Path
) -> None:
    stored = upload(client)
    request = {"demonstrations": stored["id"], "method": "lpvds"}
    started = client.post("/v1/learning/jobs", json=request, headers=AUTH).json()
    eventually(lambda: workers(tmp_path), "the learning worker", 30.0, poll_s=0.05)
    cancelled = client.post(f"/v1/learning/jobs/{started['id']}/cancel", headers=AUTH)
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    eventually(lambda: not workers(tmp_path), "the worker killed", 10.0, poll_s=0.05)
    again = client.post(f"/v1/learning/jobs/{started['id']}/cancel", headers=AUTH)
    assert again.status_code == 409 and "has ended (cancelled)" in again.text
    assert client.get("/v1/tasks").json()["count"] == 0
    rerun = client.post("/v1/learning/jobs", json=request | {"method": "linear"}, headers=AUTH)
    assert rerun.status_code == 202
    resubmitted = client.post("/v1/learning/jobs", json=request, headers=AUTH)
    assert resubmitted.status_code == 202 and resubmitted.json()["id"] != started["id"]
    for job in (rerun.json(), resubmitted.json()):
        client.post(f"/v1/learning/jobs/{job['id']}/cancel", headers=AUTH)


def test_a_job_past_its_time_limit_is_stopped_and_fails_saying_so(
    make_app: MakeApp, tmp_path: Path
) -> None:
    with TestClient(make_app(learning_time_limit_s=0.5)) as client:
        stored = upload(client)
        started = client.post(
            "/v1/learning/jobs",
            json={"demonstrations": stored["id"], "method": "lpvds"},
            headers=AUTH,
        ).json()
        job = finished(client, started["id"], timeout_s=30.0)
        assert job["state"] == "failed", job
        assert "longer than its time limit of 0.5 s" in job["detail"]
        assert client.get("/v1/tasks").json()["count"] == 0
        eventually(lambda: not workers(tmp_path), "the worker killed", 10.0, poll_s=0.05)


def test_a_restart_keeps_the_sets_and_marks_running_and_queued_jobs_interrupted(
    make_app: MakeApp, tmp_path: Path
) -> None:
    with TestClient(make_app()) as client:
        stored = upload(client)
        request = {"demonstrations": stored["id"], "method": "lpvds"}
        running = client.post("/v1/learning/jobs", json=request, headers=AUTH).json()
        queued = client.post("/v1/learning/jobs", json=request | {"seed": 1}, headers=AUTH).json()
        eventually(lambda: workers(tmp_path), "the learning worker", 30.0, poll_s=0.05)
    assert not workers(tmp_path)  # the app's end killed it, and started no other
    with TestClient(make_app()) as client:
        assert client.get(f"/v1/demonstrations/{stored['id']}").status_code == 200
        for job in (running, queued):
            interrupted = client.get(f"/v1/learning/jobs/{job['id']}").json()
            assert interrupted["state"] == "interrupted", interrupted
            assert "stopped" in interrupted["detail"]
        rerun = client.post("/v1/learning/jobs", json=request, headers=AUTH)
        assert rerun.status_code == 202 and rerun.json()["id"] != running["id"]
        client.post(f"/v1/learning/jobs/{rerun.json()['id']}/cancel", headers=AUTH)


# -- teach mode -------------------------------------------------------------------------------


def _frames_along(gateway: FakeGateway, points: np.ndarray, first_sequence: int = 1000) -> None:
    """Make the fake robot's frames pass through `points`, one frame per 20 ms of its time,
    each seen by the recorder (which polls every 0.1 s)."""
    for index, point in enumerate(points):
        frame = state_frame(sequence=first_sequence + 20 * index)
        frame.ee_position[:] = point
        gateway.frames["arm1"] = received(frame)
        time.sleep(0.11)


@pytest.fixture
def gateway_client(make_app: MakeApp, fake_gateway: FakeGateway) -> Any:
    app = make_app()
    app.dependency_overrides[get_gateway] = lambda: fake_gateway
    fake_gateway.frames["arm1"] = received(state_frame(sequence=999))
    with TestClient(app) as client:
        yield client


def test_a_taught_stroke_is_recorded_from_the_frames_and_joins_its_set(
    gateway_client: TestClient, fake_gateway: FakeGateway
) -> None:
    client = gateway_client
    started = client.post("/v1/robots/arm1/recording", json={"name": "taught"}, headers=AUTH)
    assert started.status_code == 201, started.text
    twice = client.post("/v1/robots/arm1/recording", json={"name": "taught"}, headers=AUTH)
    assert twice.status_code == 409 and "recorded already" in twice.text
    line = np.linspace([0.6, 0.1, 0.4], [0.5, 0.0, 0.4], 12)
    _frames_along(fake_gateway, line)
    assert client.get("/v1/robots/arm1/recording").json()["samples"] == 12
    stopped = client.post("/v1/robots/arm1/recording/stop", headers=AUTH)
    assert stopped.status_code == 200, stopped.text
    taught = stopped.json()
    assert (taught["strokes"], taught["samples"], taught["dim"]) == (1, 12, 3)
    body = client.get(f"/v1/demonstrations/{taught['id']}").json()["body"]
    assert np.allclose([row[1:] for row in body["strokes"][0]], line)
    assert np.allclose(np.diff([row[0] for row in body["strokes"][0]]), 0.02)
    # A second stroke joins the same set.
    client.post("/v1/robots/arm1/recording", json={"set_id": taught["id"]}, headers=AUTH)
    _frames_along(fake_gateway, line[::-1] * 0.9, first_sequence=2000)
    joined = client.post("/v1/robots/arm1/recording/stop", headers=AUTH).json()
    assert joined["id"] == taught["id"] and joined["strokes"] == 2
    assert joined["content_hash"] != taught["content_hash"]


def test_a_short_or_discarded_recording_stores_nothing(
    gateway_client: TestClient, fake_gateway: FakeGateway
) -> None:
    client = gateway_client
    client.post("/v1/robots/arm1/recording", json={"name": "short"}, headers=AUTH)
    _frames_along(fake_gateway, np.linspace([0.6, 0.1, 0.4], [0.5, 0.0, 0.4], 3))
    short = client.post("/v1/robots/arm1/recording/stop", headers=AUTH)
    assert short.status_code == 422 and "3 samples, fewer than 10" in short.text
    client.post("/v1/robots/arm1/recording", json={"name": "discarded"}, headers=AUTH)
    assert client.delete("/v1/robots/arm1/recording", headers=AUTH).status_code == 204
    assert client.post("/v1/robots/arm1/recording/stop", headers=AUTH).status_code == 404
    assert client.get("/v1/demonstrations").json()["count"] == 0
    for body, code, detail in (
        ({"name": "x", "set_id": "0" * 32}, 422, "either set_id"),
        ({}, 422, "either set_id"),
        ({"set_id": "0" * 32}, 404, "no demonstration set"),
    ):
        response = client.post("/v1/robots/arm1/recording", json=body, headers=AUTH)
        assert response.status_code == code and detail in response.text, response.text
    absent = client.post("/v1/robots/arm9/recording", json={"name": "x"}, headers=AUTH)
    assert absent.status_code == 404 and "no state from robot 'arm9'" in absent.text

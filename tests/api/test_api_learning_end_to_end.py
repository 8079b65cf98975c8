"""Teach, learn and run, with real processes: `pds controller` (MuJoCo) and `pds api`, over
HTTP and Zenoh. The arm is pushed away three ways through a perturbation session; each return
to the attractor is recorded in teach mode as a stroke; the set is learned over REST by LPV-DS
in the API's learning worker; the learned task runs on the arm, passively.

(The same loop through the dashboard's teleoperation pad, in a real browser, is the
dashboard's test.)"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from pds.clients.sdk.rest import SESSION_KEY_HEADER
from tests.conftest import REPO_ROOT, Credentials, eventually, running_api, running_controller

ROBOT = "arm1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
TOKEN = "learning-end-to-end-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PUSHES_N = ([0.0, 20.0, 0.0], [0.0, -20.0, 0.0], [0.0, 0.0, 20.0])
RETURN_S = 3.0
"""How long each return is recorded: the task's DS (ẋ = −(x − x*), a 1 s time constant) is
within 5 % of its way back by then."""


@pytest.fixture
def api(tmp_path: Path, credentials: Credentials) -> Iterator[httpx.Client]:
    with (
        running_controller(ROBOT, TASK, credentials) as (endpoint, _process),
        running_api(endpoint, credentials, tmp_path, TOKEN) as (base, _api),
        httpx.Client(base_url=base, timeout=10.0) as client,
    ):
        eventually(
            lambda: client.get(f"/v1/robots/{ROBOT}/state").status_code == 200,
            "the API's first state frame",
            30.0,
            poll_s=0.1,
        )
        yield client


def _position(api: httpx.Client) -> np.ndarray:
    return np.asarray(api.get(f"/v1/robots/{ROBOT}/state").json()["ee_position"])


def _pusher(api: httpx.Client) -> Callable[[list[float]], None]:
    """A perturbation session; push(force) holds `force` [N] on the arm for 0.5 s."""
    opened = api.post(
        f"/v1/robots/{ROBOT}/perturbations",
        json={"limits": {"max_force_N": 30.0, "energy_budget_J": 50.0, "ttl_s": 120.0}},
        headers=AUTH,
    )
    assert opened.status_code == 201, opened.text
    session, key = opened.json()["session"], opened.json()["key"]

    def push(force: list[float]) -> None:
        pushed = api.post(
            f"/v1/robots/{ROBOT}/perturbations/{session}/pulses",
            json={"force_N": force, "duration_s": 0.5},
            headers=AUTH | {SESSION_KEY_HEADER: key},
        )
        assert pushed.status_code == 202, pushed.text
        time.sleep(0.6)  # the push ends

    return push


def _teach(api: httpx.Client, push: Callable[[list[float]], None]) -> dict[str, Any]:
    """Three pushed-away returns, recorded into one set: its summary."""
    taught: dict[str, Any] = {}
    for force in PUSHES_N:
        push(force)
        which = {"set_id": taught["id"]} if taught else {"name": "pushed returns"}
        started = api.post(f"/v1/robots/{ROBOT}/recording", json=which, headers=AUTH)
        assert started.status_code == 201, started.text
        time.sleep(RETURN_S)
        stopped = api.post(f"/v1/robots/{ROBOT}/recording/stop", headers=AUTH)
        assert stopped.status_code == 200, stopped.text
        taught = stopped.json()
    return taught


def test_returns_taught_on_the_running_arm_are_learned_over_rest_and_run_passively(
    api: httpx.Client,
) -> None:
    attractor = np.asarray(api.get(f"/v1/robots/{ROBOT}/state").json()["attractor"])
    eventually(
        lambda: np.linalg.norm(_position(api) - attractor) < 5e-3, "the arm at rest", 20.0, 0.1
    )
    push = _pusher(api)
    taught = _teach(api, push)
    assert taught["strokes"] == 3 and taught["dim"] == 3
    # About 50 frames a second for RETURN_S each.
    assert 3 * 40 * RETURN_S <= taught["samples"] <= 3 * 55 * RETURN_S, taught

    started = api.post(
        "/v1/learning/jobs",
        json={"demonstrations": taught["id"], "method": "lpvds", "task_name": "taught"},
        headers=AUTH,
    )
    assert started.status_code == 202, started.text
    job = eventually(
        lambda: (
            (j := api.get(f"/v1/learning/jobs/{started.json()['id']}").json())["state"]
            not in ("queued", "running")
            and j
        ),
        "the learning job's end",
        120.0,
        0.2,
    )
    assert job["state"] == "succeeded", job
    report = job["report"]
    assert report["certificate"]["holds"] and report["metrics"]["rollouts_reach"], report
    learned_attractor = np.asarray(report["demonstrations"]["attractor_m"])
    assert np.linalg.norm(learned_attractor - attractor) < 0.01, learned_attractor

    # Start the learned task away from its attractor: push, then switch while it returns.
    push([0.0, 14.0, 14.0])
    away = np.linalg.norm(_position(api) - learned_attractor)
    assert away > 0.02, away
    switched = api.put(f"/v1/robots/{ROBOT}/task", json={"task_id": job["task_id"]}, headers=AUTH)
    assert switched.status_code == 200, switched.text
    assert switched.json()["mode"] == "running", switched.json()
    eventually(
        lambda: np.linalg.norm(_position(api) - learned_attractor) < 5e-3,
        "the arm at the learned attractor",
        20.0,
        0.1,
    )
    energy = api.get(f"/v1/robots/{ROBOT}/energy").json()
    assert energy["passive"] is True, energy

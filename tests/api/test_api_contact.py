"""A contact task end to end: `pds controller --scene table` and `pds api` as real processes; the
polishing task of examples/ submitted over REST to the running controller, its force setpoint
changed live, and the measured normal force following it in the state stream."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from tests.conftest import REPO_ROOT, Credentials, eventually, running_api, running_controller

ROBOT = "arm1"
TOKEN = "contact-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
POLISH = REPO_ROOT / "examples" / "tasks" / "polish_table.yaml"
HOVER = {
    "name": "hover",
    "ds": {
        "type": "linear",
        "A": [[-2.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -2.0]],
        "attractor": [0.6, -0.1, 0.27],
    },
    "start": {"position_m": [0.6, -0.1, 0.27]},
}


@contextlib.contextmanager
def hovering_over_the_table(tmp_path: Path, credentials: Credentials) -> Iterator[httpx.Client]:
    """A controller hovering 5 cm above the table of its scene, and the API connected to it
    (an HTTP client of it, once a state frame has come)."""
    hover = tmp_path / "hover.yaml"
    hover.write_text(yaml.safe_dump(HOVER))
    with (
        running_controller(ROBOT, hover, credentials, "--scene", "table") as (endpoint, _),
        running_api(endpoint, credentials, tmp_path, TOKEN) as (base, _process),
        httpx.Client(base_url=base, timeout=10.0) as client,
    ):
        eventually(
            lambda: (r := client.get(f"/v1/robots/{ROBOT}/state")).status_code == 200 and r.json(),
            "a state frame",
            20.0,
            0.05,
        )
        yield client


def switch_to_polishing(api: httpx.Client) -> None:
    """Store the polishing task of examples/ over REST and switch the robot to it."""
    spec: dict[str, Any] = yaml.safe_load(POLISH.read_text())
    created = api.post("/v1/tasks", json={"spec": spec}, headers=AUTH)
    assert created.status_code == 201, created.text
    switched = api.put(
        f"/v1/robots/{ROBOT}/task", json={"task_id": created.json()["id"]}, headers=AUTH
    )
    assert switched.status_code == 200, switched.text


@pytest.fixture
def api(tmp_path: Path, credentials: Credentials) -> Iterator[httpx.Client]:
    with hovering_over_the_table(tmp_path, credentials) as client:
        yield client


def _mean_normal_force(api: httpx.Client, seconds: float = 1.0) -> float:
    """The measured normal force averaged over the state frames of `seconds` [N]."""
    values: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        state = api.get(f"/v1/robots/{ROBOT}/state").json()
        if state["normal_force_N"] is not None:
            values.append(state["normal_force_N"])
        time.sleep(0.02)
    return sum(values) / len(values) if values else float("nan")


def _pressing(api: httpx.Client, force_N: float, timeout_s: float = 20.0) -> float:
    """Wait until the measured normal force averages within 1.5 N of `force_N`; that mean."""
    found: dict[str, float] = {}

    def near() -> bool:
        found["mean"] = _mean_normal_force(api)
        return abs(found["mean"] - force_N) < 1.5

    eventually(near, f"a normal force of {force_N:g} N", timeout_s, poll_s=0.0)
    return found["mean"]


def test_a_contact_task_over_rest_presses_and_follows_its_live_setpoint(
    api: httpx.Client,
) -> None:
    gains = f"/v1/robots/{ROBOT}/gains"
    # A force setpoint asked of a task that has no surface: a clear refusal, nothing changed.
    refused = api.put(gains, json={"contact_force_N": 10.0}, headers=AUTH)
    assert refused.status_code in (409, 422), refused.text
    assert "no contact section" in refused.text
    state = api.get(f"/v1/robots/{ROBOT}/state").json()
    assert state["normal_force_desired_N"] is None

    switch_to_polishing(api)
    first = _pressing(api, 10.0)
    state = api.get(f"/v1/robots/{ROBOT}/state").json()
    assert state["normal_force_desired_N"] == pytest.approx(10.0, abs=0.1)
    assert state["contact_wrench"][2] > 5.0  # the table pushes the tool up

    beyond = api.put(gains, json={"contact_force_N": 101.0}, headers=AUTH)
    assert beyond.status_code == 422, beyond.text
    changed = api.put(gains, json={"contact_force_N": 20.0}, headers=AUTH)
    assert changed.status_code == 200, changed.text
    second = _pressing(api, 20.0)
    assert second > first + 7.0
    task = api.get(f"/v1/robots/{ROBOT}/task").json()["task"]
    assert task["contact"]["force_N"] == 20.0

    energy = api.get(f"/v1/robots/{ROBOT}/energy").json()
    assert energy["passive"] is True, energy

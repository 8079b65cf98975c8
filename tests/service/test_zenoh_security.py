"""Zenoh authentication and access control, with real processes: a controller and `pds api`
run as `pds up` runs them, and raw Zenoh scripts (no pds client code) try what an attacker on
the network would.

Findings 5 and 7: with no credential, a 10-line raw-Zenoh script opened a 200 N / 1000 J / 24 h
session and pushed the arm 0.94 m; fake state frames, a fake fault event and a fake robot made
by another process were served by the API.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from pds.clients.deploy.launcher import free_port
from pds.protocol import keys
from tests.conftest import (
    REPO_ROOT,
    Credentials,
    api_client,
    controller_credentials,
    run_pds,
    running_controller,
)
from tests.service.impersonator import impersonate
from tests.service.peer import ROBOT, Peer

TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
TOKEN = "security-test-token"
FAKE_SEQUENCE = 987_654_321
OTHER = "arm2"
"""Another robot of the deployment: its controller's credentials are in the dictionary."""


@pytest.fixture(scope="module")
def controller(credentials: Credentials) -> Iterator[str]:
    controller_credentials(credentials, OTHER)  # in the dictionary before the controller reads it
    with running_controller(ROBOT, TASK, credentials) as (endpoint, _process):
        yield endpoint


@pytest.fixture(scope="module")
def api(
    controller: str, credentials: Credentials, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[httpx.Client]:
    folder = tmp_path_factory.mktemp("security-api")
    with api_client(controller, credentials, folder, TOKEN, ROBOT) as client:
        yield client


@pytest.fixture(scope="module")
def peer(controller: str, credentials: Credentials) -> Iterator[Peer]:
    peer = Peer(controller, credentials, full_rate=False)
    peer.wait_frames(50)
    yield peer
    peer.close()


def _attack(endpoint: str, credentials_file: Path | None, password: str | None = None) -> str:
    """Run a raw-Zenoh attacker: it joins `endpoint` (with the user and password of
    `credentials_file`, or `password` instead, or as nobody), then tries to open a big session
    and push with it, to publish fake state frames, a fake fault event and a fake robot, and
    to hold the arm. Prints one JSON line of what it got back."""
    auth = ""
    identity = "anonymous"
    if credentials_file is not None:
        user = json.loads(credentials_file.read_text())
        identity = user["user"]
        secret = password if password is not None else user["password"]
        usrpwd = json.dumps({"user": user["user"], "password": secret})
        auth = f"config.insert_json5('transport/auth/usrpwd', {usrpwd!r})"
    script = textwrap.dedent(
        f"""
        import json, struct, time, zenoh
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("listen/endpoints", "[]")
        config.insert_json5("connect/endpoints", json.dumps([{endpoint!r}]))
        {auth}
        session = zenoh.open(config)
        time.sleep(1.0)
        got = {{}}
        def ask(verb, body):
            replies = session.get(f"pds/{ROBOT}/control/{{verb}}", payload=json.dumps(body),
                                  timeout=2.0)
            return [r.ok.payload.to_string() for r in replies if r.ok is not None]
        opened = ask("session/{identity}", {{"action": "open",
                                  "limits": {{"max_force_N": 200, "energy_budget_J": 1000,
                                             "ttl_s": 3600}},
                                  "seal_to": "CQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQk"}})
        got["open"] = opened
        got["hold"] = ask("hold", {{}})
        # As the operator, who lists and revokes every session: the rules drop it.
        got["as_operator"] = ask("session/operator", {{"action": "list"}})
        # Push with whatever came back, and with a made-up session; version 1 and 2 layouts.
        key = json.loads(opened[0])["grant"]["wrench_key"] if opened else "pds/{ROBOT}/wrench/x"
        for sequence in range(1, 400):
            body = struct.pack("<4sHHQd6dd", b"PDSW", 3, 0, sequence, 0.0,
                               0.0, 200.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            session.put(key, body + bytes(16))
            session.put(key, body[:80])
            time.sleep(0.002)
        # A state frame that looks right, under the robot's keys; a fault event; a robot.
        frame = bytearray(568)
        struct.pack_into("<4sHHBB2xIQdI4x", frame, 0, b"PDSS", 5, 7, 2, 0, 0, {FAKE_SEQUENCE},
                         1.0, 0)
        token = session.liveliness().declare_token("pds/fake/alive")
        for _ in range(100):
            session.put("pds/{ROBOT}/state/viz", bytes(frame))
            session.put("pds/{ROBOT}/state", bytes(frame))
            session.put("pds/fake/state/viz", bytes(frame))
            session.put("pds/{ROBOT}/events", json.dumps(
                {{"type": "fault", "robot": "{ROBOT}", "time_s": 0.0, "detail": "FAKE"}}))
            time.sleep(0.02)
        print(json.dumps(got), flush=True)
        token.undeclare()
        session.close()
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=90, check=False
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1]


def _untouched(api: httpx.Client, peer: Peer, before: np.ndarray, status_before: dict) -> None:
    """Nothing the attacker did reached the robot or the API."""
    status = api.get(f"/v1/robots/{ROBOT}/status").json()
    assert status["mode"] == "running" and status["sessions"] == []
    for count in ("rejected_wrenches", "rejected_commands", "rejects"):
        assert status[count] == status_before[count]
    assert max(abs(f.external_wrench[1]) for f in peer.frames) == 0.0
    assert all(f.sequence != FAKE_SEQUENCE for f in peer.frames)
    assert api.get(f"/v1/robots/{ROBOT}/state").json()["sequence"] != FAKE_SEQUENCE
    assert api.get("/v1/robots").json()["data"] == [ROBOT]
    assert api.get("/v1/robots/fake/state").status_code == 404
    events = api.get(f"/v1/robots/{ROBOT}/events?limit=100").json()["data"]
    assert not any(e["detail"] == "FAKE" for e in events)
    # The arm went on converging to its attractor, undisturbed.
    attractor = np.array([0.55, 0.0, 0.35])
    now = peer.frames[-1].ee_position
    assert np.linalg.norm(now - attractor) <= np.linalg.norm(before - attractor) + 1e-4


@pytest.mark.parametrize("who", ["nobody", "wrong password"])
def test_without_valid_credentials_a_raw_client_can_neither_push_nor_spoof(
    who: str, controller: str, credentials: Credentials, api: httpx.Client, peer: Peer
) -> None:
    before = peer.frames[-1].ee_position.copy()
    status = api.get(f"/v1/robots/{ROBOT}/status").json()
    if who == "nobody":
        got = _attack(controller, None)
    else:
        got = _attack(controller, credentials["perturber"], password="guessed")
    assert json.loads(got) == {
        "open": [],
        "hold": [],
        "as_operator": [],
    }  # no reply at all: not even a link
    _untouched(api, peer, before, status)


def test_a_perturbation_credential_pushes_only_through_its_own_session_and_spoofs_nothing(
    controller: str, credentials: Credentials, api: httpx.Client, peer: Peer
) -> None:
    """An authenticated perturbation client may open a session (with the controller's limits)
    but not hold the arm, not feed a session without its key, and not publish as the robot."""
    before = peer.frames[-1].ee_position.copy()
    rejects_before = api.get(f"/v1/robots/{ROBOT}/status").json()["rejects"]
    got = json.loads(_attack(controller, credentials["perturber"]))
    assert got["hold"] == []  # the access-control rules drop the query
    assert got["as_operator"] == []  # and those of a perturber asking as the operator
    (opened,) = got["open"]
    reply = json.loads(opened)
    assert reply["ok"], reply  # 200 N, 1000 J, 1 h are within the limits a session may ask
    grant = reply["grant"]
    # Its unsigned and badly signed messages were all rejected, and nothing else got through.
    status = api.get(f"/v1/robots/{ROBOT}/status").json()
    added = {k: v - rejects_before.get(k, 0) for k, v in status["rejects"].items()}
    assert {k: v for k, v in added.items() if v} == {"bad_tag": 399, "malformed": 399}
    assert [s["messages"] for s in status["sessions"]] == [0]
    assert max(abs(f.external_wrench[1]) for f in peer.frames) == 0.0
    assert api.get(f"/v1/robots/{ROBOT}/state").json()["sequence"] != FAKE_SEQUENCE
    assert api.get("/v1/robots").json()["data"] == [ROBOT]
    events = api.get(f"/v1/robots/{ROBOT}/events?limit=100").json()["data"]
    assert not any(e["detail"] == "FAKE" for e in events)
    assert grant["session"] not in json.dumps(events)  # ids stay private
    # Its key was sealed to the attacker: nothing here can read it; the operator revokes.
    assert "key" not in grant and "sealed_key" in grant
    assert peer.query("session", {"action": "revoke", "session": grant["session"]}).ok
    attractor = np.array([0.55, 0.0, 0.35])
    now = peer.frames[-1].ee_position
    assert np.linalg.norm(now - attractor) <= np.linalg.norm(before - attractor) + 1e-4


def test_another_robots_controller_credentials_speak_for_this_robot_nowhere(
    controller: str, credentials: Credentials, api: httpx.Client, peer: Peer
) -> None:
    """Finding 8: every controller shared one credential, granted every robot's keys. Now a
    process with arm2's controller credentials, let into arm1's controller (the same
    deployment's dictionary), declares itself arm1's controller: its presence, its status
    replies, its state frames and its fault event reach neither the API nor a peer, and arm1
    goes on undisturbed."""
    before = peer.frames[-1].ee_position.copy()
    status = api.get(f"/v1/robots/{ROBOT}/status").json()
    impostor, linked = impersonate(
        controller, controller_credentials(credentials, OTHER), ROBOT, OTHER, "peer"
    )
    try:
        assert linked  # authenticated: what follows is the rules' per robot
        time.sleep(1.0)  # its puts under way
        replies = [
            r.ok.payload.to_bytes()
            for r in peer.session.get(keys.control(ROBOT, "status"), timeout=3.0)
            if r.ok is not None
        ]
        assert len(replies) == 1 and b"FAKE" not in replies[0]  # arm1's own answer only
    finally:
        impostor.wait_for_exit(30)
    _untouched(api, peer, before, status)


def test_a_controller_without_credentials_refuses_to_start() -> None:
    """Authentication is the default: no credentials and no --no-zenoh-auth is an error."""
    environment = {k: v for k, v in os.environ.items() if k != "PDS_ZENOH_CREDENTIALS"}
    result = run_pds("controller", "--robot", ROBOT, env=environment)
    assert result.returncode == 2
    assert "no Zenoh credentials" in result.stderr and "--no-zenoh-auth" in result.stderr


def test_on_a_trusted_bench_it_runs_without_and_says_so() -> None:
    result = run_pds(
        "controller",
        "--robot",
        ROBOT,
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--no-zenoh-auth",
        "--lockstep",
        "--seconds",
        "0.2",
    )
    assert result.returncode == 0, result.stderr
    assert "Zenoh authentication and access control are OFF" in result.stderr

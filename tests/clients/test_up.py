"""`pds up` starts the whole local deployment, with Zenoh credentials of its own, supervises it,
and stops all of it on SIGTERM."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import umsgpack
from websockets.sync.client import connect

from pds.clients.deploy.launcher import ChildProcess, free_port, free_udp_port, launch, pds_command
from tests.conftest import eventually, needs_panda

TOKEN = "up-test-token"


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def _post(url: str) -> Any:
    request = urllib.request.Request(
        url, method="POST", data=b"{}", headers={"Authorization": f"Bearer {TOKEN}"}
    )
    request.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(request, timeout=15) as response:
        return json.loads(response.read())


def _eventually(probe: Any, what: str, timeout_s: float = 30.0) -> Any:
    return eventually(probe, what, timeout_s, poll_s=0.2, tolerate=(OSError,))


@dataclass
class _Up:
    process: ChildProcess
    base: str
    viewer: str
    zenoh_port: int
    state: Path

    @property
    def printed(self) -> str:
        return "\n".join(self.process.last_lines())

    def said(self, text: str) -> bool:
        return text in self.printed


@contextlib.contextmanager
def _up(tmp_path: Path, *extra: str) -> Iterator[_Up]:
    api_port, zenoh_port, viz_port, zmq_port = (free_port() for _ in range(4))
    state = tmp_path / "state"
    process = launch(
        "pds up",
        pds_command(
            "up",
            "--api-port",
            str(api_port),
            "--zenoh-port",
            str(zenoh_port),
            "--viz-port",
            str(viz_port),
            "--zmq-port",
            str(zmq_port),
            "--state-dir",
            str(state),
            "--no-realtime",
            *extra,
        ),
        {**os.environ, "PDS_API_TOKEN": TOKEN},
        keep_lines=10_000,  # all it prints: the tests read every line
    )
    up = _Up(
        process,
        f"http://127.0.0.1:{api_port}",
        f"http://127.0.0.1:{viz_port}/static/",
        zenoh_port,
        state,
    )
    try:
        process.wait_for_line("Ctrl-C stops everything")
        yield up
    finally:
        process.stop(timeout_s=30)


def test_up_serves_the_api_dashboard_and_viewer_and_stops_cleanly(tmp_path: Path) -> None:
    with _up(tmp_path) as up:
        printed = up.printed
        assert f"{up.base}/ui/" in printed and "API token" in printed
        assert up.viewer in printed
        assert "authenticated, access-controlled" in printed
        assert _get(f"{up.base}/healthz") == {
            "status": "ok",
            "zenoh": {"state": "connected", "mode": "peer"},
        }
        assert _get(f"{up.base}/v1/config")["meshcat_url"] == up.viewer
        with urllib.request.urlopen(f"{up.base}/ui/", timeout=5) as page:
            assert b"pds dashboard" in page.read()
        with urllib.request.urlopen(up.viewer, timeout=5) as page:
            assert b"<html" in page.read().lower()
        _eventually(lambda: _get(f"{up.base}/v1/robots")["data"] == ["arm1"], "the robot")
        # The deployment's state: private files in private folders. The robot's controller
        # has credentials of its own; none is shared between robots.
        assert stat.S_IMODE(up.state.stat().st_mode) == 0o700
        zenoh = up.state / "zenoh"
        assert stat.S_IMODE(zenoh.stat().st_mode) == 0o700
        for role in ("controller-arm1", "operator", "observer", "perturber"):
            assert stat.S_IMODE((zenoh / f"{role}.json").stat().st_mode) == 0o600
        assert not (zenoh / "controller.json").exists()
        assert stat.S_IMODE((up.state / "api.sqlite3").stat().st_mode) == 0o600
    assert up.process.returncode == 0, up.printed
    assert up.said("pds up: stopped")
    leftovers = subprocess.run(
        ["pgrep", "-f", f"tcp/127.0.0.1:{up.zenoh_port}"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert leftovers.stdout.strip() == ""


@needs_panda
def test_up_with_the_panda_runs_and_draws_the_panda(tmp_path: Path) -> None:
    """`pds up --robot-model panda`: the controller holds the Panda's home (the dashboard's
    state reads its TCP there), the robot list names its model (the dashboard's badge), and
    the visualiser, which the dashboard embeds, draws its meshes."""
    with _up(tmp_path, "--robot-model", "panda") as up:
        assert up.said("pds up: robot 'arm1' (panda) on Zenoh")
        state = _eventually(lambda: _get(f"{up.base}/v1/robots/arm1/state"), "the state")
        # The Panda's ready pose puts its TCP at (0.307, 0, 0.487) m; the iiwa14's home at 0.621.
        assert state["ee_position"] == pytest.approx([0.3069, 0.0, 0.4869], abs=2e-3)
        assert state["attractor"] == pytest.approx([0.306891, 0.0, 0.486882], abs=1e-6)
        # What the controller says it drives, as the dashboard's backend badge shows it.
        (listed,) = _get(f"{up.base}/v1/robots")["robots"]
        assert listed["backend"]["model"] == "panda"
        viewer = up.viewer.removeprefix("http://").removesuffix("/static/")
        with connect(f"ws://{viewer}/") as socket:
            objects = []
            deadline = time.monotonic() + 3.0
            while (left := deadline - time.monotonic()) > 0:
                with contextlib.suppress(TimeoutError):
                    objects.append(umsgpack.unpackb(socket.recv(timeout=left)))
        meshes = [
            c["path"]
            for c in objects
            if c.get("type") == "set_object"
            and c["path"].startswith("/meshcat/pds/arm1/links/")
            and c["object"]["geometries"][0]["type"] == "BufferGeometry"
        ]
        assert len(meshes) == 9, meshes  # link0-7 and the hand
    assert up.process.returncode == 0, up.printed


def test_up_with_the_fake_robot_drives_it_over_the_bridge(tmp_path: Path) -> None:
    """`pds up --fake-robot`: the controller drives `pds fake-robot` over the bridge, as it
    would a real arm's driver; the robot list (the dashboard's badge) says so."""
    bridge_port = free_udp_port()
    with _up(tmp_path, "--fake-robot", "--fake-robot-port", str(bridge_port)) as up:
        key = up.state / "bridge" / "key"
        assert up.said(
            f"pds up: backend    pds fake-robot over the bridge (udp 127.0.0.1:{bridge_port}), "
            f"authenticated (HMAC-SHA256), key in {key}"
        )
        # Made at start, private as the Zenoh credentials: 0600 in a 0700 folder.
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert stat.S_IMODE(key.parent.stat().st_mode) == 0o700
        listed = _eventually(lambda: _get(f"{up.base}/v1/robots")["robots"], "the robot")
        (robot,) = listed
        assert robot["backend"]["kind"] == "bridge" and robot["backend"]["simulated"] is False
        # Without a task a bridged controller starts held: a real arm does not start a motion
        # nobody asked for.
        assert robot["mode"] == "holding" and robot["hold_reason"] == "started held"
        # …and the banner says so, with what to do (issue 29: a hold must be said aloud).
        hold = "pds up: the controller HOLDS the arm (started held): press Resume"
        _eventually(lambda: up.said(hold), "the hold said after the banner")
        state = _eventually(lambda: _get(f"{up.base}/v1/robots/arm1/state"), "the state")
        assert state["mode"] == "holding"
        assert not any(name.startswith("rejected_") for name in robot["backend"]["link"])
    assert up.process.returncode == 0, up.printed


def _controller_pid(zenoh_port: int) -> int:
    found = subprocess.run(
        ["pgrep", "-f", f"controller --robot arm1 --listen tcp/127.0.0.1:{zenoh_port}"],
        capture_output=True,
        text=True,
        check=False,
    )
    pids = found.stdout.split()
    assert len(pids) == 1, pids
    return int(pids[0])


def test_a_dead_controller_is_reported_and_restarted_into_a_safe_hold(tmp_path: Path) -> None:
    """Finding 11: a killed controller took the API and the visualiser down with it, and
    nothing restarted. Now they stay up, the death shows in the robot's events, and the
    controller comes back holding, until told to resume."""
    with _up(tmp_path) as up:
        status = f"{up.base}/v1/robots/arm1/status"
        _eventually(lambda: _get(status)["mode"] == "running", "the controller")
        first = _controller_pid(up.zenoh_port)
        os.kill(first, signal.SIGKILL)

        events = f"{up.base}/v1/robots/arm1/events?limit=100"
        lost = _eventually(
            lambda: [e for e in _get(events)["data"] if e["type"] == "controller_lost"],
            "the API to report the controller gone",
        )
        assert lost[0]["source"] == "api"
        assert _get(f"{up.base}/healthz")["status"] == "ok"  # the API stayed up
        with urllib.request.urlopen(up.viewer, timeout=5) as page:  # and the visualiser
            assert page.status == 200
        _eventually(lambda: up.said("controller exited with code -9"), "pds up's report")

        back = _eventually(lambda: _get(status), "the restarted controller")
        assert _controller_pid(up.zenoh_port) != first
        assert back["mode"] == "holding"
        assert "restarted by pds up after it exited with code -9" in back["note"]
        assert _eventually(
            lambda: any(e["type"] == "controller_up" for e in _get(events)["data"]), "back"
        )
        resumed = _post(f"{up.base}/v1/robots/arm1/resume")
        assert resumed["mode"] == "running"
    assert up.said("controller is back")


def test_a_killed_simulated_controller_comes_back_where_its_arm_was(tmp_path: Path) -> None:
    """Finding 8 of issue 23: a restarted simulated arm started again from the task's start
    pose, and its clients saw the end effector jump. Now `pds up` keeps the last state frame
    and the new controller resumes from it, and says so: across the restart, a reader's frames
    go on from where they were."""
    from pds.clients.sdk.zenoh_session import open_session
    from pds.protocol import keys
    from pds.protocol.state_wire import decode_state
    from pds.protocol.transport import ZenohCredentials

    task = Path(__file__).resolve().parents[2] / "examples" / "tasks" / "linear_conservative.yaml"
    with _up(tmp_path, "--no-viz", "--task", str(task)) as up:
        state = f"{up.base}/v1/robots/arm1/state"
        observer = ZenohCredentials.load(up.state / "zenoh" / "observer.json")
        reader = open_session([], [f"tcp/127.0.0.1:{up.zenoh_port}"], observer)
        frames: list[tuple[int, np.ndarray]] = []  # (sequence, end effector [m]), 50 Hz

        def record(sample: Any) -> None:
            frame = decode_state(sample.payload.to_bytes())
            frames.append((frame.sequence, frame.ee_position))

        reader.declare_subscriber(keys.state_decimated("arm1"), record)
        try:

            def settled() -> bool:
                """At the attractor and all but still: a held arm resumed with the velocity it
                had coasts on (about 0.7 s of it), which a reader reconnecting a second later
                would count as a jump."""
                now = _get(state)
                gap = np.subtract(now["ee_position"], now["attractor"])
                return bool(
                    np.linalg.norm(gap) < 2e-3 and np.linalg.norm(now["ee_twist"][:3]) < 5e-4
                )

            _eventually(settled, "the arm at rest at its attractor")
            _eventually(lambda: len(frames) > 10, "the reader's frames")
            os.kill(_controller_pid(up.zenoh_port), signal.SIGKILL)

            def restart_index() -> int | None:
                """Where the sequence starts again: the new controller's first frame."""
                return next(
                    (i for i in range(1, len(frames)) if frames[i][0] < frames[i - 1][0]), None
                )

            restarted = _eventually(restart_index, "the restarted controller's frames")
            status = f"{up.base}/v1/robots/arm1/status"
            note = _eventually(lambda: _get(status)["note"], "the restarted controller's note")
        finally:
            reader.close()
        assert note.endswith("the simulation resumed from the arm's last published state"), note
        assert up.said("robot 'arm1': its simulation resumes from its last published state")
        jump = float(np.linalg.norm(frames[restarted][1] - frames[restarted - 1][1]))
        assert jump < 2e-3, jump  # not the 0.32 m back to the task's start pose
    assert up.process.returncode == 0, up.printed


def test_up_with_a_network_delay_puts_a_relay_between_the_controller_and_its_clients(
    tmp_path: Path,
) -> None:
    from pds.clients.sdk.relay_client import ask_relay
    from pds.clients.sdk.zenoh_session import open_session
    from pds.protocol.transport import ZenohCredentials

    relay_port = free_port()
    flags = ("--no-viz", "--relay-port", str(relay_port), "--network-delay-ms", "40")
    with _up(tmp_path, *flags, "--network-loss", "0.01") as up:
        endpoint = f"tcp/127.0.0.1:{relay_port}"
        assert up.said(f"pds up: relay      {endpoint}: delay 40 ms, jitter 0 ms, loss 0.01")
        # The API reaches the robot through the relay, and reports the relay's impairment.
        _eventually(lambda: _get(f"{up.base}/v1/robots")["data"] == ["arm1"], "the robot")
        network = _get(f"{up.base}/v1/network")
        assert network["downstream"]["spec"] == {
            "delay_s": 0.04,
            "jitter_s": 0.0,
            "loss": 0.01,
            "reorder": False,
        }
        assert network["robots"] == ["arm1"]
        # Another client joins at the printed endpoint with the deployment's credentials.
        observer = ZenohCredentials.load(up.state / "zenoh" / "observer.json")
        session = open_session([], [endpoint], observer, client=True)
        try:
            status = ask_relay(session).status
            assert status is not None and status.downstream.report.sent > 0
        finally:
            session.close()
    assert up.process.returncode == 0, up.printed

"""The dashboard in a real headless Chromium, against a real `pds up` deployment (controller
with MuJoCo, `pds viz`, `pds api`): it loads, plots live, submits and activates tasks, shows
the API's validation errors, and its push buttons move the robot. Results are checked through
the REST API, not through the page alone. A screenshot is written to test-artifacts/."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pds.clients.bench.viz import CHROMIUM_ARGS
from pds.clients.deploy.launcher import free_port, launch, pds_command
from tests.conftest import REPO_ROOT, run_pds
from tests.web.dashboard_page import answer_token_prompt, chromium_or_skip, get_json
from tests.web.teleop_pad import drag, start_and_drag

playwright_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = chromium_or_skip()
ARTIFACTS = REPO_ROOT / "test-artifacts"
TOKEN = "dashboard-test-token"
ROBOT = "arm1"


@dataclass(frozen=True)
class Deployment:
    base: str
    viewer: str
    zenoh: str
    second_robot: str
    """An endpoint the API and the visualiser also connect to, for a second controller."""
    credentials: Path
    """The deployment's Zenoh credentials folder."""


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    api_port, zenoh_port, viz_port, zmq_port, second = (free_port() for _ in range(5))
    env = dict(os.environ, PDS_API_TOKEN=TOKEN)
    state = tmp_path_factory.mktemp("dashboard")
    process = launch(
        "pds up",
        pds_command(
            "up",
            "--robot",
            ROBOT,
            "--task",
            str(REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"),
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
            "--connect",
            f"tcp/127.0.0.1:{second}",
        ),
        env,
    )
    try:
        process.wait_for_line("Ctrl-C stops everything", timeout_s=90)
        base = f"http://127.0.0.1:{api_port}"
        deadline = time.monotonic() + 20
        while not _has_state(base):
            assert time.monotonic() < deadline, "no state frame reached the API"
            time.sleep(0.2)
        yield Deployment(
            base,
            f"http://127.0.0.1:{viz_port}/static/",
            f"tcp/127.0.0.1:{zenoh_port}",
            f"tcp/127.0.0.1:{second}",
            state / "zenoh",
        )
    finally:
        process.stop(timeout_s=30)


def _has_state(base: str) -> bool:
    try:
        get_json(f"{base}/v1/robots/{ROBOT}/state")
    except OSError:
        return False
    return True


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with playwright_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: Any, deployment: Deployment) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1400, "height": 1100})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{deployment.base}/")
    page.wait_for_function("window.pdsDashboard && window.pdsDashboard.messages > 0")
    yield page
    context.close()
    assert errors == [], errors


def _samples(page: Any, plot: str) -> int:
    return int(page.get_attribute(f"#plot-{plot}", "data-samples"))


def test_the_page_loads_and_plots_update_live(page: Any, deployment: Deployment) -> None:
    assert page.title() == "pds dashboard"
    assert page.text_content("#connection") == "connected"
    assert page.input_value("#robot") == ROBOT
    before = {plot: _samples(page, plot) for plot in ("tank", "energy", "force", "tracking")}
    page.wait_for_timeout(1000)
    after = {plot: _samples(page, plot) for plot in before}
    # 25 messages a second: at least 10 new samples in one second, on every plot.
    assert all(after[plot] - before[plot] >= 10 for plot in before), (before, after)
    assert page.text_content("#task-name") == "linear_conservative"
    assert "passive" in page.text_content("#residual-value")
    assert page.text_content("#port-value") == "none"
    page.wait_for_function(
        "document.querySelector('#backend').textContent === 'mujoco · iiwa14 · simulated'"
    )
    # The 3-D view is embedded, and its page (served by pds viz) draws into a WebGL canvas.
    viewer = page.frame_locator("#viewer")
    assert page.get_attribute("#viewer", "src") == deployment.viewer
    viewer.locator("canvas").first.wait_for(timeout=15_000)
    ARTIFACTS.mkdir(exist_ok=True)
    page.wait_for_timeout(1500)  # let the viewer draw the arm
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)


def test_submitting_a_task_changes_the_robot_target(page: Any, deployment: Deployment) -> None:
    attractor = [0.5, 0.12, 0.45]
    spec = {
        "name": "browser-reach",
        "ds": {
            "type": "linear",
            "A": [[-1.5, 0, 0], [0, -1.5, 0], [0, 0, -1.5]],
            "attractor": attractor,
        },
    }
    page.fill("#task-spec", json.dumps(spec))
    page.click("#task-submit-activate")
    answer_token_prompt(page, TOKEN)
    page.wait_for_function(
        "document.querySelector('#task-message').textContent.includes('runs browser-reach')",
        timeout=15_000,
    )
    active = get_json(f"{deployment.base}/v1/robots/{ROBOT}/task")
    assert active["task"]["name"] == "browser-reach"
    assert active["task"]["ds"]["attractor"] == attractor
    stored = get_json(f"{deployment.base}/v1/tasks")["data"]
    assert "browser-reach" in [task["name"] for task in stored]
    page.wait_for_function(
        "document.querySelector('#task-name').textContent === 'browser-reach'", timeout=5_000
    )
    # The controller's event reaches the page through the API's stream, and the REST route.
    page.locator("#events li[data-event='task_switched']").first.wait_for(timeout=5_000)
    assert "browser-reach" in page.text_content("#events li[data-event='task_switched']")
    events = get_json(f"{deployment.base}/v1/robots/{ROBOT}/events")["data"]
    assert any(e["type"] == "task_switched" and "browser-reach" in e["detail"] for e in events)
    # The arm heads for the new attractor (the DS is stable; 2 s of it closes most of 13 cm).
    deadline = time.monotonic() + 10
    while True:
        position = np.asarray(get_json(f"{deployment.base}/v1/robots/{ROBOT}/state")["ee_position"])
        if np.linalg.norm(position - attractor) < 0.02:
            break
        assert time.monotonic() < deadline, f"the arm is at {position}, not near {attractor}"
        time.sleep(0.2)


def test_an_invalid_task_shows_the_api_error(page: Any, deployment: Deployment) -> None:
    tasks_before = get_json(f"{deployment.base}/v1/tasks")["count"]
    invalid = {
        "name": "bad",
        "ds": {"type": "linear", "A": [[-1, 0, 0], [0, -1, 0], [0, 0, -1]], "attractor": [0, 0]},
    }
    page.fill("#task-spec", json.dumps(invalid))
    page.click("#task-submit")
    answer_token_prompt(page, TOKEN)  # a new page: the token is asked for once
    error = page.locator("#task-error")
    error.wait_for(state="visible", timeout=10_000)
    text = error.text_content()
    assert text.startswith("422: ")
    assert "attractor: expected 3 entries" in text
    assert get_json(f"{deployment.base}/v1/tasks")["count"] == tasks_before
    page.fill("#task-spec", "{not json")
    page.click("#task-submit")
    page.wait_for_function(
        "document.querySelector('#task-error').textContent.startsWith('not JSON')"
    )


def test_a_push_button_moves_the_robot(page: Any, deployment: Deployment) -> None:
    state_url = f"{deployment.base}/v1/robots/{ROBOT}/state"
    start = np.asarray(get_json(state_url)["ee_position"])
    page.fill("#push-force", "20")
    page.fill("#push-duration", "1.5")
    page.click("button.push[data-axis='1'][data-sign='-1']")
    answer_token_prompt(page, TOKEN)  # a new page: the token is asked for once
    page.wait_for_function(
        "document.querySelector('#push-message').textContent.startsWith('pushing')",
        timeout=10_000,
    )
    deadline = time.monotonic() + 5
    largest_force, largest_shift = 0.0, 0.0
    while time.monotonic() < deadline:
        state = get_json(state_url)
        largest_force = max(largest_force, float(np.linalg.norm(state["external_wrench"][:3])))
        shift = float(start[1] - state["ee_position"][1])
        largest_shift = max(largest_shift, shift)
        # Wait for the full 20 N as well as the motion: the arm can move 1 cm before the
        # state shows the whole force (CI saw 15.3 N at that moment).
        if largest_force > 20.0 - 1e-6 and largest_shift > 0.01:
            break
        time.sleep(0.05)
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-push.png"), full_page=True)
    assert largest_force == pytest.approx(20.0, abs=1e-6), largest_force
    assert largest_shift > 0.01, f"the arm moved {largest_shift:.4f} m along −y"
    energy = get_json(f"{deployment.base}/v1/robots/{ROBOT}/energy")
    assert energy["passive"], energy
    # Once the 1.5 s pulse is over, the message says so (it said "pushing" for good, before).
    page.wait_for_function(
        "document.querySelector('#push-message').textContent.startsWith('pushed ')",
        timeout=10_000,
    )


def test_a_second_robot_appears_and_can_be_watched(page: Any, deployment: Deployment) -> None:
    # A robot started by hand joins with its own controller credentials, added to the set.
    added = run_pds("credentials", str(deployment.credentials), "--robot", "arm2")
    assert added.returncode == 0, added.stderr
    second = launch(
        "the second controller",
        pds_command(
            "controller",
            "--robot",
            "arm2",
            "--task",
            str(REPO_ROOT / "examples" / "tasks" / "linear_rotational.yaml"),
            # The endpoint `pds up --connect` named: the API and the visualiser connect to it
            # (the topology is explicit, and peers do not relay for others).
            "--listen",
            deployment.second_robot,
            "--zenoh-credentials",
            str(deployment.credentials / "controller-arm2.json"),
        ),
    )
    try:
        page.wait_for_function(
            "[...document.querySelectorAll('#robot option')].map(o => o.value).includes('arm2')",
            timeout=20_000,
        )
        page.select_option("#robot", "arm2")
        page.wait_for_function(
            "document.querySelector('#task-name').textContent === 'linear_rotational'",
            timeout=10_000,
        )
        assert page.text_content("#connection") == "connected"
    finally:
        second.stop()
    # Gone from the network: the dashboard says the stream went stale.
    page.wait_for_function(
        "['stale', 'disconnected'].includes(document.querySelector('#connection').dataset.state)",
        timeout=10_000,
    )


def test_gain_controls_send_a_schedule_and_hold_resume_work(
    page: Any, deployment: Deployment
) -> None:
    # The form starts at the running task's gains (issue 29: it said 100/100, and "Send"
    # unedited changed the robot's).
    running = get_json(f"{deployment.base}/v1/robots/{ROBOT}/task")["task"]["controller"]
    lambdas = running["lambdas_Ns_per_m"]
    page.wait_for_function(
        f"Number(document.querySelector('#lambda1').value) === {lambdas[0]} && "
        f"Number(document.querySelector('#lambda2').value) === {lambdas[-1]}",
        timeout=10_000,
    )
    page.fill("#lambda1", "40")
    page.fill("#lambda2", "150")
    page.fill("#gain-ramp", "1")
    page.click("#gains")
    answer_token_prompt(page, TOKEN)
    page.wait_for_function(
        "document.querySelector('#gains-message').textContent.startsWith('gains ramp')",
        timeout=15_000,
    )
    controller = get_json(f"{deployment.base}/v1/robots/{ROBOT}/task")["task"]["controller"]
    points = controller["schedule"]["points"]
    assert controller["schedule"]["variable"] == "time"
    assert [p["at"] for p in points] == [0.0, 1.0]
    assert points[-1]["lambdas_Ns_per_m"] == [40.0, 150.0, 150.0]
    page.click("#hold")
    page.wait_for_function(
        "document.querySelector('#robot-message').textContent.endsWith('holding')",
        timeout=10_000,
    )
    assert get_json(f"{deployment.base}/v1/robots/{ROBOT}/status")["mode"] == "holding"
    page.click("#resume")
    page.wait_for_function(
        "document.querySelector('#robot-message').textContent.endsWith('running')",
        timeout=15_000,
    )
    assert get_json(f"{deployment.base}/v1/robots/{ROBOT}/status")["mode"] == "running"


def test_the_browser_master_drags_the_end_effector_through_the_wave_channel(
    page: Any, deployment: Deployment
) -> None:
    """A scripted drag on the teleoperation pad: the robot follows through the passive wave
    channel (the API runs the master's end), and the page shows the reflected force, the
    channel's energy and the coordination error."""
    page.evaluate(f"window.pdsDashboard.token = {json.dumps(TOKEN)}")
    before = np.asarray(get_json(f"{deployment.base}/v1/robots/{ROBOT}/state")["ee_position"])
    start_and_drag(page, 0.06)
    handle_y = page.evaluate("window.pdsTeleop.handle[1]")
    assert abs(handle_y - 0.06) < 0.002
    page.wait_for_function("window.pdsTeleop.last.slave_m[1] > 0.01", timeout=10_000)
    page.wait_for_timeout(1500)
    last = page.evaluate("window.pdsTeleop.last")
    assert last["stored_energy_J"] >= 0.0
    assert last["reflected_N"][1] > 0.1, last  # the master feels the robot resist
    assert last["error_m"] is not None and last["error_m"] < 0.06
    assert "N" in page.text_content("#teleop-force") and "mm" in page.text_content("#teleop-error")
    assert page.evaluate("window.pdsTeleop.errors") == []
    # Checked through the REST API: the arm moved along +y, and the session is the API's.
    after = np.asarray(get_json(f"{deployment.base}/v1/robots/{ROBOT}/state")["ee_position"])
    assert after[1] - before[1] > 0.01, (before, after)
    status = get_json(f"{deployment.base}/v1/robots/{ROBOT}/status")
    labels = [s["label"] for s in status["sessions"]]
    assert "browser master" in labels
    page.click("#teleop-stop")
    deadline = time.monotonic() + 5
    while "browser master" in [
        s["label"] for s in get_json(f"{deployment.base}/v1/robots/{ROBOT}/status")["sessions"]
    ]:
        assert time.monotonic() < deadline, "stopping did not close the session"
        time.sleep(0.1)
    assert get_json(f"{deployment.base}/v1/robots/{ROBOT}/energy")["passive"]


def test_strokes_taught_with_the_pad_are_learned_and_run_on_the_arm(
    page: Any, deployment: Deployment
) -> None:
    """Teach mode in the browser: three strokes, each the pad's handle dragged back to the
    centre from a side while the end effector is recorded; LPV-DS learned from them in the
    API's worker; its certificate, metrics and figure shown; the learned task run on the arm.
    Checked through the REST API."""
    page.evaluate(f"window.pdsDashboard.token = {json.dumps(TOKEN)}")
    page.fill("#teach-name", "pad strokes")
    page.click("#teleop-start")
    page.wait_for_function("window.pdsTeleop.started", timeout=10_000)
    for stroke, side in enumerate(((0.07, 0.0), (0.0, 0.07), (-0.06, 0.04)), start=1):
        drag(page, (0.0, 0.0), side, steps=6)
        page.wait_for_timeout(1000)  # the arm follows out
        page.click("#teach-record")
        page.wait_for_function("window.pdsTeach.recording", timeout=5_000)
        drag(page, side, (0.0, 0.0), steps=12)
        page.wait_for_timeout(2000)  # the arm follows back, and settles
        page.click("#teach-stop")
        page.wait_for_function(
            f"window.pdsTeach.set && window.pdsTeach.set.strokes === {stroke}", timeout=5_000
        )
    page.click("#teleop-stop")
    taught = page.evaluate("window.pdsTeach.set")
    assert taught["strokes"] == 3 and taught["dim"] == 3, taught
    stored = get_json(f"{deployment.base}/v1/demonstrations/{taught['id']}")
    starts = np.array([stroke[0][1:] for stroke in stored["body"]["strokes"]])
    ends = np.array([stroke[-1][1:] for stroke in stored["body"]["strokes"]])
    # Each stroke came back from its side of the pad to about where the others ended.
    assert np.linalg.norm(starts - ends, axis=1).min() > 0.005, (starts, ends)
    assert np.linalg.norm(ends - ends.mean(axis=0), axis=1).max() < 0.005, ends

    page.select_option("#learn-method", "lpvds")
    page.click("#learn-start")
    page.wait_for_function(
        "window.pdsTeach.job && !['queued', 'running'].includes(window.pdsTeach.job.state)",
        timeout=120_000,
    )
    job = page.evaluate("window.pdsTeach.job")
    assert job["state"] == "succeeded", job
    assert "holds" in page.text_content("#learn-certificate")
    assert "every rollout reaches x*" in page.text_content("#learn-metrics")
    page.wait_for_function(
        "document.getElementById('learn-figure').complete && "
        "document.getElementById('learn-figure').naturalWidth > 0",
        timeout=10_000,
    )
    page.screenshot(path=str(ARTIFACTS / "dashboard-teach.png"), full_page=True)

    page.click("#learn-run")
    page.wait_for_function(
        "document.getElementById('teach-message').textContent.includes('runs')", timeout=15_000
    )
    active = get_json(f"{deployment.base}/v1/robots/{ROBOT}/task")["task"]
    assert active["name"].startswith("learned_lpvds"), active["name"]
    attractor = np.asarray(job["report"]["demonstrations"]["attractor_m"])
    deadline = time.monotonic() + 20
    while True:
        state = get_json(f"{deployment.base}/v1/robots/{ROBOT}/state")
        if np.linalg.norm(np.asarray(state["ee_position"]) - attractor) < 0.005:
            break
        assert time.monotonic() < deadline, (state["ee_position"], attractor)
        time.sleep(0.2)
    assert get_json(f"{deployment.base}/v1/robots/{ROBOT}/energy")["passive"]

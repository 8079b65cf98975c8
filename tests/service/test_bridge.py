"""The controller and a robot driver as separate processes over the bridge protocol: `pds
controller --backend bridge` and `pds fake-robot` (MuJoCo behind UDP), on loopback
(authentication: test_bridge_auth.py).

- A task runs to its attractor, the audit holds on every interval, and the path matches the
  in-process MuJoCo backend's within the bounds stated in docs/bridge.md.
- Kill the controller: the driver's watchdog holds on its first period past its 5 ms (measured
  on the shared CLOCK_MONOTONIC). Kill the driver: the controller reports a hold within its
  stale limit's ticks. A restarted controller is followed by the driver and drives again.
- A 50 ms stall of the link: neither side's torque moves faster than the rate limit; the
  controller reports the hold, and a resume brings the arm back to its attractor.
- A power cut: the controller holds, says why, and refuses to resume.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from pds.clients.bench.bridge_loop import kill_the_controller, kill_the_driver
from pds.clients.deploy.launcher import launch
from pds.clients.sdk.fleet import ControllerRefusedError
from pds.clients.sdk.robot_link import RobotLink
from pds.protocol.commands import ControllerStatus, SessionLimits
from pds.protocol.perturbation import PerturbationFile
from pds.protocol.state_wire import StateFrame
from pds.protocol.task import load_task
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend
from tests.conftest import needs_panda
from tests.service.bridged import (
    RATE_LIMIT_NM_PER_S,
    RELAXED_MS,
    ROBOT,
    TASK,
    bridged,
    frames_until,
    problem,
    until,
)

WATCHDOG_MS = 5
STALE_MS = 5.0
KILL_STALE_MS = 100.0
"""The stale limit of the driver-kill test: its check is the count of ticks, whatever the limit,
and a stall of a loaded 2-core machine can hold the controller before the kill (three attempts
in a row at 5 ms once, and at 20 ms once, in fresh-clone runs). `pds bench bridge` measures the
5 ms figure (docs/bridge.md)."""
PERIOD_MS = 1.0


def _wait_for(
    link: RobotLink, mode: str, timeout_s: float = 10.0
) -> tuple[StateFrame, ControllerStatus]:
    """The first frame in `mode`, and the first status in it (swapped in a few ticks later)."""
    started = time.monotonic()
    for frame in link.states(decimated=False, keep=1):
        if frame.mode == mode:
            while (status := link.status()).mode != mode:
                assert time.monotonic() - started < timeout_s, status
                time.sleep(0.01)
            return frame, status
        if time.monotonic() - started > timeout_s:
            break
    raise AssertionError(f"no {mode} frame within {timeout_s:g} s")


@pytest.mark.parametrize("robot_model", ["iiwa14", pytest.param("panda", marks=needs_panda)])
def test_a_task_runs_to_its_attractor_over_the_bridge_as_in_process(
    tmp_path: Path, robot_model: str
) -> None:
    seconds = 5.0
    with bridged(tmp_path, robot_model=robot_model) as run:
        frames = frames_until(run.link, seconds)
        status = run.link.status()
        controller = run.controller_report()
        driver = run.driver_report()
    assert status.backend is not None
    assert (status.backend.kind, status.backend.model, status.backend.simulated) == (
        "bridge",
        robot_model,
        False,
    )
    assert status.mode == "running" and status.passive, status.verdict_reasons
    assert all(frame.passive for frame in frames), [f.failed_checks for f in frames][-1]
    assert frames[-1].distance_to_attractor_m < 0.005

    task = load_task(TASK)
    local = run_lockstep(
        task,
        PerturbationFile(),
        seconds,
        MujocoBackend.for_robot(robot_model),
        RobotModel.for_robot(robot_model),
    )
    path = local.log.data["ee_position"]
    ticks = np.array([round(frame.time_s / 1e-3) for frame in frames])
    bridged_path = np.array([frame.ee_position for frame in frames])
    deviation = np.linalg.norm(bridged_path - path[np.minimum(ticks, len(path) - 1)], axis=1)
    print(f"path deviation from in-process: max {deviation.max() * 1e3:.3f} mm")
    # Stated in docs/bridge.md: within 10 mm of the in-process path at the same tick (about
    # 2 mm on a quiet machine; commands a period late, under load, add to it).
    assert deviation.max() < 0.010, (deviation.max(), controller["link"], driver["late_commands"])
    assert driver["watchdog_trips"] == [] or driver["watchdog_trips"][0]["last_command"] > 0
    assert driver["max_rate_Nm_per_s"] <= RATE_LIMIT_NM_PER_S + 1e-6
    assert controller["link"]["max_rate_Nm_per_s"] <= RATE_LIMIT_NM_PER_S + 1e-6


def test_kill_the_controller_and_the_driver_holds_within_its_watchdog(tmp_path: Path) -> None:
    killed = kill_the_controller(tmp_path, WATCHDOG_MS, task=TASK, robot=ROBOT)
    print(f"kill → driver's hold: {killed.hold_after_kill_ms:.2f} ms, silence {killed.silence_ms}")
    assert killed.silence_ms is not None and killed.silence_before_ms is not None
    # The logic, not the machine: the watchdog fired on the driver's first period past its
    # limit. How far past is the driver's own lateness (11.7 ms once, on a loaded 2-core CI
    # run); `pds bench bridge` measures it on a quiet machine (docs/bridge.md).
    assert killed.silence_before_ms < WATCHDOG_MS <= killed.silence_ms
    # Kill → trip within a period of the silence (5.55 ms against 5.35 once: the two are read
    assert 0 < killed.hold_after_kill_ms <= killed.silence_ms + PERIOD_MS


def test_kill_the_driver_and_the_controller_reports_a_hold_within_its_stale_limit(
    tmp_path: Path,
) -> None:
    killed = kill_the_driver(tmp_path, KILL_STALE_MS, task=TASK, robot=ROBOT)
    print(f"kill → controller's hold: {killed.ticks} ticks after the last state")
    assert "no state from the driver" in killed.detail
    # Ticks, not time: a late controller ticks fewer times in the same silence.
    assert killed.ticks is not None and killed.ticks <= KILL_STALE_MS / PERIOD_MS + 2


def test_a_dead_driver_is_no_robot_to_resume(tmp_path: Path) -> None:
    with bridged(tmp_path, stale_ms=STALE_MS) as run:
        frames_until(run.link, 0.5)
        os.kill(run.driver.pid, signal.SIGKILL)
        held, status = _wait_for(run.link, "holding")
        with pytest.raises(ControllerRefusedError, match="cannot be driven now: no state"):
            run.link.resume()
    assert status.hold_reason is not None and "no state from the driver" in status.hold_reason
    assert held.audit_failures == 0


def test_a_50_ms_stall_holds_without_a_torque_step_and_a_resume_recovers(tmp_path: Path) -> None:
    with bridged(
        tmp_path,
        "--stall-at-s",
        "2.0",
        "--stall-ms",
        "50",
        watchdog_ms=RELAXED_MS,
        stale_ms=RELAXED_MS,
    ) as run:
        _frame, status = _wait_for(run.link, "holding", timeout_s=15.0)
        time.sleep(0.2)
        resume = run.link.resume()
        frames = frames_until(run.link, status.time_s + 3.0)
        final = run.link.status()
        controller = run.controller_report()
        driver = run.driver_report()
    # The stall cuts both ways: the controller's states stop (it holds after its stale limit),
    # and so do the driver's commands (its watchdog holds; the flag arrives after the stall).
    assert status.hold_reason is not None
    assert "no state from the driver" in status.hold_reason or "watchdog" in status.hold_reason
    assert resume.ok, resume.detail
    assert final.mode == "running" and final.passive, (final.hold_reason, final.verdict_reasons)
    assert frames[-1].distance_to_attractor_m < 0.005
    # A trip in the stall (and one more when the controller stopped first, at the end).
    assert driver["link"]["stalled"] > 0 and driver["watchdog_trips"]
    assert driver["max_rate_Nm_per_s"] <= RATE_LIMIT_NM_PER_S + 1e-6
    assert controller["link"]["max_rate_Nm_per_s"] <= RATE_LIMIT_NM_PER_S + 1e-6


def test_a_power_cut_holds_says_why_and_refuses_to_resume(tmp_path: Path) -> None:
    with bridged(tmp_path, "--power-cut-at-s", "1.5") as run:
        _frame, status = _wait_for(run.link, "holding", timeout_s=15.0)
        with pytest.raises(ControllerRefusedError, match="a fault: power_cut"):
            run.link.resume()
    assert status.hold_reason is not None and "power_cut" in status.hold_reason
    assert status.backend is not None and status.backend.problem is not None


def test_a_virtual_push_on_the_bridged_arm_is_in_the_command_and_audited(tmp_path: Path) -> None:
    """On a real arm a remote push cannot be applied by a simulator: the controller adds Jᵀ F
    to the torque it sends, and books its work as supplied energy."""
    with bridged(tmp_path) as run:
        frames_until(run.link, 3.0)
        before = run.link.status()
        with run.link.open_perturbation(SessionLimits(max_force_N=15.0), label="hand") as push:
            for _ in range(300):  # 10 N down for about a second
                push.send((0.0, 0.0, -10.0, 0.0, 0.0, 0.0))
                time.sleep(0.003)
            pushed = frames_until(run.link, run.link.status().time_s + 0.1)
            work = push.status().work_J
        after = frames_until(run.link, run.link.status().time_s + 2.0)
        status = run.link.status()
    assert max(abs(f.external_wrench[2]) for f in pushed) == pytest.approx(10.0)
    assert abs(work) > 1e-4 and before.passive
    assert abs(after[-1].energy["supplied"] - work) < 0.01 + 0.05 * abs(work)
    assert status.passive and status.mode == "running", status.verdict_reasons


def test_a_restarted_controller_is_followed_and_drives_again(tmp_path: Path) -> None:
    """Kill the controller and start it again on the same port and key: the driver follows its
    new boot (the challenge of its states), takes its commands, whose count starts again, and
    a resume runs the task on."""
    with bridged(tmp_path) as run:
        frames_until(run.link, 1.0)
        argv = list(run.controller.args)  # type: ignore[arg-type]
        endpoint = argv[argv.index("--listen") + 1]
        os.kill(run.controller.pid, signal.SIGKILL)
        run.controller.wait(timeout=10)
        again = launch("pds controller", argv)
        try:
            again.wait_for_line("running")
            with RobotLink.connect(ROBOT, [endpoint]) as link:
                until(lambda: problem(link) is None, "the driver following", 15.0)
                resume = link.resume()
                frames = frames_until(link, link.status().time_s + 1.0)
                status = link.status()
        finally:
            again.stop()
        driver = run.driver_report()
    assert resume.ok, resume.detail
    assert status.mode == "running" and frames[-1].mode == "running"
    assert driver["link"]["controllers"] == 2
    assert driver["commands_dropped"].get("out_of_order", 0) <= 5, driver["commands_dropped"]

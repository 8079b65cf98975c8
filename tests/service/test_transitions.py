"""Transitions without surprises: holds, resumes and gain changes keep the torque-rate limit,
the orientation target and the task's gains; the hold's torque is limited like the task's.

In-process nodes (tests/service/in_process.py), so that the controller's state can be read."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pds.protocol.task import TaskSpec
from tests.service.in_process import node_in_thread

RATE_NM_PER_TICK = 1.0  # the default 1000 N·m/s at 1 kHz


def _task(orientation_spring: bool = True, **controller: Any) -> TaskSpec:
    orientation = {"stiffness_Nm_per_rad": 10.0, "damping_Nms_per_rad": 2.0}
    return TaskSpec.model_validate(
        {
            "name": "reach",
            "ds": {
                "type": "linear",
                "A": [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]],
                "attractor": [0.55, 0.0, 0.35],
            },
            "controller": {"type": "passive_ds", **controller},
            "orientation": orientation if orientation_spring else {"damping_Nms_per_rad": 4.0},
            "start": {"position_m": [0.55, 0.0, 0.35]},
        }
    )


def _largest_torque_step(frames: list[Any]) -> float:
    torques = np.array([f.tau for f in frames])
    return float(np.abs(np.diff(torques, axis=0)).max())


def test_hold_and_resume_keep_the_torque_rate_limit() -> None:
    """The hold's torque and the resumed task's first torques change by at most the rate bound
    per tick: the resume used to start with no rate limit (`resume_from` did not carry it), and
    the hold's torque was not limited at all."""
    with node_in_thread(_task(), full_rate=True) as node:
        node.wait_frames(500)
        node.push((0.0, 25.0, 0.0, 0.0, 0.0, 0.0), seconds=0.5, max_force_N=30.0)
        # The push's own torque is added to the command as Jᵀ F and is not rate limited (a
        # push that stops at once is a torque that stops at once): measured from when the
        # watchdog has ramped it out, with the arm still moving.
        while node.last().external_wrench.any():
            time.sleep(0.005)
        start = node.count
        assert node.query("hold").ok
        node.wait_frames(300)
        assert node.query("resume").ok
        node.wait_frames(500)
        frames = node.frames(start)
        assert {f.mode for f in frames} == {"running", "holding"}
        assert _largest_torque_step(frames) <= RATE_NM_PER_TICK + 1e-9
        assert all(f.energy["drawup"] <= f.energy["tolerance"] for f in frames)


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """The angle [rad] between two unit quaternions (w, x, y, z)."""
    return 2.0 * float(np.arccos(min(1.0, abs(float(a @ b)))))


def test_a_gain_change_after_the_wrist_was_turned_keeps_the_orientation_target() -> None:
    """A person turns the wrist; a λ_2 change made meanwhile builds a new controller. It used to
    re-target the orientation spring to the turned pose, which then stayed; the target carries
    over now, and the wrist turns back once let go."""
    with node_in_thread(_task()) as node:
        node.wait_frames(25)
        home = node.last().ee_quaternion_wxyz.copy()
        pushing = (0.0, 0.0, 0.0, 0.0, 0.0, 3.0)  # 3 N·m about z, against a 10 N·m/rad spring
        node.push(pushing, seconds=1.5, max_torque_Nm=5.0)
        turned = node.last().ee_quaternion_wxyz.copy()
        assert _angle_between(home, turned) > 0.1
        # The push's last messages hold it turned for the 100 ms watchdog; change the gains now.
        changed = node.query("gains", {"lambdas_Ns_per_m": [20.0, 250.0, 150.0]})
        assert changed.ok, changed.detail
        node.wait_frames(150)  # 3 s at 50 Hz
        back = node.last().ee_quaternion_wxyz
        assert _angle_between(home, back) < 0.02, _angle_between(home, back)


def test_after_a_low_tank_resume_lambda_1_climbs_back_to_the_tasks_value() -> None:
    """Resumed far from the attractor with less than δ in the tank, λ_1 is lowered to what the
    tank affords. It used to stay lowered for good (a rise kept δ untouched); it returns now."""
    task = _task(
        orientation_spring=False,  # the wrist turns in the hold: its spring would not be paid
        lambdas_Ns_per_m=[20.0, 200.0, 200.0],
        tank={"capacity_J": 3.0, "initial_J": 0.25},  # δ = 0.3 J
    )
    with node_in_thread(task) as node:
        node.wait_frames(50)
        assert node.query("hold").ok
        node.push((0.0, 10.0, 0.0, 0.0, 0.0, 0.0), seconds=0.6, max_force_N=30.0)
        node.wait_frames(50)  # the hold damps the motion
        resumed = node.query("resume")
        assert resumed.ok, resumed.detail
        controller = node.node.loop.controller
        lowered = controller.lambdas[0]
        assert lowered < 20.0
        deadline = time.monotonic() + 30.0
        while controller.lambdas[0] < 20.0 - 1e-9:
            assert time.monotonic() < deadline, f"λ_1 stayed at {controller.lambdas[0]:.2f}"
            time.sleep(0.1)
        status = node.query("status").status
        assert status is not None and status.passive, status.verdict_reasons

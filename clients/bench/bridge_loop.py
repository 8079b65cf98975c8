"""`pds bench bridge-loop`: the controller driving `pds fake-robot` over the bridge, as two
processes on loopback, against the same task on the in-process MuJoCo backend.

Runs `linear_conservative` (examples/tasks) for `seconds` of controller time:

- **in process**: lockstep, the controller and MuJoCo in one loop (the reference path);
- **bridged, perfect link**: `pds controller --backend bridge` and `pds fake-robot`, the bridge
  authenticated (an HMAC on every datagram), and the same with `--no-bridge-auth` on both
  sides: what the HMAC costs the loop;
- **bridged, 0.2 ms ± 0.1 ms each way, 1 % loss**: authenticated, the link made worse by the
  driver (application layer; docs/bridge.md).

Figures per row: the bridge's round trip as the driver measures it (its state sent → the
command that answers it taken) p50/p99/p99.9/max [µs]; the controller's time from a state's
arrival to its command; the driver's commands that came too late for their period, its
watchdog trips, and its period's start lateness; the controller's stale ticks and skipped
states; the largest distance between the bridged path and the in-process one at the same tick
[mm]; the final distance to the attractor [mm]; and whether the audit held on every interval.
Then each side is killed (SIGKILL) `KILL_REPEATS` times: kill → the driver's watchdog hold
[ms], and the ticks from a killed driver's last state to the controller's hold.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pds.clients.bench.record import markdown_table, rows_report, section_heading
from pds.clients.deploy.launcher import (
    ChildProcess,
    free_port,
    free_udp_port,
    launch,
    pds_command,
    stop_all,
)
from pds.clients.sdk.robot_link import RobotLink
from pds.protocol.bridge_key import write_bridge_key
from pds.protocol.perturbation import PerturbationFile
from pds.protocol.state_wire import StateFrame
from pds.protocol.task import load_task
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend
from pds.sim_backend.pacing import realtime_permitted, run_bare, use_realtime_scheduling

TASK = Path(__file__).resolve().parents[2] / "examples" / "tasks" / "linear_conservative.yaml"
ROBOT = "bench-bridge"
IMPAIRED = ("--latency-ms", "0.2", "--jitter-ms", "0.1", "--loss", "0.01")
REALTIME = ("--realtime-priority", "80") if realtime_permitted(80) else ()
"""Both loops under SCHED_FIFO where this user may, as on a real bench."""


@dataclass
class BridgedPair:
    """A controller on the bridge backend, a fake robot driving for it, and a link to the
    controller; the reports each writes at exit are in `folder`."""

    controller: ChildProcess
    driver: ChildProcess
    link: RobotLink
    folder: Path

    def driver_report(self) -> dict[str, Any]:
        """Stop the driver; its report."""
        self.driver.stop()
        report: dict[str, Any] = json.loads((self.folder / "driver.json").read_text())
        return report

    def controller_report(self) -> dict[str, Any]:
        """Stop the controller; its pacing and link report."""
        self.controller.stop()
        report: dict[str, Any] = json.loads((self.folder / "controller.json").read_text())
        return report


@contextlib.contextmanager
def bridged_pair(
    folder: Path,
    *driver_args: str,
    task: Path = TASK,
    robot: str = ROBOT,
    watchdog_ms: int = 5,
    stale_ms: float = 5.0,
    robot_model: str = "iiwa14",
    bridge_auth: bool = True,
    before_driver: Callable[[tuple[str, int]], None] | None = None,
) -> Iterator[BridgedPair]:
    """`pds controller --backend bridge` and `pds fake-robot` on loopback, both at `task`'s
    start, both under SCHED_FIFO where permitted, with the driver's watchdog and the
    controller's stale limit as given, the bridge authenticated with a key made in `folder`
    (or both with --no-bridge-auth), until the block ends (the tests' pair too).
    `before_driver` is called with the controller's bridge address once it waits for its
    driver, before the driver starts."""
    port = free_udp_port()
    bridge = f"127.0.0.1:{port}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    model = ("--robot-model", robot_model)
    auth = (
        ("--bridge-key", str(write_bridge_key(folder / "bridge.key", replace=True)))
        if bridge_auth
        else ("--no-bridge-auth",)
    )
    controller = launch(
        "pds controller",
        pds_command(
            "controller",
            "--robot",
            robot,
            "--task",
            str(task),
            "--listen",
            endpoint,
            "--no-zenoh-auth",
            "--backend",
            "bridge",
            "--bridge-listen",
            bridge,
            "--bridge-stale-ms",
            str(stale_ms),
            "--timing-out",
            str(folder / "controller.json"),
            *model,
            *auth,
            *REALTIME,
        ),
    )
    driver: ChildProcess | None = None
    link: RobotLink | None = None
    try:
        controller.wait_for_line("waiting for the robot's driver")
        if before_driver is not None:
            before_driver(("127.0.0.1", port))
        driver = launch(
            "pds fake-robot",
            pds_command(
                "fake-robot",
                "--controller",
                bridge,
                "--task",
                str(task),
                "--watchdog-ms",
                str(watchdog_ms),
                "--report",
                str(folder / "driver.json"),
                *model,
                *auth,
                *REALTIME,
                *driver_args,
            ),
        )
        controller.wait_for_line("running")
        link = RobotLink.connect(robot, [endpoint])
        yield BridgedPair(controller, driver, link, folder)
    finally:
        if link is not None:
            link.close()
        stop_all([process for process in (driver, controller) if process is not None])


class KillMeasurement(NamedTuple):
    """What killing one side (SIGKILL) did.

    Attributes:
        hold_after_kill_ms: Kill → the driver's watchdog trip [ms, CLOCK_MONOTONIC] (None for
            a killed driver: the controller's frames carry its ticks, not that clock).
        ticks: Ticks from the killed driver's last state to the controller's first holding
            frame (None for a killed controller).
        silence_ms: The silence the driver's watchdog saw when it fired (None for a killed
            driver).
        silence_before_ms: The silence at the driver's period before that (None for a killed
            driver).
        detail: The hold's reason, as the other side reported it.
    """

    hold_after_kill_ms: float | None
    ticks: int | None
    silence_ms: float | None
    detail: str
    silence_before_ms: float | None = None


def kill_the_controller(folder: Path, watchdog_ms: int = 5, **pair: Any) -> KillMeasurement:
    """A second into the task, SIGKILL the controller; when the driver's watchdog held."""
    with bridged_pair(folder, watchdog_ms=watchdog_ms, **pair) as run:
        for frame in run.link.states():
            if frame.time_s >= 1.0:
                break
        killed_ns = time.monotonic_ns()
        os.kill(run.controller.pid, signal.SIGKILL)
        time.sleep(0.3)
        report = run.driver_report()
    # Only the trip the kill made (on a loaded machine a late command can trip it before).
    trips = [t for t in report["watchdog_trips"] if t["time_monotonic_ns"] > killed_ns]
    if len(trips) != 1:
        raise RuntimeError(f"expected one watchdog trip after the kill, got {trips}")
    (trip,) = trips
    after = (trip["time_monotonic_ns"] - killed_ns) / 1e6
    return KillMeasurement(
        round(after, 3),
        None,
        trip["silence_ms"],
        "the driver's watchdog",
        trip["silence_before_ms"],
    )


class HeldBeforeTheKillError(RuntimeError):
    """The controller held (stale state) before the driver was killed, in every attempt: a
    stall of the machine itself, with no hold left to time."""


KILL_ATTEMPTS = 3
"""Tries of a kill measurement: on a shared VM a stall of the machine itself (its floor) can
make the controller hold before the kill, and then there is no hold to time."""


def kill_the_driver(folder: Path, stale_ms: float = 5.0, **pair: Any) -> KillMeasurement:
    """A second into the 1 kHz stream, SIGKILL the driver; the ticks from its last state (the
    last frame whose q moved) to the controller's first holding frame."""
    for attempt in range(KILL_ATTEMPTS):
        found = _kill_the_driver_once(folder / f"attempt-{attempt}", stale_ms, **pair)
        if found is not None:
            return found
    raise HeldBeforeTheKillError(
        f"the controller held before the driver was killed, {KILL_ATTEMPTS} times in a row"
    )


def _kill_the_driver_once(folder: Path, stale_ms: float, **pair: Any) -> KillMeasurement | None:
    folder.mkdir(parents=True, exist_ok=True)
    with bridged_pair(folder, stale_ms=stale_ms, **pair) as run:
        frames: list[StateFrame] = []
        for frame in run.link.states(decimated=False, keep=10_000):
            frames.append(frame)
            if len(frames) == 1000:  # a second of the stream, the arm moving
                if frame.mode != "running":
                    return None
                os.kill(run.driver.pid, signal.SIGKILL)
            if len(frames) > 1000 and frame.mode == "holding":
                break
            if len(frames) > 6000:
                raise RuntimeError("no hold within 5 s of killing the driver")
        time.sleep(0.05)  # the status snapshot is swapped in a few ticks after the frame
        reason = run.link.status().hold_reason or ""
    moved = [b.sequence for a, b in itertools.pairwise(frames) if not np.array_equal(a.q, b.q)]
    if not moved or moved[-1] < frames[999].sequence - 50:
        raise RuntimeError("the arm did not move up to the kill: nothing to measure from")
    ticks = frames[-1].sequence - moved[-1]
    return KillMeasurement(None, ticks, None, reason)


def _bridged_run(
    seconds: float, folder: Path, reference: np.ndarray, *driver_args: str, bridge_auth: bool
) -> dict[str, Any]:
    with bridged_pair(folder, *driver_args, bridge_auth=bridge_auth) as pair:
        frames = []
        for frame in pair.link.states(keep=10_000):
            frames.append(frame)
            if frame.time_s >= seconds:
                break
        status = pair.link.status()
        driver_report = pair.driver_report()
        link_report = pair.controller_report()["link"]
    ticks = np.array([round(frame.time_s / 1e-3) for frame in frames])
    path = np.array([frame.ee_position for frame in frames])
    deviation = np.linalg.norm(path - reference[np.minimum(ticks, len(reference) - 1)], axis=1)
    trip = driver_report["round_trip_us"] or {}
    compute = link_report.get("compute_us", {})
    periods = max(driver_report["periods"], 1)
    return {
        "rtt_p50_us": trip.get("p50"),
        "rtt_p99_us": trip.get("p99"),
        "rtt_p999_us": trip.get("p999"),
        "rtt_max_us": trip.get("max"),
        "controller_p50_us": compute.get("p50"),
        "controller_p99_us": compute.get("p99"),
        "late_commands": driver_report["late_commands"],
        "late_share": round(driver_report["late_commands"] / periods, 4),
        "watchdog_trips": len(driver_report["watchdog_trips"]),
        "driver_lateness_p99_us": driver_report["pacing"].get("lateness_p99_us"),
        "stale_ticks": link_report["counters"].get("stale_ticks", 0),
        "skipped_states": link_report["counters"].get("skipped", 0),
        "max_deviation_mm": round(float(deviation.max()) * 1e3, 3),
        "final_distance_mm": round(frames[-1].distance_to_attractor_m * 1e3, 3),
        "passive": status.passive and all(frame.passive for frame in frames),
        "mode_at_end": status.mode,
    }


KILL_REPEATS = 3


def _floor(seconds: float) -> dict[str, Any]:
    """The bare pacer for `seconds`, in a thread under SCHED_FIFO where permitted, as the
    bridged loops run."""
    found: list[dict[str, Any]] = []

    def measure() -> None:
        if REALTIME:
            use_realtime_scheduling(int(REALTIME[1]))
        found.append(run_bare(seconds))

    thread = threading.Thread(target=measure, name="floor")
    thread.start()
    thread.join()
    return found[0]


def _kills(scratch: Path, repeats: int) -> dict[str, dict[str, Any]]:
    """Median and max of `repeats` kills of each side (None where none could be timed), and
    how many driver kills found the controller already holding (the machine's own stall)."""
    controller_killed: list[KillMeasurement] = []
    driver_killed: list[KillMeasurement] = []
    held_before = 0
    for repeat in range(repeats):
        for name, measure, found in (
            ("controller", kill_the_controller, controller_killed),
            ("driver", kill_the_driver, driver_killed),
        ):
            folder = scratch / f"kill-{name}-{repeat}"
            folder.mkdir()
            try:
                found.append(measure(folder))
            except HeldBeforeTheKillError:
                held_before += 1

    def spread(values: list[float]) -> list[float] | None:
        if not values:
            return None
        return [round(float(np.median(values)), 3), round(max(values), 3)]

    return {
        "controller_killed": {
            "hold_after_kill_ms": spread([k.hold_after_kill_ms or 0.0 for k in controller_killed]),
            "silence_ms": spread([k.silence_ms or 0.0 for k in controller_killed]),
        },
        "driver_killed": {
            "ticks": spread([float(k.ticks or 0) for k in driver_killed]),
            "held_before_the_kill": held_before,
        },
    }


def run_bridge_loop_benchmark(
    seconds: float = 10.0, record: Path | None = None, kill_repeats: int = KILL_REPEATS
) -> dict[str, Any]:
    """The three rows and the kills of the module docstring; the figures, appended to
    `record`."""
    task = load_task(TASK)
    local = run_lockstep(task, PerturbationFile(), seconds, MujocoBackend(), RobotModel())
    reference = local.log.data["ee_position"]
    attractor = np.asarray(task.ds.attractor)
    rows: list[dict[str, Any]] = [
        {
            "run": "in process (lockstep)",
            "final_distance_mm": round(float(np.linalg.norm(reference[-1] - attractor)) * 1e3, 3),
            "passive": bool(local.summary["passive"]),
        }
    ]
    with tempfile.TemporaryDirectory(prefix="pds-bench-bridge-") as scratch:
        for name, driver_args, bridge_auth in (
            ("bridged, perfect link, authenticated", (), True),
            ("bridged, perfect link, --no-bridge-auth", (), False),
            ("bridged, 0.2 ± 0.1 ms, 1 % loss, authenticated", IMPAIRED, True),
        ):
            folder = Path(scratch) / str(len(rows))
            folder.mkdir()
            found = _bridged_run(seconds, folder, reference, *driver_args, bridge_auth=bridge_auth)
            rows.append({"run": name} | found)
        kills = _kills(Path(scratch), kill_repeats)
    # The machine's floor in the same run: the pacer alone, no work between ticks. On a shared
    # VM it stalls for milliseconds on its own (the hypervisor takes the core away), and a
    # stall past 5 ms is a watchdog trip or a stale state, whoever's loop it hits.
    floor = {
        key: value
        for key, value in _floor(seconds).items()
        if key in ("miss_rate", "resyncs", "lateness_p99_us", "lateness_p999_us", "lateness_max_us")
    }
    columns = sorted({key for row in rows for key in row}, key=list(rows[1]).index)
    table = [{key: row.get(key, "") for key in ["run", *columns]} for row in rows]
    report = rows_report(seconds, table, kills=kills, floor=floor)
    if record is not None:
        section = section_heading("bridge-loop", report) + (
            f"`{TASK.name}` for {seconds:g} s of controller time: in process (lockstep), and "
            "`pds controller --backend bridge` driving `pds fake-robot` on loopback, with a "
            "perfect link (authenticated, and with --no-bridge-auth) and with a worse one "
            "(`clients/bench/bridge_loop.py`). Round trip: the driver's state sent → the "
            "command that answers it taken; controller: a state's arrival → its command sent; "
            "late: commands too late for the driver's period (its answer window, 0.7 ms: the "
            "controller's deadline); deviation: the bridged path against the in-process one at "
            "the same tick (50 Hz frames).\n\n"
            + markdown_table(table)
            + f"\nKill one side (SIGKILL), {kill_repeats} times each, watchdog and stale limit "
            "5 ms: the driver's watchdog held "
            f"{kills['controller_killed']['hold_after_kill_ms']} ms after the controller's "
            f"kill (median, max; the silence it saw: "
            f"{kills['controller_killed']['silence_ms']} ms); the controller held "
            f"{kills['driver_killed']['ticks']} ticks after the killed driver's last state "
            "(median, max; "
            f"{kills['driver_killed']['held_before_the_kill']} kills found it already holding "
            "after a stall of the machine, with no hold left to time).\n"
            "\nThe floor, the pacer alone (under the same scheduler) for "
            f"{seconds:g} s in the same run: "
            f"lateness p99 {floor.get('lateness_p99_us')} µs, p99.9 "
            f"{floor.get('lateness_p999_us')} µs, max {floor.get('lateness_max_us')} µs, "
            f"{floor['resyncs']} ticks more than a period late.\n"
        )
        with record.open("a") as stream:
            stream.write(section)
    return report


AUTH_PAIRS = 3
"""Pairs of runs of `pds bench bridge-auth`."""
AUTH_FIGURES = (
    "rtt_p50_us",
    "rtt_p99_us",
    "controller_p50_us",
    "controller_p99_us",
    "late_commands",
    "late_share",
    "watchdog_trips",
    "stale_ticks",
)


def run_bridge_auth_benchmark(
    seconds: float = 10.0, record: Path | None = None, pairs: int = AUTH_PAIRS
) -> dict[str, Any]:
    """What the bridge's HMAC costs the 1 kHz loop: the perfect-link run of `pds bench
    bridge-loop`, authenticated and with --no-bridge-auth, `seconds` each, alternated `pairs`
    times (which goes first alternating too: a shared machine's load drifts); each run's
    figures, per mode their medians, and the median of the pairs' differences. The appended
    section is `record`'s."""
    task = load_task(TASK)
    local = run_lockstep(task, PerturbationFile(), seconds, MujocoBackend(), RobotModel())
    reference = local.log.data["ee_position"]
    rows: list[dict[str, Any]] = []
    by_pair: list[dict[bool, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory(prefix="pds-bench-bridge-auth-") as scratch:
        for pair in range(pairs):
            by_pair.append({})
            for bridge_auth in (True, False) if pair % 2 == 0 else (False, True):
                mode = "authenticated" if bridge_auth else "--no-bridge-auth"
                folder = Path(scratch) / f"{pair}-{mode}"
                folder.mkdir()
                found = _bridged_run(seconds, folder, reference, bridge_auth=bridge_auth)
                rows.append({"run": f"{pair + 1}, {mode}"} | found)
                by_pair[pair][bridge_auth] = found
    medians = [
        {"mode": mode}
        | {
            figure: round(float(np.median([row[figure] for row in runs])), 4)
            for figure in AUTH_FIGURES
        }
        for mode in ("authenticated", "--no-bridge-auth")
        if (runs := [row for row in rows if row["run"].endswith(mode)])
    ]
    # Each pair's two runs came one after the other: their difference is what the load's drift
    # disturbs least.
    medians.append(
        {"mode": "authenticated − --no-bridge-auth, median of the pairs"}
        | {
            figure: round(
                float(np.median([two[True][figure] - two[False][figure] for two in by_pair])), 4
            )
            for figure in AUTH_FIGURES
        }
    )
    table = [{key: row[key] for key in ("run", *AUTH_FIGURES)} for row in rows]
    report = rows_report(seconds, table, medians=medians)
    if record is not None:
        section = section_heading("bridge-auth", report) + (
            f"What the bridge's HMAC costs the loop (`clients/bench/bridge_loop.py`): "
            f"`{TASK.name}` for {seconds:g} s, `pds controller --backend bridge` driving `pds "
            "fake-robot` on loopback over a perfect link, authenticated (an HMAC-SHA256 sealed "
            "and checked on every datagram, both ways) and with --no-bridge-auth on both sides, "
            f"alternated {pairs} times. Round trip: the driver's state sent → the command that "
            "answers it taken; controller: a state's arrival → its command sent; late: commands "
            "too late for the driver's period (its answer window, 0.7 ms: the controller's "
            "deadline).\n\n"
            + markdown_table(table)
            + "\nMedians per mode:\n\n"
            + markdown_table(medians)
        )
        with record.open("a") as stream:
            stream.write(section)
    return report

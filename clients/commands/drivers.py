"""The robot drivers behind the bridge protocol (docs/bridge.md, docs/drivers.md): `pds
fake-robot`, the reference driver on MuJoCo's arm, and `pds franka-driver`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from pds.clients.commands.bridge_flags import BRIDGE_AUTH, bridge_key
from pds.clients.commands.console import fail
from pds.clients.commands.robot_flags import (
    add_robot_model_flag,
    add_scene_flag,
    robot_model_unavailable,
)


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    fake_robot = verbs.add_parser(
        "fake-robot",
        help="the reference robot driver: MuJoCo's arm behind the bridge protocol, with its "
        "watchdog and limits, and a network made worse on purpose (docs/bridge.md)",
    )
    add_robot_model_flag(fake_robot)
    add_scene_flag(fake_robot)
    _add_driver_flags(fake_robot)
    fake_robot.add_argument(
        "--controller",
        default="127.0.0.1:7600",
        help="the controller's bridge HOST:PORT (its --bridge-listen; default 127.0.0.1:7600)",
    )
    fake_robot.add_argument("--bind", default="127.0.0.1", help="the interface to send from")
    fake_robot.add_argument(
        "--task", help="start at this task's start pose (default: the home pose)"
    )
    fake_robot.add_argument(
        "--watchdog-ms", type=int, default=5, help="hold after this long without a command"
    )
    fake_robot.add_argument(
        "--torque-rate-limit",
        type=float,
        default=1000.0,
        help="the driver's torque-rate limit, every joint [N·m/s] (default 1000)",
    )
    fake_robot.add_argument("--latency-ms", type=float, default=0.0, help="one-way delay [ms]")
    fake_robot.add_argument("--jitter-ms", type=float, default=0.0, help="delay spread [ms]")
    fake_robot.add_argument(
        "--loss", type=float, default=0.0, help="share of datagrams lost, each way"
    )
    fake_robot.add_argument("--seed", type=int, default=0, help="seed of the link's faults")
    fake_robot.add_argument(
        "--stall-at-s", type=float, help="a stall starts this long after the start [s]"
    )
    fake_robot.add_argument(
        "--stall-ms", type=float, default=50.0, help="how long the stall lasts [ms] (default 50)"
    )
    fake_robot.add_argument(
        "--power-cut-at-s", type=float, help="the power goes this long after the start [s]"
    )
    fake_robot.add_argument(
        "--realtime-priority",
        type=int,
        help="run its loop under SCHED_FIFO at this priority (1-99; needs root or "
        "CAP_SYS_NICE), as a real arm's driver runs; default: the ordinary scheduler",
    )
    fake_robot.set_defaults(handler=run_fake_robot)

    franka_driver = verbs.add_parser(
        "franka-driver",
        help="a Franka arm (Panda) behind the bridge protocol, through pylibfranka (the extra "
        "pds[franka]); untested on hardware (docs/drivers.md)",
    )
    _add_driver_flags(franka_driver)
    franka_driver.add_argument("--robot-ip", required=True, help="the robot's FCI address")
    franka_driver.add_argument(
        "--controller",
        required=True,
        help="the controller's bridge HOST:PORT (its --bridge-listen)",
    )
    franka_driver.add_argument(
        "--bind", default="0.0.0.0", help="the interface to send from (default: any)"
    )
    franka_driver.add_argument(
        "--watchdog-ms",
        type=int,
        default=5,
        help="hold (joint damping; the robot compensates gravity) after this long without a "
        "command (default 5)",
    )
    franka_driver.add_argument(
        "--recover",
        action="store_true",
        help="if the robot is in a reflex at start, recover it first (automatic_error_recovery); "
        "the driver never recovers during a run",
    )
    franka_driver.add_argument(
        "--no-realtime",
        action="store_true",
        help="let libfranka run without real-time scheduling (Franka requires a real-time "
        "kernel; for a try only)",
    )
    franka_driver.set_defaults(handler=run_franka_driver)


def _add_driver_flags(parser: argparse.ArgumentParser) -> None:
    """What every driver takes: --seconds, --report and the bridge's key."""
    parser.add_argument("--seconds", type=float, help="stop after this long [s]")
    parser.add_argument("--report", help="write the driver's report (JSON) here at exit")
    BRIDGE_AUTH.add_to(parser)


def _driver_link(args: argparse.Namespace) -> tuple[tuple[str, int], bytes | None]:
    """A driver verb's controller address, its watchdog checked, and the bridge's key;
    ValueError saying which is wrong."""
    from pds.sim_backend.bridge.controller_link import parse_endpoint

    controller = parse_endpoint(args.controller)
    if not 1 <= args.watchdog_ms <= 1000:
        raise ValueError(f"--watchdog-ms: expected 1 to 1000, got {args.watchdog_ms}")
    return controller, bridge_key(args)


def run_fake_robot(args: argparse.Namespace) -> int:
    from pds.protocol.errors import SpecError
    from pds.protocol.link_impairment import ImpairmentSpec
    from pds.protocol.task import load_task
    from pds.sim_backend.bridge.driver_link import LinkFaults

    try:
        controller, key = _driver_link(args)
        task = load_task(args.task) if args.task else None
        if not (math.isfinite(args.torque_rate_limit) and args.torque_rate_limit > 0):
            raise ValueError(f"--torque-rate-limit: expected > 0, got {args.torque_rate_limit}")
        if args.stall_ms < 0:
            raise ValueError(f"--stall-ms: expected ≥ 0, got {args.stall_ms:g}")
        if args.realtime_priority is not None and not 1 <= args.realtime_priority <= 99:
            raise ValueError(f"--realtime-priority: expected 1 to 99, got {args.realtime_priority}")
        impairment = ImpairmentSpec(
            args.latency_ms / 1e3, args.jitter_ms / 1e3, args.loss, reorder=True
        ).checked()
    except (SpecError, ValueError) as err:
        return fail(str(err))
    faulty = not impairment.is_perfect or args.stall_at_s is not None
    if (unavailable := robot_model_unavailable(args)) is not None:
        return unavailable

    from pds.server.control.robot_model import RobotModel
    from pds.server.control.start_pose import home_task, start_configuration
    from pds.sim_backend.bridge.fake_robot import FakeRobotOptions, main
    from pds.sim_backend.mujoco_backend import MujocoBackend

    robot = RobotModel.for_robot(args.robot_model)
    options = FakeRobotOptions(
        controller=controller,
        bridge_key=key,
        start_q=start_configuration(robot, (task or home_task(robot)).start),
        bind_host=args.bind,
        watchdog_ms=args.watchdog_ms,
        torque_rate_limit_Nm_per_s=args.torque_rate_limit,
        faults=LinkFaults(impairment, args.stall_at_s, args.stall_ms / 1e3, args.seed)
        if faulty
        else None,
        power_cut_at_s=args.power_cut_at_s,
        realtime_priority=args.realtime_priority,
        seconds=args.seconds,
        report_path=Path(args.report) if args.report else None,
    )
    backend = MujocoBackend.for_robot(args.robot_model, scene=args.scene)
    return main(backend, args.robot_model, options)


def run_franka_driver(args: argparse.Namespace) -> int:
    try:
        controller, key = _driver_link(args)
        if args.seconds is not None and not args.seconds > 0:
            raise ValueError(f"--seconds: expected > 0, got {args.seconds:g}")
    except ValueError as err:
        return fail(str(err))

    from pds.sim_backend.bridge.franka_driver import (
        FrankaDriverOptions,
        FrankaUnavailableError,
        load_pylibfranka,
        main,
    )

    try:
        franka = load_pylibfranka()
    except FrankaUnavailableError as err:
        return fail(str(err))
    options = FrankaDriverOptions(
        controller=controller,
        bridge_key=key,
        bind_host=args.bind,
        watchdog_ms=args.watchdog_ms,
        recover=args.recover,
        realtime=not args.no_realtime,
        seconds=args.seconds,
        report_path=Path(args.report) if args.report else None,
    )
    return main(args.robot_ip, options, franka)

"""`pds controller`: one robot's 1 kHz controller as a Zenoh node, its arm MuJoCo in this process
or a driver over the bridge."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from pds.clients.commands.bound_flags import add_bound_flags, bounds_given
from pds.clients.commands.bridge_flags import BRIDGE_AUTH, bridge_key
from pds.clients.commands.console import fail, say, stop_on_signals
from pds.clients.commands.robot_flags import (
    add_joint_friction_flag,
    add_robot_model_flag,
    add_scene_flag,
    robot_model_unavailable,
)
from pds.clients.commands.zenoh_flags import add_zenoh_flags, zenoh_credentials, zenoh_link

if TYPE_CHECKING:
    from pds.server.control.robot_model import RobotModel
    from pds.sim_backend.backend import Backend, FloatArray


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    controller = verbs.add_parser(
        "controller", help="run one robot's 1 kHz controller as a Zenoh node (MuJoCo backend)"
    )
    add_zenoh_flags(controller)
    add_robot_model_flag(controller)
    add_joint_friction_flag(controller)
    add_scene_flag(controller)
    BRIDGE_AUTH.add_to(controller)
    add_bound_flags(controller)
    controller.add_argument("--robot", required=True, help="robot id (A-Z a-z 0-9 _ -)")
    controller.add_argument(
        "--task", help="task file to run from the start (default: hold the home pose)"
    )
    controller.add_argument(
        "--listen", action="append", default=[], help="Zenoh endpoint to listen on (repeatable)"
    )
    controller.add_argument(
        "--connect", action="append", default=[], help="Zenoh endpoint to connect to (repeatable)"
    )
    controller.add_argument(
        "--lockstep", action="store_true", help="run ticks back to back instead of at 1 kHz"
    )
    controller.add_argument("--seconds", type=float, help="stop after this controller time [s]")
    controller.add_argument("--timing-out", help="write the pacing figures (JSON) here at exit")
    controller.add_argument(
        "--realtime-priority",
        type=int,
        help="run the loop thread under SCHED_FIFO at this priority (1-99; needs root or "
        "CAP_SYS_NICE); default: the ordinary scheduler",
    )
    controller.add_argument(
        "--start-held",
        action="store_true",
        help="start in the safe hold (gravity compensation and damping) until told to resume",
    )
    controller.add_argument(
        "--start-note", help="why it starts (shown in its status and first event)"
    )
    controller.add_argument(
        "--initial-q",
        metavar="Q1,…,QN",
        help="start the simulated arm at these joint positions [rad] instead of the task's "
        "start pose (pds up gives a restarted controller its last published state)",
    )
    controller.add_argument(
        "--initial-dq",
        metavar="DQ1,…,DQN",
        help="with --initial-q: and these joint velocities [rad/s] (default 0)",
    )
    controller.add_argument(
        "--backend",
        choices=("mujoco", "bridge"),
        default="mujoco",
        help="the robot: MuJoCo in this process (default), or a driver process over the bridge "
        "protocol (a real arm's driver, or pds fake-robot; docs/bridge.md)",
    )
    controller.add_argument(
        "--bridge-listen",
        default="127.0.0.1:7600",
        help="--backend bridge: the UDP HOST:PORT the driver sends its states to "
        "(default 127.0.0.1:7600)",
    )
    controller.add_argument(
        "--bridge-stale-ms",
        type=float,
        default=5.0,
        help="--backend bridge: hold after this long without a state from the driver [ms] "
        "(default 5)",
    )
    controller.add_argument(
        "--bridge-connect-timeout-s",
        type=float,
        default=60.0,
        help="--backend bridge: how long to wait for the driver's hello [s] (default 60)",
    )
    controller.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pds.protocol.errors import SpecError
    from pds.protocol.keys import check_robot_id
    from pds.protocol.task import load_task
    from pds.server.control.robot_model import RobotModel
    from pds.server.control.start_pose import home_task
    from pds.sim_backend.mujoco_backend import MujocoBackend

    if (unavailable := robot_model_unavailable(args)) is not None:
        return unavailable
    robot = RobotModel.for_robot(args.robot_model)
    try:
        check_robot_id(args.robot)
        task = load_task(args.task) if args.task else home_task(robot)
        credentials = zenoh_credentials(args)
        # A controller that listens on nothing is reached only through what it connects to:
        # a router, which routes for it only as its client (docs/deploy.md).
        behind_a_router = bool(args.connect) and not args.listen
        mode, tls = zenoh_link(args, default="client" if behind_a_router else "peer")
    except (SpecError, ValueError) as err:  # CredentialsError is a ValueError
        return fail(str(err))
    if mode == "client" and (args.listen or not args.connect):
        return fail(
            "--zenoh-mode client: a controller behind a router connects to it (--connect "
            "ENDPOINT) and listens on nothing (drop --listen)"
        )
    if credentials is not None and (mismatch := _not_this_controller(credentials.user, args.robot)):
        return fail(f"--zenoh-credentials: {mismatch}")
    if credentials is not None and credentials.dictionary_file is None:
        return fail(
            f"--zenoh-credentials: user {credentials.user!r} has no dictionary_file: a "
            "controller needs the deployment's dictionary to authenticate its peers (use the "
            "controller's credentials file)"
        )
    if args.realtime_priority is not None and not 1 <= args.realtime_priority <= 99:
        return fail(f"--realtime-priority: expected 1 to 99, got {args.realtime_priority}")
    try:
        bounds = robot.profile.interaction.lowered(**bounds_given(args))
    except ValueError as err:
        return fail(f"--bound-*: {err}")

    from pds.clients.sdk.zenoh_session import ConnectError, open_session, wait_for_session
    from pds.server.service.main import ControllerOptions, run_controller
    from pds.sim_backend.errors import BackendError

    bridged = args.backend == "bridge"
    if bridged and args.lockstep:
        return fail("--lockstep: a bridged robot sets the pace (drop --lockstep)")
    if bridged and (args.initial_q or args.initial_dq):
        return fail("--initial-q: a bridged robot starts where it is (drop --initial-q/-dq)")
    try:
        initial_q, initial_dq = _initial_state(args, robot)
    except ValueError as err:
        return fail(str(err))
    start_note = args.start_note
    if start_note is not None and not bridged:
        # What a client sees of the simulated arm across a restart: a continuation or a jump.
        start_note += (
            "; the simulation resumed from the arm's last published state"
            if initial_q is not None
            else "; the simulation was reset to the task's start pose (no last state to resume "
            "from)"
        )
    options = ControllerOptions(
        lockstep=args.lockstep,
        # A real arm does not start a motion nobody asked for: without a task, it holds.
        start_held=args.start_held or (bridged and not args.task),
        start_note=start_note,
        seconds=args.seconds,
        realtime_priority=args.realtime_priority,
        timing_out=Path(args.timing_out) if args.timing_out else None,
        task_source=args.task,
        bounds=bounds,
        initial_q=initial_q,
        initial_dq=initial_dq,
    )
    backend: Backend
    if bridged:
        try:
            backend = _bridge_backend(args, robot)
        except (BackendError, ValueError) as err:
            return fail(str(err))
    else:
        backend = MujocoBackend.for_robot(
            args.robot_model, joint_friction=args.joint_friction, scene=args.scene
        )
    try:
        if mode == "client":
            # Behind a router, started before it perhaps: wait for it rather than exit.
            session = wait_for_session(
                args.connect, credentials, mode, stop_on_signals(), say("controller"), tls
            )
            if session is None:
                return 0
        else:
            session = open_session(args.listen, args.connect, credentials, mode=mode, tls=tls)
    except ConnectError as err:
        return fail(str(err))
    try:
        return run_controller(args.robot, task, session, backend, robot, options)
    finally:
        session.close()


def _initial_state(
    args: argparse.Namespace, robot: RobotModel
) -> tuple[FloatArray | None, FloatArray | None]:
    """--initial-q [rad] (clipped into the joint ranges: a published state may lie a hair past
    a limit, which MuJoCo's soft limits allow) and --initial-dq [rad/s]; ValueError saying which
    is wrong."""
    import numpy as np

    def joints(flag: str, text: str) -> FloatArray:
        try:
            values = np.array([float(v) for v in text.split(",")])
        except ValueError:
            raise ValueError(f"{flag}: expected {robot.dof} comma-separated numbers") from None
        if values.size != robot.dof or not np.isfinite(values).all():
            raise ValueError(
                f"{flag}: expected {robot.dof} finite comma-separated numbers, got {text!r}"
            )
        return values

    if args.initial_dq and not args.initial_q:
        raise ValueError("--initial-dq: give --initial-q too")
    if not args.initial_q:
        return None, None
    q = np.clip(joints("--initial-q", args.initial_q), robot.q_min, robot.q_max)
    dq = joints("--initial-dq", args.initial_dq) if args.initial_dq else None
    return q, dq


def _not_this_controller(user: str, robot: str) -> str | None:
    """Why a controller of `robot` may not run as Zenoh `user`, or None if it may: each robot's
    controller has credentials of its own, which the access rules grant that robot's keys
    only (docs/security.md)."""
    from pds.protocol.transport import SHARED_CONTROLLER_USER, controller_user, robot_of_controller

    own = controller_user(robot)
    if user == own:
        return None
    make = f"pds credentials DIR --robot {robot} makes it, DIR/{own}.json"
    if user == SHARED_CONTROLLER_USER:
        return (
            f"user {user!r} is the controller credential older deployments shared between "
            "robots (it could speak for every robot); the access rules grant it nothing. Robot "
            f"{robot!r}'s controller runs as {own!r}: {make}"
        )
    other = robot_of_controller(user)
    if other is not None:
        return (
            f"these are robot {other!r}'s controller credentials (user {user!r}), which speak for "
            f"{other!r} only; robot {robot!r}'s controller runs as {own!r}: {make}"
        )
    return (
        f"user {user!r} is not a controller's; robot {robot!r}'s controller runs as {own!r}: {make}"
    )


def _bridge_backend(args: argparse.Namespace, robot: RobotModel) -> Backend:
    """The bridge backend, connected to its driver; the robot model's torque limits lowered to
    the driver's. ValueError or BackendError saying what is wrong."""
    import numpy as np

    from pds.sim_backend.bridge.controller_link import BridgeBackend, parse_endpoint
    from pds.sim_backend.errors import BackendError

    if args.bridge_stale_ms <= 0:
        raise ValueError(f"--bridge-stale-ms: expected > 0, got {args.bridge_stale_ms:g}")
    listen = parse_endpoint(args.bridge_listen)
    key = bridge_key(args)
    backend = BridgeBackend(listen, key=key, stale_after_s=args.bridge_stale_ms / 1e3)
    host, port = backend.address
    authenticated = "authenticated" if key is not None else "NOT authenticated"
    print(
        f"pds controller: waiting for the robot's driver on udp {host}:{port} ({authenticated})",
        flush=True,
    )
    try:
        hello = backend.connect(args.bridge_connect_timeout_s, say=say("controller"))
        if hello.dof != robot.dof:
            raise ValueError(
                f"the driver drives {hello.dof} joints; the controller's model has {robot.dof}"
            )
        if hello.model != args.robot_model:
            raise ValueError(
                f"the driver drives {hello.model!r}; this controller's --robot-model is "
                f"{args.robot_model!r}"
            )
    except (BackendError, ValueError):
        backend.close()
        raise
    # The controller's own bounds no looser than the driver's: it clips before the driver does.
    robot.tau_max = np.minimum(robot.tau_max, hello.torque_limits)
    robot.torque_rate_limit_Nm_per_s = min(
        robot.torque_rate_limit_Nm_per_s, float(hello.torque_rate_limits.min())
    )
    print(
        f"pds controller: driver {hello.model!r} connected ({hello.dof} joints, period "
        f"{hello.period_us} µs, watchdog {hello.watchdog_ms} ms)",
        flush=True,
    )
    return backend

"""`pds up`: a local deployment (controller, visualiser, REST API and dashboard) until Ctrl-C."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from pds.clients.commands.bound_flags import add_bound_flags, bound_flags
from pds.clients.commands.console import fail
from pds.clients.commands.impairment_flags import impairment_from_flags
from pds.clients.commands.robot_flags import (
    add_robot_model_flag,
    add_scene_flag,
    robot_model_unavailable,
)

if TYPE_CHECKING:
    from pds.protocol.link_impairment import ImpairmentSpec


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    up = verbs.add_parser(
        "up",
        help="start a local deployment: controller (MuJoCo), visualiser, REST API and dashboard; "
        "Ctrl-C stops it",
    )
    add_robot_model_flag(up)
    add_scene_flag(up)
    add_bound_flags(up)
    up.add_argument("--robot", default="arm1", help="robot id (default arm1)")
    up.add_argument("--task", help="task to start with (default: hold the home pose)")
    up.add_argument("--api-port", type=int, default=8000, help="REST API port (default 8000)")
    up.add_argument("--zenoh-port", type=int, default=7447, help="Zenoh port (default 7447)")
    up.add_argument("--viz-port", type=int, default=7000, help="meshcat viewer port (7000)")
    up.add_argument("--zmq-port", type=int, default=6000, help="meshcat command port (6000)")
    up.add_argument("--no-viz", action="store_true", help="start no visualiser")
    up.add_argument(
        "--realtime-priority",
        type=int,
        default=80,
        help="SCHED_FIFO priority of the controller's loop where permitted (root or "
        "CAP_SYS_NICE; default 80)",
    )
    up.add_argument(
        "--no-realtime", action="store_true", help="keep the loop on the ordinary scheduler"
    )
    up.add_argument("--db", help="SQLite file of the stored tasks (default STATE_DIR/api.sqlite3)")
    up.add_argument(
        "--state-dir",
        default=".pds",
        help="folder of the deployment's state: the task database and the Zenoh credentials "
        "(STATE_DIR/zenoh/, made on first use and kept; default .pds)",
    )
    up.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another controller's Zenoh endpoint for the API and the visualiser (repeatable)",
    )
    up.add_argument(
        "--no-zenoh-auth",
        action="store_true",
        help="no Zenoh authentication or access control: a trusted bench only",
    )
    up.add_argument(
        "--relay",
        action="store_true",
        help="put a pds relay between the controller and its clients (the API, the visualiser), "
        "its impairment set from the dashboard (docs/network.md)",
    )
    up.add_argument("--relay-port", type=int, default=7448, help="the relay's Zenoh port (7448)")
    up.add_argument(
        "--network-delay-ms", type=float, help="start the relay with this one-way delay [ms]"
    )
    up.add_argument(
        "--network-jitter-ms", type=float, help="start the relay with this delay jitter [ms]"
    )
    up.add_argument(
        "--network-loss", type=float, help="start the relay with this loss probability (0-1)"
    )
    up.add_argument(
        "--network-reorder",
        action="store_true",
        help="start the relay letting jitter reorder the messages of a key (default: each key "
        "keeps its order)",
    )
    up.add_argument(
        "--fake-robot",
        action="store_true",
        help="the controller drives pds fake-robot over the bridge protocol, as it would a real "
        "arm's driver (docs/bridge.md), instead of MuJoCo in its own process",
    )
    up.add_argument(
        "--fake-robot-port",
        type=int,
        default=7600,
        help="--fake-robot: the bridge's UDP port (default 7600)",
    )
    up.add_argument(
        "--no-bridge-auth",
        action="store_true",
        help="--fake-robot: the bridge without authentication (by default pds up keeps a key "
        "in STATE_DIR/bridge/key and gives it to both sides): a trusted bench only",
    )
    up.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pds.clients.deploy.up import Deployment, run_up

    if not 1 <= args.realtime_priority <= 99:
        return fail(f"--realtime-priority: expected 1 to 99, got {args.realtime_priority}")
    try:
        network = _network(args)
    except ValueError as err:
        return fail(str(err))
    if (unavailable := robot_model_unavailable(args)) is not None:
        return unavailable

    return run_up(
        Deployment(
            robot=args.robot,
            robot_model=args.robot_model,
            scene=args.scene,
            task=Path(args.task) if args.task else None,
            api_port=args.api_port,
            zenoh_port=args.zenoh_port,
            viz_port=None if args.no_viz else args.viz_port,
            zmq_port=args.zmq_port,
            database=Path(args.db) if args.db else None,
            state_dir=Path(args.state_dir),
            realtime_priority=None if args.no_realtime else args.realtime_priority,
            zenoh_auth=not args.no_zenoh_auth,
            also_connect=tuple(args.connect),
            network=network,
            relay_port=args.relay_port,
            fake_robot_port=args.fake_robot_port if args.fake_robot else None,
            bridge_auth=not args.no_bridge_auth,
            controller_flags=tuple(bound_flags(args)),
        )
    )


def _network(args: argparse.Namespace) -> ImpairmentSpec | None:
    """The relay's first impairment, or None without a relay; ValueError."""
    given = (args.network_delay_ms, args.network_jitter_ms, args.network_loss)
    if not args.relay and not args.network_reorder and all(value is None for value in given):
        return None
    delay, jitter, loss = (0.0 if value is None else value for value in given)
    return impairment_from_flags(delay, jitter, loss, args.network_reorder, "--network-")

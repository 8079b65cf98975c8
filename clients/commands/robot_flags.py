"""The flags that say which arm a command simulates or drives: --robot-model, checked against what
is installed here, and --joint-friction."""

from __future__ import annotations

import argparse

from pds.clients.commands.console import fail


def add_robot_model_flag(parser: argparse.ArgumentParser) -> None:
    """--robot-model, one of the robot profiles (`pds.protocol.robots.ROBOTS`)."""
    from pds.protocol.robots import DEFAULT_ROBOT, ROBOTS

    parser.add_argument(
        "--robot-model",
        choices=list(ROBOTS),
        default=DEFAULT_ROBOT,
        help=f"which arm (default {DEFAULT_ROBOT}): "
        + "; ".join(f"{name}: {profile.summary}" for name, profile in ROBOTS.items()),
    )


def add_joint_friction_flag(parser: argparse.ArgumentParser) -> None:
    """--joint-friction, of a command that simulates the arm."""
    parser.add_argument(
        "--joint-friction",
        action="store_true",
        help="give the simulated arm its profile's published joint friction (docs/robots.md); "
        "the controller's model has none, and the audit books what it dissipates",
    )


def add_scene_flag(parser: argparse.ArgumentParser) -> None:
    """--scene, what surrounds the simulated arm (`pds.protocol.scenes`)."""
    from pds.protocol.scenes import SCENES

    parser.add_argument(
        "--scene",
        choices=list(SCENES),
        default="none",
        help="what surrounds the simulated arm: "
        + "; ".join(f"{name}: {summary}" for name, summary in SCENES.items()),
    )


def robot_model_unavailable(args: argparse.Namespace) -> int | None:
    """Exit code 2 and why, when the robot of `--robot-model` cannot be loaded here (its
    package, an optional extra, is not installed); None when it can."""
    from pds.protocol.robots import RobotModelError, robot_profile

    try:
        robot_profile(args.robot_model).description_path()
    except RobotModelError as err:
        return fail(f"--robot-model: {err}")
    return None

"""`pds sim`: a task run headless in lockstep with MuJoCo, and its energy audit written."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pds.clients.commands.console import EXIT_RUN_FAILED, fail
from pds.clients.commands.robot_flags import (
    add_joint_friction_flag,
    add_robot_model_flag,
    add_scene_flag,
    robot_model_unavailable,
)


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = verbs.add_parser(
        "sim", help="run a task headless in lockstep with MuJoCo and write its energy audit"
    )
    add_robot_model_flag(sim)
    add_joint_friction_flag(sim)
    add_scene_flag(sim)
    sim.add_argument("task", help="task file (YAML or JSON)")
    sim.add_argument("--perturbation", help="perturbation file (YAML or JSON); default none")
    sim.add_argument("--seconds", type=float, default=10.0, help="simulated time [s]")
    sim.add_argument(
        "--out",
        required=True,
        help="output folder: new, empty, or a previous run's folder (which is replaced)",
    )
    sim.add_argument("--no-figure", action="store_true", help="skip the PNG figure")
    sim.add_argument("--quiet", action="store_true", help="no progress or verdict on stderr")
    sim.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pds.protocol.errors import SpecError
    from pds.protocol.perturbation import PerturbationFile, load_perturbation_file
    from pds.protocol.task import load_task

    try:
        task = load_task(args.task)
        perturbation = (
            load_perturbation_file(args.perturbation)
            if args.perturbation is not None
            else PerturbationFile(profiles=[])
        )
    except SpecError as err:
        return fail(str(err))

    from pds.server.control.factory import build_controller
    from pds.server.control.robot_model import RobotModel
    from pds.server.control.start_pose import start_configuration
    from pds.server.runtime.lockstep import run_lockstep
    from pds.server.runtime.run_output import OutputFolderError, check_output_folder, write_run
    from pds.sim_backend.errors import BackendError
    from pds.sim_backend.mujoco_backend import MujocoBackend

    if (unavailable := robot_model_unavailable(args)) is not None:
        return unavailable
    robot = RobotModel.for_robot(args.robot_model)
    backend = MujocoBackend.for_robot(
        args.robot_model, joint_friction=args.joint_friction, scene=args.scene
    )
    period = backend.period_s
    if not period <= args.seconds <= 24 * 3600:
        return fail(f"--seconds: must be in [{period:g}, 86400] s, got {args.seconds:g}")
    out = Path(args.out)
    try:
        check_output_folder(out)
    except OutputFolderError as err:
        return fail(f"--out: {err}")
    try:
        # What depends on the robot as well as the file: the start pose must be reachable and
        # the gains must fit this arm. Checked before anything runs.
        start_configuration(robot, task.start)
        build_controller(task, robot.joint_limits, period)
    except ValueError as err:
        return fail(f"{args.task}: {err}")

    from pds.server.control.ds_sanity import sanity_warnings

    for warning in sanity_warnings(task):
        print(f"pds sim: warning: {args.task}: {warning}", file=sys.stderr)
    try:
        result = run_lockstep(
            task,
            perturbation,
            args.seconds,
            backend,
            robot,
            progress=None if args.quiet else _progress,
        )
    except BackendError as err:
        print(f"pds: simulation failed, nothing written: {err}", file=sys.stderr)
        return EXIT_RUN_FAILED
    write_run(out, result, task, perturbation, figure=not args.no_figure)
    summary = result.summary
    print(json.dumps(summary, indent=2))
    if not args.quiet:
        verdict = "passive" if summary["passive"] else "NOT PASSIVE"
        reasons = "".join(f"; {reason}" for reason in summary["verdict_reasons"])
        print(
            f"pds sim: {verdict}: the residual rose at most "
            f"{summary['max_residual_drawup_J']:.3g} J over any interval (tolerance "
            f"{summary['passivity_tolerance_J']:.3g} J){reasons}; wrote {out}/",
            file=sys.stderr,
        )
    return 0


def _progress(simulated_s: float, total_s: float) -> None:
    share = 100 * simulated_s / total_s
    print(
        f"pds sim: {simulated_s:6.1f} / {total_s:.1f} s simulated ({share:3.0f} %)",
        file=sys.stderr,
        flush=True,
    )

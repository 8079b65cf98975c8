"""`pds teleop`: a robot's end effector teleoperated from a simulated haptic master over the wave
channel."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Any

from pds.clients.commands.console import fail
from pds.clients.commands.zenoh_flags import add_robot_link_flags, zenoh_login


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    teleop = verbs.add_parser(
        "teleop",
        help="teleoperate a robot's end effector from a simulated haptic master (wave channel)",
    )
    add_robot_link_flags(teleop)
    teleop.add_argument("--seconds", type=float, default=10.0, help="how long [s]")
    teleop.add_argument(
        "--target",
        default="0,0.05,0",
        help="the operator's step target x,y,z [m] relative to the start (1 value with --axes 1)",
    )
    teleop.add_argument("--step-at", type=float, default=0.5, help="when the step comes [s]")
    teleop.add_argument("--sine-amplitude", default=None, help="x,y,z [m] of a sinusoid added")
    teleop.add_argument("--sine-hz", type=float, default=0.5, help="its frequency [Hz]")
    teleop.add_argument("--start", default=None, help="the master's initial q x,y,z [m]")
    teleop.add_argument("--axes", type=int, choices=(1, 3), default=3)
    teleop.add_argument("--impedance", type=float, default=50.0, help="wave impedance b [N s/m]")
    teleop.add_argument("--lam", type=float, default=2.0, help="λ [1/s]; 0: velocity waves")
    teleop.add_argument("--gain", type=float, default=100.0, help="K_m and K_s [N s/m]")
    teleop.add_argument("--gap", choices=("hold", "zero"), default="hold")
    teleop.add_argument("--max-force", type=float, default=60.0, help="session limit [N]")
    teleop.add_argument("--budget", type=float, default=200.0, help="session energy budget [J]")
    teleop.add_argument("--samples-out", default=None, help="write each period as JSON lines")
    teleop.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pds.clients.sdk.haptic_master import Sinusoid, Step, Target
    from pds.clients.sdk.robot_link import ControllerRefusedError, LinkError, RobotLink
    from pds.clients.sdk.teleop import MasterDesign, run_teleop
    from pds.protocol.commands import SessionLimits, TeleopSettings
    from pds.protocol.transport import CredentialsError

    try:
        axes = args.axes
        settings = TeleopSettings(
            impedance_N_s_m=args.impedance,
            lam_per_s=args.lam,
            gain_N_s_m=args.gain,
            axes=axes,
            gap=args.gap,
        )
        parts: list[Any] = [
            Step(
                at_s=args.step_at,
                before=(0.0,) * axes,
                after=_vector_arg(args.target, axes, "--target"),
            )
        ]
        if args.sine_amplitude is not None:
            amplitude = _vector_arg(args.sine_amplitude, axes, "--sine-amplitude")
            parts.append(
                Sinusoid(amplitude=amplitude, frequency_hz=args.sine_hz, start_s=args.step_at)
            )
        start = (0.0,) * axes if args.start is None else _vector_arg(args.start, axes, "--start")
        design = MasterDesign(gain_N_s_m=args.gain, start_m=start)
        limits = SessionLimits(max_force_N=args.max_force, energy_budget_J=args.budget)
        if not args.seconds > 0:
            raise ValueError(f"--seconds: expected a positive number, got {args.seconds:g}")
        credentials, mode, tls = zenoh_login(args)
    except (CredentialsError, ValueError) as err:
        return fail(str(err))
    with contextlib.ExitStack() as stack:
        samples = (
            stack.enter_context(Path(args.samples_out).open("w")) if args.samples_out else None
        )

        def write(sample: Any) -> None:
            if samples is not None:
                samples.write(json.dumps(sample.__dict__) + "\n")

        try:
            with RobotLink.connect(
                args.robot, args.connect, credentials, mode=mode, tls=tls
            ) as link:
                report = run_teleop(
                    link,
                    Target(tuple(parts)),
                    args.seconds,
                    settings,
                    design,
                    limits,
                    on_period=write,
                )
        except (LinkError, ControllerRefusedError, ValueError) as err:
            return fail(str(err))
    error = "n/a" if report.final_error_m is None else f"{report.final_error_m * 1e3:.3g} mm"
    print(
        f"pds teleop: {report.seconds:g} s, {report.received} of {report.periods} periods' "
        f"packets from the robot ({report.late_periods} late); the slave ended {error} from "
        f"the master; the channel's stored energy stayed ≥ {report.min_stored_energy_J:.3g} J "
        f"({'passive' if report.min_stored_energy_J >= 0 else 'NOT passive'})",
        file=sys.stderr,
        flush=True,
    )
    print(json.dumps(report.summary(), indent=2), flush=True)  # last: for a script
    return 0


def _vector_arg(text: str, axes: int, name: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{name}: expected {axes} comma-separated numbers, got {text!r}") from None
    if len(values) != axes or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: expected {axes} finite comma-separated numbers, got {text!r}")
    return values

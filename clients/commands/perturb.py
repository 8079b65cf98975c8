"""The verbs that watch and push one robot live over Zenoh: `pds state` and `pds perturb`."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import TYPE_CHECKING

from pds.clients.commands.console import fail
from pds.clients.commands.zenoh_flags import add_robot_link_flags, zenoh_login

if TYPE_CHECKING:
    from pds.clients.sdk.robot_link import RobotLink
    from pds.protocol.commands import SessionLimits
    from pds.protocol.force_profile import ForceProfile
    from pds.protocol.state_wire import StateFrame

SEND_PERIOD_S = 0.005
"""Wrench messages are sent at 200 Hz: well inside the controller's 100 ms watchdog."""


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    state = verbs.add_parser(
        "state",
        help="print a robot's state (50 Hz stream): a line per frame on a terminal, JSON lines "
        "when piped or with --json",
    )
    add_robot_link_flags(state)
    state.add_argument("--count", type=int, default=1, help="frames to print (default 1)")
    state.add_argument("--follow", action="store_true", help="print until interrupted")
    state.add_argument(
        "--json", action="store_true", help="JSON lines even on a terminal (StateFrame.as_dict)"
    )
    state.set_defaults(handler=run_state)

    perturb = verbs.add_parser(
        "perturb", help="play a perturbation file live on a robot through a perturbation session"
    )
    perturb.add_argument("profile", help="perturbation file (the scripted profiles of pds sim)")
    add_robot_link_flags(perturb)
    perturb.add_argument("--max-force", type=float, default=30.0, help="session limit [N]")
    perturb.add_argument("--max-torque", type=float, default=5.0, help="session torque limit [N m]")
    perturb.add_argument("--budget", type=float, default=20.0, help="session energy budget [J]")
    perturb.add_argument(
        "--passivity",
        choices=("auto", "off", "observe", "enforce"),
        default="auto",
        help="a hand-spring file is a two-port reporting its hand's energy: 'enforce' (the "
        "default for one hand spring, 'auto') lets the session deliver no more than that "
        "whatever the network's delay; 'observe' only watches, and the audit flags energy "
        "the network made; 'off' (the default for force sources) relies on the budget alone",
    )
    perturb.set_defaults(handler=run_perturb)


def run_state(args: argparse.Namespace) -> int:
    from pds.clients.sdk.robot_link import LinkError, RobotLink
    from pds.protocol.transport import CredentialsError

    try:
        credentials, mode, tls = zenoh_login(args)
        with RobotLink.connect(args.robot, args.connect, credentials, mode=mode, tls=tls) as link:
            as_json = args.json or not sys.stdout.isatty()
            print_states(link, None if args.follow else args.count, as_json)
    except (LinkError, CredentialsError, ValueError) as err:
        return fail(str(err))
    except KeyboardInterrupt:
        pass
    return 0


def run_perturb(args: argparse.Namespace) -> int:
    from pds.clients.sdk.robot_link import ControllerRefusedError, LinkError, RobotLink
    from pds.protocol.commands import SessionLimits
    from pds.protocol.errors import SpecError
    from pds.protocol.force_profile import ForceProfile, TwoPortSpring
    from pds.protocol.perturbation import load_perturbation_file
    from pds.protocol.transport import CredentialsError

    try:
        profile = ForceProfile(load_perturbation_file(args.profile))
        passivity = args.passivity
        if passivity == "auto":
            kinds = [p.type for p in profile.spec.profiles]
            passivity = "enforce" if kinds == ["hand_spring"] else "off"
        limits = SessionLimits(
            max_force_N=args.max_force,
            max_torque_Nm=args.max_torque,
            energy_budget_J=args.budget,
            passivity=passivity,
        )
        if passivity != "off":
            TwoPortSpring(profile)  # a force source cannot be a two-port: say so now
        credentials, mode, tls = zenoh_login(args)
    except (SpecError, CredentialsError, ValueError) as err:
        return fail(str(err))
    try:
        with RobotLink.connect(args.robot, args.connect, credentials, mode=mode, tls=tls) as link:
            summary = run_profile(link, profile, limits)
    except (LinkError, ControllerRefusedError, ValueError) as err:
        return fail(str(err))
    # The line for a person first (stderr), then the JSON, last, for a script reading it.
    print(
        f"pds perturb: pushed {args.robot} for {summary['duration_s']:.3g} s, peak force "
        f"{summary['peak_force_N']:.3g} N, work {summary['work_J']:.3g} J of the session's "
        f"{args.budget:g} J budget; session closed",
        file=sys.stderr,
        flush=True,
    )
    print(json.dumps(summary), flush=True)
    return 0


def print_states(link: RobotLink, count: int | None, as_json: bool = True) -> None:
    """One line per frame of the 50 Hz stream, `count` of them or until interrupted: JSON
    (`StateFrame.as_dict`), or for a person reading a terminal, `state_line`."""
    for frame in link.states(count=count):
        print(json.dumps(frame.as_dict()) if as_json else state_line(frame), flush=True)


def state_line(frame: StateFrame) -> str:
    """A frame in one line for a person: time, mode, where the end effector is, the tank and
    the audit's verdict, and a contact task's force."""
    energy = frame.energy
    x = ", ".join(f"{v:.3f}" for v in frame.ee_position)
    verdict = "passive" if frame.passive else "NOT passive: " + ", ".join(frame.failed_checks)
    line = (
        f"t {frame.time_s:9.3f} s  {frame.mode:<7}  x ({x}) m  {frame.distance_to_attractor_m:.3f} "
        f"m from x*  tank {energy['tank']:.3g} J  rise {energy['drawup']:.2g} J of "
        f"{energy['tolerance']:.2g} J: {verdict}"
    )
    if math.isfinite(frame.normal_force_desired_N):
        line += (
            f"  contact {frame.normal_force_N:.3g} N measured, {frame.normal_force_desired_N:.3g}"
            " N asked"
        )
    return line


def run_profile(link: RobotLink, profile: ForceProfile, limits: SessionLimits) -> dict[str, float]:
    """Play a scripted force profile live: the forces the simulator would apply, sent over a
    perturbation session at 200 Hz, in wall time from now. Positions for profiles that need
    them (a hand spring) come from the robot's newest frame of its every-tick stream.

    With `limits.passivity` other than "off", the profile must be one hand spring, played as a
    two-port (`TwoPortSpring`): each message reports the energy the hand has put in, and the
    controller lets the session deliver no more than that (or, with "observe", watches)."""
    import numpy as np

    from pds.clients.sdk.fleet import Fleet
    from pds.protocol.force_profile import TwoPortSpring

    two_port = TwoPortSpring(profile) if limits.passivity != "off" else None
    peak = 0.0
    with (
        Fleet(link.session, full_rate=True) as fleet,
        link.open_perturbation(limits) as session,
    ):
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) <= profile.end_time_s:
            received = fleet.latest(link.robot)
            position = received.frame.ee_position if received is not None else None
            if position is None and two_port is not None:
                time.sleep(SEND_PERIOD_S)  # a spring needs to know where the arm is
                continue
            if position is None:
                position, velocity = np.zeros(3), np.zeros(3)
            else:
                assert received is not None
                velocity = received.frame.ee_twist[:3]
            if two_port is None:
                wrench = profile.wrench(elapsed, position, velocity)
                session.send(tuple(float(v) for v in wrench))
            else:
                wrench = two_port.update(elapsed, position, velocity)
                session.send(tuple(float(v) for v in wrench), two_port.energy_in_J)
            peak = max(peak, float(np.linalg.norm(wrench[:3])))
            time.sleep(SEND_PERIOD_S)
        final = session.status()
    summary = {"duration_s": profile.end_time_s, "peak_force_N": peak, "work_J": final.work_J}
    if two_port is not None:
        summary |= {
            "energy_in_J": final.energy_in_J,
            "delivered_J": final.delivered_J,
            "passivity_margin_J": final.passivity_margin_J,
            "passivity_interventions": final.passivity_interventions,
        }
    return summary

"""`pds experiment`: a published experiment reproduced, its README, results and figures
written (plate-insertion, teleop-seed)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pds.clients.commands.console import EXIT_RUN_FAILED, fail

if TYPE_CHECKING:
    from pds.protocol.robots import JointFriction
    from pds.server.experiments.plate_insertion import Location


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    experiment = verbs.add_parser("experiment", help="reproduce a published experiment")
    experiments = experiment.add_subparsers(dest="experiment", required=True)
    plate = experiments.add_parser(
        "plate-insertion",
        help="the paper's plate insertion: passive DS (A) vs open-loop impedance (B)",
    )
    plate.add_argument(
        "--out", default="docs/experiments/plate-insertion", help="folder of the outputs"
    )
    plate.add_argument("--runs", type=int, default=5, help="runs per location and controller")
    plate.add_argument("--seconds", type=float, default=15.0, help="length of each run [s] (15)")
    plate.add_argument("--locations", type=int, default=3, help="how many locations (1-3)")
    plate.add_argument(
        "--no-joint-friction",
        action="store_true",
        help="simulate the arm without its joint friction (on by default, as the paper's arm had)",
    )
    plate.add_argument(
        "--gains",
        type=float,
        nargs="*",
        help="the DS gains [1/s] to sweep (default 0.25 0.5 1 2; none: no sweep)",
    )
    plate.add_argument(
        "--ds",
        choices=("hand-shaped", "learned"),
        default="hand-shaped",
        help="the task DS: shaped by hand (default), or the LMDS learned from the committed "
        "demonstrations (server/experiments/plate_reach_demonstrations/; no gain sweep)",
    )
    plate.add_argument(
        "--calibrate-lambda1",
        action="store_true",
        help="instead of the experiment: find, per location, the smallest λ_1 that starts the "
        "arm from the start pose against its friction (writes lambda1_calibration.json)",
    )
    plate.set_defaults(handler=run_plate_insertion)
    teleop_seed = experiments.add_parser(
        "teleop-seed",
        help="the seed talk's delayed teleoperation: traditional vs Chopra-Spong-Lozano wave "
        "channel, then jitter, loss, congestion and force reflection",
    )
    teleop_seed.add_argument("--out", default="docs/teleop", help="folder of the outputs")
    teleop_seed.add_argument(
        "--seconds", type=float, default=15.0, help="length of each sweep run [s] (15)"
    )
    teleop_seed.set_defaults(handler=run_teleop_seed)


def run_plate_insertion(args: argparse.Namespace) -> int:
    if args.runs < 1 or args.seconds <= 0 or not 1 <= args.locations <= 3:
        return fail("expected --runs ≥ 1, --seconds > 0 and --locations from 1 to 3")
    from pds.server.experiments.plate_insertion import GAIN_SWEEP_PER_S, JOINT_FRICTION, LOCATIONS

    gains = GAIN_SWEEP_PER_S if args.gains is None else tuple(args.gains)
    if not all(math.isfinite(gain) and gain > 0 for gain in gains):
        return fail(f"--gains: expected rates > 0 [1/s], got {' '.join(map(str, gains))}")

    friction = None if args.no_joint_friction else JOINT_FRICTION
    locations = LOCATIONS[: args.locations]
    if args.calibrate_lambda1:
        if friction is None:
            return fail("--calibrate-lambda1: λ_1 is calibrated against the joint friction")
        return _calibrate_lambda1(Path(args.out), locations, friction)
    from pds.server.experiments.plate_insertion_report import run_experiment

    results = run_experiment(
        Path(args.out),
        runs=args.runs,
        seconds=args.seconds,
        locations=locations,
        progress=_progress,
        joint_friction=friction,
        gains=gains,
        ds=args.ds,
    )
    _say_written(results, args.out)
    return 0


def _calibrate_lambda1(out: Path, locations: tuple[Location, ...], friction: JointFriction) -> int:
    """`pds experiment plate-insertion --calibrate-lambda1`: the smallest λ_1 that starts the
    arm, per location, into `out`/lambda1_calibration.json."""
    from pds.server.experiments import lambda1_calibration as calibration

    found = calibration.calibrate_all(out, friction, locations)
    report = {
        "definition": (
            f"the smallest lambda_1 of controller A with which the flange, released at rest from "
            f"the start pose, leaves a {calibration.BALL_M * 1e3:g} mm ball within "
            f"{calibration.WINDOW_S:g} s"
        ),
        "paper_lambda_1_Ns_per_m": 20.0,
        "locations": [c.as_dict() for c in found],
    }
    (out / "lambda1_calibration.json").write_text(json.dumps(report, indent=2) + "\n")
    for c in found:
        print(
            f"pds experiment: {c.location}: λ_1 = {c.lambda_1_Ns_per_m:.3g} N·s/m starts the arm "
            f"({c.below_Ns_per_m:.3g} does not; joint {c.breakaway_joint + 1}'s friction is "
            f"exceeded at rest from {c.quasi_static_Ns_per_m:.3g}); the paper's 20 is "
            f"{20.0 / c.lambda_1_Ns_per_m:.3g} times it",
            file=sys.stderr,
        )
    print(json.dumps(report, indent=2))
    return 0


def run_teleop_seed(args: argparse.Namespace) -> int:
    if not 5.0 <= args.seconds <= 120.0:
        return fail("expected --seconds from 5 to 120")
    from pds.server.experiments.teleop_seed_report import run_experiment

    results = run_experiment(Path(args.out), seconds=args.seconds, progress=_progress)
    _say_written(results, args.out)
    findings = results["findings"]
    checks = ("traditional_keeps_the_offset", "csl_converges")
    passive = findings["channel_energy_never_negative_with_the_bound"]
    return 0 if passive and all(findings[c] for c in checks) else EXIT_RUN_FAILED


def _progress(line: str) -> None:
    print(f"pds experiment: {line}", file=sys.stderr, flush=True)


def _say_written(results: dict[str, Any], out: str) -> None:
    """The findings as JSON on stdout, then where the experiment's outputs went."""
    print(json.dumps(results["findings"], indent=2))
    print(f"pds experiment: wrote {out}/README.md, results.json and the figures")

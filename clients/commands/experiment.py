"""`pds experiment`: a published experiment reproduced, its README, results and figures
written (plate-insertion, teleop-seed, contact)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pds.clients.commands.console import EXIT_RUN_FAILED, command_line, fail

if TYPE_CHECKING:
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
        "--friction",
        nargs="+",
        choices=("paper-ratio", "published"),
        default=["paper-ratio", "published"],
        help="the joint friction settings to run: the published figures scaled to the paper's "
        "ratio of friction to drive (the experiment's own), and as published (default: both)",
    )
    plate.add_argument(
        "--ds",
        choices=("learned", "hand-shaped"),
        default="learned",
        help="the task DS: the LMDS learned from the committed demonstrations "
        "(server/experiments/plate_reach_demonstrations/; default), or the earlier one shaped "
        "by hand",
    )
    plate.add_argument(
        "--no-sweeps",
        action="store_true",
        help="skip the λ_1 calibration, B's stiffness and damping sweeps and the diagnosis: "
        "the runs alone, with the gains fixed in the code (a quick check)",
    )
    plate.add_argument(
        "--calibrate-lambda1",
        action="store_true",
        help="instead of the experiment: find, per location and start, the smallest λ_1 that "
        "starts the arm against each friction setting (writes lambda1_calibration.json)",
    )
    plate.add_argument(
        "--calibrate-friction",
        action="store_true",
        help="instead of the experiment: find the scale of the published friction at which the "
        "λ_1 calibration gives the paper's 20 N·s/m (writes friction_scale.json)",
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
    contact = experiments.add_parser(
        "contact",
        help="force generation in contact: polish a table at 5, 10 and 20 N with the passive DS "
        "(the force through the tank) vs hybrid impedance with force feed-forward, then remove "
        "or lower the table",
    )
    contact.add_argument("--out", default="docs/experiments/contact", help="folder of the outputs")
    contact.add_argument(
        "--seconds",
        type=float,
        default=12.0,
        help="length of each run [s] (12; the table moves at 8 s)",
    )
    contact.add_argument(
        "--forces",
        type=float,
        nargs="+",
        default=[5.0, 10.0, 20.0],
        help="the normal forces to press with [N] (5 10 20)",
    )
    contact.set_defaults(handler=run_contact)


def run_plate_insertion(args: argparse.Namespace) -> int:
    if args.runs < 1 or args.seconds <= 0 or not 1 <= args.locations <= 3:
        return fail("expected --runs ≥ 1, --seconds > 0 and --locations from 1 to 3")
    from pds.server.experiments.plate_insertion import LOCATIONS

    locations = LOCATIONS[: args.locations]
    settings = tuple(dict.fromkeys(args.friction))  # in order, once each
    if args.calibrate_friction:
        return _calibrate_friction(Path(args.out), locations, args.ds)
    if args.calibrate_lambda1:
        return _calibrate_lambda1(Path(args.out), locations, settings, args.ds)
    from pds.server.experiments.plate_insertion_report import run_experiment

    results = run_experiment(
        Path(args.out),
        runs=args.runs,
        seconds=args.seconds,
        locations=locations,
        settings=settings,
        ds=args.ds,
        sweeps=not args.no_sweeps,
        progress=_progress,
        command=command_line(),
    )
    _say_written(results, args.out)
    return 0


def _calibrate_lambda1(
    out: Path, locations: tuple[Location, ...], settings: tuple[str, ...], ds: str
) -> int:
    """`pds experiment plate-insertion --calibrate-lambda1`: the smallest λ_1 that starts the
    arm, per friction setting, location and start, into `out`/lambda1_calibration.json."""
    from pds.server.experiments import lambda1_calibration as calibration
    from pds.server.experiments.plate_insertion import FRICTION_SETTINGS

    report: dict[str, Any] = {"definition": _calibration_definition(), "settings": {}}
    for setting in settings:
        found = calibration.calibrate_all(FRICTION_SETTINGS[setting], locations, ds)
        starting = calibration.starting_lambda_1(found)
        report["settings"][setting] = {
            "lambda_1_Ns_per_m": starting,
            "calibrations": [c.as_dict() for c in found],
        }
        print(
            f"pds experiment: {setting} friction: λ_1 = {starting:.4g} N·s/m starts the arm from "
            f"every start (the paper's: {calibration.PAPER_LAMBDA_1_NS_PER_M:g})",
            file=sys.stderr,
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "lambda1_calibration.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


def _calibration_definition() -> str:
    from pds.server.experiments import lambda1_calibration as calibration

    return (
        f"the smallest lambda_1 of controller A with which the flange, released at rest from a "
        f"start pose, leaves a {calibration.BALL_M * 1e3:g} mm ball within "
        f"{calibration.WINDOW_S:g} s"
    )


def _calibrate_friction(out: Path, locations: tuple[Location, ...], ds: str) -> int:
    """`pds experiment plate-insertion --calibrate-friction`: the scale of the published
    friction at which the calibration gives the paper's λ_1, into `out`/friction_scale.json."""
    from pds.server.experiments import lambda1_calibration as calibration
    from pds.server.experiments.plate_insertion import JOINT_FRICTION

    try:
        steps = calibration.paper_ratio_scale(JOINT_FRICTION, locations, ds, progress=_progress)
    except RuntimeError as err:
        print(f"pds: error: --calibrate-friction: {err}", file=sys.stderr)
        return EXIT_RUN_FAILED
    report = {
        "definition": _calibration_definition(),
        "paper_lambda_1_Ns_per_m": calibration.PAPER_LAMBDA_1_NS_PER_M,
        "scale": steps[-1].scale,
        "tries": [
            {"scale": step.scale, "lambda_1_Ns_per_m": step.lambda_1_Ns_per_m} for step in steps
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "friction_scale.json").write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"pds experiment: the published friction × {steps[-1].scale:g} gives λ_1 = "
        f"{steps[-1].lambda_1_Ns_per_m:.4g} N·s/m (set PAPER_RATIO_FRICTION_SCALE in "
        "server/experiments/plate_insertion.py to it)",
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


def run_contact(args: argparse.Namespace) -> int:
    from pds.protocol.contact import MAX_CONTACT_FORCE_N
    from pds.server.experiments import contact_report, contact_setup

    if args.seconds <= contact_setup.EVENT_S + contact_report.SETTLE_S or args.seconds > 120:
        return fail(
            f"expected --seconds above {contact_setup.EVENT_S + contact_report.SETTLE_S:g} (the "
            "table moves at 8 s) and at most 120"
        )
    if not all(0.0 < force <= MAX_CONTACT_FORCE_N for force in args.forces):
        return fail(f"expected --forces in (0, {MAX_CONTACT_FORCE_N:g}] N, got {args.forces}")
    results = contact_report.run_experiment(
        Path(args.out),
        seconds=args.seconds,
        forces=tuple(dict.fromkeys(args.forces)),
        progress=lambda done, total: _progress(f"run {done} of {total}"),
        command=command_line(),
    )
    for line in contact_report.summary_lines(results):
        print(line)
    print(f"pds experiment: wrote {args.out}/README.md, results.json and the figures")
    return 0 if results["findings"]["passive_where_promised"] else EXIT_RUN_FAILED


def _progress(line: str) -> None:
    print(f"pds experiment: {line}", file=sys.stderr, flush=True)


def _say_written(results: dict[str, Any], out: str) -> None:
    """The findings as JSON on stdout, then where the experiment's outputs went."""
    if "settings" in results:  # plate insertion: the findings of each friction setting
        findings = {name: record["findings"] for name, record in results["settings"].items()}
    else:
        findings = results["findings"]
    print(json.dumps(findings, indent=2))
    print(f"pds experiment: wrote {out}/README.md, results.json and the figures")

"""`pds walk`: the passive-walking half of the talk on the compass-gait biped
(docs/walking/README.md): a gait found and described, or the whole study written."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from pds.clients.commands.console import EXIT_RUN_FAILED, command_line, fail


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    walk = verbs.add_parser(
        "walk", help="the compass-gait biped: its passive gait, controlled symmetry, energy shaping"
    )
    kinds = walk.add_subparsers(dest="walk", required=True)
    gait = kinds.add_parser(
        "gait", help="the walker's period-one gait on a slope: fixed point, period, multipliers"
    )
    gait.add_argument("--profile", default="goswami1998", help="walker profile name or YAML file")
    gait.add_argument("--slope-deg", type=float, help="the slope [°] (default: the profile's)")
    gait.add_argument(
        "--symmetry",
        action="store_true",
        help="with the controlled-symmetry law mapping the profile's passive gait to --slope-deg",
    )
    gait.set_defaults(handler=run_gait)
    study = kinds.add_parser(
        "study",
        help="the whole study: gait, bifurcation, basin, controlled symmetry and energy shaping, "
        "written as results.json, figures and a README",
    )
    study.add_argument("--out", default="docs/walking", help="folder of the outputs")
    study.add_argument("--profile", default="goswami1998", help="walker profile name or YAML file")
    study.add_argument(
        "--quick", action="store_true", help="small grids and few steps: a check, not the figures"
    )
    study.set_defaults(handler=run_study)


def run_gait(args: argparse.Namespace) -> int:
    import numpy as np

    from pds.protocol.walkers import WalkerProfileError, load_walker_profile
    from pds.server.walking import gait_analysis as analysis
    from pds.server.walking import laws
    from pds.server.walking.compass_gait import CompassGait
    from pds.server.walking.study import GUESS

    try:
        profile = load_walker_profile(args.profile)
    except WalkerProfileError as err:
        return fail(str(err))
    slope_deg = profile.slope_deg if args.slope_deg is None else args.slope_deg
    if not math.isfinite(slope_deg) or not -10.0 <= slope_deg <= 15.0:
        return fail(f"--slope-deg: expected a slope from -10 to 15°, got {slope_deg}")
    model = CompassGait.from_profile(profile)
    slope = math.radians(slope_deg)
    control = laws.symmetry(model, profile.slope_rad) if args.symmetry else None
    guess = GUESS + (np.array([profile.slope_rad - slope, 0.0, 0.0]) if args.symmetry else 0.0)
    try:
        gait = analysis.find_gait(model, slope, guess, control)
    except (analysis.GaitError, np.linalg.LinAlgError) as err:
        print(f"pds walk: no gait found on {slope_deg:g}°: {err}", file=sys.stderr)
        return EXIT_RUN_FAILED
    largest = float(np.max(np.abs(gait.multipliers)))
    law = " with controlled symmetry" if control else ""
    print(
        f"pds walk: {profile.name} on {slope_deg:g}°{law}: "
        f"period {gait.period_s:.4f} s, step {gait.step_length_m:.4f} m, "
        f"{gait.speed_m_per_s:.4f} m/s; largest multiplier {largest:.4f} "
        f"({'stable' if gait.stable else 'unstable'})",
        file=sys.stderr,
    )
    from pds.server.walking.study import _gait_record

    print(json.dumps(_gait_record(gait), indent=2))
    return 0


def run_study(args: argparse.Namespace) -> int:
    from pds.protocol.walkers import WalkerProfileError, load_walker_profile
    from pds.server.walking.study import run_study as study

    try:
        load_walker_profile(args.profile)
    except WalkerProfileError as err:
        return fail(str(err))
    results = study(
        Path(args.out),
        args.profile,
        quick=args.quick,
        progress=lambda line: print(f"pds walk: {line}", file=sys.stderr, flush=True),
        command=command_line(),
    )
    gait = results["passive_gait"]
    print(
        f"pds walk: wrote {args.out}/README.md, results.json and the figures; the passive gait "
        f"at {gait['slope_deg']:g}°: period {gait['period_s']:.4f} s, largest multiplier "
        f"{gait['largest_multiplier_modulus']:.4f}",
        file=sys.stderr,
    )
    return 0

"""`pds sweep`: the passivity campaign, many seeded randomized runs judged by both audits,
negative controls included (docs/campaign/)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from pds.clients.commands.console import EXIT_RUN_FAILED, fail


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sweep = verbs.add_parser(
        "sweep",
        help="the passivity campaign: many seeded randomized runs, each judged by both audits, "
        "negative controls included",
    )
    sweep.add_argument("--scenarios", type=int, default=100, help="how many scenarios (100)")
    sweep.add_argument("--seed", type=int, default=0, help="the campaign's seed (0)")
    sweep.add_argument("--seconds", type=float, default=6.0, help="length of each run [s] (6)")
    sweep.add_argument(
        "--workers",
        type=int,
        default=max(1, os.cpu_count() or 1),
        help="worker processes (default: one per CPU)",
    )
    sweep.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run on the Ray cluster at ADDRESS instead ('local' starts one here; needs the "
        "'ray' extra)",
    )
    sweep.add_argument(
        "--public-models",
        help="folder of published LPV-DS and SEDS model files to include (ds-opt's lpvDS/ and "
        "LASA's SEDS/ layouts, docs/campaign); default: none",
    )
    sweep.add_argument(
        "--learned-models",
        default="examples/learned",
        help="folder of learned tasks (pds learn's task.yaml files) to include, if present "
        "(default: the repository's examples/learned)",
    )
    sweep.add_argument("--only", help="run only these scenario indices (comma-separated)")
    sweep.add_argument("--out", required=True, help="output folder (replaced whole)")
    sweep.add_argument("--no-figure", action="store_true", help="skip the PNG figure")
    sweep.add_argument("--quiet", action="store_true", help="no progress on stderr")
    sweep.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.scenarios < 1 or args.seconds <= 0 or args.workers < 1:
        return fail("expected --scenarios ≥ 1, --seconds > 0 and --workers ≥ 1")
    from pds.server.runtime.campaign import (
        ProgressLine,
        run_campaign,
        scenarios_for,
        summarize,
        write_campaign,
    )

    models = Path(args.public_models) if args.public_models else None
    if models is not None and not models.is_dir():
        return fail(f"--public-models: {models} is not a folder")
    try:
        only = [int(index) for index in args.only.split(",")] if args.only else []
    except ValueError:
        return fail(f"--only: expected scenario indices separated by commas, got {args.only!r}")
    if any(index < 0 for index in only):
        return fail(f"--only: scenario indices are ≥ 0, got {args.only!r}")
    learned = Path(args.learned_models)
    if not learned.is_dir():
        print(
            f"pds sweep: {learned} is not here: the campaign runs without learned models",
            file=sys.stderr,
        )
    scenarios = list(scenarios_for(args.scenarios, args.seed, models, args.seconds, only, learned))
    where = f"Ray at {args.ray}" if args.ray else f"{args.workers} worker processes"
    print(f"pds sweep: {len(scenarios)} scenarios on {where}", file=sys.stderr)

    def interrupted(signum: int, _frame: object) -> None:
        raise SystemExit(f"pds sweep: stopped by signal {signum}; nothing written")

    # SIGTERM unwinds like Ctrl-C: the worker pool is terminated on the way out.
    signal.signal(signal.SIGTERM, interrupted)
    try:
        rows, wall_time = run_campaign(
            scenarios,
            workers=args.workers,
            ray_address=args.ray,
            progress=None if args.quiet else ProgressLine(),
        )
    except RuntimeError as err:
        return fail(str(err))
    summary = summarize(rows, wall_time, where)
    command = "pds " + " ".join(sys.argv[1:])
    write_campaign(rows, summary, Path(args.out), command, figure=not args.no_figure)
    print(json.dumps(summary, indent=2))
    verdict = "holds" if summary["verdict"] else "FAILS"
    print(
        f"pds sweep: the verdict {verdict}: {summary['passive_ds_passed']}/"
        f"{summary['passive_ds_runs']} passive-DS runs passed, negative controls flagged "
        f"{sum(c['flagged'] for c in summary['negative_controls'].values())}/"
        f"{sum(c['runs'] for c in summary['negative_controls'].values())}, "
        f"{len(summary['errors'])} errors; {summary['runs_per_s']:.2f} runs/s; wrote {args.out}/",
        file=sys.stderr,
    )
    return 0 if summary["verdict"] else EXIT_RUN_FAILED

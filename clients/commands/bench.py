"""`pds bench KIND`: the benchmarks, each a runner in `pds.clients.bench` that returns its
report, printed as a table (or JSON), and appends its figures to a markdown record when asked
(`--record docs/benchmarks.md`, as `make bench` does: a user's clone stays clean otherwise)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path
from typing import NamedTuple

from pds.clients.commands.console import EXIT_RUN_FAILED, fail


class Benchmark(NamedTuple):
    """Where a benchmark's runner is, what it measures, and what its --seconds mean."""

    module: str
    runner: str
    summary: str
    seconds_help: str


BENCHMARKS = {
    "api": Benchmark(
        "pds.clients.bench.api",
        "run_api_benchmark",
        "N REST clients and N state-stream subscribers on the API beside a controller: "
        "throughput, latency, stream rate, errors, recovery",
        "length of each level of load [s] (default 20)",
    ),
    "tick": Benchmark(
        "pds.clients.bench.tick",
        "run_tick_benchmark",
        "controller and lockstep tick timing",
        "simulated time of each timed run [s] (default 10; the peak-RSS run is six times it)",
    ),
    "loop": Benchmark(
        "pds.clients.bench.loop",
        "run_loop_benchmark",
        "paced loop, idle and under API and subscriber load (real processes)",
        "controller time per scenario [s]",
    ),
    "viz": Benchmark(
        "pds.clients.bench.viz",
        "run_viz_benchmark",
        "paced loop alone, with viz and API, and with a browser on the dashboard",
        "controller time per scenario [s]",
    ),
    "teleop": Benchmark(
        "pds.clients.bench.teleop",
        "run_teleop_benchmark",
        "the arm's end effector teleoperated over a delayed, lossy network (lockstep)",
        "simulated time per run [s]",
    ),
    "port": Benchmark(
        "pds.clients.bench.port",
        "run_port_benchmark",
        "a remote K_h = 1000 N/m spring over a delayed network, with and without passivity",
        "simulated time per run [s]",
    ),
    "bridge": Benchmark(
        "pds.clients.bench.bridge",
        "run_bridge_benchmark",
        "the bridge protocol's round trip on loopback, over UDP and over Zenoh",
        "length of each transport's run [s]",
    ),
    "bridge-loop": Benchmark(
        "pds.clients.bench.bridge_loop",
        "run_bridge_loop_benchmark",
        "the controller driving pds fake-robot over the bridge, against in-process MuJoCo",
        "controller time per run [s]",
    ),
    "bridge-auth": Benchmark(
        "pds.clients.bench.bridge_loop",
        "run_bridge_auth_benchmark",
        "what the bridge's HMAC costs the loop: authenticated and --no-bridge-auth, alternated",
        "controller time per run [s]",
    ),
    "fleet": Benchmark(
        "pds.clients.bench.fleet",
        "run_fleet_benchmark",
        "N = 1, 2, 4, 8 robots' controllers behind one API: lateness, state and API latency",
        "controller time per N [s]",
    ),
    "fleet-router": Benchmark(
        "pds.clients.bench.fleet",
        "run_fleet_router_benchmark",
        "the fleet benchmark through one pds router, every part its client",
        "controller time per N [s]",
    ),
    "router": Benchmark(
        "pds.clients.bench.router",
        "run_router_benchmark",
        "what a pds router costs: a state stream and a query through it, against the mesh",
        "length of the stream [s]",
    ),
    "relay": Benchmark(
        "pds.clients.bench.relay",
        "run_relay_benchmark",
        "what pds relay adds to latency at zero impairment, down, up and query round trip",
        "length of the streams [s]",
    ),
}
"""Every `pds bench` kind, in the order of its help."""


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bench = verbs.add_parser("bench", help="benchmarks")
    kinds = bench.add_subparsers(dest="kind", required=True)
    for kind, benchmark in BENCHMARKS.items():
        parser = kinds.add_parser(kind, help=benchmark.summary)
        parser.add_argument("--seconds", type=float, default=60.0, help=benchmark.seconds_help)
        parser.add_argument(
            "--record",
            help="markdown file to append the figures to (the project's record is "
            "docs/benchmarks.md); default: print only",
        )
        parser.add_argument(
            "--no-record", action="store_true", help="print only (the default; kept for scripts)"
        )
        parser.add_argument("--json", action="store_true", help="print the figures as JSON")
        parser.set_defaults(handler=run)
    kinds.choices["tick"].set_defaults(seconds=10.0)
    api = kinds.choices["api"]
    api.add_argument(
        "--clients",
        default="10,50,200",
        help="the levels of load: N REST clients and N stream subscribers each (10,50,200)",
    )
    api.add_argument(
        "--url", help="the API to load (default: start a pds up of its own, and stop it)"
    )
    api.add_argument(
        "--token",
        help="the API's token, to store the tasks the reads list (default $PDS_API_TOKEN; a "
        "pds up of its own makes one)",
    )
    api.add_argument(
        "--out",
        default="runs/bench-api.json",
        help="JSON file of the figures (runs/bench-api.json)",
    )
    api.set_defaults(handler=run_api, seconds=20.0)
    _register_learn(kinds)


def _register_learn(kinds: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """`pds bench learn`: no --seconds nor record; its own folder of results."""
    learn = kinds.add_parser(
        "learn",
        help="every LASA shape × learner, measured as `pds learn` measures one (docs/learning.md)",
        description="Learn every LASA shape with each method and measure it as `pds learn` "
        "does; write results.json, README.md (the tables) and the figures of the 3 hardest "
        "shapes into --out.",
    )
    learn.add_argument("--shapes", help="LASA shapes, separated by commas (default all 30)")
    learn.add_argument(
        "--methods",
        default="linear,lpvds,seds,lmds",
        help="learners, separated by commas (linear,lpvds,seds,lmds)",
    )
    learn.add_argument("--out", default="runs/bench-learn", help="output folder (runs/bench-learn)")
    learn.add_argument("--seed", type=int, default=0, help="the learners' seed (0)")
    learn.add_argument(
        "--lpvds-epsilon-rel",
        type=float,
        default=None,
        help="LPV-DS's stability margin ε T (default: lpvds.EPSILON_REL)",
    )
    learn.set_defaults(handler=run_learn)


def run(args: argparse.Namespace) -> int:
    benchmark = BENCHMARKS[args.kind]
    runner = getattr(importlib.import_module(benchmark.module), benchmark.runner)
    record = None if args.no_record or args.record is None else Path(args.record)
    try:
        report = runner(seconds=args.seconds, record=record)
    except RuntimeError as err:
        return fail(str(err))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(figures_table(report), end="")
    if record is not None:
        print(f"pds bench {args.kind}: figures appended to {record}", file=sys.stderr)
    return 0


def figures_table(report: dict[str, object], prefix: str = "") -> str:
    """The report's figures, one `name  value` line each (nested ones as `outer.inner`)."""
    lines = []
    for key, value in report.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            lines.append(figures_table(value, f"{name}."))
        else:
            lines.append(f"{name:<44} {value}\n")
    return "".join(lines)


def run_api(args: argparse.Namespace) -> int:
    """`pds bench api`: its levels of load and figures file besides the common flags."""
    from pds.clients.bench.api import run_api_benchmark, table

    try:
        levels = [int(n) for n in args.clients.split(",")]
    except ValueError:
        return fail(f"--clients: expected numbers separated by commas, got {args.clients!r}")
    if not levels or min(levels) < 1 or not args.seconds > 0:
        return fail("--clients: expected counts ≥ 1; --seconds: expected a positive length")
    try:
        report = run_api_benchmark(
            seconds=args.seconds,
            record=None if args.no_record or args.record is None else Path(args.record),
            levels=levels,
            url=args.url,
            token=args.token or os.environ.get("PDS_API_TOKEN"),
            out=Path(args.out),
        )
    except RuntimeError as err:
        return fail(str(err))
    print(table(report), end="")
    print(json.dumps({k: report[k] for k in ("errors", "targets_met")}, indent=2))
    print(f"pds bench api: figures in {args.out}", file=sys.stderr)
    return EXIT_RUN_FAILED if report["errors"] else 0


def run_learn(args: argparse.Namespace) -> int:
    """`pds bench learn`: the table on stdout, the files in --out."""
    from pds.clients.bench.learn import run_learn_benchmark, summary_table

    shapes = [s.strip() for s in args.shapes.split(",") if s.strip()] if args.shapes else None
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    options = (
        {"epsilon_rel": args.lpvds_epsilon_rel} if args.lpvds_epsilon_rel is not None else None
    )
    command = _learn_command(args)
    try:
        report = run_learn_benchmark(
            shapes=shapes,
            methods=methods,
            out=Path(args.out),
            seed=args.seed,
            lpvds_options=options,
            command=command,
        )
    except ValueError as err:
        return fail(str(err))
    print(summary_table(report), end="")
    print(f"pds bench learn: results in {args.out}/", file=sys.stderr)
    return 0


def _learn_command(args: argparse.Namespace) -> str:
    """The command line of `pds bench learn`, rebuilt from its flags."""
    parts = ["pds bench learn"]
    if args.shapes:
        parts.append(f"--shapes {args.shapes}")
    if args.methods != "linear,lpvds,seds,lmds":
        parts.append(f"--methods {args.methods}")
    parts.append(f"--out {args.out}")
    if args.seed:
        parts.append(f"--seed {args.seed}")
    if args.lpvds_epsilon_rel is not None:
        parts.append(f"--lpvds-epsilon-rel {args.lpvds_epsilon_rel:g}")
    return " ".join(parts)

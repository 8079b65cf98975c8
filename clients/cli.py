"""The `pds` command line: the parsers of the commands in `pds.clients.commands`, assembled, and
the chosen verb's handler run."""

from __future__ import annotations

import argparse
import sys

from pds.clients.commands import (
    api,
    bench,
    controller,
    credentials,
    drivers,
    experiment,
    learn,
    perturb,
    relay,
    rest,
    router,
    sim,
    soak,
    sweep,
    teleop,
    up,
    viz,
    walk,
)

COMMANDS = (
    sim,
    controller,
    drivers,
    api,
    viz,
    perturb,
    teleop,
    up,
    relay,
    router,
    credentials,
    rest,
    experiment,
    soak,
    sweep,
    bench,
    learn,
    walk,
)
"""The command modules, each with `register(verbs)`, in the order `pds --help` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `pds` and its verbs."""
    parser = argparse.ArgumentParser(
        prog="pds", description="Passive-DS compliant robot control: simulate, serve, measure."
    )
    verbs = parser.add_subparsers(dest="verb", required=True)
    for command in COMMANDS:
        command.register(verbs)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of `pds`."""
    args = build_parser().parse_args(argv)
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())

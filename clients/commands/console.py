"""How a command talks to whoever ran it: its exit codes, its errors and notes on stderr, and
Ctrl-C or SIGTERM as a request to stop."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

EXIT_RUN_FAILED = 1
"""The run went wrong, or its verdict failed."""
EXIT_BAD_INPUT = 2
"""A flag or a file that cannot be used (argparse's own code for a flag it cannot parse)."""


def fail(message: str) -> int:
    """Say on stderr what was wrong, as `pds: error: MESSAGE`; the exit code of bad input."""
    print(f"pds: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def say(verb: str) -> Callable[[str], None]:
    """A printer of a process's notes on stderr, as `pds VERB: note`."""
    return lambda line: print(f"pds {verb}: {line}", file=sys.stderr, flush=True)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (a process waiting for its router stops cleanly)."""
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    return stop


def command_line() -> str:
    """The command as the user ran it, `pds` and its arguments (quoted where a shell would
    need it): what a generated README says regenerates it."""
    import shlex
    import sys

    return shlex.join(["pds", *sys.argv[1:]])

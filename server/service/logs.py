"""Logging that never writes from the control loop's thread.

Records go into a queue (an append: no I/O, no lock held for long); a thread of their own
writes them to stderr. The loop rate-limits what it logs, so the queue stays short.
"""

from __future__ import annotations

import logging
import queue
import sys
from logging.handlers import QueueHandler, QueueListener

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def log_off_the_loop(level: int = logging.INFO) -> QueueListener:
    """Send every record of this process through a queue to stderr; the listener to stop at
    exit (it writes what is left)."""
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    writer = logging.StreamHandler(sys.stderr)
    writer.setFormatter(logging.Formatter(LOG_FORMAT))
    root = logging.getLogger()
    root.handlers[:] = [QueueHandler(records)]
    root.setLevel(level)
    listener = QueueListener(records, writer)
    listener.start()
    return listener

"""`TaskChecker`: model-sanity warnings of stored tasks, made in a child process.

The checks (`pds.server.control.ds_sanity`) evaluate the task's DS with the control core's
evaluators. The API's own process never loads the control core (nor pinocchio, nor MuJoCo:
docs/architecture.md), so it hands each task to one long-lived child,
`python -m pds.server.runtime.task_checks`, over a pipe: one JSON line there and back, a few ms.
The child starts at the first check (an API that stores no task never starts it). A child that
dies is started again at the next check; one that takes longer than `timeout_s` is
killed, and the task comes back with a warning saying it was not checked.
"""

from __future__ import annotations

import json
import selectors
import subprocess
import sys
import threading

from pds.protocol.task import TaskSpec

CHECK_TIMEOUT_S = 10.0
"""Longest wait for one task's checks [s] (a few ms for a learned model; the child's start,
about a second on a loaded machine, included)."""
WORKER_MODULE = "pds.server.runtime.task_checks"


class TaskChecker:
    """One child process answering check requests in turn (thread-safe)."""

    def __init__(self, timeout_s: float = CHECK_TIMEOUT_S) -> None:
        self._timeout_s = timeout_s
        self._lock = threading.Lock()
        self._process: subprocess.Popen[str] | None = None

    def warnings(self, task: TaskSpec) -> list[str]:
        """The task's model-sanity warnings (`sanity_warnings`); one warning if it could not be
        checked."""
        request = json.dumps({"task": task.model_dump(mode="json")}) + "\n"
        with self._lock:
            process = self._running()
            assert process.stdin is not None and process.stdout is not None
            try:
                process.stdin.write(request)
                process.stdin.flush()
                line = _read_line(process, self._timeout_s)
            except OSError:
                line = None
            if line is None:
                self._stop()
                return [
                    f"model sanity: not checked (the checker did not answer within "
                    f"{self._timeout_s:g} s)"
                ]
        answer = json.loads(line)
        if "error" in answer:
            return [f"model sanity: not checked ({answer['error']})"]
        return [str(warning) for warning in answer["warnings"]]

    def close(self) -> None:
        with self._lock:
            self._stop()

    def _running(self) -> subprocess.Popen[str]:
        if self._process is None or self._process.poll() is not None:
            self._process = subprocess.Popen(
                [sys.executable, "-m", WORKER_MODULE],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
        return self._process

    def _stop(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        if process.stdin is not None:
            process.stdin.close()
        try:
            process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        if process.stdout is not None:
            process.stdout.close()


def _read_line(process: subprocess.Popen[str], timeout_s: float) -> str | None:
    """The child's next line, or None if none comes within `timeout_s` (or it ended)."""
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout_s):
            return None
    line = process.stdout.readline()
    return line or None

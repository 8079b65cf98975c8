"""`TaskCheckPool`: the task checkers, worker processes that validate, compile and check tasks
off the API's event loop and out of its process.

A task body can be 8 MiB of JSON; parsing, validating and checking it is CPU work that, on the
event loop, stops every other request (a 1000 × 1000 matrix used to hold `/healthz` for 2 to 19 s).
So the task routes hand the body, as bytes, to a checker, `python -m
pds.server.runtime.task_checks`: it applies the strict-JSON rules, the schema and its bounds,
and makes the model-sanity warnings with the control core's evaluators (which the API's process
never loads: docs/architecture.md). The event loop only passes bytes through a pipe.

- `size` checkers at most, started at their first use and kept; a request waits at most
  `QUEUE_WAIT_S` for a free one (then `TaskChecksBusyError`, 503).
- A time limit: a check that takes longer than `timeout_s` is refused
  (`TaskCheckTimeoutError`, 422); its checker is killed and replaced at the next use, so the
  pool recovers.
- A checker that dies is replaced at the next use; its request gets `TaskCheckFailedError`
  (503).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import selectors
import subprocess
import sys
import threading
import time
from collections import OrderedDict
from typing import Any

import anyio
import anyio.to_thread

from pds.protocol.task import TaskSpec

POOL_SIZE = 2
"""Checkers at most: one per core of the machines pds is measured on."""
CHECK_TIMEOUT_S = 5.0
"""Longest a check may take [s]. A task the schema admits checks in milliseconds (the largest,
64 components, in about 10 ms); the limit is for a machine so loaded that nothing is fast."""
START_TIMEOUT_S = 30.0
"""Longest a checker may take to start [s]: it imports numpy, pydantic and the control core
(about a second on a loaded 2-core machine). Not part of a check's time limit."""
QUEUE_WAIT_S = 10.0
"""Longest a request waits for a free checker [s]."""
WARNINGS_KEPT = 1024
"""Tasks whose warnings are remembered (by their JSON), so that reading a stored task again
does not check it again."""
WORKER_MODULE = "pds.server.runtime.task_checks"
_LENGTH_BYTES = 4
_CHUNK_BYTES = 1 << 20
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)


class TaskCheckError(RuntimeError):
    """A task that could not be checked; `str(err)` says why."""


class TaskCheckTimeoutError(TaskCheckError):
    """The check took longer than the pool's time limit."""


class TaskChecksBusyError(TaskCheckError):
    """Every checker stayed busy for `QUEUE_WAIT_S`."""


class TaskCheckFailedError(TaskCheckError):
    """The checker died or answered nonsense."""


class TaskCheckPool:
    """Up to `size` task checkers (thread-safe; the async methods run the pipes in threads).

    Args:
        size: Most checkers at once.
        timeout_s: Time limit of one check [s].
        max_body_bytes: The largest body the checkers accept (the API's limit).
    """

    def __init__(
        self,
        size: int = POOL_SIZE,
        timeout_s: float = CHECK_TIMEOUT_S,
        max_body_bytes: int = 8 * 1024 * 1024,
    ) -> None:
        self.timeout_s = timeout_s
        self._max_body_bytes = max_body_bytes
        self._slots = anyio.CapacityLimiter(size)
        self._threads = anyio.CapacityLimiter(size)
        self._lock = threading.Lock()
        self._idle: list[_Checker] = []
        self._warnings: OrderedDict[str, list[str]] = OrderedDict()

    async def check_body(self, body: bytes) -> dict[str, Any]:
        """The checker's answer to a task body: `{"ok": True, "name", "spec", "warnings"}`,
        or `{"ok": False, "detail": <the 422 detail>}`; a `TaskCheckError` if it could not
        be checked."""
        return await self._ask(b"C" + body)

    async def warnings(self, task: TaskSpec) -> list[str]:
        """The model-sanity warnings of a stored task (remembered from its last check); one
        warning saying why if it could not be checked."""
        key = task.model_dump_json()
        with self._lock:
            known = self._warnings.get(key)
        if known is not None:
            return list(known)
        try:
            answer = await self._ask(b"W" + key.encode())
        except TaskCheckError as err:
            return [f"model sanity: not checked ({err})"]
        if not answer.get("ok"):
            return [f"model sanity: not checked ({answer.get('detail')})"]
        found = [str(warning) for warning in answer["warnings"]]
        self.remember(task, found)
        return found

    def remember(self, task: TaskSpec, warnings: list[str]) -> None:
        """Keep a checked task's warnings for its next reading."""
        key = task.model_dump_json()
        with self._lock:
            self._warnings[key] = list(warnings)
            self._warnings.move_to_end(key)
            while len(self._warnings) > WARNINGS_KEPT:
                self._warnings.popitem(last=False)

    def checker_pids(self) -> list[int]:
        """The process ids of the idle checkers (for tests and diagnostics)."""
        with self._lock:
            return [checker.pid for checker in self._idle]

    def close(self) -> None:
        """Stop the idle checkers (a check under way keeps its own, which ends with the API:
        its stdin closes). A later check starts new ones."""
        with self._lock:
            idle, self._idle = self._idle, []
        for checker in idle:
            checker.stop()

    async def _ask(self, request: bytes) -> dict[str, Any]:
        with anyio.move_on_after(QUEUE_WAIT_S) as waited:
            await self._slots.acquire()
        if waited.cancelled_caught:
            raise TaskChecksBusyError(
                f"every task checker stayed busy for {QUEUE_WAIT_S:g} s; try again"
            )
        try:
            return await anyio.to_thread.run_sync(self._ask_one, request, limiter=self._threads)
        finally:
            self._slots.release()

    def _ask_one(self, request: bytes) -> dict[str, Any]:
        checker, fresh = self._take()
        while True:
            try:
                reply = checker.ask(request, self.timeout_s)
                break
            except TimeoutError:
                checker.stop()
                raise TaskCheckTimeoutError(
                    f"its checks took longer than the {self.timeout_s:g} s allowed (the checker "
                    "was stopped; a task the schema admits checks in milliseconds)"
                ) from None
            except OSError as err:
                checker.stop()
                if fresh:
                    ended = checker.ended(err)
                    raise TaskCheckFailedError(f"the task checker stopped ({ended})") from err
                # It died while idle (killed, out of memory): a new one takes the request.
                checker, fresh = self._new_checker(), True
        try:
            answer = json.loads(reply)
        except ValueError as err:
            checker.stop()
            raise TaskCheckFailedError("the task checker answered nonsense") from err
        self._give_back(checker)
        return dict(answer)

    def _take(self) -> tuple[_Checker, bool]:
        """An idle checker, or a new one (then True)."""
        with self._lock:
            while self._idle:
                checker = self._idle.pop()
                if checker.alive():
                    return checker, False
                checker.stop()
        return self._new_checker(), True

    def _new_checker(self) -> _Checker:
        try:
            return _Checker(self._max_body_bytes)
        except (OSError, TimeoutError) as err:
            raise TaskCheckFailedError(f"a task checker did not start ({err})") from err

    def _give_back(self, checker: _Checker) -> None:
        with self._lock:
            self._idle.append(checker)


class _Checker:
    """One checker process, asked one request at a time."""

    def __init__(self, max_body_bytes: int) -> None:
        self._process = subprocess.Popen(
            [sys.executable, "-m", WORKER_MODULE, str(max_body_bytes)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        # Non-blocking: a write into a full pipe, or a read, must never outlast the deadline.
        os.set_blocking(self._fd_in, False)
        os.set_blocking(self._fd_out, False)
        with contextlib.suppress(OSError):  # Linux: a body in 8 writes, not 128 (64 KiB pipes)
            fcntl.fcntl(self._fd_in, _F_SETPIPE_SZ, _CHUNK_BYTES)
        try:
            _read_message(self._fd_out, time.monotonic() + START_TIMEOUT_S)
        except (OSError, TimeoutError):
            self.stop()
            raise

    @property
    def pid(self) -> int:
        return self._process.pid

    @property
    def _fd_in(self) -> int:
        assert self._process.stdin is not None
        return self._process.stdin.fileno()

    @property
    def _fd_out(self) -> int:
        assert self._process.stdout is not None
        return self._process.stdout.fileno()

    def alive(self) -> bool:
        return self._process.poll() is None

    def ask(self, request: bytes, timeout_s: float) -> bytes:
        """The reply to `request`; TimeoutError past `timeout_s`, OSError if the checker
        ended."""
        deadline = time.monotonic() + timeout_s
        _write_all(self._fd_in, len(request).to_bytes(_LENGTH_BYTES, "big") + request, deadline)
        return _read_message(self._fd_out, deadline)

    def ended(self, err: OSError) -> str:
        code = self._process.poll()
        return str(err) if code is None else f"exit code {code}"

    def stop(self) -> None:
        """Kill the checker (it holds no state worth a graceful end) and reap it."""
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait()
        for pipe in (self._process.stdin, self._process.stdout):
            if pipe is not None:
                pipe.close()


def _wait(fd: int, events: int, deadline: float) -> None:
    with selectors.DefaultSelector() as selector:
        selector.register(fd, events)
        if not selector.select(max(0.0, deadline - time.monotonic())):
            raise TimeoutError


def _write_all(fd: int, data: bytes, deadline: float) -> None:
    view = memoryview(data)
    while view:
        _wait(fd, selectors.EVENT_WRITE, deadline)
        try:
            written = os.write(fd, view[:_CHUNK_BYTES])
        except BlockingIOError:
            continue
        view = view[written:]


def _read_exactly(fd: int, count: int, deadline: float) -> bytes:
    chunks: list[bytes] = []
    remaining = count
    while remaining:
        _wait(fd, selectors.EVENT_READ, deadline)
        try:
            chunk = os.read(fd, min(remaining, _CHUNK_BYTES))
        except BlockingIOError:
            continue
        if not chunk:
            raise OSError("the task checker ended")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def _read_message(fd: int, deadline: float) -> bytes:
    length = int.from_bytes(_read_exactly(fd, _LENGTH_BYTES, deadline), "big")
    return _read_exactly(fd, length, deadline)

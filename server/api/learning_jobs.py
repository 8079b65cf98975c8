"""`LearningJobs`: the API's learning jobs, each in a worker process of its own
(`python -m pds.server.learning.worker`), never in the API's event loop nor in a
controller's tick.

- **Queue.** Jobs run one at a time by default (`workers`): a fit takes a core, and on the
  2-core machines pds is measured on the other belongs to the controller. At most `max_queued`
  wait; beyond that a request is refused (`LearningQueueFullError`, 429).
- **Progress.** The worker prints the learner's progress; the runner writes it into the job's
  row at most `PROGRESS_EVERY_S` apart, so a poll reads it from the database.
- **Time limit.** A job that runs longer than `time_limit_s` (the worker's start-up included) is
  killed and fails, saying so.
- **Cancellation.** A queued job is taken off the queue; a running one's process group is
  killed. Either way nothing is stored.
- **Outcome.** A job that succeeds stores its task (`TaskStore`) and keeps its figure; one that
  fails stores nothing and says why: the learner's own one-line reason (a bad set, a failed
  solve, a certificate that does not hold), the time limit, or the worker's crash (the end of
  its stderr).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import selectors
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from pds.protocol.learning import LearningJobCreate
from pds.protocol.task import TaskSpec
from pds.server.api.learning_store import RERUN, LearningStore, StoredJob, StoredSet, job_key
from pds.server.api.store import TaskStore

__all__ = [
    "MAX_QUEUED",
    "PROGRESS_EVERY_S",
    "TIME_LIMIT_S",
    "WORKER_MODULE",
    "LearningJobs",
    "LearningQueueFullError",
    "Submitted",
]

WORKER_MODULE = "pds.server.learning.worker"
TIME_LIMIT_S = 120.0
"""Longest a job may take [s]: a LASA shape learns in 0.1–15 s (docs/learning/README.md), and
the worker's imports take 2–4 s more on a loaded 2-core machine."""
MAX_QUEUED = 16
PROGRESS_EVERY_S = 0.25
_STDERR_KEPT = 800
"""Characters of a crashed worker's stderr put in the job's detail."""


class LearningQueueFullError(RuntimeError):
    """`max_queued` jobs wait already."""


@dataclass(frozen=True)
class Submitted:
    """A submitted job and whether this request made it (False: an equal job was found)."""

    job: StoredJob
    created: bool


class LearningJobs:
    """The runner of the module docstring (thread-safe; its methods block briefly on SQLite,
    so the routes call them in the thread pool).

    Args:
        store: The sets and jobs.
        tasks: Where a learned task is stored.
        folder: Where jobs work and their figures are kept.
        time_limit_s: A job's time limit [s].
        workers: Jobs at once.
        max_queued: Jobs that may wait.
    """

    def __init__(
        self,
        store: LearningStore,
        tasks: TaskStore,
        folder: Path,
        time_limit_s: float = TIME_LIMIT_S,
        workers: int = 1,
        max_queued: int = MAX_QUEUED,
    ) -> None:
        self.store = store
        self.time_limit_s = time_limit_s
        self._tasks = tasks
        self._folder = folder
        self._workers = workers
        self._max_queued = max_queued
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._lock = threading.Lock()
        self._running: dict[str, subprocess.Popen[bytes]] = {}
        self._cancelled: set[str] = set()
        self._threads: list[threading.Thread] = []
        self._closing = False

    # -- the app's lifespan ------------------------------------------------------------------

    def open(self) -> None:
        """Open the tables (interrupting the jobs a previous API left) and start the workers."""
        self.store.open()
        (self._folder / "figures").mkdir(parents=True, exist_ok=True)
        for index in range(self._workers):
            thread = threading.Thread(target=self._serve, name=f"learning-{index}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self) -> None:
        """Stop: the running jobs' processes are killed, and they and the queued ones are marked
        interrupted (asking for them again runs them)."""
        self._closing = True
        for _ in self._threads:
            self._queue.put(None)
        with self._lock:
            running = list(self._running.items())
        for job_id, process in running:
            self.store.finish_job(job_id, "interrupted", detail="the API stopped during the job")
            _kill(process)
        for thread in self._threads:
            thread.join(timeout=10.0)
        self._threads.clear()

    # -- requests ----------------------------------------------------------------------------

    def submit(self, demonstrations: StoredSet, request: LearningJobCreate) -> Submitted:
        """The job that learns `request` from `demonstrations`: an equal one if there is one
        (the same content, method, seed and plane) that was not cancelled or interrupted, else
        a new one, queued."""
        key = job_key(demonstrations.content_hash, request)
        with self._lock:
            found = self.store.find_job(key)
            if found is not None and found.state not in RERUN:
                return Submitted(found, False)
            if self._queue.qsize() >= self._max_queued:
                raise LearningQueueFullError(
                    f"{self._max_queued} learning jobs are waiting already; try again later"
                )
            job = self.store.create_job(key, request)
            folder = self._job_folder(job.id)
            folder.mkdir(parents=True)
            document = {
                "set": demonstrations.body.model_dump(mode="json"),
                "job": request.model_dump(mode="json"),
            }
            (folder / "request.json").write_text(json.dumps(document))
            self._queue.put(job.id)
        return Submitted(job, True)

    def cancel(self, job_id: str) -> StoredJob | None:
        """Cancel a queued or running job (a finished one is left as it is); the job as it is
        now, None if there is no such job."""
        with self._lock:
            if self.store.finish_job(job_id, "cancelled", detail="cancelled by a request"):
                self._cancelled.add(job_id)
                process = self._running.get(job_id)
                if process is not None:
                    _kill(process)
        return self.store.get_job(job_id)

    def figure(self, job_id: str) -> Path | None:
        """A succeeded job's figure (PNG), if it is kept."""
        path = self._folder / "figures" / f"{job_id}.png"
        return path if path.is_file() else None

    # -- the workers -------------------------------------------------------------------------

    def _job_folder(self, job_id: str) -> Path:
        return self._folder / "jobs" / job_id

    def _serve(self) -> None:
        while (job_id := self._queue.get()) is not None:
            if self._closing:
                self.store.finish_job(job_id, "interrupted", detail="the API stopped first")
                continue
            try:
                if self.store.start_job(job_id):
                    self._run(job_id)
            except Exception as err:
                self.store.finish_job(job_id, "failed", detail=f"the job runner failed: {err!r}")
            finally:
                shutil.rmtree(self._job_folder(job_id), ignore_errors=True)
                with self._lock:
                    self._cancelled.discard(job_id)

    def _run(self, job_id: str) -> None:
        folder = self._job_folder(job_id)
        with (folder / "stderr.txt").open("wb") as stderr:
            process = subprocess.Popen(
                [sys.executable, "-m", WORKER_MODULE, str(folder)],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=stderr,
                start_new_session=True,  # its solvers' children are killed with it
            )
        with self._lock:
            self._running[job_id] = process
            cancelled = job_id in self._cancelled
            # `close` sets _closing before it takes the lock to list the running jobs: read
            # here, under the lock, it tells whether that list could have missed this one.
            closing = self._closing
        if cancelled or closing:
            _kill(process)
        try:
            last, timed_out = self._follow(job_id, process)
        finally:
            with self._lock:
                self._running.pop(job_id, None)
            _kill(process)
        with self._lock:
            if job_id in self._cancelled:
                return
        if self._closing:  # stopped by `close`, whatever the worker managed before the kill
            self.store.finish_job(job_id, "interrupted", detail="the API stopped during the job")
            return
        if timed_out:
            self.store.finish_job(
                job_id,
                "failed",
                detail=f"the job took longer than its time limit of {self.time_limit_s:g} s "
                "(it was stopped; nothing was stored)",
            )
        elif last is None:
            self.store.finish_job(job_id, "failed", detail=_crash(process, folder))
        elif not last.get("ok"):
            self.store.finish_job(job_id, "failed", detail=str(last.get("detail")))
        else:
            self._succeed(job_id, last)

    def _follow(
        self, job_id: str, process: subprocess.Popen[bytes]
    ) -> tuple[dict[str, Any] | None, bool]:
        """Read the worker's lines until it ends or its time is up: (its last message, or
        None; whether the time limit stopped it)."""
        assert process.stdout is not None
        deadline = time.monotonic() + self.time_limit_s
        written_at = 0.0
        last: dict[str, Any] | None = None
        buffer = b""
        with selectors.DefaultSelector() as selector:
            selector.register(process.stdout, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None, True
                if not selector.select(timeout=min(left, 1.0)):
                    continue
                chunk = os.read(process.stdout.fileno(), 1 << 16)
                if not chunk:
                    return last, False
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    message = _message(line)
                    if message is None:
                        continue
                    if "progress" in message:
                        now = time.monotonic()
                        if now - written_at >= PROGRESS_EVERY_S:
                            written_at = now
                            self.store.set_progress(
                                job_id, float(message["progress"]), str(message.get("stage"))
                            )
                    else:
                        last = message

    def _succeed(self, job_id: str, last: dict[str, Any]) -> None:
        job = self.store.get_job(job_id)
        assert job is not None
        try:
            spec = TaskSpec.model_validate(last["task"])
        except (ValidationError, KeyError) as err:
            self.store.finish_job(job_id, "failed", detail=f"the learned task is not valid: {err}")
            return
        report = last.get("report") or {}
        set_name = report.get("demonstrations", {}).get("name", "demonstrations")
        name = job.request.task_name or f"{set_name} ({job.request.method})"
        figure = Path(str(last.get("figure", "")))
        if figure.is_file():
            shutil.copyfile(figure, self._folder / "figures" / f"{job_id}.png")
        task = self._tasks.create(name, spec)
        if not self.store.finish_job(job_id, "succeeded", task_id=task.id, report=report):
            # Cancelled between the worker's end and here: nothing stays stored.
            self._tasks.delete(task.id)
            with contextlib.suppress(OSError):
                (self._folder / "figures" / f"{job_id}.png").unlink()


def _message(line: bytes) -> dict[str, Any] | None:
    try:
        message = json.loads(line)
    except ValueError:
        return None
    return message if isinstance(message, dict) else None


def _crash(process: subprocess.Popen[bytes], folder: Path) -> str:
    code = process.wait()
    try:
        tail = (folder / "stderr.txt").read_text(errors="replace").strip()[-_STDERR_KEPT:]
    except OSError:
        tail = ""
    ended = f"signal {-code}" if code < 0 else f"exit status {code}"
    return f"the learning worker stopped ({ended}) without a result" + (f": {tail}" if tail else "")


def _kill(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(timeout=5.0)

"""SQLite persistence of what learning needs: demonstration sets and learning jobs, in the
task database's file (`TaskStore`'s), in tables of their own.

- A **demonstration set** is stored as its validated upload (`DemonstrationSetCreate` as JSON)
  with a content hash: the SHA-256 of its canonical JSON (the name left out), so that uploading
  the same strokes again finds the set that holds them instead of making a copy. A taught stroke
  (teach mode) is appended to its set, whose hash is then recomputed.
- A **learning job** is a row with its inputs, its state (`JobState`), its progress, and its
  outcome: the stored task's id and the learner's report, or the reason it failed. A job's key is
  the hash of what decides its result (the set's content, the method, the seed, the plane): a
  second request with the same key gets the same job back, unless that job was cancelled or
  interrupted, and then it runs again.

Only the API process touches the file; every call opens its own connection (the worker threads
of the job runner write progress from theirs), as `TaskStore` does.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import uuid
from contextlib import AbstractContextManager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from pds.protocol.learning import DemonstrationSetCreate, LearningJobCreate
from pds.server.api.store import connection, stored_time, utc_now

__all__ = [
    "FINISHED",
    "RERUN",
    "JobState",
    "LearningStore",
    "StoredJob",
    "StoredSet",
    "content_hash",
    "job_key",
]

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]
FINISHED: frozenset[str] = frozenset({"succeeded", "failed", "cancelled", "interrupted"})
RERUN: frozenset[str] = frozenset({"cancelled", "interrupted"})
"""States whose job is run again when it is asked for again (a failure is the same failure)."""

_SCHEMA = (
    """
    CREATE TABLE IF NOT EXISTS demonstration_sets (
        id TEXT PRIMARY KEY,
        name TEXT NOT NULL,
        body TEXT NOT NULL,
        content_hash TEXT NOT NULL,
        created_at TEXT NOT NULL,
        updated_at TEXT NOT NULL
    )
    """,
    "CREATE INDEX IF NOT EXISTS demonstration_sets_hash ON demonstration_sets (content_hash)",
    """
    CREATE TABLE IF NOT EXISTS learning_jobs (
        id TEXT PRIMARY KEY,
        key TEXT NOT NULL,
        request TEXT NOT NULL,
        state TEXT NOT NULL,
        progress REAL NOT NULL,
        stage TEXT NOT NULL,
        detail TEXT,
        task_id TEXT,
        report TEXT,
        created_at TEXT NOT NULL,
        started_at TEXT,
        finished_at TEXT
    )
    """,
    "CREATE INDEX IF NOT EXISTS learning_jobs_key ON learning_jobs (key, created_at)",
)


@dataclass(frozen=True)
class StoredSet:
    """One stored demonstration set. Times are UTC."""

    id: str
    name: str
    body: DemonstrationSetCreate
    content_hash: str
    created_at: datetime
    updated_at: datetime

    @property
    def samples(self) -> int:
        return sum(len(stroke) for stroke in self.body.strokes)


@dataclass(frozen=True)
class StoredJob:
    """One learning job (module docstring). Times are UTC."""

    id: str
    key: str
    request: LearningJobCreate
    state: JobState
    progress: float
    stage: str
    detail: str | None
    task_id: str | None
    report: dict[str, Any] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


def content_hash(body: DemonstrationSetCreate) -> str:
    """The SHA-256 of the strokes, units and attractor, as canonical JSON (the name left out:
    the same strokes under another name are the same demonstrations)."""
    canonical = json.dumps(
        body.model_dump(mode="json", exclude={"name"}), sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def job_key(set_hash: str, request: LearningJobCreate) -> str:
    """What decides a job's result: the set's content, the method, the seed and the plane
    (the task's name does not change the model)."""
    decided = f"{set_hash}:{request.method}:{request.seed}:{request.plane}"
    return hashlib.sha256(decided.encode()).hexdigest()


class LearningStore:
    """Demonstration sets and learning jobs in the database file `path`."""

    def __init__(self, path: Path) -> None:
        self._path = path

    def open(self) -> None:
        """Create the tables if needed; the jobs that were queued or running when the API
        stopped are marked interrupted (their worker died with it)."""
        with self._connection() as db:
            for statement in _SCHEMA:
                db.execute(statement)
            db.execute(
                "UPDATE learning_jobs SET state = 'interrupted', finished_at = ?, detail = ? "
                "WHERE state IN ('queued', 'running')",
                (
                    stored_time(utc_now()),
                    "the API stopped before the job ended; ask for it again",
                ),
            )

    # -- demonstration sets ------------------------------------------------------------------

    def find_set(self, set_hash: str) -> StoredSet | None:
        """The oldest set whose content hash is `set_hash`."""
        with self._connection() as db:
            row = db.execute(
                f"SELECT {_SET_COLUMNS} FROM demonstration_sets WHERE content_hash = ? "
                "ORDER BY created_at LIMIT 1",
                (set_hash,),
            ).fetchone()
        return None if row is None else _set(row)

    def create_set(self, body: DemonstrationSetCreate) -> tuple[StoredSet, bool]:
        """Store `body` unless a set with its content is stored already: (the set, created)."""
        found = self.find_set(content_hash(body))
        if found is not None:
            return found, False
        now = utc_now()
        stored = StoredSet(uuid.uuid4().hex, body.name, body, content_hash(body), now, now)
        with self._connection() as db:
            db.execute(
                f"INSERT INTO demonstration_sets ({_SET_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?)",
                (
                    stored.id,
                    stored.name,
                    body.model_dump_json(),
                    stored.content_hash,
                    stored_time(now),
                    stored_time(now),
                ),
            )
        return stored, True

    def get_set(self, set_id: str) -> StoredSet | None:
        with self._connection() as db:
            row = db.execute(
                f"SELECT {_SET_COLUMNS} FROM demonstration_sets WHERE id = ?", (set_id,)
            ).fetchone()
        return None if row is None else _set(row)

    def page_sets(self, offset: int, limit: int) -> tuple[list[StoredSet], int]:
        with self._connection() as db:
            rows = db.execute(
                f"SELECT {_SET_COLUMNS} FROM demonstration_sets ORDER BY created_at, id "
                "LIMIT ? OFFSET ?",
                (limit, offset),
            ).fetchall()
            count = int(db.execute("SELECT COUNT(*) FROM demonstration_sets").fetchone()[0])
        return [_set(row) for row in rows], count

    def replace_set(self, set_id: str, body: DemonstrationSetCreate) -> StoredSet | None:
        """Replace a set's strokes (a taught stroke appended); None if there is no such set."""
        now = stored_time(utc_now())
        with self._connection() as db:
            changed = db.execute(
                "UPDATE demonstration_sets SET name = ?, body = ?, content_hash = ?, "
                "updated_at = ? WHERE id = ?",
                (body.name, body.model_dump_json(), content_hash(body), now, set_id),
            ).rowcount
        return self.get_set(set_id) if changed else None

    def delete_set(self, set_id: str) -> bool:
        with self._connection() as db:
            return db.execute("DELETE FROM demonstration_sets WHERE id = ?", (set_id,)).rowcount > 0

    # -- learning jobs -----------------------------------------------------------------------

    def find_job(self, key: str) -> StoredJob | None:
        """The newest job with `key`."""
        with self._connection() as db:
            row = db.execute(
                f"SELECT {_JOB_COLUMNS} FROM learning_jobs WHERE key = ? "
                "ORDER BY created_at DESC LIMIT 1",
                (key,),
            ).fetchone()
        return None if row is None else _job(row)

    def create_job(self, key: str, request: LearningJobCreate) -> StoredJob:
        now = utc_now()
        job_id = uuid.uuid4().hex
        with self._connection() as db:
            db.execute(
                "INSERT INTO learning_jobs (id, key, request, state, progress, stage, "
                "created_at) VALUES (?, ?, ?, 'queued', 0.0, 'queued', ?)",
                (job_id, key, request.model_dump_json(), stored_time(now)),
            )
        job = self.get_job(job_id)
        assert job is not None
        return job

    def get_job(self, job_id: str) -> StoredJob | None:
        with self._connection() as db:
            row = db.execute(
                f"SELECT {_JOB_COLUMNS} FROM learning_jobs WHERE id = ?", (job_id,)
            ).fetchone()
        return None if row is None else _job(row)

    def page_jobs(self, offset: int, limit: int) -> tuple[list[StoredJob], int]:
        with self._connection() as db:
            rows = db.execute(
                f"SELECT {_JOB_COLUMNS} FROM learning_jobs ORDER BY created_at, id "
                "LIMIT ? OFFSET ?",
                (limit, offset),
            ).fetchall()
            count = int(db.execute("SELECT COUNT(*) FROM learning_jobs").fetchone()[0])
        return [_job(row) for row in rows], count

    def start_job(self, job_id: str) -> bool:
        """A queued job is running from now; False if it is no longer queued (cancelled)."""
        with self._connection() as db:
            return (
                db.execute(
                    "UPDATE learning_jobs SET state = 'running', started_at = ? "
                    "WHERE id = ? AND state = 'queued'",
                    (stored_time(utc_now()), job_id),
                ).rowcount
                > 0
            )

    def set_progress(self, job_id: str, progress: float, stage: str) -> None:
        with self._connection() as db:
            db.execute(
                "UPDATE learning_jobs SET progress = ?, stage = ? WHERE id = ? AND state = "
                "'running'",
                (progress, stage, job_id),
            )

    def finish_job(
        self,
        job_id: str,
        state: JobState,
        *,
        detail: str | None = None,
        task_id: str | None = None,
        report: dict[str, Any] | None = None,
    ) -> bool:
        """End a job that has not ended; False if it had (a cancel came first)."""
        with self._connection() as db:
            return (
                db.execute(
                    "UPDATE learning_jobs SET state = ?, detail = ?, task_id = ?, report = ?, "
                    "finished_at = ?, progress = CASE WHEN ? = 'succeeded' THEN 1.0 ELSE "
                    "progress END, stage = ? WHERE id = ? AND state IN ('queued', 'running')",
                    (
                        state,
                        detail,
                        task_id,
                        None if report is None else json.dumps(report),
                        stored_time(utc_now()),
                        state,
                        state,
                        job_id,
                    ),
                ).rowcount
                > 0
            )

    def _connection(self) -> AbstractContextManager[sqlite3.Connection]:
        return connection(self._path)


_SET_COLUMNS = "id, name, body, content_hash, created_at, updated_at"
_JOB_COLUMNS = (
    "id, key, request, state, progress, stage, detail, task_id, report, created_at, "
    "started_at, finished_at"
)


def _set(row: tuple[Any, ...]) -> StoredSet:
    set_id, name, body, set_hash, created_at, updated_at = row
    return StoredSet(
        set_id,
        name,
        DemonstrationSetCreate.model_validate_json(body),
        set_hash,
        datetime.fromisoformat(created_at),
        datetime.fromisoformat(updated_at),
    )


def _job(row: tuple[Any, ...]) -> StoredJob:
    (job_id, key, request, state, progress, stage, detail, task_id, report) = row[:9]
    created_at, started_at, finished_at = row[9:]
    return StoredJob(
        job_id,
        key,
        LearningJobCreate.model_validate_json(request),
        state,
        float(progress),
        stage,
        detail,
        task_id,
        None if report is None else json.loads(report),
        datetime.fromisoformat(created_at),
        None if started_at is None else datetime.fromisoformat(started_at),
        None if finished_at is None else datetime.fromisoformat(finished_at),
    )

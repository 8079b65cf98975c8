"""SQLite persistence of the API's tasks.

Only the API process touches this file; no controller loop ever waits on SQLite. Every call
opens its own connection, so the store is safe to use from the server's worker threads, and
SQLite's own locking serialises writers (with a busy timeout instead of an immediate error).

A task is validated once, when it is stored. Reading it back builds its model again, which runs
the DS's checks (a few ms for a learned model); the store remembers the models it built, by
their stored JSON, so that a page of tasks read again costs no validation.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import uuid
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import AbstractContextManager, closing, contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from pds.protocol.task import TaskSpec

SCHEMA_VERSION = 1
_BUSY_TIMEOUT_S = 5.0
SPECS_KEPT = 1024
"""Task models the store remembers (a page holds at most 1000)."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
)
"""


class StoreError(RuntimeError):
    """The database file cannot be used (wrong schema version, not a database, unwritable)."""


@dataclass(frozen=True)
class StoredTask:
    """One stored task. Times are UTC."""

    id: str
    name: str
    spec: TaskSpec
    created_at: datetime
    updated_at: datetime


class TaskStore:
    """Tasks in one SQLite file; ids are uuid4 hex strings.

    Args:
        path: The database file; its folder is created if missing.
    """

    def __init__(self, path: Path) -> None:
        self._path = path
        self._lock = threading.Lock()
        self._specs: OrderedDict[str, TaskSpec] = OrderedDict()

    @property
    def path(self) -> Path:
        return self._path

    def open(self) -> None:
        """Create the file and its table if needed, and check the schema version."""
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._create_private()
            with self._connection() as db:
                version = int(db.execute("PRAGMA user_version").fetchone()[0])
                if version not in (0, SCHEMA_VERSION):
                    raise StoreError(
                        f"{self._path}: schema version {version}, expected {SCHEMA_VERSION}"
                    )
                db.execute(_SCHEMA)
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except (OSError, sqlite3.DatabaseError) as err:
            raise StoreError(f"{self._path}: cannot open the task database ({err})") from err

    def _create_private(self) -> None:
        """Create the file with mode 0600 if it is missing: SQLite would create it with the
        umask's mode (0644, readable by every local user), and its journals take the file's."""
        try:
            descriptor = os.open(self._path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            return
        os.close(descriptor)

    def create(self, name: str, spec: TaskSpec) -> StoredTask:
        now = utc_now()
        task = StoredTask(uuid.uuid4().hex, name, spec, now, now)
        with self._connection() as db:
            db.execute(
                "INSERT INTO tasks (id, name, spec, created_at, updated_at) VALUES (?, ?, ?, ?, ?)",
                (task.id, name, spec.model_dump_json(), stored_time(now), stored_time(now)),
            )
        return task

    def get(self, task_id: str) -> StoredTask | None:
        with self._connection() as db:
            row = db.execute(
                "SELECT id, name, spec, created_at, updated_at FROM tasks WHERE id = ?", (task_id,)
            ).fetchone()
        return None if row is None else self._task(row)

    def page(self, offset: int, limit: int) -> tuple[list[StoredTask], int]:
        """Tasks in creation order from `offset`, at most `limit`, and the total count."""
        with self._connection() as db:
            rows = db.execute(
                "SELECT id, name, spec, created_at, updated_at FROM tasks "
                "ORDER BY created_at, id LIMIT ? OFFSET ?",
                (limit, offset),
            ).fetchall()
            count = int(db.execute("SELECT COUNT(*) FROM tasks").fetchone()[0])
        return [self._task(row) for row in rows], count

    def update(self, task_id: str, name: str, spec: TaskSpec) -> StoredTask | None:
        """Replace a task's name and spec; None if there is no such task."""
        now = stored_time(utc_now())
        with self._connection() as db:
            changed = db.execute(
                "UPDATE tasks SET name = ?, spec = ?, updated_at = ? WHERE id = ?",
                (name, spec.model_dump_json(), now, task_id),
            ).rowcount
        return self.get(task_id) if changed else None

    def delete(self, task_id: str) -> bool:
        """Remove a task; False if there was none."""
        with self._connection() as db:
            return db.execute("DELETE FROM tasks WHERE id = ?", (task_id,)).rowcount > 0

    def _task(self, row: tuple[str, str, str, str, str]) -> StoredTask:
        task_id, name, spec, created_at, updated_at = row
        return StoredTask(
            id=task_id,
            name=name,
            spec=self._spec(spec),
            created_at=datetime.fromisoformat(created_at),
            updated_at=datetime.fromisoformat(updated_at),
        )

    def _spec(self, stored: str) -> TaskSpec:
        """The model of a stored spec, built once (models are immutable: shared safely)."""
        with self._lock:
            known = self._specs.get(stored)
            if known is not None:
                self._specs.move_to_end(stored)
                return known
        spec = TaskSpec.model_validate_json(stored)
        with self._lock:
            self._specs[stored] = spec
            while len(self._specs) > SPECS_KEPT:
                self._specs.popitem(last=False)
        return spec

    def _connection(self) -> AbstractContextManager[sqlite3.Connection]:
        return connection(self._path)


@contextmanager
def connection(path: Path) -> Iterator[sqlite3.Connection]:
    """A connection to the database file `path` whose changes are committed on success and
    rolled back on error (the task store's and the learning store's)."""
    with closing(sqlite3.connect(path, timeout=_BUSY_TIMEOUT_S)) as db, db:
        yield db


def utc_now() -> datetime:
    return datetime.now(UTC)


def stored_time(moment: datetime) -> str:
    """A fixed-width ISO 8601 time, so that text order is time order in SQL."""
    return moment.isoformat(timespec="microseconds")

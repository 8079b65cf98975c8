"""Stored tasks: create, list, read, replace, delete.

Plain `def` routes: FastAPI runs them in its thread pool, so neither SQLite nor the model-sanity
checks (made in a child process, `task_checks`) block the event loop.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status

from pds.server.api.deps import AUTH_ERRORS, NOT_FOUND, Authorized, CheckerDep, StoreDep
from pds.server.api.schemas import TaskCreate, TaskPublic, TasksPublic, TaskUpdate
from pds.server.api.store import StoredTask
from pds.server.api.task_checks import TaskChecker

router = APIRouter(prefix="/v1/tasks", tags=["tasks"])


def _public(task: StoredTask, checker: TaskChecker | None) -> TaskPublic:
    """The reply for `task`, with its model-sanity warnings unless `checker` is None."""
    return TaskPublic(
        id=task.id,
        name=task.name,
        spec=task.spec,
        created_at=task.created_at,
        updated_at=task.updated_at,
        warnings=checker.warnings(task.spec) if checker is not None else [],
    )


def _not_found(task_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no task with id {task_id!r}")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses=AUTH_ERRORS,
)
def create_task(body: TaskCreate, store: StoreDep, checker: CheckerDep) -> TaskPublic:
    """Store a validated task; it can then be sent to any robot. Implausible figures of its DS
    (a model saved in mm) come back as `warnings`, and the task is stored all the same."""
    return _public(store.create(body.name or body.spec.name, body.spec), checker)


@router.get("")
def list_tasks(
    store: StoreDep,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> TasksPublic:
    """Stored tasks in creation order, one page."""
    tasks, count = store.page(skip, limit)
    # Unchecked: a page of 1000 learned models would take seconds to check.
    return TasksPublic(data=[_public(task, None) for task in tasks], count=count)


@router.get("/{task_id}", responses=NOT_FOUND)
def read_task(task_id: str, store: StoreDep, checker: CheckerDep) -> TaskPublic:
    task = store.get(task_id)
    if task is None:
        raise _not_found(task_id)
    return _public(task, checker)


@router.put("/{task_id}", dependencies=[Authorized], responses={**AUTH_ERRORS, **NOT_FOUND})
def replace_task(
    task_id: str, body: TaskUpdate, store: StoreDep, checker: CheckerDep
) -> TaskPublic:
    """Replace a task's name and spec (robots running it keep their copy)."""
    task = store.update(task_id, body.name or body.spec.name, body.spec)
    if task is None:
        raise _not_found(task_id)
    return _public(task, checker)


@router.delete(
    "/{task_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **NOT_FOUND},
)
def delete_task(task_id: str, store: StoreDep) -> None:
    if not store.delete(task_id):
        raise _not_found(task_id)

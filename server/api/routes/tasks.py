"""Stored tasks: create, list, read, replace, delete.

The event loop never parses, validates or checks a task body. `CheckedTaskRoute` hands the
body's bytes to a task checker (`task_checks.TaskCheckPool`, worker processes): strict JSON,
the schema with its bounds, and the model-sanity warnings, under a time limit. Only a body the
checker accepted reaches the route, as the task it parsed; the API rebuilds its typed model in
a worker thread, a bounded cost since the schema bounds the task (about 4 ms for the largest).
SQLite runs in the thread pool too.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute

from pds.protocol.task import TaskSpec
from pds.server.api.deps import AUTH_ERRORS, NOT_FOUND, Authorized, CheckerDep, StoreDep
from pds.server.api.schemas import TaskCreate, TaskPublic, TasksPublic, TaskUpdate
from pds.server.api.store import StoredTask
from pds.server.api.task_checks import TaskCheckError, TaskCheckPool, TaskCheckTimeoutError

_WARNINGS = "task_warnings"
"""Where `CheckedTaskRoute` leaves the checker's warnings for the route (`request.state`)."""


class _CheckedRequest(Request):
    """The request as FastAPI's handler sees it once checked: its body is the parsed task."""

    def __init__(self, request: Request, body: bytes, document: dict[str, Any]) -> None:
        super().__init__(request.scope, request.receive)
        self._checked_body = body
        self._checked_document = document

    async def body(self) -> bytes:
        return self._checked_body

    async def json(self) -> Any:
        # The spec is a model already: FastAPI's validation of the body keeps it as it is.
        return self._checked_document


class CheckedTaskRoute(APIRoute):
    """A route whose body is checked by a task checker before FastAPI reads it (routes
    without a body are left as they are). OpenAPI still documents the body's model."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler

        async def checked(request: Request) -> Response:
            checker: TaskCheckPool = request.app.state.services.checker
            body = await request.body()
            try:
                answer = await checker.check_body(body)
            except TaskCheckTimeoutError as err:
                return JSONResponse(
                    {"detail": f"spec: {err}"}, status.HTTP_422_UNPROCESSABLE_CONTENT
                )
            except TaskCheckError as err:
                return JSONResponse({"detail": str(err)}, status.HTTP_503_SERVICE_UNAVAILABLE)
            if not answer["ok"]:
                return JSONResponse(
                    {"detail": answer["detail"]}, status.HTTP_422_UNPROCESSABLE_CONTENT
                )
            spec = await anyio.to_thread.run_sync(TaskSpec.model_validate, answer["spec"])
            warnings = [str(warning) for warning in answer["warnings"]]
            checker.remember(spec, warnings)
            setattr(request.state, _WARNINGS, warnings)
            return await handler(
                _CheckedRequest(request, body, {"name": answer["name"], "spec": spec})
            )

        return checked


router = APIRouter(prefix="/v1/tasks", tags=["tasks"], route_class=CheckedTaskRoute)


def checks_its_body(method: str, path: str) -> bool:
    """Whether a request goes to a route whose body a task checker parses (for `BodyGuard`,
    which leaves the strict-JSON rules to the checker)."""
    return any(
        isinstance(route, CheckedTaskRoute)
        and route.body_field is not None
        and method in (route.methods or ())
        and route.path_regex.fullmatch(path) is not None
        for route in router.routes
    )


def _public(task: StoredTask, warnings: list[str]) -> TaskPublic:
    return TaskPublic(
        id=task.id,
        name=task.name,
        spec=task.spec,
        created_at=task.created_at,
        updated_at=task.updated_at,
        warnings=warnings,
    )


def _checked_warnings(request: Request) -> list[str]:
    warnings: list[str] = getattr(request.state, _WARNINGS)
    return warnings


def _not_found(task_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no task with id {task_id!r}")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses=AUTH_ERRORS,
)
async def create_task(body: TaskCreate, request: Request, store: StoreDep) -> TaskPublic:
    """Store a validated task; it can then be sent to any robot. Implausible figures of its DS
    (a model saved in mm) come back as `warnings`, and the task is stored all the same."""
    task = await run_in_threadpool(store.create, body.name or body.spec.name, body.spec)
    return _public(task, _checked_warnings(request))


@router.get("")
def list_tasks(
    store: StoreDep,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> TasksPublic:
    """Stored tasks in creation order, one page."""
    tasks, count = store.page(skip, limit)
    # Unchecked: a page of 1000 learned models would take seconds to check.
    return TasksPublic(data=[_public(task, []) for task in tasks], count=count)


@router.get("/{task_id}", responses=NOT_FOUND)
async def read_task(task_id: str, store: StoreDep, checker: CheckerDep) -> TaskPublic:
    task = await run_in_threadpool(store.get, task_id)
    if task is None:
        raise _not_found(task_id)
    return _public(task, await checker.warnings(task.spec))


@router.put("/{task_id}", dependencies=[Authorized], responses={**AUTH_ERRORS, **NOT_FOUND})
async def replace_task(
    task_id: str, body: TaskUpdate, request: Request, store: StoreDep
) -> TaskPublic:
    """Replace a task's name and spec (robots running it keep their copy)."""
    task = await run_in_threadpool(store.update, task_id, body.name or body.spec.name, body.spec)
    if task is None:
        raise _not_found(task_id)
    return _public(task, _checked_warnings(request))


@router.delete(
    "/{task_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses={**AUTH_ERRORS, **NOT_FOUND},
)
def delete_task(task_id: str, store: StoreDep) -> None:
    if not store.delete(task_id):
        raise _not_found(task_id)

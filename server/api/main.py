"""`create_app`: the FastAPI application of `pds api`, and nothing else."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib.metadata import version
from pathlib import Path

import anyio.to_thread
from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from pds.server.api.body_guard import BodyGuard
from pds.server.api.deps import Services
from pds.server.api.gateway import ZenohGateway
from pds.server.api.latest_status import StatusCache
from pds.server.api.learning_jobs import LearningJobs
from pds.server.api.learning_store import LearningStore
from pds.server.api.metrics import ApiMetrics, MetricsMiddleware
from pds.server.api.pulses import PulsePlayer
from pds.server.api.recordings import Recordings
from pds.server.api.routes import (
    health,
    learning,
    live,
    network,
    perturbations,
    robots,
    tasks,
    teleop,
)
from pds.server.api.settings import Settings
from pds.server.api.state_streams import StateStreams
from pds.server.api.store import TaskStore
from pds.server.api.task_checks import TaskCheckPool
from pds.web import DASHBOARD_DIR

DESCRIPTION = """\
Tasks, gains, perturbation sessions and learning jobs of passive-DS robot controllers.

The dashboard is at `/ui/`. POST, PUT and DELETE need `Authorization: Bearer <token>`, checked
before the body is read. Errors carry a `detail`: 404 unknown resource, 409 refused by the
controller (or the resource) in its current state, 413 body too large, 422 invalid request (NaN
and infinite numbers included), 429 too many learning jobs waiting, 503 no controller answered
in time. See docs/api.md.
"""


def learning_folder(database_path: Path) -> Path:
    """Where the learning jobs work and keep their figures: beside the database."""
    return database_path.with_name(f"{database_path.name}.learning")


def create_app(settings: Settings) -> FastAPI:
    """The app; its lifespan opens the task store and joins the Zenoh network."""
    store = TaskStore(settings.database_path)
    gateway = ZenohGateway(
        settings.connect,
        settings.query_timeout_s,
        settings.max_robots,
        settings.zenoh_credentials,
        settings.zenoh_mode,
        settings.zenoh_tls,
    )
    pulses = PulsePlayer()
    checker = TaskCheckPool(max_body_bytes=settings.max_body_bytes)
    metrics = ApiMetrics()
    streams = StateStreams(metrics)
    jobs = LearningJobs(
        LearningStore(settings.database_path),
        store,
        learning_folder(settings.database_path),
        time_limit_s=settings.learning_time_limit_s,
    )
    recordings = Recordings()

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # Both block (file system, Zenoh's handshake with the endpoints): off the event loop.
        await anyio.to_thread.run_sync(store.open)
        await anyio.to_thread.run_sync(jobs.open)
        await anyio.to_thread.run_sync(gateway.open)
        try:
            async with anyio.create_task_group() as group:
                group.start_soon(streams.serve)
                group.start_soon(recordings.serve)
                yield
                group.cancel_scope.cancel()
        finally:
            await anyio.to_thread.run_sync(jobs.close)
            await pulses.close()
            await anyio.to_thread.run_sync(gateway.close)
            await anyio.to_thread.run_sync(checker.close)

    app = FastAPI(
        title="pds",
        description=DESCRIPTION,
        version=version("pds"),
        lifespan=lifespan,
    )
    app.state.services = Services(
        settings,
        store,
        gateway,
        metrics,
        pulses,
        checker,
        StatusCache(settings.status_max_age_s, settings.max_robots),
        streams,
        jobs,
        recordings,
    )
    # The last added runs first: metrics count the guard's refusals too.
    app.add_middleware(BodyGuard, settings=settings, checked_elsewhere=tasks.checks_its_body)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    for module in (health, tasks, robots, live, perturbations, network, teleop):
        app.include_router(module.router)
    for router in learning.routers:
        app.include_router(router)
    app.mount("/ui", StaticFiles(directory=DASHBOARD_DIR, html=True), name="dashboard")

    @app.get("/", include_in_schema=False)
    async def to_dashboard() -> RedirectResponse:
        return RedirectResponse("/ui/")

    return app

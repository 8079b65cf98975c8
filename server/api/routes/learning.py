"""Learning over REST: demonstration sets, teach mode (recording a robot's end effector), and
learning jobs whose result is a stored task that any robot can run (docs/learning.md).

Every mutating route is authorised like the others (`Authorized`) and idempotent in what it
stores: an upload of strokes already stored returns that set (200, not 201), and a job asked
for again with the same set content, method, seed and plane returns the same job (200, not 202)
unless it was cancelled or interrupted. SQLite and the job runner run in the thread pool; the
fit runs in a worker process (`learning_jobs`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from pydantic import ValidationError

from pds.protocol.errors import format_validation_error
from pds.protocol.learning import (
    MIN_SAMPLES_PER_STROKE,
    DemonstrationSetCreate,
    LearningJobCreate,
    RecordingStart,
)
from pds.server.api.deps import (
    AUTH_ERRORS,
    NOT_FOUND,
    QUEUE_FULL,
    STATE_CONFLICT,
    UNPROCESSABLE,
    Authorized,
    GatewayDep,
    LearningDep,
    RecordingsDep,
    RobotIdDep,
)
from pds.server.api.learning_jobs import LearningJobs, LearningQueueFullError
from pds.server.api.learning_store import FINISHED, StoredJob, StoredSet
from pds.server.api.recordings import Recording, RecordingError
from pds.server.api.schemas import (
    DemonstrationSetPublic,
    DemonstrationSetsPublic,
    DemonstrationSetSummary,
    LearningJobPublic,
    LearningJobsPublic,
    RecordingPublic,
)

demonstrations = APIRouter(prefix="/v1/demonstrations", tags=["learning"])
jobs = APIRouter(prefix="/v1/learning/jobs", tags=["learning"])
recording = APIRouter(prefix="/v1/robots/{robot}/recording", tags=["learning"])
routers = (demonstrations, jobs, recording)

_Id = Annotated[str, Path(pattern=r"^[0-9a-f]{32}$", description="uuid4 hex")]
_Skip = Annotated[int, Query(ge=0, le=1_000_000)]
_Limit = Annotated[int, Query(ge=1, le=1000)]


def _summary(stored: StoredSet) -> DemonstrationSetSummary:
    return DemonstrationSetSummary(
        id=stored.id,
        name=stored.name,
        strokes=len(stored.body.strokes),
        samples=stored.samples,
        dim=stored.body.dim,
        units=stored.body.units,
        content_hash=stored.content_hash,
        created_at=stored.created_at,
        updated_at=stored.updated_at,
    )


def _job(job: StoredJob) -> LearningJobPublic:
    return LearningJobPublic(
        id=job.id,
        request=job.request,
        state=job.state,
        progress=job.progress,
        stage=job.stage,
        detail=job.detail,
        task_id=job.task_id,
        report=job.report,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


def _no_set(set_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no demonstration set with id {set_id!r}")


def _no_job(job_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no learning job with id {job_id!r}")


# -- demonstration sets -----------------------------------------------------------------------


@demonstrations.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses=AUTH_ERRORS | {200: {"model": DemonstrationSetSummary}},
)
async def create_set(
    body: DemonstrationSetCreate, response: Response, learning: LearningDep
) -> DemonstrationSetSummary:
    """Store a demonstration set (201); the same strokes, units and attractor stored already
    (under any name): that set (200)."""
    stored, created = await run_in_threadpool(learning.store.create_set, body)
    if not created:
        response.status_code = status.HTTP_200_OK
    return _summary(stored)


@demonstrations.get("")
async def list_sets(
    learning: LearningDep, skip: _Skip = 0, limit: _Limit = 100
) -> DemonstrationSetsPublic:
    """Stored sets in creation order, one page (without their strokes)."""
    found, count = await run_in_threadpool(learning.store.page_sets, skip, limit)
    return DemonstrationSetsPublic(data=[_summary(stored) for stored in found], count=count)


@demonstrations.get("/{set_id}", responses=NOT_FOUND)
async def read_set(set_id: _Id, learning: LearningDep) -> DemonstrationSetPublic:
    """A stored set with its strokes."""
    stored = await run_in_threadpool(learning.store.get_set, set_id)
    if stored is None:
        raise _no_set(set_id)
    return DemonstrationSetPublic(**_summary(stored).model_dump(), body=stored.body)


@demonstrations.delete(
    "/{set_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND,
)
async def delete_set(set_id: _Id, learning: LearningDep) -> None:
    """Remove a set (the tasks learned from it stay)."""
    if not await run_in_threadpool(learning.store.delete_set, set_id):
        raise _no_set(set_id)


# -- learning jobs ----------------------------------------------------------------------------


@jobs.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND | QUEUE_FULL | {200: {"model": LearningJobPublic}},
)
async def start_job(
    body: LearningJobCreate, response: Response, learning: LearningDep
) -> LearningJobPublic:
    """Learn a DS from a stored set, in a worker process (202, then poll the job). On success
    the job's `task_id` is a stored task that runs the learned DS. An equal job (the same
    strokes, method, seed and plane) that was not cancelled or interrupted: that job (200)."""
    stored = await run_in_threadpool(learning.store.get_set, body.demonstrations)
    if stored is None:
        raise _no_set(body.demonstrations)
    try:
        submitted = await run_in_threadpool(learning.submit, stored, body)
    except LearningQueueFullError as err:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(err)) from err
    if not submitted.created:
        response.status_code = status.HTTP_200_OK
    return _job(submitted.job)


@jobs.get("")
async def list_jobs(
    learning: LearningDep, skip: _Skip = 0, limit: _Limit = 100
) -> LearningJobsPublic:
    """Learning jobs in creation order, one page."""
    found, count = await run_in_threadpool(learning.store.page_jobs, skip, limit)
    return LearningJobsPublic(data=[_job(job) for job in found], count=count)


@jobs.get("/{job_id}", responses=NOT_FOUND)
async def read_job(job_id: _Id, learning: LearningDep) -> LearningJobPublic:
    """A job: its state, progress and, once it ended, its task or why it failed."""
    job = await run_in_threadpool(learning.store.get_job, job_id)
    if job is None:
        raise _no_job(job_id)
    return _job(job)


@jobs.post(
    "/{job_id}/cancel",
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND | STATE_CONFLICT,
)
async def cancel_job(job_id: _Id, learning: LearningDep) -> LearningJobPublic:
    """Cancel a queued or running job (its worker is killed; nothing is stored). A job that
    has ended: 409."""
    before = await run_in_threadpool(learning.store.get_job, job_id)
    if before is None:
        raise _no_job(job_id)
    if before.state in FINISHED:
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"the job has ended ({before.state}): nothing to cancel"
        )
    job = await run_in_threadpool(learning.cancel, job_id)
    assert job is not None
    if job.state != "cancelled":
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"the job ended ({job.state}) before it could be cancelled"
        )
    return _job(job)


@jobs.get(
    "/{job_id}/figure",
    response_class=FileResponse,
    responses=NOT_FOUND | {200: {"content": {"image/png": {}}}},
)
async def job_figure(job_id: _Id, learning: LearningDep) -> FileResponse:
    """A succeeded job's figure: the demonstrations, the learned streamlines and the rollouts."""
    path = learning.figure(job_id)
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no figure for learning job {job_id!r}")
    return FileResponse(path, media_type="image/png")


# -- teach mode -------------------------------------------------------------------------------


def _recording(found: Recording) -> RecordingPublic:
    samples = found.samples
    return RecordingPublic(
        robot=found.robot,
        set_id=found.set_id,
        name=found.name,
        samples=len(samples),
        seconds=round(samples[-1][0] - samples[0][0], 3) if len(samples) > 1 else 0.0,
        ended=found.ended,
    )


@recording.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND | STATE_CONFLICT,
)
async def start_recording(
    robot: RobotIdDep,
    body: RecordingStart,
    gateway: GatewayDep,
    recordings: RecordingsDep,
    learning: LearningDep,
) -> RecordingPublic:
    """Teach mode: record the robot's end effector, from now until the stop, as one stroke of a
    demonstration set. Move the arm meanwhile (the dashboard's pad, a push, a hand)."""
    if gateway.latest_frame(robot) is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"no state from robot {robot!r}: is its controller running?",
        )
    if (
        body.set_id is not None
        and await run_in_threadpool(learning.store.get_set, body.set_id) is None
    ):
        raise _no_set(body.set_id)
    try:
        return _recording(recordings.start(gateway, robot, body.set_id, body.name))
    except RecordingError as err:
        raise HTTPException(status.HTTP_409_CONFLICT, str(err)) from err


@recording.get("", responses=NOT_FOUND)
async def read_recording(robot: RobotIdDep, recordings: RecordingsDep) -> RecordingPublic:
    """The robot's recording so far."""
    found = recordings.get(robot)
    if found is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"{robot!r} is not being recorded")
    return _recording(found)


@recording.post(
    "/stop",
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND | UNPROCESSABLE,
)
async def stop_recording(
    robot: RobotIdDep, recordings: RecordingsDep, learning: LearningDep
) -> DemonstrationSetSummary:
    """End the recording and keep its stroke: appended to its set, or a new set. A stroke of
    fewer than 10 samples (0.2 s) is refused (422) and nothing is stored."""
    try:
        found = recordings.stop(robot)
    except RecordingError as err:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(err)) from err
    if len(found.samples) < MIN_SAMPLES_PER_STROKE:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"the stroke has {len(found.samples)} samples, fewer than {MIN_SAMPLES_PER_STROKE} "
            "(record for longer): nothing was stored",
        )
    stored = await run_in_threadpool(_keep_stroke, learning, found)
    return _summary(stored)


def _keep_stroke(learning: LearningJobs, found: Recording) -> StoredSet:
    store = learning.store
    if found.set_id is None:
        assert found.name is not None
        stored, _ = store.create_set(_valid_set(name=found.name, strokes=[found.samples]))
        return stored
    existing = store.get_set(found.set_id)
    if existing is None:
        raise _no_set(found.set_id)
    if existing.body.dim != 3 or existing.body.units != "m":
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"set {found.set_id!r} holds {existing.body.dim}-D strokes in {existing.body.units}: "
            "a taught stroke (3-D, m) cannot join it; nothing was stored",
        )
    values = existing.body.model_dump()
    body = _valid_set(**(values | {"strokes": [*values["strokes"], found.samples]}))
    replaced = store.replace_set(found.set_id, body)
    if replaced is None:
        raise _no_set(found.set_id)
    return replaced


def _valid_set(**values: object) -> DemonstrationSetCreate:
    try:
        return DemonstrationSetCreate.model_validate(values)
    except ValidationError as err:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"the taught stroke cannot be stored: {format_validation_error(err)}",
        ) from err


@recording.delete(
    "",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses=AUTH_ERRORS | NOT_FOUND,
)
async def discard_recording(robot: RobotIdDep, recordings: RecordingsDep) -> None:
    """End the recording and keep nothing."""
    if not recordings.discard(robot):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"{robot!r} is not being recorded")

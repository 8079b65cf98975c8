"""Learning over the network: the demonstration sets clients upload and the learning jobs they
start (`POST /v1/demonstrations`, `POST /v1/learning/jobs`, docs/learning.md).

A stroke is a table of samples, one row per sample: `[t, x, y]` or `[t, x, y, z]`, times in
seconds (strictly increasing, any spacing) and positions in the set's `units`. The rows are
checked here for what a table can get wrong (widths, order, finite numbers, sizes); whether the
strokes make a set that can be learned (they move, they end together, their span is an arm's)
is the learner's check, `pds.server.learning.demonstrations`, made in the job, whose failure
says which stroke and why.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "LEARNING_METHODS",
    "MAX_SAMPLES_PER_STROKE",
    "MAX_SAMPLES_TOTAL",
    "MAX_STROKES",
    "MIN_SAMPLES_PER_STROKE",
    "DemonstrationSetCreate",
    "LearningJobCreate",
    "LearningMethod",
    "RecordingStart",
]

LearningMethod = Literal["linear", "lpvds", "seds", "lmds"]
LEARNING_METHODS: tuple[LearningMethod, ...] = ("linear", "lpvds", "seds", "lmds")
Plane = Literal["yz", "xz", "xy"]

MAX_STROKES = 32
MIN_SAMPLES_PER_STROKE = 10
MAX_SAMPLES_PER_STROKE = 20_000
"""Samples of one stroke: 400 s recorded at 50 Hz, 20 s at 1 kHz."""
MAX_SAMPLES_TOTAL = 50_000
"""Samples of a set: about 2 MB of JSON, which the API parses in tens of milliseconds."""

_Number = Annotated[float, Field(allow_inf_nan=False)]
_Name = Annotated[
    str, Field(min_length=1, max_length=120, pattern=r"^[A-Za-z0-9][A-Za-z0-9 _.,:()+-]*$")
]
_Sample = Annotated[list[_Number], Field(min_length=3, max_length=4)]
_Stroke = Annotated[
    list[_Sample], Field(min_length=MIN_SAMPLES_PER_STROKE, max_length=MAX_SAMPLES_PER_STROKE)
]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DemonstrationSetCreate(_Request):
    """A set of demonstrations to store: strokes toward one attractor."""

    name: _Name = Field(description="What the set is called")
    strokes: list[_Stroke] = Field(
        min_length=1,
        max_length=MAX_STROKES,
        description="One table per stroke, one row per sample: [t, x, y] or [t, x, y, z], t [s] "
        "strictly increasing, positions in `units`",
    )
    units: Literal["m", "mm"] = Field("m", description="The positions' unit")
    attractor: Annotated[list[_Number], Field(min_length=2, max_length=3)] | None = Field(
        None,
        description="x* in `units`, or null for the mean of the strokes' end points",
    )

    @model_validator(mode="after")
    def _consistent(self) -> DemonstrationSetCreate:
        width = len(self.strokes[0][0])
        total = 0
        for number, stroke in enumerate(self.strokes, start=1):
            total += len(stroke)
            for index, row in enumerate(stroke):
                if len(row) != width:
                    raise ValueError(
                        f"stroke {number}, sample {index}: {len(row)} numbers where stroke 1 "
                        f"has {width} ([t, x, y] or [t, x, y, z] in every row)"
                    )
                if index and row[0] <= stroke[index - 1][0]:
                    raise ValueError(
                        f"stroke {number}, sample {index}: time {row[0]:g} s is not after "
                        f"{stroke[index - 1][0]:g} s (times must increase strictly)"
                    )
        if total > MAX_SAMPLES_TOTAL:
            raise ValueError(f"{total} samples in the set, more than {MAX_SAMPLES_TOTAL}")
        if self.attractor is not None and len(self.attractor) != width - 1:
            raise ValueError(
                f"attractor: {len(self.attractor)} coordinates for {width - 1}-D strokes"
            )
        return self

    @property
    def dim(self) -> int:
        """The positions' dimension, 2 or 3."""
        return len(self.strokes[0][0]) - 1


class LearningJobCreate(_Request):
    """A learning job: learn a DS from a stored demonstration set and store it as a task."""

    demonstrations: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")] = Field(
        description="The id of a stored demonstration set"
    )
    method: LearningMethod = Field("lpvds", description="The learner (docs/learning.md)")
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = Field(
        0, description="The learner's seed: the same set, method and seed learn the same model"
    )
    plane: Plane = Field(
        "yz", description="Where a 2-D set is placed in the arm's workspace (3-D sets are not)"
    )
    task_name: _Name | None = Field(
        None, description="The stored task's name; default: the set's name and the method"
    )


class RecordingStart(_Request):
    """Teach mode: record the robot's end effector as one stroke of a demonstration set, the
    set `set_id` or, without it, a new set called `name` (made when the stroke is kept)."""

    set_id: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")] | None = Field(
        None, description="The stored set the stroke joins"
    )
    name: _Name | None = Field(None, description="The new set's name, without `set_id`")

    @model_validator(mode="after")
    def _one_set(self) -> RecordingStart:
        if (self.set_id is None) == (self.name is None):
            raise ValueError("give either set_id (a stored set) or name (a new set), not both")
        return self

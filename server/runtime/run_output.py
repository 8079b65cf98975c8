"""Writing a run: the log as Parquet (self-describing, with units), summary.json and a figure.

Everything goes into a temporary sibling folder that is renamed into place at the end, so an
interrupted or failed run leaves no partial output directory behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.runtime.lockstep import RunLog, RunResult

RUN_LOG_FORMAT = "pds-run-log"
RUN_LOG_VERSION = "1"
RUN_LOG_FILE = "run.parquet"
SUMMARY_FILE = "summary.json"
FIGURE_FILE = "run.png"

_AXES = ("x", "y", "z")


def _column_names(name: str, width: int) -> list[str]:
    if width == 1:
        return [name]
    if width == 3:
        return [f"{name}_{axis}" for axis in _AXES]
    return [f"{name}_{i}" for i in range(width)]


def run_log_table(log: RunLog, metadata: dict[str, str]) -> pa.Table:
    """The log as an Arrow table: one float64 column per scalar, units in field metadata."""
    fields: list[pa.Field] = []
    arrays: list[pa.Array] = []
    for column in log.columns:
        values = log.data[column.name]
        matrix = values.reshape(len(values), -1)
        for i, name in enumerate(_column_names(column.name, column.width)):
            fields.append(
                pa.field(
                    name,
                    pa.float64(),
                    metadata={"unit": column.unit, "description": column.description},
                )
            )
            arrays.append(pa.array(np.ascontiguousarray(matrix[:, i])))
    schema = pa.schema(
        fields,
        metadata={"pds.format": RUN_LOG_FORMAT, "pds.version": RUN_LOG_VERSION, **metadata},
    )
    return pa.Table.from_arrays(arrays, schema=schema)


def read_run_log(path: Path | str) -> pa.Table:
    """Read a run log written by `write_run` (or open it with pandas / polars / DuckDB)."""
    return pq.read_table(path)


class OutputFolderError(ValueError):
    """The output folder exists and holds something other than a previous run."""


def check_output_folder(out_dir: Path) -> None:
    """Refuse an existing folder unless it is empty or a previous run's (it gets replaced)."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise OutputFolderError(f"{out_dir} exists and is not a folder")
    entries = {entry.name for entry in out_dir.iterdir()}
    if entries and SUMMARY_FILE not in entries:
        raise OutputFolderError(
            f"{out_dir} exists and is not a pds run folder (no {SUMMARY_FILE}); "
            "give a new or empty folder, or a previous run's folder to replace"
        )


def write_run(
    out_dir: Path,
    result: RunResult,
    task: TaskSpec,
    perturbation: PerturbationFile,
    figure: bool = True,
) -> None:
    """Write run.parquet, summary.json and run.png into `out_dir`.

    An existing `out_dir` is replaced only if it is empty or a previous run's folder (see
    `check_output_folder`); the new folder appears at once, complete, or not at all.
    """
    out_dir = out_dir.resolve()
    check_output_folder(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        # mkdtemp makes the folder private (0700); give it the mode a plain mkdir would.
        umask = os.umask(0)
        os.umask(umask)
        staging.chmod(0o777 & ~umask)
        metadata = {
            "task": task.model_dump_json(),
            "perturbation": perturbation.model_dump_json(),
            "summary": json.dumps(result.summary),
        }
        pq.write_table(run_log_table(result.log, metadata), staging / RUN_LOG_FILE)
        (staging / SUMMARY_FILE).write_text(json.dumps(result.summary, indent=2) + "\n")
        if figure:
            from pds.server.runtime.run_figure import draw_run_figure

            draw_run_figure(result, staging / FIGURE_FILE, title=task.name)
        if out_dir.exists():
            # Keep the previous run until the new one is in place.
            previous = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=out_dir.parent))
            os.replace(out_dir, previous / out_dir.name)
            try:
                os.replace(staging, out_dir)
            except BaseException:
                os.replace(previous / out_dir.name, out_dir)
                raise
            finally:
                shutil.rmtree(previous, ignore_errors=True)
        else:
            os.replace(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise

"""`python -m pds.server.runtime.task_checks`: the model-sanity warnings of tasks, in a process of
their own, for `pds api` (whose process must not load the control core: docs/architecture.md).

One JSON line per request on stdin, `{"task": <task>}`; one JSON line per answer on stdout,
`{"warnings": [...]}` (`pds.server.control.ds_sanity.sanity_warnings`), or `{"error": "..."}`
for a request that is not a valid task. Ends at the end of stdin.
"""

from __future__ import annotations

import json
import sys
from typing import TextIO

from pydantic import ValidationError

from pds.protocol.errors import format_validation_error
from pds.protocol.task import parse_task
from pds.server.control.ds_sanity import sanity_warnings


def answer(line: str) -> dict[str, object]:
    """The answer to one request line."""
    try:
        request = json.loads(line)
        if not isinstance(request, dict) or set(request) != {"task"}:
            return {"error": 'expected {"task": <task>} and nothing else'}
        return {"warnings": sanity_warnings(parse_task(request["task"]))}
    except ValidationError as err:
        return {"error": format_validation_error(err)}
    except ValueError as err:
        return {"error": str(err)}


def serve(requests: TextIO, answers: TextIO) -> None:
    for line in requests:
        answers.write(json.dumps(answer(line)) + "\n")
        answers.flush()


if __name__ == "__main__":
    serve(sys.stdin, sys.stdout)

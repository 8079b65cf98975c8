"""The model-sanity checks the API has made in a child process: the same warnings as the
control core's, a child that died is replaced, and a request that is not a task is answered."""

from __future__ import annotations

import copy

from pds.protocol.task import parse_task
from pds.server.api.task_checks import TaskChecker
from pds.server.control.ds_sanity import sanity_warnings
from pds.server.runtime.task_checks import answer
from tests.api.fakes import TASK


def test_the_child_gives_the_control_cores_warnings_and_is_replaced_when_it_dies() -> None:
    in_mm = copy.deepcopy(TASK)
    in_mm["ds"]["attractor"] = [550.0, 0.0, 350.0]
    task = parse_task(in_mm)
    checker = TaskChecker()
    try:
        assert checker.warnings(task) == sanity_warnings(task) != []
        process = checker._process
        assert process is not None
        process.kill()
        process.wait()
        assert checker.warnings(parse_task(TASK)) == []
        assert checker._process is not process
    finally:
        checker.close()


def test_a_request_that_is_not_a_task_gets_an_error_not_a_crash() -> None:
    assert answer('{"spec": {}}') == {"error": 'expected {"task": <task>} and nothing else'}
    assert "ds" in str(answer('{"task": {"name": "x"}}')["error"])
    assert "error" in answer("not json")

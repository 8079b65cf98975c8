"""The task checkers, the API's worker processes: they give the control core's warnings and the
API's 422s, a checker that died is replaced, a check past the time limit is refused and the pool
recovers, and a request that is not one gets an answer, not a dead checker."""

from __future__ import annotations

import asyncio
import copy
import json
import os
import signal

import numpy as np
import pytest
from fastapi.testclient import TestClient

from pds.protocol.task import parse_task
from pds.server.api.task_checks import TaskCheckPool, TaskCheckTimeoutError
from pds.server.control.ds_sanity import sanity_warnings
from pds.server.runtime.task_checks import MAX_ERRORS_SHOWN, answer, check_body
from tests.api.conftest import MakeApp
from tests.api.fakes import AUTH, TASK

JSON = {**AUTH, "Content-Type": "application/json"}


def _in_mm() -> dict[str, object]:
    task = copy.deepcopy(TASK)
    task["ds"]["attractor"] = [550.0, 0.0, 350.0]  # type: ignore[index]
    return task


def test_a_checker_gives_the_control_cores_warnings_and_is_replaced_when_it_dies() -> None:
    task = parse_task(_in_mm())
    pool = TaskCheckPool(size=1)
    try:
        assert asyncio.run(pool.warnings(task)) == sanity_warnings(task) != []
        (pid,) = pool.checker_pids()
        os.kill(pid, signal.SIGKILL)
        assert asyncio.run(pool.warnings(parse_task(TASK))) == []
        assert pool.checker_pids() != [pid]
    finally:
        pool.close()


def test_a_check_past_the_time_limit_is_refused_and_the_pool_recovers() -> None:
    body = json.dumps({"spec": TASK}).encode()
    pool = TaskCheckPool(size=1, timeout_s=1e-6)
    try:
        with pytest.raises(TaskCheckTimeoutError, match="took longer than the 1e-06 s allowed"):
            asyncio.run(pool.check_body(body))
        assert pool.checker_pids() == []  # the checker that ran over was killed
        pool.timeout_s = 10.0
        checked = asyncio.run(pool.check_body(body))
        assert checked["ok"] and checked["warnings"] == []
        assert len(pool.checker_pids()) == 1
    finally:
        pool.close()


def test_a_task_whose_checks_run_over_is_refused_with_422_saying_so(make_app: MakeApp) -> None:
    app = make_app()
    with TestClient(app) as client:
        pool: TaskCheckPool = app.state.services.checker
        pool.timeout_s = 1e-6
        response = client.post("/v1/tasks", json={"spec": TASK}, headers=AUTH)
        assert response.status_code == 422, response.text
        assert response.json()["detail"].startswith("spec: its checks took longer than")
        pool.timeout_s = 10.0
        assert client.post("/v1/tasks", json={"spec": TASK}, headers=AUTH).status_code == 201
        assert client.get("/v1/tasks").json()["count"] == 1


def test_a_request_that_is_not_one_gets_an_answer_not_a_dead_checker() -> None:
    assert answer(b"X{}", 1000) == {
        "ok": False,
        "detail": "unknown request kind b'X' (expected C or W)",
    }
    assert not answer(b"W{}", 1000)["ok"]
    assert answer(b"C{not json", 1000)["detail"][0]["type"] == "json_invalid"
    assert answer(b"C" + b"[" * 40 + b"]" * 40, 1000)["detail"].startswith(
        "body: arrays and objects nested deeper than 32 levels"
    )


def test_a_huge_matrix_is_refused_by_its_bounds_and_not_quoted_back() -> None:
    n = 1000
    spec = {"ds": {"type": "linear", "A": (-np.eye(n)).tolist(), "attractor": [0.0] * n}}
    checked = check_body(json.dumps({"spec": spec}).encode(), 8 << 20)
    assert not checked["ok"]
    first = checked["detail"][0]
    assert first["type"] == "too_long" and first["loc"] == ["body", "spec", "ds", "linear", "A"]
    assert first["msg"] == "List should have at most 3 items after validation, not 1000"
    assert first["input"] == "<a list of 1000 items, not quoted>"


def test_many_errors_are_counted_past_the_first_ones() -> None:
    spec = copy.deepcopy(TASK)
    spec["ds"]["A"] = [["x", "x", "x"]] * 3  # type: ignore[index]
    spec["start"] = {"q_rad": ["x"] * 16}
    checked = check_body(json.dumps({"spec": spec}).encode(), 1 << 20)
    detail = checked["detail"]
    assert len(detail) == MAX_ERRORS_SHOWN + 1
    assert detail[-1]["type"] == "too_many_errors"
    assert detail[-1]["msg"] == f"5 more errors not shown (the first {MAX_ERRORS_SHOWN} are)"


def test_a_number_that_overflows_is_named_by_the_strict_rules() -> None:
    text = json.dumps({"spec": TASK}).replace("-1.5, 0.0", "-1.5, 1e999", 1)
    assert check_body(text.encode(), 1 << 20) == {
        "ok": False,
        "detail": "body: non-finite number 1e999 at body.spec.ds.A[0][1]; JSON numbers must "
        "be finite",
    }
    named = json.dumps({"spec": TASK, "name": [1.0]}).replace("1.0]", "-1e400]")
    assert check_body(named.encode(), 1 << 20)["detail"] == (
        "body: non-finite number -1e400 at body.name[0]; JSON numbers must be finite"
    )

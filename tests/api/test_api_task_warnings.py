"""Stored tasks carry model-sanity warnings: a DS saved in mm is stored, and the reply says so."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import yaml
from fastapi.testclient import TestClient

from tests.api.conftest import MakeApp, Serve
from tests.api.fakes import AUTH, TASK, TOKEN
from tests.conftest import run_pds

IN_MM = copy.deepcopy(TASK)
IN_MM["ds"]["attractor"] = [550.0, 0.0, 350.0]
ATTRACTOR_IN_MM = (
    "attractor 652 m from the robot base (at [550, 0, 350] m, world): farther than 3 m, out of "
    "reach of a 1 m arm; was the model saved in mm or cm?"
)


def test_a_well_scaled_task_is_stored_without_warnings(client: TestClient) -> None:
    response = client.post("/v1/tasks", json={"spec": TASK}, headers=AUTH)
    assert response.status_code == 201, response.text
    assert response.json()["warnings"] == []


def test_a_task_saved_in_mm_is_stored_with_a_warning_naming_the_figure(
    client: TestClient,
) -> None:
    response = client.post("/v1/tasks", json={"spec": IN_MM}, headers=AUTH)
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["warnings"] == [ATTRACTOR_IN_MM]
    assert created["spec"]["ds"]["attractor"] == [550.0, 0.0, 350.0]  # stored as given

    assert client.get(f"/v1/tasks/{created['id']}").json() == created
    (listed,) = client.get("/v1/tasks").json()["data"]
    assert listed == created | {"warnings": []}  # pages skip the checks

    fixed = client.put(f"/v1/tasks/{created['id']}", json={"spec": TASK}, headers=AUTH)
    assert fixed.status_code == 200, fixed.text
    assert fixed.json()["warnings"] == []
    broken = client.put(f"/v1/tasks/{created['id']}", json={"spec": IN_MM}, headers=AUTH)
    assert broken.json()["warnings"] == [ATTRACTOR_IN_MM]


def test_the_schema_documents_the_warnings(client: TestClient) -> None:
    task_public = client.get("/openapi.json").json()["components"]["schemas"]["TaskPublic"]
    warnings = task_public["properties"]["warnings"]
    assert warnings["type"] == "array" and warnings["items"] == {"type": "string"}
    assert "warnings" not in task_public.get("required", [])


def test_pds_task_submit_prints_the_warnings_on_stderr(
    make_app: MakeApp, serve: Serve, tmp_path: Path
) -> None:
    host, port = serve(make_app())
    api = ["--api", f"http://{host}:{port}", "--token", TOKEN]
    in_mm, well_scaled = tmp_path / "in_mm.yaml", tmp_path / "reach.yaml"
    in_mm.write_text(yaml.safe_dump(IN_MM))
    well_scaled.write_text(yaml.safe_dump(TASK))

    submitted = run_pds("task", "submit", str(in_mm), *api)
    assert submitted.returncode == 0, submitted.stderr
    assert json.loads(submitted.stdout)["name"] == "reach"  # stdout stays one JSON line
    assert submitted.stderr == f"pds task submit: warning: {in_mm}: {ATTRACTOR_IN_MM}\n"

    quiet = run_pds("task", "submit", str(well_scaled), *api)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr

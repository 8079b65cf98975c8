"""Published LPV-DS and SEDS models (LASA's ds_motion_generator files) run on the arm.

The files are third-party data read from ../shared (see its README); their positions are in
metres in the base frame of LASA's setup, where the demonstrations lie behind our arm's base
(x < 0): the task's `ds_frame` turns them by 180° about z to the front, as a user would.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from pds.protocol.ds import LPVDSSpec, SEDSSpec
from tests.conftest import SHARED_DATA, Simulate, needs_shared_data

TURN_TO_FRONT = {"quaternion_wxyz": [0.0, 0.0, 0.0, 1.0]}  # 180° about z
MIRROR_XY = np.array([-1.0, -1.0, 1.0])


@needs_shared_data
@pytest.mark.parametrize(("name", "start_index"), [("CShape-top-pqlf", 0), ("sink-pqlf", 3)])
def test_published_lpv_ds_reaches_its_attractor_passively(
    simulate: Simulate, name: str, start_index: int
) -> None:
    path = SHARED_DATA / "lpvDS" / f"{name}.yml"
    spec = LPVDSSpec.from_lpvds_file(path)
    starts = np.asarray(yaml.safe_load(path.read_text())["x0_all"]).reshape(-1, 3)
    task = {
        "name": name,
        "ds": spec.model_dump(),
        "ds_frame": TURN_TO_FRONT,
        "start": {"position_m": (MIRROR_XY * starts[start_index]).tolist()},
    }
    push = {"type": "step", "start_s": 1.0, "end_s": 1.5, "force": [0.0, 0.0, -10.0]}
    result = simulate(task, [push], seconds=12.0)
    summary = result.summary
    assert summary["passive"] is True, summary
    assert summary["final_position_error_m"] < 5e-3, summary
    attractor = MIRROR_XY * np.asarray(spec.attractor)
    np.testing.assert_allclose(result.log.data["ee_position"][-1], attractor, atol=5e-3)


@needs_shared_data
def test_published_seds_model_runs_passively(simulate: Simulate) -> None:
    spec = SEDSSpec.from_seds_file(SHARED_DATA / "seDS" / "Curve_go_left.yml")
    attractor = MIRROR_XY * np.asarray(spec.attractor)
    start = attractor + np.array([0.0, 0.15, 0.1])
    task = {
        "ds": spec.model_dump(),
        "ds_frame": TURN_TO_FRONT,
        "start": {"position_m": start.tolist()},
    }
    result = simulate(task, seconds=10.0)
    assert result.summary["passive"] is True
    path = result.log.data["ee_position"]
    # This model is slow near its attractor (eigenvalues ≈ −0.23 1/s): halfway in 10 s.
    assert np.linalg.norm(path[-1] - attractor) < 0.5 * np.linalg.norm(path[0] - attractor)

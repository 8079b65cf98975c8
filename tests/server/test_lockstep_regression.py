"""The refactor's regression test: the lockstep runs of the example tasks under scripted pushes
(and one task switch) are the same as before the one-tick refactor.

Bit for bit where the machine and the numerical libraries are those of the recording (the
bits depend on the CPU's floating-point kernels); to 1e-9 of the pre-refactor values everywhere.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.server.lockstep_golden import (
    COMPARED_COLUMNS,
    GOLDEN_PATH,
    RUNS,
    SAMPLE_EVERY,
    digest,
    machine,
    run,
)

_GOLDEN = json.loads(GOLDEN_PATH.read_text())


@pytest.mark.parametrize("name", [r[0] for r in RUNS])
def test_lockstep_run_is_unchanged(name: str) -> None:
    result = run(name)
    reference = _GOLDEN["runs"][name]
    for column in COMPARED_COLUMNS:
        expected = np.asarray(reference["samples"][column])
        actual = result.log.data[column][::SAMPLE_EVERY]
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-9, err_msg=column)
    if _GOLDEN["machine"] == machine():
        assert digest(result) == reference["sha256"], "same machine and libraries, other bits"


def test_the_comparison_can_fail() -> None:
    """A change of one tick's torque by 1e-6 N·m is seen in the bits and the values."""
    result = run(RUNS[0][0])
    result.log.data["tau"][SAMPLE_EVERY, 0] += 1e-6
    assert digest(result) != _GOLDEN["runs"][RUNS[0][0]]["sha256"]
    expected = np.asarray(_GOLDEN["runs"][RUNS[0][0]]["samples"]["tau"])
    assert np.max(np.abs(result.log.data["tau"][::SAMPLE_EVERY] - expected)) > 1e-9

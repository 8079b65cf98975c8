"""The refactor's regression test: the lockstep runs of the example tasks under scripted pushes
(and one task switch) are the same as before the one-tick refactor.

With the tick's numpy reference (tick_kernel's Python functions): bit for bit where the machine
and the numerical libraries are those of the recording (the bits depend on the CPU's
floating-point kernels); to 1e-9 of the pre-refactor values everywhere.

With the compiled kernel, which rounds differently in the last bits: to 1e-9 of the same
values, except in the run whose tank sits in the band where β_R switches (see
`test_compiled_kernel_keeps_the_runs`).
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pds.server.control import tick_kernel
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
    with tick_kernel.reference_kernel():
        result = run(name)
    reference = _GOLDEN["runs"][name]
    for column in COMPARED_COLUMNS:
        expected = np.asarray(reference["samples"][column])
        actual = result.log.data[column][::SAMPLE_EVERY]
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-9, err_msg=column)
    if _GOLDEN["machine"] == machine():
        assert digest(result) == reference["sha256"], "same machine and libraries, other bits"


# The run whose tank is in the band where β_R switches over ε_f ≈ 1e-8 m²/s² of z: any change
# of rounding parts it from the reference within 1.5 s, the switch landing a tick earlier or
# later (measured with the final kernel: 0.14 N·m of torque, the arm 3.2e-6 rad at most; 0.085
# N·m and 6.9e-6 rad with an earlier one; f2a7d25 re-recorded it once for the same reason).
_CHAOTIC_RUN = "modulated_obstacle-hand_spring"


@pytest.mark.parametrize("name", [r[0] for r in RUNS])
def test_compiled_kernel_keeps_the_runs(name: str) -> None:
    """The compiled kernel's runs: the reference values to 1e-9 (a millionth of a millimetre),
    and in the chaotic run the same verdict with the arm within 1e-4 rad."""
    if not tick_kernel.COMPILED:
        if os.environ.get("CI") == "true":
            pytest.fail(
                "the compiled tick kernel is not built (CI builds it: a C compiler is there)"
            )
        pytest.skip("the compiled tick kernel is not built here (no C compiler at install)")
    reference = _GOLDEN["runs"][name]
    with tick_kernel.compiled_kernel():
        result = run(name)
    # In the chaotic run the arm and its torque, which every other column follows.
    tolerances = (
        {"q": 1e-4, "tau": 0.25} if name == _CHAOTIC_RUN else dict.fromkeys(COMPARED_COLUMNS, 1e-9)
    )
    for column, atol in tolerances.items():
        expected = np.asarray(reference["samples"][column])
        actual = result.log.data[column][::SAMPLE_EVERY]
        np.testing.assert_allclose(actual, expected, rtol=0, atol=atol, err_msg=column)
    if name == _CHAOTIC_RUN:
        with tick_kernel.reference_kernel():
            assert result.summary["passive"] == run(name).summary["passive"]


def test_the_comparison_can_fail() -> None:
    """A change of one tick's torque by 1e-6 N·m is seen in the bits and the values."""
    with tick_kernel.reference_kernel():
        result = run(RUNS[0][0])
    result.log.data["tau"][SAMPLE_EVERY, 0] += 1e-6
    assert digest(result) != _GOLDEN["runs"][RUNS[0][0]]["sha256"]
    expected = np.asarray(_GOLDEN["runs"][RUNS[0][0]]["samples"]["tau"])
    assert np.max(np.abs(result.log.data["tau"][::SAMPLE_EVERY] - expected)) > 1e-9

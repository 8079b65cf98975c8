"""The refactor's regression test: the lockstep runs of the example tasks under scripted pushes
(and one task switch) are the same as before the one-tick refactor.

"The same" is measured against each run's own sensitivity to rounding (`lockstep_golden`): a
run may depart from its recording by 1e-9 plus ten times the spread that one-ulp noise on its
state makes of it. Five of the six runs do not amplify rounding, and are held to 1e-9
everywhere; the one whose tank sits in β_R's narrow switch amplifies a last-bit difference past
a microradian from 1.5 s on, whichever rounding makes it (another CPU's BLAS kernels, the
compiled kernel), and is held to 1e-9 until then and to its measured spread after. Its verdict
is the same either way. Where the machine and the numerical libraries are those of the
recording, the reference kernel's bits are the recording's.
"""

from __future__ import annotations

import json
import os
from functools import cache

import numpy as np
import pytest

from pds.server.control import tick_kernel
from pds.server.runtime.lockstep import RunResult
from tests.server.lockstep_golden import (
    ABSOLUTE_TOLERANCE,
    GOLDEN_PATH,
    RUNS,
    SAMPLE_EVERY,
    SENSITIVITY_FACTOR,
    departures,
    digest,
    machine,
    run,
    scenario,
    sensitivity,
)

_GOLDEN = json.loads(GOLDEN_PATH.read_text())
_CHAOTIC_RUN = "modulated_obstacle-hand_spring"


@cache
def _reference_run(name: str) -> RunResult:
    with tick_kernel.reference_kernel():
        return run(name)


@cache
def _spread(name: str) -> dict[str, np.ndarray]:
    with tick_kernel.reference_kernel():
        return sensitivity(name, _reference_run(name))


@pytest.mark.parametrize("name", [r[0] for r in RUNS])
def test_lockstep_run_is_unchanged(name: str) -> None:
    result = _reference_run(name)
    reference = _GOLDEN["runs"][name]
    assert departures(result, reference["samples"], _spread(name)) == []
    if _GOLDEN["machine"] == machine():
        assert digest(result) == reference["sha256"], "same machine and libraries, other bits"


def _requires_compiled_kernel() -> None:
    if not tick_kernel.COMPILED:
        if os.environ.get("CI") == "true":
            pytest.fail(
                "the compiled tick kernel is not built (CI builds it: a C compiler is there)"
            )
        pytest.skip("the compiled tick kernel is not built here (no C compiler at install)")


@pytest.mark.parametrize("name", [r[0] for r in RUNS])
def test_compiled_kernel_keeps_the_runs(name: str) -> None:
    """The compiled kernel's runs, held to the same tolerance as the reference kernel's, and
    with the same verdict."""
    _requires_compiled_kernel()
    with tick_kernel.compiled_kernel():
        result = run(name)
    assert departures(result, _GOLDEN["runs"][name]["samples"], _spread(name)) == []
    assert result.summary["passive"] == _reference_run(name).summary["passive"]


def test_only_the_run_in_the_switch_amplifies_rounding() -> None:
    """The tolerance is 1e-9 (at most doubled by the spread) in five runs everywhere, and in
    the run whose tank sits in β_R's switch until it departs (after 1.4 s, at the earliest)."""
    for name, *_ in RUNS:
        widest = max(float(s.max()) for s in _spread(name).values())
        if name == _CHAOTIC_RUN:
            first = min(
                int(np.flatnonzero(s > ABSOLUTE_TOLERANCE)[0])
                for s in _spread(name).values()
                if s[-1] > ABSOLUTE_TOLERANCE
            )
            assert first * SAMPLE_EVERY * 1e-3 >= 1.4, name
        else:
            assert SENSITIVITY_FACTOR * widest < ABSOLUTE_TOLERANCE, name


def test_the_comparison_can_fail() -> None:
    """A change of one tick's torque by 1e-6 N·m is seen in the bits and the values."""
    name = RUNS[0][0]
    result = _reference_run(name)
    tau = result.log.data["tau"]
    saved = tau[SAMPLE_EVERY, 0]
    tau[SAMPLE_EVERY, 0] += 1e-6
    try:
        assert digest(result) != _GOLDEN["runs"][name]["sha256"]
        found = departures(result, _GOLDEN["runs"][name]["samples"], _spread(name))
        assert [(d.column, d.sample) for d in found] == [("tau", 1)]
    finally:
        tau[SAMPLE_EVERY, 0] = saved


def test_the_sensitive_run_still_catches_a_real_change() -> None:
    """The sensitive run's wider tolerance still catches a change of the law far below what a
    bug makes: the hand's damping 1e-9 relative higher (measured: 94 times its tolerance)."""
    _task, perturbation, _changes = scenario(_CHAOTIC_RUN)
    hand = perturbation.profiles[0]
    changed = perturbation.model_copy(
        update={"profiles": [hand.model_copy(update={"damping": hand.damping * (1 + 1e-9)})]}
    )
    with tick_kernel.reference_kernel():
        result = run(_CHAOTIC_RUN, perturbation=changed)
    assert departures(result, _GOLDEN["runs"][_CHAOTIC_RUN]["samples"], _spread(_CHAOTIC_RUN))

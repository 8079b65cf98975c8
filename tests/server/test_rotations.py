"""The batch quaternion conversion against pinocchio's, one matrix at a time."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pds.server.control.robot_model import quaternion_wxyz
from pds.server.control.rotations import quaternions_wxyz


def test_batch_quaternions_match_pinocchio_sign_included() -> None:
    rng = np.random.default_rng(3)
    rotations = [pin.exp3(rng.normal(size=3) * scale) for scale in np.linspace(0.0, 3.1, 400)]
    # Half turns about each axis and near them: the branches without a positive trace.
    for axis in np.eye(3):
        rotations += [pin.exp3(np.pi * axis), pin.exp3((np.pi - 1e-3) * axis)]
    rotations.append(np.diag([1.0, -1.0, -1.0]))
    batch = quaternions_wxyz(np.array(rotations))
    one_by_one = np.array([quaternion_wxyz(r) for r in rotations])
    np.testing.assert_allclose(batch, one_by_one, rtol=0, atol=1e-14)

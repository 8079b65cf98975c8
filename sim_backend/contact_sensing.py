"""The simulated arm's force sensing: the wrench its surroundings exert on it through contacts.

What a wrist force/torque sensor, or a driver's external-wrench estimate (Franka's
`O_F_ext_hat_K`), tells a controller on hardware: the force and moment the environment applies
to the arm, here summed over MuJoCo's contacts between an arm geom and any other, expressed in
world axes about the end-effector point. `mj_contactForce` gives each contact's force in its
frame, whose first axis is the normal from geom1 to geom2; that force acts on geom2, and its
opposite on geom1.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pds.sim_backend.backend import FloatArray


def arm_geoms(model: mujoco.MjModel, first_joint_body: int) -> np.ndarray:
    """Which geoms belong to the arm: those of the bodies in the tree of `first_joint_body`'s
    root (a boolean mask over the model's geoms)."""
    root = model.body_rootid[first_joint_body]
    return np.asarray(model.body_rootid[model.geom_bodyid] == root)


def contact_wrench(
    model: mujoco.MjModel, data: mujoco.MjData, on_arm: np.ndarray, point: FloatArray
) -> FloatArray:
    """The contacts' wrench on the arm, [f; m] about `point` in world axes [N, N·m] (zero when
    no contact touches the arm; two arm geoms touching each other is not sensed)."""
    total = np.zeros(6)
    local = np.zeros(6)
    for index in range(data.ncon):
        contact = data.contact[index]
        first, second = on_arm[contact.geom1], on_arm[contact.geom2]
        if first == second:
            continue
        mujoco.mj_contactForce(model, data, index, local)
        frame = contact.frame.reshape(3, 3)
        force = frame.T @ local[:3]  # on geom2
        torsion = frame.T @ local[3:]  # the torsional and rolling friction (condim 4 and 6)
        if first:
            force, torsion = -force, -torsion
        moment = np.cross(contact.pos - point, force) + torsion
        total[:3] += force
        total[3:] += moment
    return total

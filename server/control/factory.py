"""Build a controller from a validated task."""

from __future__ import annotations

import numpy as np

from pds.protocol.task import BaselineImpedanceSpec, PassiveDSControllerSpec, TaskSpec
from pds.server.control.baseline_impedance import BaselineImpedanceController
from pds.server.control.ds_contact import ContactDS, ContactForce, PlaneSurface
from pds.server.control.ds_factory import build_ds
from pds.server.control.ds_frame import FramedDS
from pds.server.control.dynamical_system import DynamicalSystem
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import JointLimits
from pds.server.control.rotations import quaternion_wxyz_to_matrix
from pds.server.control.task_space import TaskSpaceController


def build_task_ds(task: TaskSpec) -> DynamicalSystem:
    """The task's DS in world coordinates (placed by `ds_frame` when the task has one), carried
    onto the task's surface when it has one (`ds_contact.ContactDS`)."""
    ds: DynamicalSystem = build_ds(task.ds)
    if task.ds_frame is not None:
        frame = task.ds_frame
        rotation = quaternion_wxyz_to_matrix(frame.quaternion_wxyz)
        ds = FramedDS(ds, np.asarray(frame.position_m), rotation)
    contact = task.contact
    if contact is not None:
        surface = PlaneSurface(
            np.asarray(contact.surface.point_m), np.asarray(contact.surface.normal)
        )
        ds = ContactDS(ds, surface, contact.approach_rate_per_s)
    return ds


def build_controller(
    task: TaskSpec, joint_limits: JointLimits, period_s: float
) -> TaskSpaceController:
    """The controller the task names, following the task's DS, within the robot's limits."""
    ds = build_task_ds(task)
    common = (task.orientation, task.posture, task.limits, joint_limits, period_s)
    contact = None if task.contact is None else ContactForce(task.contact, period_s)
    if isinstance(task.controller, PassiveDSControllerSpec):
        return PassiveDSController(ds, task.controller, *common, contact=contact)
    if isinstance(task.controller, BaselineImpedanceSpec):
        return BaselineImpedanceController(ds, task.controller, *common, contact=contact)
    raise TypeError(f"controller.type: unknown controller {type(task.controller).__name__}")

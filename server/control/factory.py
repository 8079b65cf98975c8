"""Build a controller from a validated task."""

from __future__ import annotations

from pds.protocol.task import BaselineImpedanceSpec, PassiveDSControllerSpec, TaskSpec
from pds.server.control.baseline_impedance import BaselineImpedanceController
from pds.server.control.ds_factory import build_ds
from pds.server.control.dynamical_system import FloatArray
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.task_space import TaskSpaceController


def build_controller(
    task: TaskSpec, torque_limits: FloatArray, period_s: float
) -> TaskSpaceController:
    """The controller the task names, following the task's DS."""
    ds = build_ds(task.ds)
    common = (task.orientation, task.posture, task.limits, torque_limits, period_s)
    if isinstance(task.controller, PassiveDSControllerSpec):
        return PassiveDSController(ds, task.controller, *common)
    if isinstance(task.controller, BaselineImpedanceSpec):
        return BaselineImpedanceController(ds, task.controller, *common)
    raise TypeError(f"controller.type: unknown controller {type(task.controller).__name__}")

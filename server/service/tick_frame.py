"""The state frame of one tick as the controller node publishes it (`protocol.state_wire`'s
layout): the joint state and torque, the end effector, the virtual wrench, the task DS's f(x)
and attractor, the energy audit's terms and its failure flags, and the sessions' port totals.
"""

from __future__ import annotations

import numpy as np

from pds.protocol.state_wire import StateEncoder
from pds.server.control.control_loop import ControlLoop, TickRecord
from pds.server.control.robot_model import FloatArray, quaternion_wxyz
from pds.server.service.wrench_sessions import SessionTable

_MODE_CODES = {"running": 0, "holding": 1, "fault": 2}
_NO_WRENCH = np.zeros(6)
_UNSENSED = (float("nan"),) * 6
_UINT32_MAX = 2**32 - 1


def encode_tick(
    encoder: StateEncoder,
    sequence: int,
    record: TickRecord,
    loop: ControlLoop,
    sessions: SessionTable,
    task_revision: int,
    sensed_wrench: FloatArray | None = None,
) -> bytes:
    """The frame of tick `sequence`, which `loop` computed as `record`, with `sessions`'
    rejects and port totals, the node's `task_revision`, and the contact wrench the robot
    sensed at the tick (None: it cannot tell)."""
    sample = record.sample
    kin = record.kin
    wrench = record.virtual_wrench
    ds = loop.controller.ds
    attractor = ds.attractor
    audit = loop.audit
    port_in, port_out, interventions = sessions.port_totals()
    audit_failures = (
        int(audit.max_drawup_J > audit.tolerance_J)
        | int(audit.deficit_J > 0.0) << 1
        | int(audit.tank_min_J < 0.0) << 2
        | int(audit.port_active) << 3
    )
    return encoder.encode(
        sequence,
        record.time_s,
        _MODE_CODES[loop.mode],
        sessions.rejected_total,
        task_revision,
        audit_failures,
        (
            record.q,
            record.dq,
            record.torque,
            kin.position,
            quaternion_wxyz(kin.rotation),
            kin.twist,
            _NO_WRENCH if wrench is None else wrench,
            record.ds_velocity,
            attractor,
            (ds.distance_to_goal(kin.position),),
            (
                sample.tank_J,
                sample.kinetic_J,
                sample.potential_J,
                sample.storage_J,
                sample.supplied_J,
                sample.dissipated_J,
                sample.residual_J,
                audit.tolerance_J,
                sample.drawup_J,
                port_in,
                port_out,
            ),
            _UNSENSED if sensed_wrench is None else sensed_wrench,
            _contact_forces(loop),
        ),
        min(interventions, _UINT32_MAX),
    )


def _contact_forces(loop: ControlLoop) -> tuple[float, float]:
    """A contact task's measured normal force and what its force term asks [N]; NaN without
    one."""
    contact = loop.controller.contact
    if contact is None:
        return (float("nan"), float("nan"))
    return (contact.measured_normal_N, contact.desired_normal_N)

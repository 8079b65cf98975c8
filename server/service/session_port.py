"""The open sessions as the control loop's virtual force port (`SessionForcePort`): each tick,
the last tick's work booked, the expired sessions closed, the teleoperation sessions stepped,
and the sum of the sessions' wrenches, within their budgets and the robot's bounds, returned
for the loop to add to the command as Jᵀ F."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pds.server.control.robot_model import RobotKinematics
from pds.server.service.wrench_session import FloatArray, PortMotion, WrenchSession
from pds.server.service.wrench_sessions import SessionTable


def solve3(matrix: FloatArray, vector: FloatArray) -> FloatArray:
    """x with `matrix` x = `vector`, for a 3×3 symmetric positive definite matrix, by Cramer's
    rule on floats (a tenth of `np.linalg.solve`'s cost at this size)."""
    (a, b, c), (d, e, f), (g, h, i) = matrix.tolist()
    x, y, z = vector.tolist()
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    determinant = a * co_a + b * co_b + c * co_c
    return np.array(
        (
            (x * co_a + y * (c * h - b * i) + z * (b * f - c * e)) / determinant,
            (x * co_b + y * (a * i - c * g) + z * (c * d - a * f)) / determinant,
            (x * co_c + y * (b * g - a * h) + z * (a * e - b * d)) / determinant,
        )
    )


class SessionForcePort:
    """The open sessions as the control loop's virtual force port (`VirtualForcePort`): each
    tick, the last tick's work is booked to each session's budget, sessions past their TTL
    close, and the sum of the sessions' wrenches (each scaled to its budget) is returned, for
    the loop to add to the command as Jᵀ F.

    Args:
        sessions: The robot's sessions.
        period_s: Control period [s].
        event: Publishes an event (kind, detail): a session exhausted or expired.
    """

    def __init__(
        self, sessions: SessionTable, period_s: float, event: Callable[[str, str], None]
    ) -> None:
        self._sessions = sessions
        self._period_s = period_s
        self._event = event
        self._applied: list[tuple[WrenchSession, FloatArray]] = []
        self._previous: tuple[FloatArray, FloatArray, FloatArray] | None = None
        self.applied_scale = 1.0
        """The share of the last tick's wrench the loop let through (its torque headroom)."""

    def take_outgoing(self) -> list[tuple[str, bytes]]:
        """After the tick (`applied_scale` set): (key, packet) of every teleoperation
        session's packet back, its wave formed from the wrench it applied."""
        return self._sessions.take_outgoing(self.applied_scale)

    def __call__(
        self, kin: RobotKinematics, q: FloatArray, dq: FloatArray, now_s: float
    ) -> FloatArray | None:
        sessions = self._sessions
        previous = self._previous
        self._previous = (q, dq, kin.jacobian)
        if previous is not None and self._applied:
            previous_q, _previous_dq, previous_jacobian = previous
            scale = self.applied_scale
            applied = self._applied if scale == 1.0 else [(s, scale * w) for s, w in self._applied]
            for name in sessions.account(applied, previous_jacobian @ (q - previous_q), now_s):
                self._event("session_exhausted", f"session {name}: energy budget spent")
        for name in sessions.expire(now_s):
            self._event("session_expired", f"session {name}: its TTL ended")
        if not len(sessions):
            self._applied = []
            return None
        motion = None if previous is None else self._motion(kin, dq, previous[1])
        if sessions.teleoperated:
            if motion is None:
                jacobian = kin.jacobian[:3]
                mobility = jacobian @ kin.mass_matrix_inverse @ jacobian.T
            else:
                mobility = motion.response[:3, :3] / (0.5 * self._period_s**2)
            momentum = solve3(mobility, kin.linear_velocity)
            sessions.step_teleop(now_s, kin.position, kin.linear_velocity, momentum)
        self._applied = sessions.wrenches(now_s, motion)
        wrench = np.zeros(6)
        for _session, session_wrench in self._applied:
            wrench += session_wrench
        return wrench

    def _motion(self, kin: RobotKinematics, dq: FloatArray, previous_dq: FloatArray) -> PortMotion:
        """The end effector's predicted motion over the coming tick, for the session budgets."""
        period = self._period_s
        jacobian = kin.jacobian
        response = (0.5 * period**2) * (jacobian @ kin.mass_matrix_inverse @ jacobian.T)
        # The measured acceleration includes the last tick's wrench; its part is taken out so
        # that the prediction adds this tick's wrench instead.
        free = jacobian @ (dq * period + 0.5 * period * (dq - previous_dq))
        free -= response @ (self.applied_scale * self._sessions.applied_total())
        return PortMotion(free, response)

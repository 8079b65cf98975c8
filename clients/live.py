"""Live client verbs over Zenoh: `pds state` and `pds perturb`."""

from __future__ import annotations

import json
import time

import numpy as np

from pds.clients.robot_link import RobotLink
from pds.protocol import keys
from pds.protocol.commands import SessionLimits
from pds.protocol.force_profile import ForceProfile
from pds.protocol.state_wire import StateFrame, decode_state

SEND_PERIOD_S = 0.005
"""Wrench messages are sent at 200 Hz: well inside the controller's 100 ms watchdog."""


def frame_as_dict(frame: StateFrame) -> dict[str, object]:
    """A state frame as JSON-ready values (units as in protocol/state_wire.py)."""
    return {
        "sequence": frame.sequence,
        "time_s": frame.time_s,
        "mode": frame.mode,
        "rejected_wrenches": frame.rejected_wrenches,
        "q": frame.q.tolist(),
        "dq": frame.dq.tolist(),
        "tau": frame.tau.tolist(),
        "ee_position": frame.ee_position.tolist(),
        "ee_quaternion_wxyz": frame.ee_quaternion_wxyz.tolist(),
        "ee_twist": frame.ee_twist.tolist(),
        "external_wrench": frame.external_wrench.tolist(),
        "energy": frame.energy,
    }


def print_states(link: RobotLink, count: int | None) -> None:
    """One JSON line per frame of the 50 Hz stream, `count` of them or until interrupted."""
    for frame in link.states(count=count):
        print(json.dumps(frame_as_dict(frame)), flush=True)


def run_profile(link: RobotLink, profile: ForceProfile, limits: SessionLimits) -> dict[str, float]:
    """Play a scripted force profile live: the forces the simulator would apply, sent over a
    perturbation session at 200 Hz, in wall time from now. Positions for profiles that need
    them (a hand spring) come from the robot's 50 Hz state stream."""
    latest: list[StateFrame] = []
    subscriber = link.session.declare_subscriber(
        keys.state_decimated(link.robot),
        lambda sample: latest.append(decode_state(sample.payload.to_bytes())),
    )
    peak = 0.0
    try:
        with link.open_perturbation(limits) as session:
            start = time.monotonic()
            while (elapsed := time.monotonic() - start) <= profile.end_time_s:
                frame = latest[-1] if latest else None
                position = frame.ee_position if frame is not None else np.zeros(3)
                velocity = frame.ee_twist[:3] if frame is not None else np.zeros(3)
                del latest[:-1]
                wrench = profile.wrench(elapsed, position, velocity)
                peak = max(peak, float(np.linalg.norm(wrench[:3])))
                session.send(tuple(float(v) for v in wrench))
                time.sleep(SEND_PERIOD_S)
    finally:
        subscriber.undeclare()
    return {"duration_s": profile.end_time_s, "peak_force_N": peak}

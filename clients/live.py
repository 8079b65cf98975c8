"""Live client verbs over Zenoh: `pds state` and `pds perturb`."""

from __future__ import annotations

import json
import time

import numpy as np

from pds.clients.fleet import Fleet
from pds.clients.robot_link import RobotLink
from pds.protocol.commands import SessionLimits
from pds.protocol.force_profile import ForceProfile

SEND_PERIOD_S = 0.005
"""Wrench messages are sent at 200 Hz: well inside the controller's 100 ms watchdog."""


def print_states(link: RobotLink, count: int | None) -> None:
    """One JSON line per frame of the 50 Hz stream (`StateFrame.as_dict`), `count` of them or
    until interrupted."""
    for frame in link.states(count=count):
        print(json.dumps(frame.as_dict()), flush=True)


def run_profile(link: RobotLink, profile: ForceProfile, limits: SessionLimits) -> dict[str, float]:
    """Play a scripted force profile live: the forces the simulator would apply, sent over a
    perturbation session at 200 Hz, in wall time from now. Positions for profiles that need
    them (a hand spring) come from the robot's newest frame of its 50 Hz stream."""
    peak = 0.0
    with Fleet(link.session) as fleet, link.open_perturbation(limits) as session:
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) <= profile.end_time_s:
            received = fleet.latest(link.robot)
            position = received.frame.ee_position if received is not None else np.zeros(3)
            velocity = received.frame.ee_twist[:3] if received is not None else np.zeros(3)
            wrench = profile.wrench(elapsed, position, velocity)
            peak = max(peak, float(np.linalg.norm(wrench[:3])))
            session.send(tuple(float(v) for v in wrench))
            time.sleep(SEND_PERIOD_S)
    return {"duration_s": profile.end_time_s, "peak_force_N": peak}

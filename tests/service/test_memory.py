"""The controller's tick allocates nothing it keeps (finding 9: 5 MB a minute, in native code).

A regression test of the cause found with memray: pinocchio's `Quaternion` built from a
row-major 3×3 array leaks a 72-byte copy per call. 200 000 calls (200 s of ticks) grew the
resident memory by about 16 MB before the fix.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pds.server.control.robot_model import quaternion_wxyz


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_the_state_frames_quaternion_leaks_nothing() -> None:
    rotation = np.ascontiguousarray(np.eye(3))  # as RobotModel.compute returns it
    assert quaternion_wxyz(rotation) == (1.0, 0.0, 0.0, 0.0)
    for _ in range(10_000):  # warm up allocator pools
        quaternion_wxyz(rotation)
    before = _rss_mb()
    for _ in range(200_000):
        quaternion_wxyz(rotation)
    assert _rss_mb() - before < 4.0

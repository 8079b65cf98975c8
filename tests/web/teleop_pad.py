"""Driving the dashboard's Teleoperate panel from a browser test."""

from __future__ import annotations

from typing import Any

PAD_RANGE_M = 0.1
"""The pad spans ±this in y across its width (web/dashboard/teleop.js)."""


def start_and_drag(page: Any, across_m: float = 0.06, steps: int = 20) -> None:
    """Start teleoperating, wait for the robot's first update, then drag the handle from the
    pad's centre to `across_m` in y, in `steps` moves 30 ms apart."""
    page.click("#teleop-start")
    page.wait_for_function("window.pdsTeleop.started", timeout=10_000)
    page.wait_for_function("window.pdsTeleop.last && window.pdsTeleop.last.slave_m", timeout=15_000)
    pad = page.locator("#teleop-pad").bounding_box()
    center_x, center_y = pad["x"] + pad["width"] / 2, pad["y"] + pad["height"] / 2
    share = across_m / (2 * PAD_RANGE_M)
    page.mouse.move(center_x, center_y)
    page.mouse.down()
    for step in range(1, steps + 1):
        page.mouse.move(center_x + step * share * pad["width"] / steps, center_y)
        page.wait_for_timeout(30)
    page.mouse.up()

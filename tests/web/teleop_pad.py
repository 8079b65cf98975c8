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


def drag(
    page: Any, start_m: tuple[float, float], end_m: tuple[float, float], steps: int = 25
) -> None:
    """Drag the handle from `start_m` to `end_m` ((y, z) [m] on the pad, its centre 0), in
    `steps` moves 30 ms apart: grab it where it is, so that it does not jump."""
    pad = page.locator("#teleop-pad").bounding_box()

    def point(y_m: float, z_m: float) -> tuple[float, float]:
        return (
            pad["x"] + (y_m / PAD_RANGE_M + 1) / 2 * pad["width"],
            pad["y"] + (1 - z_m / PAD_RANGE_M) / 2 * pad["height"],
        )

    page.mouse.move(*point(*start_m))
    page.mouse.down()
    for step in range(1, steps + 1):
        share = step / steps
        page.mouse.move(
            *point(
                start_m[0] + share * (end_m[0] - start_m[0]),
                start_m[1] + share * (end_m[1] - start_m[1]),
            )
        )
        page.wait_for_timeout(30)
    page.mouse.up()

"""The plate-insertion experiment's figure, in the layout of the paper's Fig. 4: per location, A
and B side by side; on top the flange's YZ paths against the nominal DS curves from the same
starts, with the rack drawn where the flange is when the plate meets it; below, the plate–rack
contact force over time, raw and as a moving average."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pds.server.experiments import plate_insertion as setup

if TYPE_CHECKING:
    from pds.server.experiments.plate_insertion_report import Key, Trace

MOVING_AVERAGE_S = 0.1
"""Window of the force's moving average [s]."""
Z_RANGE_M = (0.26, 0.47)
"""The paths' panels show the flange's height from below the attractors to above the arc."""
FORCE_TOP_N = 320.0
"""The force panels share this scale, above the largest impact measured (291 N)."""


def fig4(
    traces: dict[Key, list[Trace]],
    locations: tuple[setup.Location, ...],
    path: Path,
    title: str,
) -> None:
    """The figure of one condition's runs (`traces` keyed by (label, setting, location,
    controller)) into `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    by_cell = {(key[2], key[3]): runs for key, runs in traces.items()}
    columns = [(location, controller) for location in locations for controller in ("A", "B")]
    figure, axes = plt.subplots(2, len(columns), figsize=(3.4 * len(columns), 6.4), squeeze=False)
    window = round(MOVING_AVERAGE_S / 1e-3)
    kernel = np.ones(window) / window
    for column, (location, controller) in enumerate(columns):
        runs = by_cell.get((location.name, controller), [])
        top, bottom = axes[0][column], axes[1][column]
        for run in runs:
            (line,) = top.plot(run.path_yz[:, 0], run.path_yz[:, 1], lw=1.1)
            top.plot(run.nominal_yz[:, 0], run.nominal_yz[:, 1], ":", color=line.get_color())
            force = run.contact_force_N
            time_s = np.arange(force.size) * 1e-3
            bottom.plot(time_s, force, color="0.8", lw=0.5)
            bottom.plot(time_s, np.convolve(force, kernel, mode="same"), color="k", lw=0.9)
        _draw_rack(top, location, Rectangle)
        goal = setup.attractor(location)
        top.plot(*goal[1:], "k+", ms=9)
        top.set_title(f"{location.name}, {controller}", fontsize=9)
        walls = setup.wall_positions(location)
        start_y = setup.START_CENTER_M[1] - setup.START_HALF_RANGE_M[1]
        top.set_xlim(start_y - 0.02, walls[-1] + 0.04)
        top.set_ylim(Z_RANGE_M)
        top.set_aspect("equal", adjustable="box")
        bottom.set_ylim(0.0, FORCE_TOP_N)
        top.set_xlabel("y [m]", fontsize=8)
        bottom.set_xlabel("time [s]", fontsize=8)
        if column == 0:
            top.set_ylabel("z of the flange [m]", fontsize=8)
            bottom.set_ylabel("‖contact force‖ [N]", fontsize=8)
        for axis in (top, bottom):
            axis.tick_params(labelsize=7)
    figure.suptitle(
        f"Plate insertion, {title}. Top: flange paths in the YZ plane, actual (solid) and "
        "nominal DS curve (dotted), rack in grey where the flange is when the plate meets it, "
        "attractor (+).\nBottom: plate–rack contact force, raw (grey) and "
        f"{MOVING_AVERAGE_S * 1e3:g} ms moving average (black).",
        fontsize=9,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def _draw_rack(axis: Any, location: setup.Location, rectangle: Any) -> None:
    lift = setup.PLATE_BOTTOM_BELOW_FLANGE_M
    for y in setup.wall_positions(location):
        axis.add_patch(
            rectangle(
                (y - setup.WALL_THICKNESS_M / 2, setup.BASE_TOP_Z_M + lift),
                setup.WALL_THICKNESS_M,
                setup.WALL_HEIGHT_M,
                color="0.6",
            )
        )
    axis.axhline(setup.BASE_TOP_Z_M + lift, color="0.6", lw=1)

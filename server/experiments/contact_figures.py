"""The contact experiment's figures: the normal force over time, the path on the surface, and
what the table's removal and lowering did (the tool's height, the tank, the force)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pds.server.experiments import contact_setup as setup

if TYPE_CHECKING:
    from pds.server.experiments.contact_report import Trace

_STYLE: dict[str, dict[str, Any]] = {
    "A": {"color": "tab:blue"},
    "A+I": {"color": "tab:green"},
    "B": {"color": "tab:red"},
    "A, tank nearly spent": {"color": "tab:purple"},
    "A without tank": {"color": "tab:gray", "linestyle": "--"},
}


def _key(controller: str, force: float, event: str) -> str:
    return f"{controller} | {force:g} N | {event}"


def draw(traces: dict[str, Trace], forces: tuple[float, ...], out: Path, filter_ms: float) -> None:
    """fig-force.png, fig-path.png and fig-events.png into `out`; the forces drawn through a
    `filter_ms` moving average."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(forces), figsize=(4.6 * len(forces), 3.6), squeeze=False)
    for axis, force in zip(axes[0], forces, strict=True):
        for controller in ("A", "A+I", "B"):
            trace = traces.get(_key(controller, force, "none"))
            if trace is not None:
                axis.plot(
                    trace.time_s,
                    trace.normal_force_N,
                    lw=0.9,
                    label=controller,
                    **_STYLE[controller],
                )
        axis.axhline(force, color="black", lw=0.8, ls=":", label="F_d")
        axis.set_title(f"F_d = {force:g} N, table in place")
        axis.set_xlabel("time [s]")
        axis.set_ylim(0, 2.5 * force)
    axes[0][0].set_ylabel(f"normal force [N], {filter_ms:g} ms average")
    axes[0][0].legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "fig-force.png", dpi=110)
    plt.close(figure)

    middle = forces[len(forces) // 2]
    figure, axis = plt.subplots(figsize=(4.8, 4.6))
    angle = np.linspace(0, 2 * np.pi, 200)
    cx, cy, _ = setup.CIRCLE_CENTER_M
    radius = setup.CIRCLE_RADIUS_M
    axis.plot(
        cx + radius * np.cos(angle), cy + radius * np.sin(angle), "k:", lw=1, label="DS cycle"
    )
    for controller in ("A", "B"):
        trace = traces.get(_key(controller, middle, "none"))
        if trace is not None:
            axis.plot(
                trace.path_xy[:, 0],
                trace.path_xy[:, 1],
                lw=1,
                label=controller,
                **_STYLE[controller],
            )
    axis.set_aspect("equal")
    axis.set_xlabel("x [m]")
    axis.set_ylabel("y [m]")
    axis.set_title(f"the tool's path, F_d = {middle:g} N")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "fig-path.png", dpi=110)
    plt.close(figure)

    strongest = max(forces)
    figure, axes = plt.subplots(1, 3, figsize=(14.0, 3.8))
    height, tank, lowered = axes
    for controller in _STYLE:
        trace = traces.get(_key(controller, strongest, "removed"))
        if trace is None:
            continue
        height.plot(trace.time_s, trace.height_mm, lw=1, label=controller, **_STYLE[controller])
        if np.isfinite(trace.tank_J).all() and trace.tank_J.any():
            tank.plot(trace.time_s, trace.tank_J, lw=1, label=controller, **_STYLE[controller])
    for axis in (height, tank):
        axis.axvline(setup.EVENT_S, color="black", lw=0.8, ls=":")
        axis.set_xlabel("time [s]")
    height.set_ylim(-150, 70)
    height.set_ylabel("tool height above the surface [mm]")
    height.set_title(f"table removed at {setup.EVENT_S:g} s, F_d = {strongest:g} N")
    height.legend(fontsize=7, loc="lower left")
    tank.set_ylabel("tank level [J]")
    tank.set_title("the tank (A's runs)")
    tank.legend(fontsize=7)
    for controller in ("A", "A+I", "B"):
        trace = traces.get(_key(controller, strongest, "lowered"))
        if trace is not None:
            lowered.plot(
                trace.time_s, trace.normal_force_N, lw=0.9, label=controller, **_STYLE[controller]
            )
    lowered.axhline(strongest, color="black", lw=0.8, ls=":")
    lowered.axvline(setup.EVENT_S, color="black", lw=0.8, ls=":")
    lowered.set_ylim(0, 2.5 * strongest)
    lowered.set_xlabel("time [s]")
    lowered.set_ylabel("normal force [N]")
    lowered.set_title(f"table lowered by {setup.LOWERED_BY_M * 1e3:g} mm")
    lowered.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(out / "fig-events.png", dpi=110)
    plt.close(figure)

"""The walking study's figures: the passive limit cycle, the bifurcation diagram over the slope,
the basin slices without and with energy shaping, and the convergence across steps by gain."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pds.server.walking import gait_analysis as analysis
from pds.server.walking import hybrid
from pds.server.walking.compass_gait import CompassGait


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def limit_cycle(model: CompassGait, gait: analysis.Gait, path: Path) -> None:
    """Both legs' angle against rate over one step of the passive gait, the strike's jump
    dashed; the multipliers in the unit circle beside it."""
    plt = _pyplot()
    result = hybrid.take_step(
        model, analysis.full_state(gait.z, gait.slope_rad), gait.slope_rad, keep_trajectory=True
    )
    assert result.trajectory is not None
    states = result.trajectory[:, 0]
    figure, (cycle, circle) = plt.subplots(1, 2, figsize=(10, 4.2), width_ratios=(1.6, 1))
    cycle.plot(states[:, 0], states[:, 2], label="stance leg")
    cycle.plot(states[:, 1], states[:, 3], label="swing leg")
    before, after = result.before[0], result.after[0]
    for leg in (0, 1):
        other = 1 - leg
        cycle.plot([before[leg], after[other]], [before[2 + leg], after[2 + other]], "k--", lw=0.8)
    cycle.set_xlabel("angle from vertical [rad]")
    cycle.set_ylabel("angular rate [rad/s]")
    cycle.legend(fontsize=8)
    cycle.set_title(
        f"passive gait at {math.degrees(gait.slope_rad):g}°: period {gait.period_s:.3f} s, "
        f"step {gait.step_length_m:.3f} m",
        fontsize=9,
    )
    angle = np.linspace(0, 2 * np.pi, 200)
    circle.plot(np.cos(angle), np.sin(angle), color="0.6", lw=0.8)
    circle.plot(gait.multipliers.real, gait.multipliers.imag, "o")
    circle.set_aspect("equal")
    circle.set_title("Floquet multipliers", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def bifurcation(
    diagram: analysis.Bifurcation, continuation: list[dict[str, Any]], path: Path
) -> None:
    """θ_1 after each of the last strikes, slope by slope, with the period-one branch and
    where it turns unstable."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(9, 4.5))
    degrees = np.degrees(diagram.slopes_rad)
    for column in range(diagram.settled.shape[1]):
        axis.plot(degrees, diagram.settled[:, column], ".k", ms=1.5)
    branch = [(row["slope_deg"], row["z"][0], row["stable"]) for row in continuation]
    stable = [(s, t) for s, t, ok in branch if ok]
    unstable = [(s, t) for s, t, ok in branch if not ok]
    if stable:
        axis.plot(
            *zip(*stable, strict=True), "-", color="tab:blue", lw=1, label="period one, stable"
        )
    if unstable:
        axis.plot(
            *zip(*unstable, strict=True), "--", color="tab:red", lw=1, label="period one, unstable"
        )
    axis.set_xlabel("slope [°]")
    axis.set_ylabel("θ_1 just after the strike [rad]")
    axis.set_title(
        "Where the passive walker settles, by slope (last strikes of a long walk)", fontsize=9
    )
    if branch:
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def basins(
    passive: analysis.BasinSlice, shaped: analysis.BasinSlice, gain: float, path: Path
) -> None:
    plt = _pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for axis, basin, title in (
        (axes[0], passive, "passive (and, mapped, controlled symmetry)"),
        (axes[1], shaped, f"symmetry + energy shaping, k = {gain:g}"),
    ):
        axis.imshow(
            basin.converged.T,
            origin="lower",
            extent=(basin.first[0], basin.first[-1], basin.second[0], basin.second[-1]),
            aspect="auto",
            cmap="Greens",
            vmin=0,
            vmax=1.4,
        )
        axis.set_title(f"{title}: area {basin.area:.3g} (rad/s)²", fontsize=9)
        axis.set_xlabel("θ̇_1 at the start [rad/s]")
    axes[0].set_ylabel("θ̇_2 at the start [rad/s]")
    figure.suptitle(
        "Basin of attraction on the slice θ_1 = θ_1*: starts that walk into the gait (green)",
        fontsize=9,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def convergence(rows: list[dict[str, Any]], path: Path) -> None:
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(7, 4))
    for row in rows:
        distance = np.array([np.nan if d is None else d for d in row["distance"]], dtype=float)
        axis.semilogy(np.arange(distance.size), distance, "o-", ms=3, label=f"k = {row['gain']:g}")
    axis.axhline(analysis.CONVERGED_WITHIN, color="0.6", lw=0.8)
    axis.set_xlabel("step")
    axis.set_ylabel("|z_k − z*| just after the strike")
    axis.set_title("Convergence to the gait on level ground, by the shaping gain", fontsize=9)
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)

"""The run figure: path against the DS integral curve, forces, energy terms and the tank."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from pds.server.runtime.lockstep import RunResult


def draw_run_figure(result: RunResult, path: Path, title: str) -> None:
    """Save a 2×2 PNG figure of a run to `path`."""
    data = result.log.data
    t = data["time"]
    x = data["ee_position"]
    nominal = result.nominal_curve
    summary = result.summary

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5), constrained_layout=True)
    fig.suptitle(
        f"{title} — {summary['controller']}: "
        f"{'passive' if summary['passive'] else 'NOT PASSIVE'}, residual's largest rise "
        f"{summary['max_residual_drawup_J']:.2e} J (tolerance "
        f"{summary['passivity_tolerance_J']:.2e} J), final error "
        f"{1000 * float(summary['final_position_error_m']):.1f} mm"
    )

    ax = axes[0, 0]
    ax.plot(nominal[:, 1], nominal[:, 2], "k:", label="DS integral curve from start")
    ax.plot(x[:, 1], x[:, 2], "C0-", label="end effector")
    reference = data["reference_position"]
    if np.isfinite(reference).any():
        ax.plot(reference[:, 1], reference[:, 2], "C3--", lw=1, label="baseline reference")
    attractor = summary["attractor_m"]
    ax.plot(attractor[1], attractor[2], "k*", ms=12, label="attractor")
    ax.plot(x[0, 1], x[0, 2], "C0o", label="start")
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]")
    ax.set_title("Path, world y–z plane")
    ax.axis("equal")
    ax.legend(fontsize=8)

    ax = axes[0, 1]
    external = data["external_force"]
    ax.plot(t, np.linalg.norm(external, axis=1), "k", label="‖external force‖")
    for i, axis in enumerate("xyz"):
        ax.plot(t, external[:, i], lw=0.8, label=f"external {axis}")
    ax.plot(
        t, np.linalg.norm(data["command_force"], axis=1), "C3", lw=0.8, label="‖commanded force‖"
    )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force [N]")
    ax.set_title("Forces")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    w0 = data["storage"][0]
    ax.plot(t, data["kinetic"], label="kinetic ½q̇ᵀMq̇")
    ax.plot(t, data["potential"], label="controller potential")
    ax.plot(t, data["storage"], "k", label="storage W")
    ax.plot(t, w0 + data["supplied"], "k--", label="W(0) + supplied")
    ax.plot(t, data["dissipated"], label="dissipated")
    ax.plot(t, data["residual"], "C3", label="residual W − W(0) − supplied")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [J]")
    ax.set_title("Energy audit")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    ax.plot(t, data["tank"], "C2", label="tank s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tank [J]")
    ax.set_title("Energy tank")
    if np.isfinite(data["beta_r"]).any():
        gates = ax.twinx()
        gates.plot(t, data["alpha"], "C0", lw=0.6, label="α")
        gates.plot(t, data["beta_r"], "C1", lw=0.6, label="β_R")
        gates.set_ylim(-0.05, 1.05)
        gates.set_ylabel("gate [-]")
        gates.legend(fontsize=8, loc="lower right")
    ax.legend(fontsize=8, loc="upper right")

    fig.savefig(path, dpi=110)
    plt.close(fig)

"""The contact experiment's README: what ran, the tables at each force, what the table's removal
and lowering did, the audits, and the discussion, all from `results.json`'s figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

CONTROLLERS = ("A", "A+I", "B")


def _n(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}g}"


def _runs(results: dict[str, Any]) -> dict[tuple[str, float, str], dict[str, Any]]:
    return {(run["controller"], run["force_N"], run["event"]): run for run in results["runs"]}


def _moving_table(results: dict[str, Any]) -> list[str]:
    runs = _runs(results)
    lines = [
        "| F_d | controller | contact at | impact peak | normal force mean | RMS error "
        "(20 ms avg) | RMS error (raw) | path error mean / max | speed | audit |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for force in results["forces_N"]:
        for controller in CONTROLLERS:
            run = runs[(controller, force, "none")]
            moving = run.get("moving")
            if moving is None:
                lines.append(f"| {force:g} N | {controller} | no contact | | | | | | | |")
                continue
            verdict = (
                "passive" if run["passive"] else f"flagged ({_n(run['max_residual_rise_J'])} J)"
            )
            lines.append(
                f"| {force:g} N | {controller} | {run['contact_s']:.2f} s | "
                f"{_n(run['impact_peak_N'])} N | {_n(moving['normal_force_mean_N'])} N | "
                f"{_n(moving['normal_force_rms_error_N'], 2)} N | "
                f"{_n(moving['normal_force_rms_error_raw_N'], 2)} N | "
                f"{_n(moving['path_error_mean_mm'], 2)} / "
                f"{_n(moving['path_error_max_mm'], 2)} mm | "
                f"{_n(moving['speed_mean_m_per_s'], 2)} m/s | {verdict} |"
            )
    return lines


def _event_table(results: dict[str, Any], event: str) -> list[str]:
    runs = _runs(results)
    lines = [
        "| F_d | controller | deepest beyond the surface | at the end | fastest | force's work "
        "after | tank at the event → lowest | force share at the end | normal force, last "
        "second | audit |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = [(force, controller) for force in results["forces_N"] for controller in CONTROLLERS]
    if event == "removed":
        strongest = max(results["forces_N"])
        rows += [(strongest, "A, tank nearly spent"), (strongest, "A without tank")]
    for force, controller in rows:
        run = runs.get((controller, force, event))
        if run is None or "after_event" not in run:
            continue
        after = run["after_event"]
        tank = (
            "–"
            if after["tank_at_event_J"] is None
            else f"{after['tank_at_event_J']:.2f} → {after['tank_min_after_J']:.2f} J"
        )
        share = "–" if after["force_share_end"] is None else f"{after['force_share_end']:.2f}"
        verdict = "passive" if run["passive"] else f"flagged ({_n(run['max_residual_rise_J'])} J)"
        lines.append(
            f"| {force:g} N | {controller} | {_n(after['depth_max_mm'])} mm | "
            f"{_n(after['depth_end_mm'])} mm | {_n(after['speed_max_m_per_s'], 2)} m/s | "
            f"{_n(after['force_work_J'])} J | {tank} | {share} | "
            f"{_n(after['normal_force_last_second_N'])} N | {verdict} |"
        )
    return lines


def write_readme(results: dict[str, Any], path: Path) -> None:
    """README.md from the results."""
    protocol = results["protocol"]
    found = results["findings"]
    a, b = protocol["A"], protocol["B"]
    motion = protocol["motion"]
    text = [
        "# Force generation in contact: polishing a table with a passive DS",
        "",
        "Regenerate everything here (results.json, the figures, this file) with:",
        "",
        f"    {results['command']}",
        "",
        f"Written {results['date']}; each run {results['seconds_per_run']:g} s of simulated time.",
        "",
        "## The setup",
        "",
        f"- A sphere tool of {protocol['tool']['sphere_radius_m'] * 1e3:g} mm radius on the "
        f"iiwa14's flange polishes a table (top at z = {protocol['table']['top_z_m']:g} m, "
        f"friction {protocol['table']['friction']:g}) in circles: a limit-cycle DS of radius "
        f"{motion['radius_m'] * 1e3:g} mm at {motion['speed_m_per_s']:g} m/s, carried onto the "
        f"surface (docs/contact.md), from a start {motion['start_above_m'] * 1e3:g} mm above "
        "it.",
        f"- **A**, the passive DS: λ = {a['lambdas_Ns_per_m']} N·s/m, approach rate k_n = "
        f"{a['approach_rate_per_s']:g}/s (normal stiffness λ_1 k_n = "
        f"{a['normal_stiffness_N_per_m']:g} N/m), the force term ramped in over "
        f"{a['activation_distance_m'] * 1e3:g} mm and routed through the tank "
        f"(s̄ = {a['tank_capacity_J']:g} J, s(0) = {a['tank_initial_J']:g} J).",
        f"- **A+I**: A with the integral correction on the measured force (k_i = "
        f"{protocol['A+I']['integral_gain_per_s']:g}/s, |F_i| ≤ "
        f"{protocol['A+I']['integral_limit_ratio']:g} F_d), through the tank too.",
        f"- **B**, the classical baseline: the same DS integrated open loop and tracked by "
        f"impedance, K = {b['stiffness_N_per_m']:g} N/m, D = {b['damping_Ns_per_m']:g} N·s/m, "
        "the force fed forward and, in contact, the normal direction force-controlled (the "
        "spring's normal part fades as the force comes in): hybrid force/motion control.",
        f"- At {protocol['event_s']:g} s the table stays, is removed, or is lowered by "
        f"{protocol['lowered_by_m'] * 1e3:g} mm. Two more runs at the strongest force with the "
        f"table removed: A with its tank nearly spent (s(0) = {a['spent_tank_initial_J']:g} J), "
        "and the negative control, A's law with its tank bypassed.",
        "- The normal force is the simulator's contact force between the tool and the table "
        "along the surface's normal, as the controller reads it (`JointState.external_wrench`). "
        f'"While moving" is from {protocol["settle_s"]:g} s after contact to the event (or '
        "the end).",
        "",
        "## Pressing while moving (the table in place)",
        "",
        *_moving_table(results),
        "",
        "![the normal force over time](fig-force.png)",
        "",
        "![the path on the surface](fig-path.png)",
        "",
        "## The table removed",
        "",
        *_event_table(results, "removed"),
        "",
        "## The table lowered by 2 cm",
        "",
        *_event_table(results, "lowered"),
        "",
        "![the table removed and lowered](fig-events.png)",
        "",
        "## The audits",
        "",
        f"- A, A+I and A with its tank nearly spent: passive on every interval in "
        f"{found['promised_runs_passive']} runs.",
        f"- The negative control, A's law with the tank bypassed and the table removed: "
        f"{'flagged' if found['negative_control_flagged'] else 'NOT flagged'}, its residual "
        f"rose {', '.join(f'{v:.3g} J' for v in found['negative_control_residual_rise_J'])}.",
        f"- B: flagged in {found['baseline_runs_flagged']} runs (its moving reference and its "
        "fed-forward force generate energy; nothing bounds it).",
        "",
        "## Discussion",
        "",
        *_discussion(results),
        "",
    ]
    path.write_text("\n".join(text))


def _discussion(results: dict[str, Any]) -> list[str]:
    """What the figures say, each point from the runs' numbers."""
    runs = _runs(results)
    strongest = max(results["forces_N"])
    lines: list[str] = []
    a_removed = runs[("A", strongest, "removed")]["after_event"]
    b_removed = runs[("B", strongest, "removed")]["after_event"]
    spent = runs.get(("A, tank nearly spent", strongest, "removed"))
    lines.append(
        f"- **When the table goes, A stays near it.** At {strongest:g} N, A went "
        f"{a_removed['depth_max_mm']:.0f} mm beyond the old surface, where its DS's spring "
        f"(λ_1 k_n) balances the force, and its force did {a_removed['force_work_J']:.2f} J, "
        f"paid from a tank that held {a_removed['tank_at_event_J']:.2f} J. B fell "
        f"{b_removed['depth_max_mm']:.0f} mm at up to {b_removed['speed_max_m_per_s']:.2f} m/s: "
        f"its fed-forward force did {b_removed['force_work_J']:.2f} J, and only the arm's "
        "reach stopped it."
    )
    if spent is not None:
        after = spent["after_event"]
        lines.append(
            f"- **A tank that cannot pay fades the force.** With {after['tank_at_event_J']:.2f} J "
            f"left when the table went, A's gate closed to {after['force_share_end']:.2f} of the "
            f"force and the tool stopped at {after['depth_max_mm']:.0f} mm; the tank kept "
            f"{after['tank_min_after_J']:.2f} J. The gate does not close further because "
            "nothing moves once the spring balances what is left of the force: a static force "
            "does no work, so passivity does not ask it to vanish."
        )
    a_lowered = runs[("A", strongest, "lowered")]["after_event"]
    i_lowered = runs[("A+I", strongest, "lowered")]["after_event"]
    b_lowered = runs[("B", strongest, "lowered")]["after_event"]
    lines.append(
        f"- **A surface that is not where the task says.** Lowered by 2 cm, A pressed "
        f"{a_lowered['normal_force_last_second_N']:.1f} N instead of {strongest:g} N: its DS still "
        "holds the tool at the surface it was given, and that spring takes its share of the "
        f"force. The integral correction restores it (A+I: "
        f"{i_lowered['normal_force_last_second_N']:.1f} N), as does B's force-controlled normal "
        f"({b_lowered['normal_force_last_second_N']:.1f} N), whose price is the fall above."
    )
    a_steady = runs[("A", strongest, "none")]
    b_steady = runs[("B", strongest, "none")]
    if "moving" in a_steady and "moving" in b_steady:
        lines.append(
            f"- **Impacts and speed.** A touched down more softly ({a_steady['impact_peak_N']:.0f} "
            f"N against B's {b_steady['impact_peak_N']:.0f} N at {strongest:g} N): its approach "
            "slows as the tool nears the surface, B's reference does not wait for the tool. "
            f"Along the surface A moves at {a_steady['moving']['speed_mean_m_per_s']:.3f} m/s, "
            "below the DS's 0.1 m/s: friction takes λ_1 (f − ẋ) of its tangential force, and a "
            f"passive DS yields to it; B holds {b_steady['moving']['speed_mean_m_per_s']:.3f} "
            "m/s with a stiff spring to a reference that moves regardless."
        )
    lines.append(
        "- **The tank is the task's energy budget.** Polishing against friction takes the "
        "friction's work from the tank (its level falls steadily in fig-events.png), because "
        "only the DS's non-conservative rotation moves the tool along the circle. A tank sized "
        "for the task's length is also what the force may release when contact is lost; "
        "docs/contact.md says how to size it."
    )
    return lines

"""The walking study's README, from its results; a `## Discussion` already in the file is
kept."""

from __future__ import annotations

from pathlib import Path
from typing import Any

DISCUSSION_HEADING = "## Discussion"
NO_DISCUSSION = (
    f"{DISCUSSION_HEADING}\n\nNot written for this run: the full study's, with its reading of "
    "the figures, is in the repository's docs/walking/README.md. (A README that already has a "
    "discussion keeps it when the study is run again.)\n"
)


def write_readme(results: dict[str, Any], path: Path) -> None:
    kept = ""
    if path.exists():
        previous = path.read_text()
        if DISCUSSION_HEADING in previous:
            kept = previous[previous.index(DISCUSSION_HEADING) :]
    profile, gait, checks = results["profile"], results["passive_gait"], results["checks"]
    bif, basin = results["bifurcation"], results["basin"]
    symmetry, shaping = results["symmetry"], results["energy_shaping"]
    lines = [
        "# Passive walking: the compass gait, controlled symmetry and energy shaping",
        "",
        'The second half of the seed talk ("Passive Walking and Passivity Based Control") on the '
        "compass-gait biped, in `server/walking/` (the model's docstring gives the equations). "
        "Regenerate:",
        "",
        "```sh",
        f".venv/bin/{results['command']}",
        "```",
        "",
        f"Written {results['date']}{' (quick: small grids)' if results['quick'] else ''}. "
        f"The walker: `{profile['name']}`, m_H = {profile['hip_mass_kg']:g} kg, m = "
        f"{profile['leg_mass_kg']:g} kg, a = {profile['a_m']:g} m, b = {profile['b_m']:g} m, "
        f"g = {profile['gravity_m_per_s2']:g} m/s², slope {profile['slope_deg']:g}° "
        f"({profile['source']}). The swing phase is integrated by RK4 at "
        f"{results['integrator']['rk4_step_s'] * 1e3:g} ms; each strike is located on the guard "
        f"to {results['integrator']['guard_tolerance_rad']:g} rad by bisection within its step.",
        "",
        "## The passive gait",
        "",
        f"Newton's method on the step-to-step map finds the fixed point in "
        f"{gait['newton_steps']} steps (|P(z) − z| = {gait['residual']:.2g}):",
        "",
        "| θ_1⁺ [rad] | θ̇_1⁺ [rad/s] | θ̇_2⁺ [rad/s] | period [s] | step [m] | speed [m/s] | "
        "multipliers | stable |",
        "|---|---|---|---|---|---|---|---|",
        f"| {gait['z'][0]:.5f} | {gait['z'][1]:.5f} | {gait['z'][2]:.5f} | "
        f"{gait['period_s']:.4f} | {gait['step_length_m']:.4f} | {gait['speed_m_per_s']:.4f} | "
        f"{_multipliers(gait['multipliers'])} | {'yes' if gait['stable'] else 'no'} |",
        "",
        "θ_1⁺ is the stance leg just after the strike (θ_2⁺ = −2γ − θ_1⁺). The checks, on this "
        "cycle:",
        "",
        f"- the swing keeps its energy to {checks['swing_energy_drift_J']:.2g} J;",
        f"- the strike lands on the guard to {checks['guard_at_strike_rad']:.2g} rad, and keeps "
        "the angular momentum about the striking foot to "
        f"{checks['momentum_about_striking_foot_relative_change']:.2g} (relative);",
        f"- the strike's loss of kinetic energy, {checks['strike_kinetic_loss_J']:.6g} J, is the "
        f"potential the step gains, {checks['potential_gained_J']:.6g} J: the talk's account of "
        "a passive gait.",
        "",
        "Figure: [`limit_cycle.png`](limit_cycle.png).",
        "",
        "## Over the slope: stability and period doubling",
        "",
        "The period-one gait, followed over the slope by Newton from each neighbour:",
        "",
        "| slope [°] | period [s] | step [m] | largest multiplier | stable |",
        "|---|---|---|---|---|",
        *(
            f"| {row['slope_deg']:g} | {row['period_s']:.4f} | {row['step_length_m']:.4f} | "
            f"{row['largest_multiplier_modulus']:.4f} | {'yes' if row['stable'] else 'no'} |"
            for row in results["continuation"]
        ),
        "",
        f"The bifurcation diagram ([`bifurcation.png`](bifurcation.png)) walks each of "
        f"{len(bif['slopes_deg'])} slopes from its own period-one gait (the branch above, "
        "interpolated) and keeps the last strikes: first period two at "
        f"{_deg(bif['first_period_two_deg'])}, period four at "
        f"{_deg(bif['first_period_four_deg'])}, more than eight values (chaos or a long period) "
        f"at {_deg(bif['first_beyond_period_eight_deg'])}; the walker first falls at "
        f"{_deg(bif['first_fall_deg'])}.",
        "",
        "## The basin of attraction",
        "",
        f"On the slice θ_1 = θ_1*, θ̇_1 in [{basin['first_range'][0]:.3f}, "
        f"{basin['first_range'][1]:.3f}] and θ̇_2 in [{basin['second_range'][0]:.3f}, "
        f"{basin['second_range'][1]:.3f}] rad/s, a {basin['grid'][0]} × {basin['grid'][1]} "
        f"grid walked {basin['steps']} steps each: {basin['converged_cells']} of "
        f"{basin['cells']} starts reach the gait, an area of {basin['area_rad2_per_s2']:.4g} "
        "(rad/s)². Figure: [`basin.png`](basin.png).",
        "",
        "## Controlled symmetry",
        "",
        "u_A = ∂/∂q (V(q) − V(Φ(q))), with Φ the slope change from "
        f"{symmetry['passive_slope_deg']:g}°:",
        "",
        "| ground | θ_1⁺ [rad] | period [s] | largest multiplier | largest difference from the "
        "passive gait, slope-relative | period difference [s] |",
        "|---|---|---|---|---|---|",
        *(
            f"| {name} ({row['slope_deg']:g}°) | {row['z'][0]:.5f} | {row['period_s']:.4f} | "
            f"{row['largest_multiplier_modulus']:.4f} | "
            f"{row['largest_difference_from_passive_relative']:.2g} | "
            f"{row['period_difference_s']:.2g} |"
            for name, row in (("level", symmetry["level"]), ("steeper", symmetry["steeper"]))
        ),
        "",
        "The basin slice on level ground, with the law: "
        f"{symmetry['level_basin']['converged_cells']} starts reach the gait, and "
        f"{symmetry['level_basin']['cells_differing_from_passive']} cells differ from the "
        "passive slice: the basin maps onto the passive one.",
        "",
        f"A slope that varies step by step, {symmetry['varying']['slope_deg']}° over "
        f"{symmetry['varying']['steps']} steps: with the law the walker takes "
        f"{symmetry['varying']['steps_walked']} steps, within "
        f"{_figure(symmetry['varying']['largest_relative_deviation'])} rad of the passive gait "
        "relative to the ground ahead; without it, "
        f"{symmetry['varying']['passive_steps_walked']} of {symmetry['varying']['steps']}.",
        "",
        "## Total energy shaping",
        "",
        "ū = −k q̇ (E∘Φ − E_ref) on top of u_A, E_ref the passive gait's energy. Within a step, "
        f"S = ½ (E∘Φ − E_ref)² fell from {shaping['within_step']['storage_start_J2']:.4g} to "
        f"{shaping['within_step']['storage_end_J2']:.4g} J² "
        f"(k = {shaping['within_step']['gain']:g}), as Ṡ = −2k‖q̇‖²S predicts to "
        f"{shaping['within_step']['largest_relative_error_against_prediction']:.2g} (relative).",
        "",
        "Across steps, from the gait perturbed by Δz = "
        f"{shaping['perturbation_z']} on level ground ([`convergence.png`](convergence.png)):",
        "",
        "| k [1/(J·s)] | still walking at the end | steps to within 1e-3 |",
        "|---|---|---|",
        *(
            f"| {row['gain']:g} | {'yes' if row['walking'] else 'no'} | "
            f"{'—' if row['steps_to_converge'] is None else row['steps_to_converge']} |"
            for row in shaping["convergence"]
        ),
        "",
        f"The basin slice with shaping (k = {shaping['within_step']['gain']:g}): "
        f"{shaping['basin']['converged_cells']} of {shaping['basin']['cells']} starts reach the "
        f"gait, an area of {shaping['basin']['area_rad2_per_s2']:.4g} (rad/s)², against "
        f"{basin['area_rad2_per_s2']:.4g} without.",
        "",
        f"Robustness: {shaping['robustness']['walkers']} walkers on ground whose slope varies "
        f"±{shaping['robustness']['spread_deg']:g}° per step about level (seeded), the law "
        f"knowing only that it is level, {shaping['robustness']['steps']} steps: "
        + ", ".join(
            f"{name}: {count} still walking"
            for name, count in shaping["robustness"]["still_walking"].items()
        )
        + ".",
        "",
        *_torso(results.get("torso_walker")),
    ]
    path.write_text("\n".join(lines) + "\n" + (kept or NO_DISCUSSION))


def _multipliers(values: list[list[float]]) -> str:
    return ", ".join(
        f"{re:.4f}" if abs(im) < 1e-9 else f"{re:.4f} {'+' if im > 0 else '−'} {abs(im):.4f}i"
        for re, im in values
    )


def _deg(value: float | None) -> str:
    return "none in the range" if value is None else f"{value:g}°"


def _figure(value: float | None) -> str:
    return "—" if value is None else f"{value:.3g}"


def _torso(torso: dict[str, Any] | None) -> list[str]:
    if torso is None:
        return []
    return [
        "## The biped with a torso, on level ground",
        "",
        f"A torso of {torso['torso_mass_kg']:g} kg at {torso['torso_length_m']:g} m above the "
        f"hip, held at {torso['lean_deg']:g}° by a PD at the hip (K_p = "
        f"{torso['kp_Nm_per_rad']:g} N·m/rad, K_d = {torso['kd_Nms_per_rad']:.3g} N·m·s/rad, "
        "its reaction on the stance leg), on level ground by the symmetry law from "
        f"{torso['symmetry_from_deg']:g}° (`server/walking/torso_walker.py` says why both). "
        f"The limit cycle: z = {torso['z']} (θ_1, θ_3, θ̇_1, θ̇_2, θ̇_3 just after the strike, "
        f"|P(z) − z| = {torso['residual']:.2g}), period {torso['period_s']:.4f} s, multiplier "
        f"moduli {', '.join(f'{m:.3g}' for m in torso['multiplier_moduli'])}: "
        f"{'stable' if torso['stable'] else 'unstable'}. Without the symmetry law the same "
        f"start takes {torso['steps_without_the_symmetry_law']} step(s) before it falls.",
        "",
    ]

"""`pds walk study`: the talk's passive-walking half on the compass gait, as numbers, figures and
a README (`docs/walking/`): the passive gait and its checks, its stability over the slope and
the bifurcation diagram, the basin of attraction on a slice, the controlled-symmetry law on
level ground, a steeper slope and a slope that varies step by step, total energy shaping, and the
biped with a torso on level ground.

Every figure is seeded or deterministic; `quick` shrinks the grids for the smoke test.
"""

from __future__ import annotations

import datetime
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pds.protocol.walkers import load_walker_profile
from pds.server.walking import gait_analysis as analysis
from pds.server.walking import hybrid, laws
from pds.server.walking.compass_gait import CompassGait, FloatArray

COMMAND = "pds walk study --out docs/walking"
GUESS = np.array([0.2, -1.0, -0.4])
"""Newton's first guess at the profile's slope: legs 0.4 rad apart, the stance leg falling."""
SLICE_HALF_WIDTHS = (0.5, 1.5)
"""The basin slice: θ̇_1 ± 0.5 and θ̇_2 ± 1.5 rad/s around the fixed point, θ_1 as at it."""
STEEPER_DEG = 6.0
VARYING_MEAN_DEG, VARYING_AMPLITUDE_DEG, VARYING_PERIOD_STEPS = 3.0, 3.0, 40
"""The varying slope, rolling ground: step k's slope is 3° + 3° sin(2πk / 40), from level to 6°
and back, at most 0.47° from one step to the next."""
SHAPING_GAINS = (0.0, 0.02, 0.05, 0.1, 0.2)
"""k of ū = −k q̇ (E∘Φ − E_ref) [1/(J·s)]."""
SHAPED_GAIN = 0.05
"""The gain of the basin and robustness runs with shaping."""
ROBUSTNESS_SPREAD_DEG = 0.5
"""The robustness run: the ground's slope varies ± this per step about level ground, which
the law does not know (it shapes for level ground)."""


def _gait_record(gait: analysis.Gait) -> dict[str, Any]:
    return {
        "slope_deg": round(math.degrees(gait.slope_rad), 4),
        "z": [round(float(v), 8) for v in gait.z],
        "residual": gait.residual,
        "newton_steps": gait.newton_steps,
        "period_s": round(gait.period_s, 6),
        "step_length_m": round(gait.step_length_m, 6),
        "speed_m_per_s": round(gait.speed_m_per_s, 6),
        "multipliers": [
            [round(float(m.real), 6), round(float(m.imag), 6)] for m in gait.multipliers
        ],
        "largest_multiplier_modulus": round(float(np.max(np.abs(gait.multipliers))), 6),
        "stable": gait.stable,
        "energy_J": round(gait.energy_J, 6),
    }


def _slice_axes(gait: analysis.Gait, points: int) -> tuple[FloatArray, FloatArray]:
    first = gait.z[1] + np.linspace(-SLICE_HALF_WIDTHS[0], SLICE_HALF_WIDTHS[0], points)
    second = gait.z[2] + np.linspace(-SLICE_HALF_WIDTHS[1], SLICE_HALF_WIDTHS[1], points)
    return first, second


def _checks(model: CompassGait, gait: analysis.Gait) -> dict[str, float]:
    """The passive cycle's physics: energy kept in the swing, the strike's two angular momenta
    kept, and its kinetic-energy loss against the potential the step gains."""
    start = analysis.full_state(gait.z, gait.slope_rad)
    result = hybrid.take_step(model, start, gait.slope_rad, keep_trajectory=True)
    assert result.trajectory is not None
    energy = model.energy(result.trajectory[:, 0])
    before = result.before
    after = model.impact(before)
    foot = model.points(before)["swing_foot"]
    momentum_pre = float(model.angular_momentum(before, foot)[0])
    momentum_post = float(model.angular_momentum(after, np.zeros((1, 2)))[0])
    lost = float(
        (model.kinetic(before[:, :2], before[:, 2:]) - model.kinetic(after[:, :2], after[:, 2:]))[0]
    )
    gained = (
        model.total_mass_kg * model.gravity_m_per_s2 * gait.step_length_m * math.sin(gait.slope_rad)
    )
    return {
        "swing_energy_drift_J": float(np.ptp(energy)),
        "guard_at_strike_rad": float(abs(model.guard(before, gait.slope_rad)[0])),
        "momentum_about_striking_foot_relative_change": abs(momentum_post - momentum_pre)
        / abs(momentum_pre),
        "strike_kinetic_loss_J": lost,
        "potential_gained_J": gained,
    }


def _continuation(
    model: CompassGait, start: analysis.Gait, slopes_deg: FloatArray
) -> list[dict[str, Any]]:
    """The period-one gait followed over the slope, each Newton from the last fixed point."""
    rows: list[dict[str, Any]] = []
    for direction in (-1, 1):
        z = start.z
        start_deg = math.degrees(start.slope_rad)
        ordered = sorted(
            (s for s in slopes_deg if direction * (s - start_deg) >= 0), key=lambda s: direction * s
        )
        for slope_deg in ordered:
            try:
                gait = analysis.find_gait(model, math.radians(slope_deg), z)
            except (analysis.GaitError, np.linalg.LinAlgError):
                break
            rows.append(_gait_record(gait))
            z = gait.z
    unique = {row["slope_deg"]: row for row in rows}
    return [unique[key] for key in sorted(unique)]


def run_study(
    out: Path,
    profile: str = "goswami1998",
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    command: str = COMMAND,
) -> dict[str, Any]:
    """The study (see the module) into `out`; returns its results; `command` is what the
    README says regenerates them (the command line that ran)."""
    from pds.server.walking import figures

    say = progress or (lambda _line: None)
    walker = load_walker_profile(profile)
    model = CompassGait.from_profile(walker)
    slope = walker.slope_rad
    out.mkdir(parents=True, exist_ok=True)
    points = 9 if quick else 31
    basin_steps = 15 if quick else 40

    say("the passive gait")
    passive = analysis.find_gait(model, slope, GUESS)
    results: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": command,
        "quick": quick,
        "profile": walker.model_dump(),
        "integrator": {
            "rk4_step_s": hybrid.STEP_S,
            "guard_tolerance_rad": hybrid.GUARD_TOLERANCE,
            "newton_tolerance": analysis.NEWTON_TOLERANCE,
        },
        "passive_gait": _gait_record(passive),
        "checks": _checks(model, passive),
    }

    say("the gait over the slope")
    slopes_deg = np.arange(0.25, 6.01, 1.0 if quick else 0.25)
    results["continuation"] = _continuation(model, passive, slopes_deg)
    unstable = [row for row in results["continuation"] if not row["stable"]]
    results["first_unstable_slope_deg"] = unstable[0]["slope_deg"] if unstable else None

    say("the bifurcation diagram")
    bif_slopes = np.radians(np.linspace(0.5, 6.0, 23 if quick else 111))
    branch = results["continuation"]
    branch_deg = np.array([row["slope_deg"] for row in branch])
    branch_z = np.array([row["z"] for row in branch])
    starts = np.stack(
        [np.interp(np.degrees(bif_slopes), branch_deg, branch_z[:, i]) for i in range(3)], axis=1
    )
    diagram = analysis.bifurcation(
        model,
        bif_slopes,
        starts,
        transient=40 if quick else 200,
        kept=8 if quick else 32,
        progress=say,
    )
    results["bifurcation"] = _bifurcation_record(diagram)

    say("the basin slice")
    first, second = _slice_axes(passive, points)
    basin = analysis.basin_slice(model, passive, (1, 2), first, second, basin_steps)
    results["basin"] = _basin_record(basin)

    say("controlled symmetry")
    symmetry = laws.symmetry(model, slope)
    results["symmetry"] = _symmetry(
        model, passive, symmetry, basin, first, second, basin_steps, quick
    )

    say("energy shaping")
    shaping_record, shaped_basin = _shaping(model, passive, first, second, basin_steps, quick)
    results["energy_shaping"] = shaping_record

    say("the torso walker")
    results["torso_walker"] = _torso(model, slope)

    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    figures.limit_cycle(model, passive, out / "limit_cycle.png")
    figures.bifurcation(diagram, results["continuation"], out / "bifurcation.png")
    figures.basins(basin, shaped_basin, SHAPED_GAIN, out / "basin.png")
    figures.convergence(shaping_record["convergence"], out / "convergence.png")
    from pds.server.walking import study_readme

    study_readme.write_readme(results, out / "README.md")
    return results


def _torso(model: CompassGait, passive_slope_rad: float) -> dict[str, Any]:
    """The torso walker on level ground: its gait and multipliers, and the same start without
    the symmetry law."""
    from pds.server.walking import torso_walker as torso

    walker = torso.level_walker(model, passive_slope_rad)
    start = np.array([0.271, passive_slope_rad, -1.092, -0.377, 0.0])
    gait = torso.find_torso_gait(walker, start)
    unaided = torso.TorsoWalker(
        model,
        walker.torso_mass_kg,
        walker.torso_length_m,
        walker.lean_rad,
        walker.kp_Nm_per_rad,
        walker.kd_Nms_per_rad,
    )
    steps = 0
    z: FloatArray | None = start
    while z is not None and steps < 20:
        z, _ = torso.step_map(unaided, z)
        steps += z is not None
    return {
        "torso_mass_kg": walker.torso_mass_kg,
        "torso_length_m": walker.torso_length_m,
        "lean_deg": round(math.degrees(walker.lean_rad), 4),
        "kp_Nm_per_rad": walker.kp_Nm_per_rad,
        "kd_Nms_per_rad": round(walker.kd_Nms_per_rad, 4),
        "symmetry_from_deg": round(math.degrees(passive_slope_rad), 4),
        "z": [round(float(v), 8) for v in gait.z],
        "residual": gait.residual,
        "period_s": round(gait.period_s, 6),
        "multiplier_moduli": sorted(
            (round(float(abs(m)), 6) for m in gait.multipliers), reverse=True
        ),
        "stable": gait.stable,
        "steps_without_the_symmetry_law": steps,
    }


def _bifurcation_record(diagram: analysis.Bifurcation) -> dict[str, Any]:
    degrees = np.degrees(diagram.slopes_rad)

    def first_with(condition: np.ndarray[Any, Any]) -> float | None:
        hits = np.flatnonzero(condition)
        return round(float(degrees[hits[0]]), 4) if hits.size else None

    return {
        "slopes_deg": [round(float(v), 4) for v in degrees],
        "periods": [int(v) for v in diagram.periods],
        "settled_theta1": [[round(float(v), 6) for v in row] for row in diagram.settled],
        "first_period_two_deg": first_with(diagram.periods == 2),
        "first_period_four_deg": first_with(diagram.periods == 4),
        "first_beyond_period_eight_deg": first_with(diagram.periods > 8),
        "first_fall_deg": first_with(diagram.periods == 0),
    }


def _basin_record(basin: analysis.BasinSlice) -> dict[str, Any]:
    return {
        "axes": ["theta1_dot", "theta2_dot"],
        "first_range": [round(float(basin.first[0]), 6), round(float(basin.first[-1]), 6)],
        "second_range": [round(float(basin.second[0]), 6), round(float(basin.second[-1]), 6)],
        "grid": [len(basin.first), len(basin.second)],
        "steps": basin.steps,
        "converged_cells": int(basin.converged.sum()),
        "cells": int(basin.converged.size),
        "area_rad2_per_s2": round(basin.area, 6),
        "converged": basin.converged.astype(int).tolist(),
    }


def _symmetry(
    model: CompassGait,
    passive: analysis.Gait,
    symmetry: hybrid.Control,
    passive_basin: analysis.BasinSlice,
    first: FloatArray,
    second: FloatArray,
    steps: int,
    quick: bool,
) -> dict[str, Any]:
    record: dict[str, Any] = {"passive_slope_deg": math.degrees(passive.slope_rad)}
    gaits = {}
    for name, degrees in (("level", 0.0), ("steeper", STEEPER_DEG)):
        gamma = math.radians(degrees)
        shift = np.array([passive.slope_rad - gamma, 0.0, 0.0])
        gait = analysis.find_gait(model, gamma, passive.z + shift, symmetry)
        gaits[name] = gait
        record[name] = _gait_record(gait) | {
            "largest_difference_from_passive_relative": float(
                np.max(np.abs(gait.z - shift - passive.z))
            ),
            "period_difference_s": gait.period_s - passive.period_s,
        }
    mapped = analysis.basin_slice(
        model, gaits["level"], (1, 2), first, second, steps, control=symmetry
    )
    record["level_basin"] = {
        "converged_cells": int(mapped.converged.sum()),
        "cells_differing_from_passive": int(np.sum(mapped.converged != passive_basin.converged)),
    }
    # The varying slope, with the law and without it.
    count = 10 if quick else 80
    slopes = varying_slopes(count)
    record["varying"] = {
        "slope_deg": f"{VARYING_MEAN_DEG:g} + {VARYING_AMPLITUDE_DEG:g} sin(2 pi k / "
        f"{VARYING_PERIOD_STEPS})",
        "steps": count,
        **_varying_walk(model, passive, slopes, symmetry),
        "passive_steps_walked": _varying_walk(model, passive, slopes, None)["steps_walked"],
    }
    return record


def varying_slopes(count: int) -> FloatArray:
    """The rolling ground's slopes, step by step [rad]."""
    k = np.arange(count)
    degrees = VARYING_MEAN_DEG + VARYING_AMPLITUDE_DEG * np.sin(
        2 * np.pi * k / VARYING_PERIOD_STEPS
    )
    result: FloatArray = np.radians(degrees)
    return result


def _varying_walk(
    model: CompassGait,
    passive: analysis.Gait,
    slopes: FloatArray,
    control: hybrid.Control | None,
) -> dict[str, Any]:
    """Walk one step per slope of `slopes` (the ground's slope changes at each stance foot),
    from the passive gait's start in slope-relative angles: how many steps it took, and how far
    each post-strike state was from the passive gait's, in angles relative to the ground ahead
    (the slope's change is the step's perturbation: the law maps a constant slope's gait)."""
    reference = analysis.full_state(passive.z, passive.slope_rad)
    reference[:2] += passive.slope_rad
    state = analysis.full_state(
        passive.z + np.array([passive.slope_rad - slopes[0], 0.0, 0.0]), slopes[0]
    )
    deviations = []
    for k, gamma in enumerate(slopes):
        result = hybrid.take_step(model, state, gamma, control)
        if not result.ok.all():
            return {"steps_walked": k, "largest_relative_deviation": None, "final": None}
        state = result.after
        ahead = slopes[k + 1] if k + 1 < len(slopes) else gamma
        relative = state[0].copy()
        relative[:2] += ahead
        deviations.append(float(np.max(np.abs(relative - reference))))
    return {
        "steps_walked": len(slopes),
        "largest_relative_deviation": max(deviations),
        "final": deviations[-1],
    }


def _shaping(
    model: CompassGait,
    passive: analysis.Gait,
    first: FloatArray,
    second: FloatArray,
    steps: int,
    quick: bool,
) -> tuple[dict[str, Any], analysis.BasinSlice]:
    level = 0.0
    shift = np.array([passive.slope_rad - level, 0.0, 0.0])
    target = passive.z + shift
    perturbation = np.array([0.0, 0.05, 0.15])
    convergence = []
    walked = 6 if quick else 30
    for gain in (SHAPING_GAINS[0], SHAPED_GAIN) if quick else SHAPING_GAINS:
        law = laws.energy_shaping(model, passive.slope_rad, passive.energy_J, gain)
        states, _, alive = hybrid.walk(
            model, analysis.full_state(target + perturbation, level), level, walked, law
        )
        distance = np.linalg.norm(analysis.reduced(states[:, 0]) - target, axis=1)
        within = np.flatnonzero(distance < analysis.CONVERGED_WITHIN)
        convergence.append(
            {
                "gain": gain,
                "walking": bool(alive[0]),
                "steps_to_converge": int(within[0]) if within.size else None,
                "distance": [None if not np.isfinite(d) else round(float(d), 8) for d in distance],
            }
        )
    law = laws.energy_shaping(model, passive.slope_rad, passive.energy_J, SHAPED_GAIN)
    level_gait = analysis.find_gait(model, level, target, law)
    shaped = analysis.basin_slice(model, level_gait, (1, 2), first, second, steps, control=law)
    # Within a step: S against the prediction −2k‖q̇‖²S.
    result = hybrid.take_step(
        model, analysis.full_state(target + perturbation, level), level, law, keep_trajectory=True
    )
    assert result.trajectory is not None
    trajectory = result.trajectory[:, 0]
    energy = laws.shaped_energy(model, trajectory, np.zeros(len(trajectory)), passive.slope_rad)
    storage = 0.5 * (energy - passive.energy_J) ** 2
    speed2 = (trajectory[:, 2:] ** 2).sum(axis=1)
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (speed2[1:] + speed2[:-1]) * hybrid.STEP_S)))
    predicted = storage[0] * np.exp(-2.0 * SHAPED_GAIN * integral)
    record = {
        "gains": [row["gain"] for row in convergence],
        "perturbation_z": perturbation.tolist(),
        "convergence": convergence,
        "within_step": {
            "gain": SHAPED_GAIN,
            "storage_start_J2": float(storage[0]),
            "storage_end_J2": float(storage[-1]),
            "largest_relative_error_against_prediction": float(
                np.max(np.abs(storage - predicted)) / storage[0]
            ),
        },
        "level_gait_with_shaping": _gait_record(level_gait),
        "basin": _basin_record(shaped),
        "robustness": _robustness(model, passive, quick),
    }
    return record, shaped


def _robustness(model: CompassGait, passive: analysis.Gait, quick: bool) -> dict[str, Any]:
    """Walkers on ground whose slope varies ± `ROBUSTNESS_SPREAD_DEG` per step about level,
    with the symmetry law for level ground only, with and without shaping: how many walk."""
    walkers, steps = (4, 6) if quick else (50, 40)
    rng = np.random.default_rng(1)
    slopes = np.radians(
        rng.uniform(-ROBUSTNESS_SPREAD_DEG, ROBUSTNESS_SPREAD_DEG, (steps, walkers))
    )
    start = np.tile(
        analysis.full_state(passive.z + np.array([passive.slope_rad, 0.0, 0.0]), 0.0), (walkers, 1)
    )
    outcome = {}
    for name, gain in (("symmetry only", 0.0), ("with shaping", SHAPED_GAIN)):
        law = laws.energy_shaping(model, passive.slope_rad, passive.energy_J, gain)

        def unaware(state: FloatArray, _slope: FloatArray, law: hybrid.Control = law) -> FloatArray:
            return law(state, np.zeros(state.shape[0]))

        _, _, alive = hybrid.walk(
            model, start, 0.0, steps, unaware, slope_of_step=lambda k: slopes[k]
        )
        outcome[name] = int(alive.sum())
    return {
        "spread_deg": ROBUSTNESS_SPREAD_DEG,
        "walkers": walkers,
        "steps": steps,
        "seed": 1,
        "still_walking": outcome,
        "gain": SHAPED_GAIN,
    }

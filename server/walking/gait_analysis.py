"""The walker's step-to-step (Poincaré) map and what it tells: the passive gait's fixed point by
Newton's method, its period, step length and speed, its Floquet multipliers (the map's Jacobian's
eigenvalues), the basin of attraction on a 2-D slice, and the bifurcation diagram over the slope.

The map's section is the set of states just after a strike, where θ_1 + θ_2 = −2γ: it is
reduced to z = (θ_1, θ̇_1, θ̇_2), θ_2 = −2γ − θ_1 (`full_state`, `reduced`), so that its
Jacobian is 3 × 3 with no multiplier fixed by the section's constraint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pds.server.walking import hybrid
from pds.server.walking.compass_gait import BoolArray, CompassGait, FloatArray

NEWTON_TOLERANCE = 1e-10
"""Newton stops when |P(z) − z| is below this."""
NEWTON_STEPS = 30
DIFFERENCE_STEP = 1e-6
"""The central differences' step of the Jacobian."""
CONVERGED_WITHIN = 1e-3
"""A walker of the basin slice has converged when its last post-strike state is within this of
the fixed point (the Euclidean norm of z)."""


def full_state(z: FloatArray, slope_rad: float | FloatArray) -> FloatArray:
    """(θ_1, θ_2, θ̇_1, θ̇_2) on the section from z = (θ_1, θ̇_1, θ̇_2), (…, 3) → (…, 4)."""
    theta2 = -2.0 * np.asarray(slope_rad) - z[..., 0]
    return np.stack((z[..., 0], theta2, z[..., 1], z[..., 2]), axis=-1)


def reduced(state: FloatArray) -> FloatArray:
    """z = (θ_1, θ̇_1, θ̇_2) of a state on the section."""
    return state[..., (0, 2, 3)]


def step_map(
    model: CompassGait,
    z: FloatArray,
    slope_rad: float | FloatArray,
    control: hybrid.Control | None = None,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """P(z) for each row of z (N, 3): the next post-strike z (NaN where the walker failed),
    the step's duration, and whether it struck."""
    result = hybrid.take_step(model, full_state(np.atleast_2d(z), slope_rad), slope_rad, control)
    return reduced(result.after), result.duration_s, result.ok


def jacobian(
    model: CompassGait,
    z: FloatArray,
    slope_rad: float,
    control: hybrid.Control | None = None,
) -> FloatArray:
    """DP(z) by central differences, the seven maps in one batch."""
    offsets = DIFFERENCE_STEP * np.vstack((np.zeros(3), np.eye(3), -np.eye(3)))
    images, _, ok = step_map(model, z + offsets, slope_rad, control)
    if not ok.all():
        raise GaitError("a walker near the point failed to take its step")
    plus, minus = images[1:4], images[4:7]
    result: FloatArray = ((plus - minus) / (2.0 * DIFFERENCE_STEP)).T
    return result


class GaitError(RuntimeError):
    """No gait where one was looked for."""


@dataclass(frozen=True)
class Gait:
    """A period-one gait: the fixed point of the map and what describes it.

    Attributes:
        slope_rad: γ.
        z: The fixed point, (θ_1, θ̇_1, θ̇_2) just after a strike [rad, rad/s].
        residual: |P(z) − z| at the end of Newton's method.
        newton_steps: How many it took.
        period_s: The step's duration.
        step_length_m: The distance between the feet at a strike, 2 l sin(α), α half the angle
            between the legs.
        speed_m_per_s: Step length over period, along the slope.
        multipliers: The Floquet multipliers, the eigenvalues of DP(z).
        energy_J: K + V relative to the stance foot just after the strike: the gait's energy,
            constant along the whole cycle (kept in the swing, and the strike's loss equals
            the potential gained by the drop of the stance foot).
    """

    slope_rad: float
    z: FloatArray
    residual: float
    newton_steps: int
    period_s: float
    step_length_m: float
    speed_m_per_s: float
    multipliers: np.ndarray[Any, Any]
    energy_J: float

    @property
    def stable(self) -> bool:
        return bool(np.max(np.abs(self.multipliers)) < 1.0)


def find_gait(
    model: CompassGait,
    slope_rad: float,
    guess: FloatArray,
    control: hybrid.Control | None = None,
) -> Gait:
    """The fixed point of P near `guess`, by Newton's method on P(z) − z.

    Raises:
        GaitError: Newton did not converge, or a walker on the way failed.
    """
    z = np.asarray(guess, dtype=float).copy()
    for steps in range(1, NEWTON_STEPS + 1):
        image, _, ok = step_map(model, z, slope_rad, control)
        if not ok.all():
            raise GaitError(f"the walker fell from {z.tolist()} (slope {slope_rad:.4g} rad)")
        error = image[0] - z
        residual = float(np.linalg.norm(error))
        if residual < NEWTON_TOLERANCE:
            return _describe(model, slope_rad, z, residual, steps - 1, control)
        derivative = jacobian(model, z, slope_rad, control) - np.eye(3)
        z = z - np.linalg.solve(derivative, error)
    raise GaitError(f"Newton's method did not converge in {NEWTON_STEPS} steps")


def _describe(
    model: CompassGait,
    slope_rad: float,
    z: FloatArray,
    residual: float,
    steps: int,
    control: hybrid.Control | None,
) -> Gait:
    start = full_state(z, slope_rad)
    result = hybrid.take_step(model, start, slope_rad, control)
    before = result.before[0]
    half_angle = 0.5 * (before[1] - before[0])
    length = 2.0 * model.leg_length * np.sin(half_angle)
    period = float(result.duration_s[0])
    multipliers = np.linalg.eigvals(jacobian(model, z, slope_rad, control))
    return Gait(
        slope_rad,
        z.copy(),
        residual,
        steps,
        period,
        float(length),
        float(length / period),
        multipliers,
        float(model.energy(start)),
    )


@dataclass(frozen=True)
class BasinSlice:
    """Which starts on a 2-D slice of the section walk into the gait.

    Attributes:
        axes: The two varied coordinates of z (indices into (θ_1, θ̇_1, θ̇_2)).
        first, second: The grid's values along each (rows, columns).
        converged: (rows, columns): the walker came within `CONVERGED_WITHIN` of the fixed
            point after `steps` steps.
        steps: How many steps each walker took (at most).
    """

    axes: tuple[int, int]
    first: FloatArray
    second: FloatArray
    converged: FloatArray
    steps: int

    @property
    def cell_area(self) -> float:
        return float(np.diff(self.first[:2])[0] * np.diff(self.second[:2])[0])

    @property
    def area(self) -> float:
        """The slice's area that converges, in the units of the two axes."""
        return float(self.converged.sum()) * self.cell_area


def basin_slice(
    model: CompassGait,
    gait: Gait,
    axes: tuple[int, int],
    first: FloatArray,
    second: FloatArray,
    steps: int = 40,
    control: hybrid.Control | None = None,
    target: FloatArray | None = None,
) -> BasinSlice:
    """Walk a grid of starts, z* with coordinates `axes` set to the values of `first` ×
    `second`, for `steps` steps each; which end within `CONVERGED_WITHIN` of `target` (default:
    the gait's fixed point)."""
    rows, columns = np.meshgrid(first, second, indexing="ij")
    starts = np.tile(gait.z, (rows.size, 1))
    starts[:, axes[0]] = rows.ravel()
    starts[:, axes[1]] = columns.ravel()
    states, _, alive = hybrid.walk(
        model, full_state(starts, gait.slope_rad), gait.slope_rad, steps, control
    )
    goal = gait.z if target is None else target
    final = reduced(states[-1])
    close = alive & (np.linalg.norm(final - goal, axis=1) < CONVERGED_WITHIN)
    return BasinSlice(axes, np.asarray(first), np.asarray(second), close.reshape(rows.shape), steps)


@dataclass(frozen=True)
class Bifurcation:
    """Where the walker settles, slope by slope: the post-strike θ_1 of its last steps.

    Attributes:
        slopes_rad: (S,).
        settled: (S, K): θ_1 just after each of the last K strikes (NaN: it fell).
        periods: (S,): how many distinct values those take (1: period one; 2: doubled …; 0:
            fell), to `DISTINCT_WITHIN`.
    """

    slopes_rad: FloatArray
    settled: FloatArray
    periods: FloatArray


DISTINCT_WITHIN = 1e-5
"""Two settled values are the same point of a periodic orbit within this [rad]."""


def bifurcation(
    model: CompassGait,
    slopes_rad: FloatArray,
    start: FloatArray,
    transient: int = 150,
    kept: int = 32,
    progress: Callable[[str], None] | None = None,
) -> Bifurcation:
    """Walk from `start` (z, or one z per slope (S, 3)) on each slope for `transient` +
    `kept` steps, keeping the last `kept` post-strike θ_1. All slopes at once (each walker its
    own slope). Started on each slope's own period-one orbit, stable or not, a walker leaves it
    for the attractor nearby where the orbit is unstable: the period-doubled gait, or chaos."""
    slopes = np.asarray(slopes_rad, dtype=float)
    z = np.broadcast_to(np.asarray(start, dtype=float), (slopes.size, 3)).copy()
    state = full_state(z, slopes)
    settled = np.full((slopes.size, kept), np.nan)
    alive = np.ones(slopes.size, dtype=bool)
    for k in range(transient + kept):
        index = np.flatnonzero(alive)
        if not index.size:
            break
        result = hybrid.take_step(model, state[index], slopes[index])
        alive[index[~result.ok]] = False
        state[index] = np.where(result.ok[:, None], result.after, np.nan)
        if k >= transient:
            settled[:, k - transient] = state[:, 0]
        if progress is not None and k % 25 == 0:
            progress(f"bifurcation: step {k}/{transient + kept}, {alive.sum()} walking")
    periods = np.array([_distinct(row) for row in settled], dtype=float)
    return Bifurcation(slopes, settled, periods)


def _distinct(values: FloatArray) -> int:
    """How many values differ by more than `DISTINCT_WITHIN` (0 if any is NaN)."""
    if not np.isfinite(values).all():
        return 0
    ordered = np.sort(values)
    return 1 + int(np.count_nonzero(np.diff(ordered) > DISTINCT_WITHIN))

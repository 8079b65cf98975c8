"""One step of a walker, from just after a strike to just after the next: the swing phase
integrated by classical RK4 at `STEP_S`, the strike located on the guard by a root-finder,
then the impact map. No step is taken across a strike: the RK4 step in which the guard changes
sign is replaced by the step to the root, found by bisection on the step's length until the
guard is within `GUARD_TOLERANCE` of zero (or the bracket below 1e-15 s).

Batched: a step advances every walker of an array of states (N, 4) at once, each on its own
slope, and stops each one at its own strike; walkers that fall (the hip below `FALLEN_HIP_M` of
the leg's length) or take longer than `MAX_STEP_S` are marked failed.

The guard is armed once the legs have passed (δ = θ_1 − θ_2 < 0): just after a strike it is at
zero with δ > 0, and that zero is the last strike's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pds.server.walking.compass_gait import BoolArray, CompassGait, FloatArray

STEP_S = 1e-3
"""The RK4 step of the swing phase [s]."""
GUARD_TOLERANCE = 1e-12
"""The strike is located when the guard θ_1 + θ_2 + 2γ is within this of zero [rad]."""
BISECTIONS = 60
MAX_STEP_S = 3.0
FALLEN_HIP_M = 0.3
"""A walker whose hip falls below this fraction of the leg's length above its stance foot has
fallen."""

Control = Callable[[FloatArray, FloatArray], FloatArray]
"""u(state (N, 4), slope (N,)) → the generalised force (N, 2) on the two absolute angles."""


@dataclass
class StepResult:
    """What one step did to each walker.

    Attributes:
        before: The state at the strike, just before the impact (N, 4).
        after: Just after it, legs swapped: the next step's start (N, 4).
        duration_s: The step's time (N,).
        ok: Whether the walker struck the ground (N,); False: it fell, or took too long.
        trajectory: Every RK4 state of the step, (T, N, 4), when asked for; the strike's state
            is the last for each walker (later rows repeat it).
    """

    before: FloatArray
    after: FloatArray
    duration_s: FloatArray
    ok: BoolArray
    trajectory: FloatArray | None = None


def rk4(
    model: CompassGait,
    state: FloatArray,
    h: FloatArray | float,
    slope: FloatArray,
    control: Control | None = None,
) -> FloatArray:
    """One classical RK4 step of length `h` (a scalar or one per walker) of the swing phase."""
    step = np.asarray(h, dtype=float)[..., None] if np.ndim(h) else h

    def derivative(x: FloatArray) -> FloatArray:
        return model.derivative(x, None if control is None else control(x, slope))

    k1 = derivative(state)
    k2 = derivative(state + 0.5 * step * k1)
    k3 = derivative(state + 0.5 * step * k2)
    k4 = derivative(state + step * k3)
    result: FloatArray = state + step / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return result


def take_step(
    model: CompassGait,
    start: FloatArray,
    slope: FloatArray | float,
    control: Control | None = None,
    keep_trajectory: bool = False,
) -> StepResult:
    """Every walker of `start` (N, 4) from just after a strike through its next strike."""
    state = np.array(start, dtype=float, ndmin=2)
    count = state.shape[0]
    slopes = np.broadcast_to(np.asarray(slope, dtype=float), (count,)).copy()
    before = state.copy()
    duration = np.zeros(count)
    running = np.ones(count, dtype=bool)
    ok = np.zeros(count, dtype=bool)
    rows = [state.copy()] if keep_trajectory else []
    elapsed = 0.0
    while running.any() and elapsed < MAX_STEP_S:
        index = np.flatnonzero(running)
        x = state[index]
        gamma = slopes[index]
        x_next = rk4(model, x, STEP_S, gamma, control)
        g_now = model.guard(x, gamma)
        g_next = model.guard(x_next, gamma)
        armed = (x[:, 0] < x[:, 1]) & (x_next[:, 0] < x_next[:, 1])
        struck = armed & ((g_now > 0.0) != (g_next > 0.0))
        fallen = model.leg_length * np.cos(x_next[:, 0]) < FALLEN_HIP_M * model.leg_length
        if struck.any():
            hit = index[struck]
            located, dt = _locate(model, x[struck], gamma[struck], control)
            before[hit] = located
            duration[hit] = elapsed + dt
            ok[hit] = True
            running[hit] = False
            x_next[struck] = located
        lost = fallen & ~struck
        if lost.any():
            running[index[lost]] = False
            duration[index[lost]] = elapsed + STEP_S
            before[index[lost]] = x_next[lost]
        moving = ~struck & ~lost
        state[index[moving]] = x_next[moving]
        elapsed += STEP_S
        if keep_trajectory:
            row = state.copy()
            row[ok] = before[ok]
            rows.append(row)
    duration[running] = elapsed
    before[running] = state[running]
    after = model.impact(before)
    after[~ok] = np.nan
    trajectory = np.stack(rows) if keep_trajectory else None
    return StepResult(before, after, duration, ok, trajectory)


def _locate(
    model: CompassGait, x: FloatArray, gamma: FloatArray, control: Control | None
) -> tuple[FloatArray, FloatArray]:
    """The state on the guard within the RK4 step from `x`, and the time to it: bisection on
    the step's length, each trial an RK4 step from `x` of that length."""
    low = np.zeros(x.shape[0])
    high = np.full(x.shape[0], STEP_S)
    g_low = model.guard(x, gamma)
    best = x.copy()
    for _ in range(BISECTIONS):
        middle = 0.5 * (low + high)
        trial = rk4(model, x, middle, gamma, control)
        g_mid = model.guard(trial, gamma)
        same = (g_mid > 0.0) == (g_low > 0.0)
        low = np.where(same, middle, low)
        g_low = np.where(same, g_mid, g_low)
        high = np.where(same, high, middle)
        best = trial
        if np.all(np.abs(g_mid) < GUARD_TOLERANCE):
            break
    return best, 0.5 * (low + high)


def walk(
    model: CompassGait,
    start: FloatArray,
    slope: FloatArray | float,
    steps: int,
    control: Control | None = None,
    slope_of_step: Callable[[int], FloatArray | float] | None = None,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """`steps` steps of every walker of `start` (N, 4): the states just after each strike
    (steps + 1, N, 4; NaN once a walker failed), each step's duration (steps, N), and the
    walkers still walking at the end (N,). `slope_of_step(k)` gives step k's slope, a scalar
    or one per walker. Only the walkers still walking are stepped."""
    state = np.array(start, dtype=float, ndmin=2)
    count = state.shape[0]
    states = np.full((steps + 1, count, 4), np.nan)
    states[0] = state
    durations = np.full((steps, count), np.nan)
    alive = np.isfinite(state).all(axis=1)
    for k in range(steps):
        gamma = slope if slope_of_step is None else slope_of_step(k)
        slopes = np.broadcast_to(np.asarray(gamma, dtype=float), (count,))
        index = np.flatnonzero(alive)
        if not index.size:
            break
        result = take_step(model, state[index], slopes[index], control)
        alive[index[~result.ok]] = False
        walking = index[result.ok]
        state[walking] = result.after[result.ok]
        states[k + 1, walking] = state[walking]
        durations[k, walking] = result.duration_s[result.ok]
    return states, durations, alive

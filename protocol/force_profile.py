"""Evaluate a perturbation file: the "virtual human" force on the end effector.

`ForceProfile` turns a validated `PerturbationFile` into a function of time and end-effector
state that a simulation loop calls once per control tick (1 kHz), and that `pds perturb` plays
live over a perturbation session (200 Hz):

    w(t, x, ẋ) = [F(t, x, ẋ), 0, 0, 0],   F = clip(Σ_i F_i(t, x, ẋ), max_force_n)   [N, Nm]

in world axes, acting at the end-effector point, with clip(v, m) = v · min(1, m / ‖v‖). The
result is meant for a simulator's disturbance port (`apply_disturbance_wrench`), the control
loop's virtual force port, or a wrench message. Numpy only, so that a
client needs no simulator to play a file. Everything that does not depend on t is
computed once in the constructor; a call is plain float arithmetic on a few profiles.

The value is a pure function of (t, x, ẋ): no state is kept between calls, so the force does
not depend on how often, or in which order, it is evaluated.
"""

from __future__ import annotations

import bisect
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from pds.protocol.perturbation import (
    HandSpringSpec,
    ImpulseSpec,
    PerturbationFile,
    PerturbationSpec,
    RampSpec,
    RandomSpec,
    StepSpec,
    load_perturbation_file,
)

__all__ = ["RANDOM_COMPONENTS", "ForceProfile", "TwoPortSpring", "random_components"]

FloatArray = NDArray[np.float64]

Vec3 = tuple[float, float, float]
"""A 3-vector as plain floats (cheaper than a numpy array at this size)."""

RANDOM_COMPONENTS = 8
"""Sinusoids per axis in a `random` profile."""

_RANDOM_MIN_FREQUENCY = 0.1
"""Lowest component frequency of a `random` profile, as a fraction of its bandwidth."""

_RANDOM_SAMPLES_PER_PERIOD = 40
"""Grid density (per period of bandwidth_hz) for finding a `random` profile's peak norm."""

_RANDOM_MAX_SAMPLES = 1_000_000
"""Cap on that grid; longer windows use a coarser grid (the final clip still holds)."""

_RANDOM_CHUNK = 20_000
"""Grid points evaluated at once when searching the peak (bounds memory to a few MB)."""

_MASK64 = (1 << 64) - 1


def _clip3(fx: float, fy: float, fz: float, limit: float) -> Vec3:
    """(fx, fy, fz) · min(1, limit / ‖f‖) [N]."""
    norm2 = fx * fx + fy * fy + fz * fz
    if norm2 > limit * limit:
        scale = limit / math.sqrt(norm2)
        return (fx * scale, fy * scale, fz * scale)
    return (fx, fy, fz)


def _xyz(array: FloatArray | Sequence[float], name: str) -> Vec3:
    """A shape-(3,) input as three floats."""
    values = array.tolist() if isinstance(array, np.ndarray) else list(array)
    if len(values) != 3 or isinstance(values[0], list):
        raise ValueError(f"{name}: expected shape (3,), got {np.shape(array)}")
    return (float(values[0]), float(values[1]), float(values[2]))


class _Part(ABC):
    """One compiled profile: zero outside [t0, t1) [s]."""

    __slots__ = ("t0", "t1")

    def __init__(self, t0: float, t1: float) -> None:
        self.t0 = t0
        self.t1 = t1

    @abstractmethod
    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The force at t ∈ [t0, t1) [N]; callers check the window."""


class _Impulse(_Part):
    """F = force · sin(π (t − t0) / T) (half-sine) or force (rectangular)."""

    __slots__ = ("fx", "fy", "fz", "half_sine", "omega")

    def __init__(self, spec: ImpulseSpec) -> None:
        super().__init__(*spec.window_s)
        self.fx, self.fy, self.fz = spec.force
        self.half_sine = spec.shape == "half_sine"
        self.omega = math.pi / spec.duration_s  # [rad/s]

    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The pulse value at t [N]."""
        if not self.half_sine:
            return (self.fx, self.fy, self.fz)
        s = math.sin(self.omega * (t - self.t0))
        return (self.fx * s, self.fy * s, self.fz * s)


class _Step(_Part):
    """F = force on [t0, t1)."""

    __slots__ = ("value",)

    def __init__(self, spec: StepSpec) -> None:
        super().__init__(*spec.window_s)
        self.value: Vec3 = spec.force

    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The constant force [N]."""
        return self.value


class _Ramp(_Part):
    """Trapezoid: F = force · g(t), g rising 0→1 on rise_s, 1 on hold_s, 1→0 on fall_s."""

    __slots__ = ("fall", "fx", "fy", "fz", "hold_end", "rise", "rise_end")

    def __init__(self, spec: RampSpec) -> None:
        super().__init__(*spec.window_s)
        self.fx, self.fy, self.fz = spec.force
        self.rise = spec.rise_s
        self.fall = spec.fall_s
        self.rise_end = spec.start_s + spec.rise_s
        self.hold_end = self.rise_end + spec.hold_s

    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The trapezoid value at t [N]."""
        if t < self.rise_end:
            g = (t - self.t0) / self.rise
        elif t < self.hold_end:
            g = 1.0
        else:
            g = (self.t1 - t) / self.fall
        return (self.fx * g, self.fy * g, self.fz * g)


class _HandSpring(_Part):
    """F = clip(K (p_hand(t) − x) − D ẋ, max_force), p_hand linear or piecewise linear in t."""

    __slots__ = ("damping", "limit", "origin", "points", "rate", "stiffness", "times")

    def __init__(self, spec: HandSpringSpec) -> None:
        super().__init__(*spec.window_s)
        self.stiffness = spec.stiffness  # [N/m]
        self.damping = spec.damping  # [N s/m]
        self.limit = spec.max_force  # [N]
        if spec.waypoints is not None:
            self.times = [w.t_s for w in spec.waypoints]
            self.points = [w.position for w in spec.waypoints]
            self.origin: Vec3 = self.points[0]
            self.rate: Vec3 = (0.0, 0.0, 0.0)
        else:
            assert spec.hand_start is not None  # guaranteed by HandSpringSpec's validator
            self.times = []
            self.points = []
            self.origin = spec.hand_start
            self.rate = spec.hand_velocity or (0.0, 0.0, 0.0)

    def hand(self, t: float) -> Vec3:
        """p_hand(t) [m]."""
        if not self.times:
            tau = t - self.t0
            (ox, oy, oz), (vx, vy, vz) = self.origin, self.rate
            return (ox + vx * tau, oy + vy * tau, oz + vz * tau)
        i = bisect.bisect_right(self.times, t)
        if i == 0:
            return self.points[0]
        if i == len(self.times):
            return self.points[-1]
        ta, tb = self.times[i - 1], self.times[i]
        (ax, ay, az), (bx, by, bz) = self.points[i - 1], self.points[i]
        u = (t - ta) / (tb - ta)
        return (ax + u * (bx - ax), ay + u * (by - ay), az + u * (bz - az))

    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The clipped spring-damper force at t [N]."""
        hx, hy, hz = self.hand(t)
        x, y, z = _xyz(position, "position")
        vx, vy, vz = _xyz(velocity, "velocity")
        k, d = self.stiffness, self.damping
        return _clip3(
            k * (hx - x) - d * vx, k * (hy - y) - d * vy, k * (hz - z) - d * vz, self.limit
        )


def _splitmix64(seed: int, count: int) -> list[float]:
    """`count` uniforms in [0, 1) from SplitMix64 seeded with `seed` (mod 2⁶⁴).

    A fixed, documented generator so that a seed in a file means the same force everywhere
    (numpy does not promise stable streams across versions).
    """
    state = seed & _MASK64
    out = []
    for _ in range(count):
        state = (state + 0x9E3779B97F4A7C15) & _MASK64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        z ^= z >> 31
        out.append((z >> 11) * 2.0**-53)
    return out


def random_components(spec: RandomSpec) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The sinusoids of a `random` profile, before scaling.

    The raw force on axis a ∈ {x, y, z} is, with τ = t − start_s [s],

        s_a(τ) = Σ_k A_ak sin(ω_ak τ + φ_ak),   k = 1 … RANDOM_COMPONENTS

    where, drawing uniforms u ∈ [0, 1) from SplitMix64(seed) in the order (a, k, [ω, φ, A]):
    ω_ak = 2π · bandwidth_hz · (0.1 + 0.9 u) [rad/s], φ_ak = 2π u [rad], A_ak = 0.5 + 0.5 u [-].

    Returns:
        (omega [rad/s], phase [rad], amplitude [-]), each shape (3, RANDOM_COMPONENTS).
    """
    u = np.array(_splitmix64(spec.seed, 3 * RANDOM_COMPONENTS * 3)).reshape(3, RANDOM_COMPONENTS, 3)
    low = _RANDOM_MIN_FREQUENCY
    omega = 2.0 * math.pi * spec.bandwidth_hz * (low + (1.0 - low) * u[:, :, 0])
    phase = 2.0 * math.pi * u[:, :, 1]
    amplitude = 0.5 + 0.5 * u[:, :, 2]
    return omega, phase, amplitude


class _Random(_Part):
    """F(t) = c · e(τ) · s(τ), then norm-clipped to max_force.

    s is `random_components`' sum of sinusoids, e the fade envelope (raised cosine of length
    f = min(fade_s, (end_s − start_s) / 2) at both ends, 1 in between):

        e(τ) = ½ (1 − cos(π τ / f))        for τ < f
        e(τ) = ½ (1 − cos(π (L − τ) / f))  for τ > L − f,   L = end_s − start_s
        e(τ) = 1                            otherwise

    and c [N] makes the largest ‖e s‖ on a grid of 40 points per 1 / bandwidth_hz over the window
    equal to max_force (the clip catches overshoot between grid points).
    """

    __slots__ = ("fade", "gain", "length", "limit", "omega", "phase")

    def __init__(self, spec: RandomSpec) -> None:
        super().__init__(*spec.window_s)
        omega, phase, amplitude = random_components(spec)
        self.omega = omega.ravel()  # (3K,) [rad/s]
        self.phase = phase.ravel()  # (3K,) [rad]
        self.length = spec.end_s - spec.start_s  # [s]
        self.fade = min(spec.fade_s, 0.5 * self.length)  # [s]
        self.limit = spec.max_force  # [N]
        samples = min(
            _RANDOM_MAX_SAMPLES,
            math.ceil(self.length * spec.bandwidth_hz * _RANDOM_SAMPLES_PER_PERIOD) + 1,
        )
        grid = np.linspace(0.0, self.length, max(samples, 2))
        peak = 0.0
        for tau in np.array_split(grid, math.ceil(grid.size / _RANDOM_CHUNK)):
            raw = np.einsum(
                "ak,akn->an", amplitude, np.sin(omega[:, :, None] * tau + phase[:, :, None])
            )
            norms = np.linalg.norm(raw * self._envelope_array(tau), axis=0)
            peak = max(peak, float(np.max(norms)))
        # gain[a*K + k] = c · A_ak, so that F_a = e · Σ_k gain sin(...).
        block = np.zeros((3 * RANDOM_COMPONENTS, 3))
        for a in range(3):
            block[a * RANDOM_COMPONENTS : (a + 1) * RANDOM_COMPONENTS, a] = amplitude[a]
        self.gain = block * (self.limit / peak if peak > 0.0 else 0.0)  # (3K, 3) [N]

    def _envelope_array(self, tau: FloatArray) -> FloatArray:
        """e(τ) on an array of τ [s]."""
        if self.fade <= 0.0:
            return np.ones_like(tau)
        edge = np.minimum(tau, self.length - tau)
        return np.where(edge < self.fade, 0.5 * (1.0 - np.cos(np.pi * edge / self.fade)), 1.0)

    def force(self, t: float, position: FloatArray, velocity: FloatArray) -> Vec3:
        """The random force at t [N]."""
        tau = t - self.t0
        edge = min(tau, self.length - tau)
        e = 0.5 * (1.0 - math.cos(math.pi * edge / self.fade)) if edge < self.fade else 1.0
        fx, fy, fz = (np.sin(self.omega * tau + self.phase) @ self.gain).tolist()
        return _clip3(e * fx, e * fy, e * fz, self.limit)


def _compile(spec: PerturbationSpec) -> _Part:
    """The evaluator for one validated profile."""
    if isinstance(spec, ImpulseSpec):
        return _Impulse(spec)
    if isinstance(spec, StepSpec):
        return _Step(spec)
    if isinstance(spec, RampSpec):
        return _Ramp(spec)
    if isinstance(spec, HandSpringSpec):
        return _HandSpring(spec)
    return _Random(spec)


class ForceProfile:
    """The summed, clipped perturbation force of a `PerturbationFile`, as a function of time.

    Attributes:
        spec: The file it was built from.
        max_force_n: Global norm clip of the summed force [N].
        end_time_s: Last time any profile can be non-zero [s] (end of its window; for
            hand_spring and random profiles their end_s); 0 when there are no profiles.
    """

    def __init__(self, spec: PerturbationFile) -> None:
        self.spec = spec
        self.max_force_n = spec.max_force_n
        self._parts = [_compile(p) for p in spec.profiles]
        self._begin = min((p.t0 for p in self._parts), default=0.0)
        self.end_time_s = max((p.t1 for p in self._parts), default=0.0)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ForceProfile:
        """Build from a YAML/JSON file; raises `pds.protocol.errors.SpecError` if invalid."""
        return cls(load_perturbation_file(path))

    def active(self, t: float) -> bool:
        """Whether t [s] lies in some profile's window [start, end).

        A profile may be active with zero force (a hand spring at rest, a random force at a
        zero crossing); outside every window the force is exactly zero.
        """
        return any(p.t0 <= t < p.t1 for p in self._parts)

    def wrench(self, t: float, position: FloatArray, velocity: FloatArray) -> FloatArray:
        """The external wrench [fx, fy, fz, 0, 0, 0] at time t [N, Nm], world axes.

        Args:
            t: Simulation time [s].
            position: End-effector position x, shape (3,), world axes [m] (used by hand_spring).
            velocity: End-effector velocity ẋ, shape (3,), world axes [m/s] (used by
                hand_spring).

        Returns:
            A new array of shape (6,): Σ of the active profiles, norm-clipped to max_force_n;
            the torque part is zero (the force acts at the end-effector point).
        """
        if not math.isfinite(t):
            raise ValueError(f"t: expected a finite time [s], got {t}")
        fx = fy = fz = 0.0
        if self._begin <= t < self.end_time_s:
            for part in self._parts:
                if part.t0 <= t < part.t1:
                    ax, ay, az = part.force(t, position, velocity)
                    fx += ax
                    fy += ay
                    fz += az
            fx, fy, fz = _clip3(fx, fy, fz, self.max_force_n)
        return np.array((fx, fy, fz, 0.0, 0.0, 0.0))


class TwoPortSpring:
    """A hand-spring profile played by a remote client as a two-port: the wrench it sends, and
    the energy its side has put in so far, E_in, which it reports with each wrench message
    (a session opened with `passivity: enforce` delivers no more than E_in to the robot).

    The spring joins two ports: the hand, which moves it, and the end effector, which it pulls.
    With the force F held over each send period, the hand's work over the period is
    F · Δp_hand; only the positive part is counted (what the hand gives back is not paid back
    to the robot side), so E_in never decreases and a late or lost report is a smaller one:

        E_in(t_k) = S(e₀) + Σ_{j ≤ k} max(0, F_{j−1} · (p_hand(t_j) − p_hand(t_{j−1})))

    S(e₀) is what the spring holds when the hand takes hold at distance e₀ from the end effector
    (½ K e₀², linear beyond the force clip). Undelayed, the work the spring does on the robot,
    Σ F · Δx, is at most E_in (the spring's storage and its damping take the rest); a delay
    breaks that, and the controller's passivity observer catches it.

    Args:
        profile: A profile of exactly one `hand_spring` (ValueError otherwise: a force source
            has no input energy to report).
    """

    def __init__(self, profile: ForceProfile) -> None:
        parts = profile._parts
        if len(parts) != 1 or not isinstance(parts[0], _HandSpring):
            kinds = [p.type for p in profile.spec.profiles]
            raise ValueError(
                f"a two-port needs exactly one hand_spring profile, got {kinds or 'none'}: a "
                "force source has no input energy to report (open its session with passivity "
                "'off')"
            )
        self._profile = profile
        self._spring = parts[0]
        self._force: Vec3 = (0.0, 0.0, 0.0)
        self._hand: Vec3 | None = None
        self.energy_in_J = 0.0
        """E_in so far [J]."""

    def hand(self, t: float) -> Vec3:
        """Where the hand is at t [s] [m]."""
        return self._spring.hand(t)

    def update(self, t: float, position: FloatArray, velocity: FloatArray) -> FloatArray:
        """The wrench to send at t [s] for the end effector at `position` [m] moving at
        `velocity` [m/s] (as last seen); books the hand's work since the previous call."""
        spring = self._spring
        wrench = self._profile.wrench(t, position, velocity)
        if not spring.t0 <= t < spring.t1:
            self._force = (0.0, 0.0, 0.0)
            return wrench
        hand = spring.hand(t)
        if self._hand is None:
            gap = math.dist(hand, _xyz(position, "position"))
            self.energy_in_J += _clipped_spring_storage(spring.stiffness, spring.limit, gap)
        else:
            (fx, fy, fz), (ax, ay, az) = self._force, self._hand
            work = fx * (hand[0] - ax) + fy * (hand[1] - ay) + fz * (hand[2] - az)
            if work > 0.0:
                self.energy_in_J += work
        self._hand = hand
        self._force = (float(wrench[0]), float(wrench[1]), float(wrench[2]))
        return wrench


def _clipped_spring_storage(stiffness: float, limit: float, gap: float) -> float:
    """Energy in a spring of stiffness K [N/m] whose force is clipped at `limit` [N], stretched
    by `gap` [m]: ½ K e² up to the clip, linear beyond [J]."""
    if stiffness <= 0.0:
        return 0.0
    knee = limit / stiffness
    if gap <= knee:
        return 0.5 * stiffness * gap * gap
    return 0.5 * limit * knee + limit * (gap - knee)

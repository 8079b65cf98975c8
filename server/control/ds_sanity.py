"""Model sanity: warnings for a loaded DS whose figures are implausible for a 1 m arm.

A model saved in other units than the task's (mm for m, mm/s for m/s) passes every check of the
loaders, which test structure (shapes, SPD, Hurwitz, SEDS's constraints), not scale. These checks
test scale. Each warning names the component and the figure. They are warnings, not errors: a
task that trips one still loads and runs.

Checks, with the bounds below:

- Each component's matrix A_k (the linear DS's A, each LPV-DS A_k, each SEDS
  A_k = Σ_ẋx,k Σ_xx,k⁻¹): its largest eigenvalue modulus |λ| against `MAX_EIGENVALUE_PER_S`.
- The speed against `MAX_SPEED_M_PER_S`: each component's own ‖A_k (x − x*)‖ over its data
  region (the Gaussian's mean and mean ± 2σ along its principal axes), and the whole field's
  ‖f(x)‖ on shells around the attractor up to `SPEED_SAMPLE_RADIUS_M`.
- The attractor and the Gaussians' means, in world coordinates (after `ds_frame`), against
  `MAX_DISTANCE_FROM_BASE_M` from the robot base at the world origin.
- Stability at the attractor where the loaders do not guarantee it: the LPV-DS mixture
  J = Σ_k γ_k(x*) A_k (each A_k is Hurwitz, their mixture need not be) and the modulated
  field's Jacobian. The linear DS (A Hurwitz) and SEDS (A_k + A_kᵀ ≺ 0 for every k, so every
  mixture has a negative definite symmetric part) are rejected at load when unstable.

Components with prior 0 do not shape the flow and are skipped; indices are those of the spec.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple, TypeAlias

import numpy as np

from pds.protocol.ds import LimitCycleDSSpec, LinearDSSpec, LPVDSSpec, ModulatedDSSpec, SEDSSpec
from pds.protocol.task import TaskSpec
from pds.server.control.ds_factory import build_point_ds
from pds.server.control.ds_linear import QuadraticSplitDS
from pds.server.control.ds_lpv import LPVDS
from pds.server.control.ds_seds import SEDS
from pds.server.control.dynamical_system import FloatArray
from pds.server.control.rotations import quaternion_wxyz_to_matrix

__all__ = [
    "DATA_REGION_SIGMAS",
    "MAX_DISTANCE_FROM_BASE_M",
    "MAX_EIGENVALUE_PER_S",
    "MAX_SPEED_M_PER_S",
    "SPEED_SAMPLE_RADIUS_M",
    "sanity_warnings",
]

MAX_EIGENVALUE_PER_S = 100.0
"""Largest plausible |λ| of a component's A_k [1/s]: a time scale of 10 ms, ten 1 kHz ticks.
With |λ| = 100 1/s the DS already asks 1 m/s 1 cm from the attractor and 2 m/s (the top speed
of a 1 m arm) 2 cm away, so a faster component drives the arm into its speed limit everywhere
but in a hand's width of the target. Learned models have |λ| of a few 1/s (the published LPV-DS
here: ≤ 6 1/s); positions in m with velocities in mm/s multiply |λ| by 1000."""
MAX_SPEED_M_PER_S = 10.0
"""Largest plausible DS speed [m/s] where it is sampled: 5× the ~2 m/s top end-effector speed
of a 1 m arm. Recorded demonstrations move at about 1 m/s at most (the published LPV-DS: ≤ 1.4
m/s over their data). Beyond its data a DS grows with the distance to x*: the project's spiral
example asks 5.2 m/s 1 m from its attractor. A model saved in mm asks 1000× its data's speeds."""
SPEED_SAMPLE_RADIUS_M = 1.0
"""Speeds are sampled on shells around the attractor up to this distance [m]: a 1 m arm never
starts farther from its target."""
_SPEED_SAMPLE_FRACTIONS = (0.1, 0.25, 0.5, 1.0)
"""Shell radii as fractions of `SPEED_SAMPLE_RADIUS_M`, each with the 26 directions of a cube."""
DATA_REGION_SIGMAS = 2.0
"""The data region of a Gaussian: its mean and mean ± this many σ along each principal axis."""
MAX_DISTANCE_FROM_BASE_M = 3.0
"""Farthest plausible attractor or Gaussian mean from the robot base [m]: 3× the reach of a 1 m
arm. A misplaced model lies within a few metres; one saved in mm lies hundreds of metres away."""

_MM_HINT = "was the model saved in mm or cm?"


class _Component(NamedTuple):
    """One linear piece of a DS, in the DS frame.

    Attributes:
        label: How a message names it, e.g. "SEDS component 3".
        matrix_name: How a message names its matrix, e.g. "A_3".
        matrix: A_k, shape (M, M) [1/s].
        mean_m: The Gaussian's mean μ_k (absolute, not relative to x*), shape (M,) [m], or None.
        covariance_m2: Its position covariance, shape (M, M) [m²], or None.
    """

    label: str
    matrix_name: str
    matrix: FloatArray
    mean_m: FloatArray | None
    covariance_m2: FloatArray | None


DSSpecModel: TypeAlias = LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec


def _family(spec: DSSpecModel) -> str:
    """The DS family as messages name it."""
    if isinstance(spec, LinearDSSpec):
        return "linear DS"
    if isinstance(spec, LPVDSSpec):
        return "LPV-DS"
    if isinstance(spec, SEDSSpec):
        return "SEDS"
    return "modulated DS"


def _components(spec: DSSpecModel, prefix: str = "") -> list[_Component]:
    """The linear pieces of `spec` with a prior > 0; a modulated DS's are its base's."""
    if isinstance(spec, ModulatedDSSpec):
        base = spec.base
        if isinstance(base, LimitCycleDSSpec):  # the model refuses it; for the type checker
            return []
        return _components(base, prefix + "base ")
    if isinstance(spec, LinearDSSpec):
        return [_Component(f"{prefix}linear DS", "A", np.array(spec.A, dtype=float), None, None)]
    m = spec.dim
    pieces = []
    for k, prior in enumerate(spec.priors):
        if prior <= 0.0:
            continue
        label = f"{prefix}{_family(spec)} component {k}"
        if isinstance(spec, LPVDSSpec):
            matrix = np.array(spec.A[k], dtype=float)
            mean = np.array(spec.means[k], dtype=float)
            covariance = np.array(spec.covariances[k], dtype=float)
        else:
            sigma = np.array(spec.covariances[k], dtype=float)
            covariance = sigma[:m, :m]
            # A_k = Σ_ẋx Σ_xx⁻¹, so A_kᵀ = Σ_xx⁻¹ Σ_ẋxᵀ (Σ_xx symmetric).
            matrix = np.linalg.solve(covariance, sigma[m:, :m].T).T
            mean = np.array(spec.attractor, dtype=float) + np.array(spec.means[k][:m])
        pieces.append(_Component(label, f"A_{k}", matrix, mean, covariance))
    return pieces


def _number(value: float) -> str:
    """`value` to 3 significant digits, exponents short: -8.5e3, 1.2e-5, 0.118."""
    text = f"{value:.3g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}e{int(exponent)}"
    return text


def _vector(values: FloatArray) -> str:
    return "[" + ", ".join(_number(float(v)) for v in values) + "]"


def _is_real(value: complex) -> bool:
    return abs(value.imag) <= 1e-12 * max(1.0, abs(value))


def _eigenvalue(value: complex) -> str:
    """A real eigenvalue as a number, a complex one as a±bj."""
    if _is_real(value):
        return _number(value.real)
    sign = "+" if value.imag >= 0.0 else "-"
    return f"{_number(value.real)}{sign}{_number(abs(value.imag))}j"


def _eigenvalue_warning(piece: _Component) -> str | None:
    """The component's fastest eigenvalue, if |λ| > MAX_EIGENVALUE_PER_S."""
    eigenvalues = np.linalg.eigvals(piece.matrix)
    fastest = complex(eigenvalues[int(np.argmax(np.abs(eigenvalues)))])
    modulus = abs(fastest)
    if not modulus > MAX_EIGENVALUE_PER_S:
        return None
    time_ms = _number(1e3 / modulus)
    if _is_real(fastest):
        figure = f"time constant {time_ms} ms"
    else:
        figure = f"|λ| = {_number(modulus)} 1/s, time scale {time_ms} ms"
    return (
        f"{piece.label}: eigenvalue {_eigenvalue(fastest)} 1/s of {piece.matrix_name} "
        f"({figure}): faster than {_number(MAX_EIGENVALUE_PER_S)} 1/s, implausible for a 1 m "
        f"arm; {_MM_HINT}"
    )


class _Frame(NamedTuple):
    """The task's DS frame in the world: x_world = origin + rotation x_ds."""

    origin: FloatArray
    rotation: FloatArray

    def to_world(self, x: FloatArray) -> FloatArray:
        return self.origin + self.rotation @ x


def _frame(task: TaskSpec) -> _Frame:
    if task.ds_frame is None:
        return _Frame(np.zeros(3), np.eye(3))
    frame = task.ds_frame
    rotation = quaternion_wxyz_to_matrix(frame.quaternion_wxyz)
    return _Frame(np.array(frame.position_m, dtype=float), rotation)


def _distance_warning(what: str, x_world: FloatArray) -> str | None:
    """`what` at `x_world` [m], if farther than MAX_DISTANCE_FROM_BASE_M from the base."""
    distance = float(np.linalg.norm(x_world))
    if not distance > MAX_DISTANCE_FROM_BASE_M:
        return None
    return (
        f"{what} {_number(distance)} m from the robot base (at {_vector(x_world)} m, world): "
        f"farther than {_number(MAX_DISTANCE_FROM_BASE_M)} m, out of reach of a 1 m arm; "
        f"{_MM_HINT}"
    )


def _speed(ds: QuadraticSplitDS, x: FloatArray) -> float:
    """‖f(x)‖ [m/s]; inf where f overflows, so an overflow counts as too fast."""
    with np.errstate(over="ignore", invalid="ignore"):
        speed = float(np.linalg.norm(ds.velocity(x)))
    return speed if math.isfinite(speed) else math.inf


def _data_speed_warning(piece: _Component, attractor: FloatArray, frame: _Frame) -> str | None:
    """The fastest ‖A_k (x − x*)‖ over the component's data region, if above MAX_SPEED_M_PER_S.

    The component's own field, not the mixture, so that the speed is the named component's:
    near a neighbour's Gaussian the mixture takes that neighbour's speed.
    """
    if piece.mean_m is None or piece.covariance_m2 is None:
        return None
    variances, axes = np.linalg.eigh(piece.covariance_m2)
    half_axes = DATA_REGION_SIGMAS * np.sqrt(np.clip(variances, 0.0, None)) * axes
    off_mean = f"{_number(DATA_REGION_SIGMAS)}σ from its mean"
    points = [(piece.mean_m, "its mean")] + [
        (piece.mean_m + sign * half_axes[:, i], off_mean)
        for i in range(half_axes.shape[1])
        for sign in (1.0, -1.0)
    ]
    with np.errstate(over="ignore", invalid="ignore"):
        speeds = [float(np.linalg.norm(piece.matrix @ (x - attractor))) for x, _ in points]
    speeds = [v if math.isfinite(v) else math.inf for v in speeds]
    fastest = int(np.argmax(speeds))
    if not speeds[fastest] > MAX_SPEED_M_PER_S:
        return None
    x, where = points[fastest]
    return (
        f"{piece.label}: speed ‖{piece.matrix_name} (x − x*)‖ = {_number(speeds[fastest])} m/s "
        f"at {where} ({_vector(frame.to_world(x))} m, world): above "
        f"{_number(MAX_SPEED_M_PER_S)} m/s, implausible for a 1 m arm; {_MM_HINT}"
    )


def _shell_offsets(dim: int) -> list[FloatArray]:
    """Offsets from the attractor [m]: each shell radius along the 3^N − 1 cube directions."""
    directions = [np.array(d, dtype=float) for d in itertools.product((-1, 0, 1), repeat=dim)]
    units = [d / np.linalg.norm(d) for d in directions if np.any(d)]
    return [
        fraction * SPEED_SAMPLE_RADIUS_M * u for fraction in _SPEED_SAMPLE_FRACTIONS for u in units
    ]


def _dominant_component(ds: QuadraticSplitDS, spec: DSSpecModel, e: FloatArray) -> str:
    """The clause ", where component k dominates" for a mixture at e = x − x*, else empty."""
    if not (isinstance(ds, LPVDS | SEDS) and isinstance(spec, LPVDSSpec | SEDSSpec)):
        return ""
    # The evaluator dropped the components with prior 0; map its index back to the spec's.
    kept = np.flatnonzero(np.array(spec.priors) > 0.0)
    return f", where component {int(kept[int(np.argmax(ds.gate.weights(e)))])} dominates"


def _attractor_speed_warning(ds: QuadraticSplitDS, spec: DSSpecModel, frame: _Frame) -> str | None:
    """The fastest ‖f‖ within SPEED_SAMPLE_RADIUS_M of x*, if above MAX_SPEED_M_PER_S."""
    attractor = ds.attractor
    offsets = _shell_offsets(ds.dim)
    speeds = [_speed(ds, attractor + e) for e in offsets]
    fastest = int(np.argmax(speeds))
    if not speeds[fastest] > MAX_SPEED_M_PER_S:
        return None
    e = offsets[fastest]
    return (
        f"{_family(spec)}: speed {_number(speeds[fastest])} m/s "
        f"{_number(float(np.linalg.norm(e)))} m from the attractor "
        f"({_vector(frame.to_world(attractor + e))} m, world"
        f"{_dominant_component(ds, spec, e)}): above {_number(MAX_SPEED_M_PER_S)} m/s, "
        f"implausible for a 1 m arm; {_MM_HINT}"
    )


def _stability_warning(ds: QuadraticSplitDS, spec: DSSpecModel) -> str | None:
    """An eigenvalue of J at x* with real part ≥ 0, for the families the loaders let through."""
    if isinstance(spec, LPVDSSpec):
        jacobian = "J = Σ_k γ_k(x*) A_k"
        why = "every A_k is Hurwitz, their mixture at x* is not (no common Lyapunov function)"
    elif isinstance(spec, ModulatedDSSpec):
        jacobian = "the Jacobian of the modulated field"
        why = "an obstacle near x* can do this to a stable base (M(x*) A is not Hurwitz)"
    else:
        return None
    eigenvalues = np.linalg.eigvals(ds.jacobian_at_attractor())
    worst = complex(eigenvalues[int(np.argmax(eigenvalues.real))])
    if worst.real < 0.0:
        return None
    return (
        f"{_family(spec)}: the attractor is unstable: {jacobian} at x* has eigenvalue "
        f"{_eigenvalue(worst)} 1/s (real part ≥ 0): {why}"
    )


def sanity_warnings(task: TaskSpec) -> list[str]:
    """Warnings about figures of the task's DS that are implausible for a 1 m arm.

    Pure and deterministic (fixed sample points); a few ms, mostly the 104 evaluations of f on
    the shells. Run it when a task is loaded, not in the control loop. Order: the
    attractor, then each component (its distance from the base, eigenvalue, data-region
    speed), then the flow around the attractor and its stability. Bounds:
    `MAX_EIGENVALUE_PER_S`, `MAX_SPEED_M_PER_S` (within `SPEED_SAMPLE_RADIUS_M` of x* and over
    `DATA_REGION_SIGMAS` of each Gaussian) and `MAX_DISTANCE_FROM_BASE_M`; see the module
    docstring.

    Returns:
        One line per finding, e.g. "SEDS component 3: eigenvalue -8.5e3 1/s of A_3 (time
        constant 0.118 ms): faster than 100 1/s, implausible for a 1 m arm; was the model saved
        in mm or cm?"; empty when the model looks well scaled. A model that the evaluator
        refuses is one finding too, not an exception.
    """
    spec = task.ds
    if isinstance(spec, LimitCycleDSSpec):
        # A circle at a given speed: its figures are its fields, checked here for scale.
        frame = _frame(task)
        findings = [_distance_warning("limit cycle: centre", frame.to_world(np.array(spec.center)))]
        reach = spec.radial_rate_per_s * spec.radius_m
        if max(abs(spec.speed_m_per_s), reach) > MAX_SPEED_M_PER_S:
            findings.append(
                f"limit cycle: speed {_number(max(abs(spec.speed_m_per_s), reach))} m/s (along "
                f"it, or onto it from its centre): faster than {MAX_SPEED_M_PER_S:g} m/s, "
                "implausible for a 1 m arm; was the model saved in mm?"
            )
        return [finding for finding in findings if finding is not None]
    try:
        ds = build_point_ds(spec)
    except ValueError as err:
        # A spec on the edge of a check that the evaluator rounds the other way (an attractor on
        # a rotation ball's surface): the task loads, but no controller can be built from it.
        return [f"{_family(spec)}: not checked, the controller's evaluator refuses it: {err}"]
    frame = _frame(task)
    findings = [_distance_warning("attractor", frame.to_world(ds.attractor))]
    for piece in _components(spec):
        if piece.mean_m is not None:
            findings.append(_distance_warning(f"{piece.label}: mean", frame.to_world(piece.mean_m)))
        findings.append(_eigenvalue_warning(piece))
        findings.append(_data_speed_warning(piece, ds.attractor, frame))
    findings.append(_attractor_speed_warning(ds, spec, frame))
    findings.append(_stability_warning(ds, spec))
    return [finding for finding in findings if finding is not None]

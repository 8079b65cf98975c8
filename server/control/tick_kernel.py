"""The control tick's small linear algebra: a compiled kernel and its Python reference.

On the tick's sizes (a 6 × n Jacobian, an n × n M⁻¹, n = 7) each numpy call costs 0.5–1.5 µs of
dispatch whatever it computes, which was most of the controller's time (docs/benchmarks.md).
Two steps of the tick are therefore done in one compiled call each, by the C extension
`_tick_kernel` (server/control/_tick_kernel.c):

- `torque_rows`: the per-role wrenches through Jᵀ into the ledger's rows, gravity and the
  springs' joint torques, the dynamically consistent nullspace's damping and posture projection
  (with the tank's gates when the tank pays for it), the rows' sum (the command) and whether it
  meets the torque and torque-rate bounds;
- `settle_period`: the energy of the last period (energy_ledger.settle_period);
- `kinetic_energy` (½ q̇ᵀ M q̇) and `outside_range` (is a joint in its limit zone?), for which
  numpy's calls cost ten times the arithmetic.

The Python functions here are the reference: the same arithmetic in numpy, used when the
extension is not built (it is optional: a machine without a C compiler still installs pds) and
by the tests, which check that both agree. They round differently in the last bits (the kernel
sums in plain loops, numpy in its BLAS kernels); both are exact to the ledger's needs, and the
energy audit checks whichever runs.

`use_compiled(False)` switches every controller to the reference at once (the benchmark times
both in one run); `COMPILED` says whether the extension is there.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

import numpy as np
from numpy.linalg import _umath_linalg

from pds.server.control.energy_ledger import ACTIVE, CONSERVATIVE, DISSIPATIVE, ROUTED, HeldTorques
from pds.server.control.energy_ledger import settle_period as _settle_held
from pds.server.control.robot_model import FloatArray
from pds.server.control.tank import TankParameters, flow_gates

_tick_kernel: ModuleType | None
try:
    from pds.server.control import _tick_kernel
except ImportError:  # not built: no C compiler where pds was installed
    _tick_kernel = None

_LOG = logging.getLogger(__name__)

COMPILED: bool = _tick_kernel is not None
"""Whether the compiled kernel is installed."""

TASK_INERTIA_REGULARISATION = 1e-6
"""Added to the diagonal of the task-space inertia inverse J M⁻¹ Jᵀ near singular configurations
[1/kg] (the kernel uses the same value)."""

_solve = _umath_linalg.solve  # np.linalg.solve's gufunc, without its wrapper (see task_space)
_REGULARISATION = TASK_INERTIA_REGULARISATION * np.eye(6)

PostureGating = tuple[float, float, float, float, float, float]
"""What gates a tank-routed posture projection: the tank's level, capacity and band [J], the
full side's band ratio (tank.FULL_SIDE_BAND_RATIO), and the width of the switch in the
projection's power, per (N·m)² of it and its floor [W]."""


def torque_rows_reference(
    wrenches: FloatArray,
    jacobian: FloatArray,
    mass_matrix_inverse: FloatArray,
    gravity: FloatArray,
    dq: FloatArray,
    posture_error: FloatArray | None,
    posture_stiffness: float,
    zone_excess: FloatArray | None,
    zone_stiffness: float,
    zone_damping: float,
    nullspace_damping: float | None,
    posture_gating: PostureGating | None,
    components: FloatArray,
    command: FloatArray,
    torque_bound: FloatArray,
    previous_torque: FloatArray,
    rate_bound: float,
) -> tuple[bool, float]:
    """The ledger's rows and the command of one tick, written into `components` and `command`.

    Args:
        wrenches: Each role's end-effector wrench [F; m], one row per ledger row up to ROUTED,
            shape (R, 6) [N, N·m].
        jacobian: J, (6, n); mass_matrix_inverse: M⁻¹, (n, n); gravity: g(q), (n,) [N·m];
            dq: q̇, (n,) [rad/s].
        posture_error: q − q_d (n,) [rad], or None when the posture spring is off.
        posture_stiffness: K_q [N·m/rad].
        zone_excess: How far each joint is inside its limit zone (n,) [rad], or None.
        zone_stiffness, zone_damping: The zone's spring [N·m/rad] and damping [N·m·s/rad].
        nullspace_damping: d of the nullspace damping N d Nᵀ q̇ [N·m·s/rad]; None: no nullspace
            terms at all (the posture spring is then a plain joint spring).
        posture_gating: With a tank, what gates the posture projection (which then takes a
            row of its own, ROUTED + 1); None without a tank (the projection is active).
        components: Out: the rows, (R, n), or (R + 1, n) with a routed posture projection.
        command: Out: their sum, (n,) [N·m].
        torque_bound: |τ| bound per joint [N·m]; previous_torque: the last tick's torque
            [N·m]; rate_bound: the bound on its change per tick [N·m].

    Returns:
        (whether the command meets every bound, so that no scaling is needed; β_s/β_R of the
        routed posture projection, 1 when there is none).
    """
    rows = wrenches.shape[0]
    np.dot(wrenches, jacobian, out=components[:rows])
    conservative_row = components[CONSERVATIVE]  # a view: += needs no write-back
    conservative_row += gravity
    if posture_error is not None:
        components[CONSERVATIVE] -= posture_stiffness * posture_error
    if zone_excess is not None:
        # Inside a joint-limit zone: a spring (its potential is in the storage) and damping.
        components[CONSERVATIVE] -= zone_stiffness * zone_excess
        components[DISSIPATIVE] -= zone_damping * np.where(zone_excess != 0.0, dq, 0.0)
    share = 1.0
    if nullspace_damping is not None:
        # Dynamically consistent nullspace: J̄ᵀ = (J M⁻¹ Jᵀ)⁻¹ J M⁻¹, N = I − Jᵀ J̄ᵀ, and the
        # damping N D Nᵀ q̇ with D = d I. J̄ᵀ by one solve (not the inverse times J M⁻¹), and
        # Nᵀ = I − J̄ J as a matrix, which applies both projections in one product each.
        # `a.dot(b)` rather than `a @ b`: for arrays this small the matmul ufunc's dispatch
        # costs as much as the product; and vᵀA rather than Aᵀv, which saves the transpose.
        j_minv = jacobian.dot(mass_matrix_inverse)
        task_inertia_inverse = j_minv.dot(jacobian.T)
        task_inertia_inverse += _REGULARISATION
        jbar_t = _solve(task_inertia_inverse, j_minv)
        nullspace_t = np.eye(dq.size) - jbar_t.T.dot(jacobian)  # Nᵀ = I − J̄ J
        damping = nullspace_damping * nullspace_t.dot(dq)  # D Nᵀ q̇
        dissipative_row = components[DISSIPATIVE]
        dissipative_row -= damping.dot(nullspace_t)  # N D Nᵀ q̇, as (D Nᵀ q̇)ᵀ Nᵀ
        if posture_error is not None:
            # Jᵀ J̄ᵀ K_q (q − q_d) = (I − N) K_q (q − q_d).
            spring = posture_stiffness * posture_error
            projection = spring - spring.dot(nullspace_t)
            if posture_gating is not None:
                level, capacity, band, _ratio, band_per_nm2, band_floor = posture_gating
                gates = flow_gates(
                    float(projection @ dq),
                    level,
                    TankParameters(capacity, band),
                    z_band=band_per_nm2 * float(projection @ projection) + band_floor,
                )
                share = gates.beta_s / gates.beta_r if gates.beta_r > 0.0 else 1.0
                np.multiply(gates.beta_r, projection, out=components[ROUTED + 1])
            else:
                components[ACTIVE] += projection
    # The rows' sum as 1ᵀ·components by OpenBLAS's gemv, at 40 % of the cost of np.add.reduce's
    # axis handling. Each multiply by 1 is exact, and the five rows of the usual ledger are added
    # in their order; a sixth, the routed posture, joins in the kernel's blocks of four.
    np.dot(np.ones(components.shape[0]), components, out=command)
    return meets_bounds(command, torque_bound, previous_torque, rate_bound), share


def meets_bounds(command: FloatArray, bound: FloatArray, previous: FloatArray, rate: float) -> bool:
    """Whether max(−bound, previous − rate) ≤ command ≤ min(bound, previous + rate) on every
    joint [N·m], with the roundings of task_space.saturation_scale.

    Then σ = 1 is feasible there and `saturation_scale` returns exactly 1: subtracting gravity
    from both sides keeps each ≤ (rounding is monotonic), so every joint's ratio interval holds
    1 (a correctly rounded quotient of a ≥ b > 0 by b is ≥ 1). A Python loop over the joints
    is several times faster than the numpy expressions for a 7-vector; comparing with each
    bound, rather than with their max and min, saves two calls per joint. A NaN meets no bound,
    so it takes `saturation_scale`'s own path.
    """
    # zip without strict=: the keyword costs CPython 3.11 a slower call path, 0.4 µs here.
    for torque, last, most in zip(command.tolist(), previous.tolist(), bound.tolist()):  # noqa: B905
        if not (-most <= torque <= most and last - rate <= torque <= last + rate):
            return False
    return True


def settle_period_reference(
    components: FloatArray,
    q: FloatArray,
    previous_q: FloatArray,
    potential_before_J: float,
    potential_after_J: float,
    fill_gate: float,
    routed_shares: tuple[float, ...],
    clipping: FloatArray | None,
    has_tank: bool,
) -> tuple[float, float, float]:
    """(tank change, dissipated, generated) of the period from `previous_q` to `q` [J]: the
    held torques' energy_ledger.settle_period, its fields given one by one."""
    held = HeldTorques(components, potential_before_J, fill_gate, routed_shares, clipping)
    energy = _settle_held(held, q - previous_q, potential_after_J, has_tank)
    return energy.tank_change_J, energy.dissipated_J, energy.generated_J


def kinetic_energy_reference(mass_matrix: FloatArray, dq: FloatArray) -> float:
    """½ q̇ᵀ M q̇ [J]."""
    # `dot`, the same products as `@` to the bit, at half the dispatch.
    return 0.5 * float(dq.dot(mass_matrix).dot(dq))


def outside_range_reference(q: FloatArray, low: FloatArray, high: FloatArray) -> bool:
    """Whether a joint is outside [low, high] (a NaN is): a loop over Python floats, several
    times cheaper than numpy's comparisons for a 7-vector."""
    # zip without strict= (see meets_bounds).
    for angle, lowest, highest in zip(q.tolist(), low.tolist(), high.tolist()):  # noqa: B905
        if not lowest <= angle <= highest:
            return True
    return False


torque_rows = torque_rows_reference
settle_period = settle_period_reference
kinetic_energy = kinetic_energy_reference
outside_range = outside_range_reference


def use_compiled(compiled: bool = True) -> None:
    """Make every controller use the compiled kernel (if installed) or the Python reference.

    Raises:
        RuntimeError: `compiled` asked for, and the extension is not installed.
    """
    global torque_rows, settle_period, kinetic_energy, outside_range
    if compiled and _tick_kernel is None:
        raise RuntimeError(
            "the compiled tick kernel is not installed (pds was built without a C compiler); "
            "reinstall pds with one (gcc or clang) to build it"
        )
    if compiled and _tick_kernel is not None:
        torque_rows, settle_period = _tick_kernel.torque_rows, _tick_kernel.settle_period
        kinetic_energy, outside_range = _tick_kernel.kinetic_energy, _tick_kernel.outside_range
    else:
        torque_rows, settle_period = torque_rows_reference, settle_period_reference
        kinetic_energy, outside_range = kinetic_energy_reference, outside_range_reference


@contextmanager
def reference_kernel() -> Iterator[None]:
    """The Python reference for the duration of the block (then what was in use before)."""
    with _kernel_in_use(compiled=False):
        yield


@contextmanager
def compiled_kernel() -> Iterator[None]:
    """The compiled kernel for the duration of the block (RuntimeError if not installed)."""
    with _kernel_in_use(compiled=True):
        yield


@contextmanager
def _kernel_in_use(compiled: bool) -> Iterator[None]:
    global torque_rows, settle_period, kinetic_energy, outside_range
    saved = torque_rows, settle_period, kinetic_energy, outside_range
    use_compiled(compiled)
    try:
        yield
    finally:
        torque_rows, settle_period, kinetic_energy, outside_range = saved


use_compiled(COMPILED)
if not COMPILED:
    _LOG.info("the compiled tick kernel is not installed: the controller runs its numpy path")

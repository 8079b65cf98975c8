"""Type stub of the compiled tick kernel (server/control/_tick_kernel.c); tick_kernel.py holds
the Python reference of each function, with its documentation."""

from collections.abc import Sequence

from pds.server.control.tick_kernel import (
    DampingGains,
    FloatArray,
    PostureGating,
    TankGating,
    TorqueMap,
)

def torque_rows(
    forces: tuple[object, ...],
    wall_offset: Sequence[float] | None,
    rotation_moment: Sequence[float] | None,
    posture_error: FloatArray | None,
    zone_excess: FloatArray | None,
    twist: FloatArray,
    jacobian: FloatArray,
    mass_matrix_inverse: FloatArray,
    gravity: FloatArray,
    dq: FloatArray,
    previous_torque: FloatArray,
    posture_gating: PostureGating | None,
    torque_map: TorqueMap,
) -> tuple[bool, float, FloatArray, FloatArray, FloatArray]: ...
def settle_period(
    components: FloatArray,
    q: FloatArray,
    previous_q: FloatArray,
    potential_before_J: float,
    potential_after_J: float,
    fill_gate: float,
    routed_shares: tuple[float, ...],
    clipping: FloatArray | None,
    has_tank: bool,
) -> tuple[float, float, float]: ...
def kinetic_energy(mass_matrix: FloatArray, dq: FloatArray) -> float: ...
def outside_range(q: FloatArray, low: FloatArray, high: FloatArray) -> bool: ...
def inverse_and_twist(
    mass_matrix: FloatArray, jacobian: FloatArray, dq: FloatArray
) -> tuple[FloatArray, FloatArray]: ...
def passive_ds_forces(
    velocity: FloatArray,
    f: FloatArray,
    f_c: FloatArray,
    f_r: FloatArray,
    lambda_1: float,
    damping: DampingGains | None,
    damping_force: Sequence[float] | None,
    tank: TankGating | None,
) -> tuple[tuple[object, ...], Sequence[float], float, float, float, float]: ...
def quadratic_split(
    e: FloatArray, f: FloatArray, neg_p: FloatArray
) -> tuple[FloatArray, FloatArray, float]: ...
def linear_split(
    x: FloatArray, attractor: FloatArray, a: FloatArray, neg_p: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, float]: ...
def pack_row(row: FloatArray, *pieces: float | Sequence[float] | FloatArray) -> None: ...
def lpv_split(
    x: FloatArray,
    attractor: FloatArray,
    gate_weights: FloatArray,
    a_stack: FloatArray,
    neg_p: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, float]: ...

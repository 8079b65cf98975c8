"""Type stub of the compiled tick kernel (server/control/_tick_kernel.c); tick_kernel.py holds
the Python reference of each function, with its documentation."""

from pds.server.control.tick_kernel import FloatArray, PostureGating

def torque_rows(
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
) -> tuple[bool, float]: ...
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

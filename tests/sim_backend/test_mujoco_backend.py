"""MujocoBackend: the seam's contract, gravity compensation, and external-work bookkeeping."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.sim_backend.errors import (
    BackendError,
    BackendInputError,
    ModelLoadError,
    SimulationDivergedError,
)
from pds.sim_backend.mujoco_backend import DEFAULT_MODEL_PATH, MujocoBackend

Q_READY = np.deg2rad([10.0, 40.0, -20.0, -70.0, 30.0, 50.0, 0.0])
WRENCH = np.array([10.0, -5.0, 8.0, 0.5, 0.3, -0.2])  # [N, N, N, Nm, Nm, Nm]


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture
def backend() -> MujocoBackend:
    sim = MujocoBackend()
    sim.reset(Q_READY)
    return sim


def test_basic_contract(backend: MujocoBackend) -> None:
    assert backend.dof == 7
    assert backend.period_s == pytest.approx(1e-3)
    state = backend.read_state()
    assert state.time_s == 0.0
    np.testing.assert_array_equal(state.q, Q_READY)
    np.testing.assert_array_equal(state.dq, np.zeros(7))
    backend.step()
    assert backend.read_state().time_s == pytest.approx(1e-3)


def test_read_state_returns_copies(backend: MujocoBackend) -> None:
    state = backend.read_state()
    state.q[:] = 1.0
    state.dq[:] = 1.0
    np.testing.assert_array_equal(backend.read_state().q, Q_READY)
    np.testing.assert_array_equal(backend.read_state().dq, np.zeros(7))


def test_zero_torque_falls_under_gravity(backend: MujocoBackend) -> None:
    """Sanity check for the next test: the backend does not compensate gravity itself."""
    for _ in range(100):
        backend.step()
    assert np.abs(backend.read_state().q - Q_READY).max() > 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gravity_compensation_holds_arm_still(robot: RobotModel, seed: int) -> None:
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(0.8 * robot.q_min, 0.8 * robot.q_max)
    sim = MujocoBackend()
    sim.reset(q0)
    drift = 0.0
    for _ in range(1000):  # 1 s
        state = sim.read_state()
        sim.write_torques(robot.compute(state.q, state.dq).gravity_torque)
        sim.step()
        drift = max(drift, float(np.abs(sim.read_state().q - q0).max()))
    assert drift < 1e-6


def test_external_torque_is_jacobian_transpose_wrench(
    backend: MujocoBackend, robot: RobotModel
) -> None:
    np.testing.assert_array_equal(backend.disturbance_joint_torque(), np.zeros(7))
    backend.apply_disturbance_wrench(WRENCH)
    for _ in range(5):
        state = backend.read_state()
        expected = robot.compute(state.q, state.dq).jacobian.T @ WRENCH
        np.testing.assert_allclose(backend.disturbance_joint_torque(), expected, atol=1e-9)
        np.testing.assert_allclose(
            backend.ee_position(), robot.forward_position(state.q), atol=1e-9
        )
        backend.step()


def test_reset_clears_wrench_and_torque(backend: MujocoBackend) -> None:
    backend.apply_disturbance_wrench(WRENCH)
    backend.write_torques(np.full(7, 5.0))
    backend.reset(Q_READY)
    np.testing.assert_array_equal(backend.disturbance_joint_torque(), np.zeros(7))
    # Only gravity acts now: compare with a fresh backend stepping from the same state.
    fresh = MujocoBackend()
    fresh.reset(Q_READY)
    backend.step()
    fresh.step()
    np.testing.assert_array_equal(backend.read_state().q, fresh.read_state().q)


def _run_push(
    sim: MujocoBackend, robot: RobotModel, compensate_gravity: bool, steps: int = 200
) -> tuple[float, float, float, float]:
    """Push a resting arm; return (W_ext, W_ctrl, ΔT, ΔV) [J] summed over `steps` steps."""
    sim.reset(Q_READY)
    sim.apply_disturbance_wrench(WRENCH)
    state = sim.read_state()
    v_start = robot.gravity_potential(state.q)
    work_ext = work_ctrl = 0.0
    for _ in range(steps):
        tau_e = sim.disturbance_joint_torque()
        tau_c = robot.compute(state.q, state.dq).gravity_torque if compensate_gravity else None
        sim.write_torques(np.zeros(7) if tau_c is None else tau_c)
        sim.step()
        nxt = sim.read_state()
        work_ext += float(tau_e @ (nxt.q - state.q))
        if tau_c is not None:
            work_ctrl += float(tau_c @ (nxt.q - state.q))
        state = nxt
    delta_t = robot.kinetic_energy(state.q, state.dq)  # starts from rest
    delta_v = robot.gravity_potential(state.q) - v_start
    assert np.abs(state.q - Q_READY).max() > 0.05  # the push really moved the arm
    return work_ext, work_ctrl, delta_t, delta_v


def test_external_work_equals_kinetic_energy_without_gravity(robot: RobotModel) -> None:
    """No gravity, no controller torque: ΔT = Σ τ_e·Δq exactly up to RK4 error."""
    sim = MujocoBackend()
    sim.model.opt.gravity[:] = 0.0
    work_ext, _, delta_t, _ = _run_push(sim, robot, compensate_gravity=False)
    assert abs(delta_t - work_ext) < 1e-6 * abs(work_ext)


def test_energy_balance_of_gravity_compensated_push(robot: RobotModel) -> None:
    """With gravity and a zero-order-hold g(q_k): ΔT + ΔV = W_ext + W_ctrl to < 1e-6 relative.

    ΔT alone differs from W_ext by ~4e-4 relative here: holding g(q_k) over a step leaves a
    residual Σ(g(q_k)·Δq_k − ΔV_k) ≈ −½ Σ Δq_kᵀ (∂g/∂q) Δq_k, so the audit must book the
    controller's work and the potential, not assume compensation is exact.
    """
    work_ext, work_ctrl, delta_t, delta_v = _run_push(MujocoBackend(), robot, True)
    assert abs(delta_t + delta_v - work_ctrl - work_ext) < 1e-6 * abs(work_ext)


# ---------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda b: b.write_torques(np.zeros(6)), r"write_torques: tau: expected shape \(7,\)"),
        (lambda b: b.write_torques(np.zeros((7, 1))), r"write_torques: tau: .*got \(7, 1\)"),
        (lambda b: b.write_torques("abc"), r"write_torques: tau: not convertible"),
        (
            lambda b: b.write_torques(np.array([0, 0, np.nan, 0, 0, 0, 0])),
            r"write_torques: tau: non-finite entries at indices \[2\]",
        ),
        (
            lambda b: b.apply_disturbance_wrench(np.zeros(3)),
            r"apply_disturbance_wrench: wrench: expected shape \(6,\), got \(3,\)",
        ),
        (
            lambda b: b.apply_disturbance_wrench(np.array([0, 0, 0, 0, np.inf, 0])),
            r"apply_disturbance_wrench: wrench: non-finite entries at indices \[4\]",
        ),
        (lambda b: b.reset(np.zeros(8)), r"reset: q: expected shape \(7,\), got \(8,\)"),
        (lambda b: b.reset(np.zeros(7), np.full(7, np.nan)), r"reset: dq: non-finite"),
        (
            lambda b: b.reset(np.array([0, 0, 0, 2.5, 0, 0, 0])),
            r"reset: q\[3\]=2.5 rad not in joint4 range",
        ),
    ],
)
def test_bad_inputs_raise_backend_error(
    backend: MujocoBackend, call: Callable[[MujocoBackend], None], pattern: str
) -> None:
    with pytest.raises(BackendInputError, match=pattern) as info:
        call(backend)
    assert isinstance(info.value, BackendError)
    assert isinstance(info.value, ValueError)


def test_rejected_input_leaves_state_untouched(backend: MujocoBackend) -> None:
    backend.apply_disturbance_wrench(WRENCH)
    tau_e = backend.disturbance_joint_torque()
    with pytest.raises(BackendError):
        backend.apply_disturbance_wrench(np.full(6, np.nan))
    np.testing.assert_array_equal(backend.disturbance_joint_torque(), tau_e)


def test_bad_model_raises_model_load_error(tmp_path: Path) -> None:
    with pytest.raises(ModelLoadError, match="not found"):
        MujocoBackend(tmp_path / "missing.xml")
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ModelLoadError, match="cannot load"):
        MujocoBackend(broken)
    with pytest.raises(ModelLoadError, match="no site named 'tool'"):
        MujocoBackend(DEFAULT_MODEL_PATH, ee_site="tool")


def test_divergence_raises_instead_of_silent_reset(
    backend: MujocoBackend, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # MuJoCo appends its instability warning to MUJOCO_LOG.TXT in the working directory.
    monkeypatch.chdir(tmp_path)
    backend.write_torques(np.full(7, 1e300))
    with pytest.raises(SimulationDivergedError, match="not finite"):
        for _ in range(10):
            backend.step()


def test_rk4_free_swing_conserves_energy(robot: RobotModel) -> None:
    """10 s of unactuated swinging under gravity: |ΔE| < 1e-5 J (semi-implicit Euler: ~7 J).

    Limits are disabled for this run: the limit constraint is dissipative by design.
    """
    sim = MujocoBackend()
    sim.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    sim.reset(np.deg2rad([10.0, 60.0, -20.0, -70.0, 30.0, 50.0, 0.0]))

    def energy() -> float:
        state = sim.read_state()
        return robot.kinetic_energy(state.q, state.dq) + robot.gravity_potential(state.q)

    e_start = energy()
    worst = 0.0
    peak_kinetic = 0.0
    for k in range(10_000):
        sim.step()
        if k % 100 == 99:
            worst = max(worst, abs(energy() - e_start))
            state = sim.read_state()
            peak_kinetic = max(peak_kinetic, robot.kinetic_energy(state.q, state.dq))
    assert peak_kinetic > 50.0  # it really swung
    assert worst < 1e-5

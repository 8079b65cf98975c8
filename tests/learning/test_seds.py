"""SEDS: the MSE fit under SEDS's conditions, its certificate (P = I) checked as stored, and the
LASA ds_motion_generator file it writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import approx_fprime

from pds.protocol.ds import SEDSSpec
from pds.server.control.ds_factory import build_ds
from pds.server.learning import linear, seds
from pds.server.learning.model import (
    Demonstration,
    DemonstrationSet,
    FloatArray,
    LearnedDS,
    LearningError,
)
from tests.learning.fits import rk4_end, velocity_rmse
from tests.learning.lasa import lasa_set

SHAPES = ("CShape", "Sine")
RMSE_BOUND = 0.35
"""SEDS's velocity RMSE is below 0.35 × RMS ‖ẋ‖ on these shapes (measured 0.26 on CShape, 0.19
on Sine) and below 0.6 × the linear baseline's."""


def local_matrices(spec: SEDSSpec) -> FloatArray:
    """A_k = Σ_ẋx,k Σ_xx,k⁻¹ from the stored covariances, shape (K, M, M)."""
    m = spec.dim
    sigma = np.array(spec.covariances)
    return np.linalg.solve(sigma[:, :m, :m], sigma[:, :m, m:]).transpose(0, 2, 1)


@pytest.fixture(scope="module", params=SHAPES)
def fitted(request: pytest.FixtureRequest) -> tuple[DemonstrationSet, LearnedDS]:
    demos = lasa_set(request.param, demos=7, stride=20)
    return demos, seds.learn(demos)


@pytest.mark.parametrize(("k", "d"), [(3, 2), (2, 3)])
def test_seds_objective_gradient_matches_finite_differences(k: int, d: int) -> None:
    rng = np.random.default_rng(k * 10 + d)
    layout = seds._Layout(k, d)
    e, v = rng.normal(size=(40, d)), rng.normal(size=(40, d))
    theta = 0.5 * rng.normal(size=layout.size)
    _, grad = seds._objective(theta, layout, e, v, 0.01)
    numeric = approx_fprime(theta, lambda t: seds._objective(t, layout, e, v, 0.01)[0], 1e-7)
    np.testing.assert_allclose(grad, numeric, atol=1e-5 * np.max(np.abs(grad)))


def test_seds_parametrisation_keeps_the_contraction_margin() -> None:
    rng = np.random.default_rng(1)
    ell = np.tril(rng.normal(size=(5, 3, 3)))
    w = np.triu(rng.normal(size=(5, 3, 3)), 1)
    a = seds._stable_matrices(ell, w, 0.5 * 0.2)
    assert np.linalg.eigvalsh(a + a.transpose(0, 2, 1)).max() <= -0.2 + 1e-12


def test_seds_certificate_holds_on_the_stored_parameters(
    fitted: tuple[DemonstrationSet, LearnedDS],
) -> None:
    _, learned = fitted
    spec = learned.spec
    assert isinstance(spec, SEDSSpec)
    cert = learned.certificate
    assert cert.holds and cert.kind == "quadratic_lyapunov" and np.eye(2).tolist() == cert.P
    a = local_matrices(spec)
    measured = float(np.linalg.eigvalsh(a + a.transpose(0, 2, 1)).max())
    assert cert.worst_eigenvalue == pytest.approx(measured)
    assert measured <= -cert.epsilon
    mu = np.array(spec.means)
    b = mu[:, 2:] - np.einsum("kij,kj->ki", a, mu[:, :2])
    assert np.max(np.abs(b)) < 1e-9 * np.max(np.abs(mu[:, 2:]))
    bic = learned.details["bic"]
    assert learned.components == spec.n_components == min(bic, key=bic.get)
    assert sorted(bic) == list(range(1, seds.DEFAULT_MAX_COMPONENTS + 1))


def test_seds_rmse_beats_the_bound_and_the_linear_baseline(
    fitted: tuple[DemonstrationSet, LearnedDS],
) -> None:
    demos, learned = fitted
    rmse, scale = velocity_rmse(learned, demos)
    assert rmse < RMSE_BOUND * scale
    baseline, _ = velocity_rmse(linear.learn(demos), demos)
    assert rmse < 0.6 * baseline
    assert learned.details["train_rmse"] < learned.details["initial_train_rmse"]


def test_seds_rollouts_from_each_start_reach_the_attractor(
    fitted: tuple[DemonstrationSet, LearnedDS],
) -> None:
    demos, learned = fitted
    for demo in demos.demonstrations:
        start = demo.positions[0]
        end = rk4_end(learned, start, 3.0 * (demo.times[-1] - demo.times[0]))
        assert np.linalg.norm(end - demos.attractor) < 1e-3 * np.linalg.norm(start)


def test_seds_yaml_round_trips_through_from_seds_file(
    fitted: tuple[DemonstrationSet, LearnedDS], tmp_path: Path
) -> None:
    _, learned = fitted
    path = seds.write_seds_yaml(learned, tmp_path / "seds.yml")
    loaded = SEDSSpec.from_seds_file(path)
    assert loaded == learned.spec
    assert seds.verify(loaded, learned.certificate.epsilon).holds
    x = np.array([0.01, -0.02])
    np.testing.assert_array_equal(
        build_ds(loaded).evaluate(x).f, build_ds(learned.spec).evaluate(x).f
    )


def test_seds_learns_in_3d_about_a_given_attractor() -> None:
    planar = lasa_set("Sine", demos=4, stride=20)
    rotation = np.array([[1.0, 0.0], [0.0, 0.6], [0.0, 0.8]])  # the plane tilted about x
    attractor = np.array([0.5, 0.0, 0.3])
    demos = DemonstrationSet(
        demonstrations=tuple(
            Demonstration(d.times, d.positions @ rotation.T + attractor, d.velocities @ rotation.T)
            for d in planar.demonstrations
        ),
        attractor=attractor,
        name="Sine 3-D",
    )
    stages: list[tuple[float, str]] = []
    learned = seds.learn(demos, components=4, progress=lambda f, s: stages.append((f, s)))
    fractions = [f for f, _ in stages]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert learned.certificate.holds and learned.spec.dim == 3 and learned.components == 4
    start = demos.demonstrations[0].positions[0]
    end = rk4_end(learned, start, 3.0 * demos.demonstrations[0].times[-1])
    assert np.linalg.norm(end - attractor) < 1e-3 * np.linalg.norm(start - attractor)


def test_seds_rejects_a_component_that_is_not_stable(monkeypatch: pytest.MonkeyPatch) -> None:
    stable = seds._stable_matrices

    def one_unstable(ell: FloatArray, w: FloatArray, half_margin: float) -> FloatArray:
        a = stable(ell, w, half_margin)
        a[0] = np.eye(a.shape[1])
        return a

    monkeypatch.setattr(seds, "_stable_matrices", one_unstable)
    with pytest.raises(LearningError, match="seds: the learned GMM is not a valid SEDS model"):
        seds.learn(lasa_set("CShape", demos=3, stride=20), components=2, max_iterations=5)


def test_seds_rejects_a_component_inside_the_margin(monkeypatch: pytest.MonkeyPatch) -> None:
    stable = seds._stable_matrices

    def one_inside(ell: FloatArray, w: FloatArray, half_margin: float) -> FloatArray:
        a = stable(ell, w, half_margin)
        a[0] = -0.5 * half_margin * np.eye(a.shape[1])  # A + Aᵀ = −0.505 ε I: stable, not ≼ −εI
        return a

    monkeypatch.setattr(seds, "_stable_matrices", one_inside)
    with pytest.raises(LearningError, match=r"fails SEDS's conditions: .*needs ≤ −ε = -0.1 "):
        seds.learn(lasa_set("CShape", demos=3, stride=20), components=2, max_iterations=5)


def _one_component(a: FloatArray, mu_x: FloatArray, mu_v: FloatArray) -> SEDSSpec:
    sigma_xx = np.eye(2) * 1e-4
    sigma_vx = a @ sigma_xx
    sigma = np.block([[sigma_xx, sigma_vx.T], [sigma_vx, sigma_vx @ a.T + 1e-6 * np.eye(2)]])
    return SEDSSpec(
        priors=[1.0],
        means=[[*mu_x, *mu_v]],
        covariances=[sigma.tolist()],
        attractor=[0.0, 0.0],
    )


def test_seds_verify_catches_a_missed_margin_and_an_equilibrium_off_x_star() -> None:
    a = np.array([[-0.01, 0.0], [0.0, -1.0]])
    mu_x = np.array([0.01, 0.02])
    good = seds.verify(_one_component(-np.eye(2), mu_x, -mu_x), 0.05)
    assert good.holds
    weak = seds.verify(_one_component(a, mu_x, a @ mu_x), 0.05)
    assert not weak.holds and weak.worst_eigenvalue == pytest.approx(-0.02)
    # b_k = 3e-6 μ_ẋ,k: within pds's loader tolerance (1e-5), not within the learner's (1e-6).
    shifted = seds.verify(_one_component(-np.eye(2), mu_x, -mu_x * (1.0 + 3e-6)), 0.05)
    assert not shifted.holds and shifted.worst_eigenvalue == pytest.approx(-2.0)
    assert shifted.details["equilibrium_residual_per_component"][0] > 0.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"epsilon": 0.0}, "epsilon: expected a margin > 0"),
        ({"components": 0}, "components: expected K in 1…64, got 0"),
        ({"max_components": 100}, "max_components: expected 1…64, got 100"),
        ({"components": 8}, "expected at least 160 samples for K = 8 in 2-D, got 50"),
    ],
)
def test_seds_rejects_bad_options(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(LearningError, match=message):
        seds.learn(lasa_set("CShape", demos=1, stride=20), **kwargs)


def test_seds_rejects_a_set_that_stays_at_the_attractor() -> None:
    times = np.linspace(0.0, 1.0, 200)
    still = np.zeros((200, 2))
    demos = DemonstrationSet((Demonstration(times, still, still),), np.zeros(2), "still")
    with pytest.raises(LearningError, match="still: the set never moves"):
        seds.learn(demos)

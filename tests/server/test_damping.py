"""The damping matrix: the paper's D where f is defined, smooth where it is not."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pds.server.control.damping import DampingMatrix


def _paper_matrix(f: np.ndarray, lambdas: np.ndarray) -> np.ndarray:
    """D = λ_2 I + (λ_1 − λ_2) e_1 e_1ᵀ, valid when λ_2 = … = λ_N."""
    e1 = f / np.linalg.norm(f)
    return lambdas[1] * np.eye(f.size) + (lambdas[0] - lambdas[1]) * np.outer(e1, e1)


@pytest.mark.parametrize("dim", [2, 3, 5])
def test_equal_orthogonal_eigenvalues_give_the_exact_basis_free_matrix(dim: int) -> None:
    rng = np.random.default_rng(dim)
    lambdas = np.array([20.0] + [200.0] * (dim - 1))
    damping = DampingMatrix(lambdas, flow_speed_epsilon=1e-3)
    for _ in range(50):
        f = rng.normal(size=dim) * rng.uniform(0.01, 2.0)
        d = damping.matrix(f)
        np.testing.assert_allclose(d, _paper_matrix(f, lambdas), atol=1e-12)
        np.testing.assert_allclose(d @ f, lambdas[0] * f, atol=1e-12)


def test_distinct_eigenvalues_have_f_as_first_eigenvector_and_a_continuous_basis() -> None:
    lambdas = np.array([10.0, 100.0, 300.0])
    damping = DampingMatrix(lambdas, flow_speed_epsilon=1e-3)
    previous = None
    for t in np.linspace(0.0, 4 * np.pi, 4000):
        f = np.array([np.cos(t), np.sin(t), 0.3 * np.sin(0.5 * t)])
        d = damping.matrix(f)
        np.testing.assert_allclose(d @ f, lambdas[0] * f, atol=1e-9)
        np.testing.assert_allclose(np.linalg.eigvalsh(d), np.sort(lambdas), atol=1e-9)
        if previous is not None:
            assert np.abs(d - previous).max() < 2.0  # the field turns 3 mrad per sample
        previous = d


@pytest.mark.parametrize("lambdas", [[20.0, 200.0, 200.0], [10.0, 100.0, 300.0]])
def test_matrix_is_continuous_through_the_attractor(lambdas: list[float]) -> None:
    damping = DampingMatrix(np.array(lambdas), flow_speed_epsilon=1e-3)
    direction = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    speeds = np.linspace(-3e-3, 3e-3, 6001)  # f passes through zero and flips direction
    matrices = [damping.matrix(s * direction) for s in speeds]
    jumps = [np.abs(b - a).max() for a, b in itertools.pairwise(matrices)]
    assert max(jumps) < 2.0  # ≪ the eigenvalue gap: no jump, a smooth blend
    rest = np.mean(lambdas[1:])
    np.testing.assert_allclose(damping.matrix(np.zeros(3)), rest * np.eye(3))


def test_matrix_is_positive_semidefinite() -> None:
    rng = np.random.default_rng(0)
    damping = DampingMatrix(np.array([0.0, 5.0, 50.0]), flow_speed_epsilon=1e-3)
    for _ in range(200):
        d = damping.matrix(rng.normal(size=3) * 10 ** rng.uniform(-5, 0))
        np.testing.assert_allclose(d, d.T, atol=1e-12)
        assert np.linalg.eigvalsh(d).min() > -1e-9


def test_negative_eigenvalues_are_refused() -> None:
    with pytest.raises(ValueError, match="lambdas"):
        DampingMatrix(np.array([1.0, -1.0, 1.0]), flow_speed_epsilon=1e-3)


@pytest.mark.parametrize("lambdas", [[20.0, 200.0, 200.0], [10.0, 100.0, 300.0]])
def test_force_equals_minus_matrix_times_velocity(lambdas: list[float]) -> None:
    rng = np.random.default_rng(7)
    damping = DampingMatrix(np.array(lambdas), flow_speed_epsilon=1e-3)
    reference = DampingMatrix(np.array(lambdas), flow_speed_epsilon=1e-3)
    for _ in range(200):
        f = rng.normal(size=3) * 10 ** rng.uniform(-4.5, 0)
        velocity = rng.normal(size=3)
        np.testing.assert_allclose(
            damping.force(f, velocity), -(reference.matrix(f) @ velocity), atol=1e-10
        )

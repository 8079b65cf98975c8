"""The LPV-DS learner: the direction-respecting mixture, the P-QLF, the SDP, the certificate and
its failures, the YAML writer, on LASA shapes and on strokes built here."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from threadpoolctl import threadpool_limits

from pds.protocol.ds import LPVDSSpec
from pds.server.control.ds_factory import build_ds
from pds.server.learning import lpvds
from pds.server.learning.lpvds import SDPSolution, learn, lpvds_velocities, write_lpvds_yaml
from pds.server.learning.lyapunov import fit_pqlf
from pds.server.learning.mixture import fit_mixture
from pds.server.learning.model import (
    Demonstration,
    DemonstrationSet,
    LearnedDS,
    LearningError,
)

from .lasa import lasa_set

SHAPES = ("CShape", "Sine", "Angle")
STRIDE = 15
RMSE_BOUND = 0.45
"""Velocity RMSE on the demonstrations over their mean speed. LPV-DS cannot follow the start of
a stroke (f ∝ x − x* is not 0 where the hand starts from rest) nor the spread between the 7
demonstrations; these three shapes measure 0.25–0.36 here."""
ROLLOUT_HORIZON = 6.0
"""Rollouts run for this many median demonstration durations T."""
ROLLOUT_TOLERANCE = 0.01
"""A rollout has reached x* when it is within this fraction of the data's size L."""


@pytest.fixture(scope="module", params=SHAPES)
def shape(request: pytest.FixtureRequest) -> tuple[DemonstrationSet, LearnedDS]:
    demos = lasa_set(request.param, stride=STRIDE)
    return demos, learn(demos)


def _arrays(spec: LPVDSSpec) -> list[np.ndarray]:
    return [
        np.array(v) for v in (spec.priors, spec.means, spec.covariances, spec.A, spec.attractor)
    ]


def _rollout(spec: LPVDSSpec, starts: np.ndarray, duration: float, steps: int) -> np.ndarray:
    """RK4 of ẋ = f(x) from each start (rows), for `duration` [s]; the end points."""
    arrays = _arrays(spec)
    h = duration / steps
    x = starts.copy()
    with threadpool_limits(limits=1):  # tiny matrices: BLAS threads only contend
        for _ in range(steps):
            x = _rk4_step(x, h, arrays)
    return x


def _rk4_step(x: np.ndarray, h: float, arrays: list[np.ndarray]) -> np.ndarray:
    k1 = lpvds_velocities(x, *arrays)
    k2 = lpvds_velocities(x + 0.5 * h * k1, *arrays)
    k3 = lpvds_velocities(x + 0.5 * h * k2, *arrays)
    k4 = lpvds_velocities(x + h * k3, *arrays)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _strokes(offset: float, speed: float = 0.1) -> DemonstrationSet:
    """Two straight strokes 2·offset apart through the same region, in opposite directions
    along x, each ending at its own end (the attractor is not used by the mixture)."""
    times = np.linspace(0.0, 2.0, 101)
    forward = np.column_stack([-0.1 + speed * times, np.full_like(times, offset)])
    backward = np.column_stack([0.1 - speed * times, np.full_like(times, -offset)])
    velocity = np.tile([speed, 0.0], (times.size, 1))
    return DemonstrationSet(
        demonstrations=(
            Demonstration(times, forward, velocity),
            Demonstration(times, backward, -velocity),
        ),
        attractor=np.zeros(2),
        name="opposite strokes",
    )


def test_learned_lasa_shape_is_certified(shape: tuple[DemonstrationSet, LearnedDS]) -> None:
    _, learned = shape
    cert = learned.certificate
    assert learned.method == "lpvds" and cert.holds and cert.kind == "quadratic_lyapunov"
    assert cert.worst_eigenvalue is not None and cert.worst_eigenvalue <= -cert.epsilon
    assert cert.solver_status == "optimal"
    P = np.array(cert.P)
    assert np.all(np.linalg.eigvalsh(P) > 0.0)
    for a_k in np.array(learned.spec.A):
        assert np.linalg.eigvalsh(a_k.T @ P + P @ a_k).max() <= -cert.epsilon
    assert 1 <= learned.components <= 10


def test_learned_lasa_shape_fits_the_velocities(shape: tuple[DemonstrationSet, LearnedDS]) -> None:
    demos, learned = shape
    positions, velocities = demos.stacked()
    predicted = lpvds_velocities(positions, *_arrays(learned.spec))
    rmse = np.sqrt(np.mean(np.sum((predicted - velocities) ** 2, axis=1)))
    assert rmse == pytest.approx(learned.details["velocity_rmse"])
    assert rmse / np.mean(np.linalg.norm(velocities, axis=1)) < RMSE_BOUND


def test_rollouts_from_each_demonstration_start_reach_the_attractor(
    shape: tuple[DemonstrationSet, LearnedDS],
) -> None:
    demos, learned = shape
    starts = np.array([d.positions[0] for d in demos.demonstrations])
    duration = ROLLOUT_HORIZON * learned.details["time_scale_s"]
    ends = _rollout(learned.spec, starts, duration, steps=600)
    distance = np.linalg.norm(ends - demos.attractor, axis=1)
    assert distance.max() < ROLLOUT_TOLERANCE * learned.details["length_scale_m"]


def test_learned_spec_runs_in_the_controllers_evaluator(
    shape: tuple[DemonstrationSet, LearnedDS],
) -> None:
    demos, learned = shape
    ds = build_ds(learned.spec)
    np.testing.assert_allclose(ds.evaluate(demos.attractor).f, 0.0, atol=1e-15)
    positions, _ = demos.stacked()
    expected = lpvds_velocities(positions[::20], *_arrays(learned.spec))
    got = np.array([ds.evaluate(x).f for x in positions[::20]])
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


def test_yaml_file_reads_back_the_same_spec(
    shape: tuple[DemonstrationSet, LearnedDS], tmp_path: Path
) -> None:
    _, learned = shape
    path = write_lpvds_yaml(learned, tmp_path / "learned.yml")
    assert LPVDSSpec.from_lpvds_file(path) == learned.spec
    data = yaml.safe_load(path.read_text())
    k, m = learned.components, learned.spec.dim
    assert data["K"] == k and data["M"] == m and len(data["A"]) == k * m * m
    np.testing.assert_array_equal(np.array(data["P"]).reshape(m, m).T, learned.certificate.P)


def test_mixture_keeps_opposite_strokes_apart() -> None:
    positions, velocities = _strokes(offset=0.002).stacked()
    mixture = fit_mixture(positions, velocities, k_max=6)
    for k in range(mixture.n_components):
        directions = np.sign(velocities[mixture.labels == k, 0])
        assert directions.size > 0 and np.all(directions == directions[0])
    # a mixture on the positions alone mixes them: the check above can fail
    blind = fit_mixture(positions, velocities, k_max=6, direction_weight=0.0)
    mixed = [
        np.unique(np.sign(velocities[blind.labels == k, 0])).size for k in range(blind.n_components)
    ]
    assert max(mixed) == 2


def test_pqlf_is_no_worse_than_identity_and_spd() -> None:
    positions, velocities = lasa_set("CShape", stride=STRIDE).stacked()
    fit = fit_pqlf(positions, velocities, np.zeros(2))
    assert fit.violations <= fit.violations_identity
    assert fit.violations_identity > 0.2  # CShape moves away from x* in the Euclidean norm
    assert np.trace(fit.P) == pytest.approx(2.0)
    assert np.linalg.eigvalsh(fit.P).min() >= 0.1 - 1e-6


def test_pqlf_rejects_a_set_with_no_usable_sample() -> None:
    positions = np.zeros((10, 2))
    with pytest.raises(LearningError, match="no sample is away from x"):
        fit_pqlf(positions, np.ones((10, 2)), np.zeros(2))


def test_mixture_rejects_a_set_that_does_not_move() -> None:
    with pytest.raises(LearningError, match="do not move"):
        fit_mixture(np.ones((20, 2)), np.ones((20, 2)))


def test_identity_option_gives_p_equal_to_identity_and_reports_progress() -> None:
    seen: list[tuple[float, str]] = []
    learned = learn(
        lasa_set("Angle", stride=20),
        lyapunov="identity",
        progress=lambda fraction, stage: seen.append((fraction, stage)),
    )
    assert learned.certificate.holds and learned.certificate.P == [[1.0, 0.0], [0.0, 1.0]]
    fractions = [fraction for fraction, _ in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and seen[-1] == (1.0, "done")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"lyapunov": "sos"}, "expected 'pqlf' or 'identity'"),
        ({"epsilon_rel": 0.0}, "epsilon_rel: expected a finite number > 0"),
        ({"k_max": 0}, "k_max must be a whole number ≥ 1"),
    ],
)
def test_bad_options_are_rejected(options: dict[str, object], message: str) -> None:
    with pytest.raises(LearningError, match=message):
        learn(lasa_set("Angle", stride=20), **options)  # type: ignore[arg-type]


def _forced(A: np.ndarray | None, status: str) -> Callable[..., SDPSolution]:
    def solve(*args: object, **kwargs: object) -> SDPSolution:
        return SDPSolution(A, "CLARABEL", status, 0.0)

    return solve


@pytest.mark.parametrize(
    ("A", "status", "message"),
    [
        # Hurwitz, but A + Aᵀ is indefinite: with P = I, V grows along some directions
        (np.array([[-1.0, 10.0], [0.0, -1.0]]), "optimal", "certificate fails"),
        # a good A_k, but the solver did not say optimal
        (-np.eye(2), "optimal_inaccurate", "certificate fails.*optimal_inaccurate"),
        (np.array([[1.0, 0.0], [0.0, -1.0]]), "optimal", "not a valid LPV-DS"),
        (None, "infeasible", "the SDP gave no solution.*infeasible"),
    ],
)
def test_failed_solve_or_certificate_raises_and_writes_nothing(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    A: np.ndarray | None,
    status: str,
    message: str,
) -> None:
    demos = lasa_set("Angle", stride=20)
    forced = None if A is None else np.repeat(A[None], 2, axis=0) / demos.median_duration("lpvds")
    monkeypatch.setattr(lpvds, "_solve_sdp", _forced(forced, status))
    target = tmp_path / "learned.yml"
    with pytest.raises(LearningError, match=message):
        write_lpvds_yaml(learn(demos, lyapunov="identity", k_max=2, bic_tolerance=0.0), target)
    assert list(tmp_path.iterdir()) == []


def test_epsilon_beyond_the_solved_margin_fails_the_certificate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The certificate checks ε itself, not the solver: a solve asked for less than ε fails."""
    monkeypatch.setattr(lpvds, "SOLVE_MARGIN", 0.5)
    with pytest.raises(LearningError, match=r"certificate fails: max_k λ_max"):
        learn(lasa_set("Angle", stride=20), k_max=3)


def test_scs_is_the_fallback_when_clarabel_fails() -> None:
    learned = learn(lasa_set("Angle", stride=20), k_max=3, solvers=("NO_SUCH_SOLVER", "SCS"))
    assert learned.certificate.holds and learned.certificate.solver == "SCS"


def test_learns_a_certified_3d_model_in_the_arms_workspace() -> None:
    """Angle lifted into a tilted plane around x* = (0.5, 0, 0.4) m, as the arm's tasks run."""
    flat = lasa_set("Angle", stride=20)
    attractor = np.array([0.5, 0.0, 0.4])
    basis = np.array([[1.0, 0.0, 0.0], [0.0, 0.8, 0.6]])  # two orthonormal rows
    lifted = DemonstrationSet(
        demonstrations=tuple(
            Demonstration(d.times, attractor + d.positions @ basis, d.velocities @ basis)
            for d in flat.demonstrations
        ),
        attractor=attractor,
        name="Angle 3-D",
    )
    learned = learn(lifted, k_max=6)
    assert learned.certificate.holds and learned.spec.dim == 3
    np.testing.assert_allclose(build_ds(learned.spec).evaluate(attractor).f, 0.0, atol=1e-15)
    _, velocities = lifted.stacked()
    assert learned.details["velocity_rmse"] / np.mean(np.linalg.norm(velocities, axis=1)) < 0.45

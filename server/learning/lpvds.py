"""LPV-DS learned from demonstrations (Figueroa & Billard 2018; the pipeline of ds-opt), with open
solvers: f(x) = Σ_k γ_k(x) A_k (x − x*).

1. The gate γ: a direction-respecting Gaussian mixture on the positions, K by BIC
   (`pds.server.learning.mixture`).
2. The Lyapunov matrix P: the P-QLF fitted to the data, or P = I
   (`pds.server.learning.lyapunov`).
3. The A_k by one SDP, in the data's own units (positions over L, the data's size; times over
   T, the median duration of a demonstration, so that A_k T and the residuals are O(1)):

       minimise   (1/N) Σ_i ‖ẋ_i − Σ_k γ_k(x_i) A_k (x_i − x*)‖²  (+ a 1e-6 ridge)
       subject to A_kᵀP + P A_k ≼ −ε_solve I   for every k.

   The residual is linear in B = [A_1 … A_K] (d × Kd): Σ_k γ_ik A_k e_i = B w_i with
   w_i = γ_i ⊗ e_i, so with W = [w_iᵀ] (N × Kd), V = [ẋ_iᵀ] and C Cᵀ = WᵀW + λI (Cholesky),
   the objective is ‖B C − VᵀW C⁻ᵀ‖²_F / N up to a constant: the SDP's size is K d² unknowns,
   K LMIs of size d and one d × Kd residual, whatever the number of samples (no subsampling).
4. The certificate, recomputed from the spec as it is stored: P ≻ 0, every A_k Hurwitz and
   max_k λ_max(A_kᵀP + P A_k) ≤ −ε; otherwise LearningError and no model.

ε = `epsilon_rel` / T [1/s] (0.1 / T by default; ds-opt uses ε = 1e-3 in its units): a strict
margin that survives the solver's tolerance (≈ 1e-8 relative) and the float round trip of a
file; the solver is asked for 2ε so that the stored parameters still meet ε. Why 0.1 and not
1e-3: `pds bench learn` on the 30 LASA shapes (docs/learning.md, "Benchmark"). With 1e-3 a
component can be nearly neutral (an eigenvalue of −0.0003 1/s on CShape), and at seed 0 6 of 30
shapes had a rollout that did not reach x* within the metrics' horizons; 0.1 left 2 (CShape,
Leaf_1) for a median velocity RMSE of 7.00 mm/s against 6.85. Larger margins are not better:
0.2 and 0.3 fail a rollout of CShape taken every 15th sample (tests/learning/test_lpvds.py),
which 1e-3 and 0.1 pass, and 0.5 passed all 30 shapes but raised the RMSE of a 3-D Angle over
its mean speed from 0.34 to 0.52 (0.36 at 0.1) and doubled Leaf_1's and Line's.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cvxpy as cp
import numpy as np
import yaml
from pydantic import ValidationError
from threadpoolctl import threadpool_limits

from pds.protocol.ds import LPVDSSpec
from pds.server.learning.lyapunov import LyapunovFit, fit_pqlf, identity
from pds.server.learning.mixture import (
    BIC_TOLERANCE,
    DIRECTION_WEIGHT,
    fit_mixture,
    responsibilities,
)
from pds.server.learning.model import (
    Certificate,
    DemonstrationSet,
    FloatArray,
    LearnedDS,
    LearningError,
    Progress,
    no_progress,
)

__all__ = ["EPSILON_REL", "SDPSolution", "learn", "lpvds_velocities", "write_lpvds_yaml"]

EPSILON_REL = 0.1
"""ε T: the certificate's margin in units of the demonstrations' time scale T (the module's
docstring says why 0.1)."""
SOLVE_MARGIN = 2.0
"""The SDP is asked for A_kᵀP + P A_k ≼ −SOLVE_MARGIN·ε I; the certificate checks −ε."""
RIDGE = 1e-6
"""λ relative to the mean diagonal of WᵀW: keeps a component with little weight determined."""
SOLVERS = ("CLARABEL", "SCS")
"""Tried in order; the next one only if the previous raised or did not end optimal."""


@dataclass(frozen=True)
class SDPSolution:
    """What the SDP returned.

    Attributes:
        A: the A_k [1/s], (K, d, d), or None if the solver gave none.
        solver: the solver's name.
        status: what it said ("optimal", "infeasible", "error: …").
        solve_time_s: its wall time [s].
        figures: the SDP's size (unknowns, LMIs, their size, samples).
    """

    A: FloatArray | None
    solver: str
    status: str
    solve_time_s: float
    figures: dict[str, int] = field(default_factory=dict)


def lpvds_velocities(
    positions: FloatArray,
    priors: FloatArray,
    means: FloatArray,
    covariances: FloatArray,
    A: FloatArray,
    attractor: FloatArray,
) -> FloatArray:
    """f(x_i) = Σ_k γ_k(x_i) A_k (x_i − x*), (N, d) [m/s], for positions (N, d) [m]."""
    gamma = responsibilities(positions, priors, means, covariances)
    return np.einsum("nk,kij,nj->ni", gamma, A, positions - attractor)


def _solve_sdp(
    gamma: FloatArray,
    errors: FloatArray,
    velocities: FloatArray,
    P: FloatArray,
    epsilon: float,
    scales: tuple[float, float],
    solvers: tuple[str, ...],
) -> SDPSolution:
    """The module's SDP on γ (N, K), errors x_i − x* (N, d) [m] and velocities (N, d) [m/s],
    solved in the units `scales` = (L [m], T [s]); the first of `solvers` that ends optimal,
    else the last attempt. The A_k returned are in 1/s."""
    length, duration = scales
    errors, velocities = errors / length, velocities * duration / length
    epsilon_scaled = epsilon * duration
    n, d = errors.shape
    k = gamma.shape[1]
    w = (gamma[:, :, None] * errors[:, None, :]).reshape(n, k * d)
    gram = w.T @ w / n
    gram += RIDGE * max(float(np.trace(gram)) / (k * d), 1e-12) * np.eye(k * d)
    chol = np.linalg.cholesky(gram)
    target = np.linalg.solve(chol, (w.T @ velocities / n)).T  # VᵀW C⁻ᵀ / N, (d, Kd)
    blocks = [cp.Variable((d, d)) for _ in range(k)]
    lmis = [cp.Variable((d, d), symmetric=True) for _ in range(k)]
    constraints = []
    for a_k, q_k in zip(blocks, lmis, strict=True):
        constraints += [
            q_k == a_k.T @ P + P @ a_k,
            q_k << -SOLVE_MARGIN * epsilon_scaled * np.eye(d),
        ]
    problem = cp.Problem(
        cp.Minimize(cp.sum_squares(cp.hstack(blocks) @ chol - target)), constraints
    )
    figures = {"unknowns": k * d * d, "lmis": k, "lmi_size": d, "samples": n}
    last = SDPSolution(None, solvers[-1], "not run", 0.0, figures)
    for solver in solvers:
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():  # "may be inaccurate": the status says it, below
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=solver)
        except cp.SolverError as exc:
            last = SDPSolution(None, solver, f"error: {exc}", time.perf_counter() - start, figures)
            continue
        elapsed = time.perf_counter() - start
        values = [np.asarray(b.value, dtype=np.float64) for b in blocks if b.value is not None]
        stacked = np.stack(values) / duration if len(values) == k else None
        last = SDPSolution(stacked, solver, str(problem.status), elapsed, figures)
        if problem.status == cp.OPTIMAL and stacked is not None:
            break
    return last


def _certify(spec: LPVDSSpec, P: FloatArray, epsilon: float, solution: SDPSolution) -> Certificate:
    """The quadratic-Lyapunov certificate, measured on `spec`'s stored A_k and `P`."""
    a = np.array(spec.A, dtype=np.float64)
    p_eigs = np.linalg.eigvalsh(P)
    lmi_eigs = [float(np.linalg.eigvalsh(a_k.T @ P + P @ a_k).max()) for a_k in a]
    real_parts = [float(np.linalg.eigvals(a_k).real.max()) for a_k in a]
    worst = max(lmi_eigs)
    holds = (
        solution.status == cp.OPTIMAL
        and bool(np.all(P == P.T))
        and float(p_eigs.min()) > 0.0
        and max(real_parts) < 0.0
        and worst <= -epsilon
    )
    return Certificate(
        kind="quadratic_lyapunov",
        holds=holds,
        P=P.tolist(),
        epsilon=epsilon,
        worst_eigenvalue=worst,
        solver=solution.solver,
        solver_status=solution.status,
        details={
            "lmi_max_eigenvalues": lmi_eigs,
            "A_max_real_eigenvalues": real_parts,
            "P_eigenvalues": p_eigs.tolist(),
        },
    )


def learn(
    demos: DemonstrationSet,
    *,
    progress: Progress = no_progress,
    lyapunov: Literal["pqlf", "identity"] = "pqlf",
    k_max: int = 10,
    direction_weight: float = DIRECTION_WEIGHT,
    epsilon_rel: float = EPSILON_REL,
    seed: int = 0,
    bic_tolerance: float = BIC_TOLERANCE,
    solvers: tuple[str, ...] = SOLVERS,
) -> LearnedDS:
    """An LPV-DS fitted to `demos`, with its verified certificate.

    Args:
        demos: a checked set of d = 2 or 3 dimensional demonstrations.
        progress: called with (fraction, stage).
        lyapunov: "pqlf" (P fitted to the data) or "identity" (P = I).
        k_max: the most mixture components tried by the BIC.
        direction_weight: β of the direction-respecting mixture.
        epsilon_rel: ε T, the certificate's margin in units of the time scale T.
        seed: the mixture's random state.
        bic_tolerance: how near the lowest BIC the chosen K's must be (a fraction of the drop).
        solvers: the SDP solvers, tried in order.

    Raises:
        LearningError: a bad option, a failed solve, or a certificate that does not hold (the
            message carries the figures).

    BLAS runs on one thread here: every matrix is at most Kd × Kd, and OpenBLAS's threads on a
    busy machine made the mixture's EM ten times slower (4.3 s against 0.46 s on LASA Sine, all
    7000 samples, on the 2-core machine).
    """
    with threadpool_limits(limits=1):
        return _learn(
            demos,
            progress=progress,
            lyapunov=lyapunov,
            k_max=k_max,
            direction_weight=direction_weight,
            epsilon_rel=epsilon_rel,
            seed=seed,
            bic_tolerance=bic_tolerance,
            solvers=solvers,
        )


def _learn(
    demos: DemonstrationSet,
    *,
    progress: Progress,
    lyapunov: str,
    k_max: int,
    direction_weight: float,
    epsilon_rel: float,
    seed: int,
    bic_tolerance: float,
    solvers: tuple[str, ...],
) -> LearnedDS:
    """`learn`, inside its BLAS thread limit."""
    if lyapunov not in ("pqlf", "identity"):
        raise LearningError(f"lyapunov: expected 'pqlf' or 'identity', got {lyapunov!r}")
    if not (math.isfinite(epsilon_rel) and epsilon_rel > 0.0):
        raise LearningError(f"epsilon_rel: expected a finite number > 0, got {epsilon_rel!r}")
    if demos.dim not in (2, 3):
        raise LearningError(f"lpvds: expected 2- or 3-dimensional positions, got d = {demos.dim}")
    start = time.perf_counter()
    positions, velocities = demos.stacked()
    attractor = np.asarray(demos.attractor, dtype=np.float64)
    duration = demos.median_duration("lpvds")
    epsilon = epsilon_rel / duration

    progress(0.0, "mixture")
    mixture = fit_mixture(
        positions,
        velocities,
        k_max=k_max,
        direction_weight=direction_weight,
        seed=seed,
        bic_tolerance=bic_tolerance,
    )
    progress(0.4, "lyapunov")
    fit: LyapunovFit = (
        fit_pqlf(positions, velocities, attractor)
        if lyapunov == "pqlf"
        else identity(positions, velocities, attractor)
    )
    P = 0.5 * (fit.P + fit.P.T)

    progress(0.6, "sdp")
    length = mixture.length_scale
    gamma = responsibilities(positions, mixture.priors, mixture.means, mixture.covariances)
    solution = _solve_sdp(
        gamma, positions - attractor, velocities, P, epsilon, (length, duration), solvers
    )
    if solution.A is None:
        raise LearningError(
            f"lpvds: the SDP gave no solution (solver {solution.solver}, status "
            f"{solution.status!r}, K = {mixture.n_components}); nothing stored"
        )

    progress(0.9, "certificate")
    try:
        spec = LPVDSSpec(
            priors=mixture.priors.tolist(),
            means=mixture.means.tolist(),
            covariances=mixture.covariances.tolist(),
            A=solution.A.tolist(),
            attractor=attractor.tolist(),
        )
    except ValidationError as err:
        raise LearningError(
            f"lpvds: the solved model is not a valid LPV-DS (solver {solution.solver}, status "
            f"{solution.status!r}): {err.errors()[0]['msg']}; nothing stored"
        ) from err
    certificate = _certify(spec, P, epsilon, solution)
    if not certificate.holds:
        raise LearningError(
            f"lpvds: certificate fails: max_k λ_max(A_kᵀP + P A_k) = "
            f"{certificate.worst_eigenvalue:.3e} 1/s (needs ≤ −ε = {-epsilon:.3e}), "
            f"λ_min(P) = {min(certificate.details['P_eigenvalues']):.3e}, "
            f"max Re λ(A_k) = {max(certificate.details['A_max_real_eigenvalues']):.3e}, "
            f"solver {solution.solver} status {solution.status!r}; nothing stored"
        )
    stored_a = np.array(spec.A)
    predicted = lpvds_velocities(
        positions,
        np.array(spec.priors),
        np.array(spec.means),
        np.array(spec.covariances),
        stored_a,
        attractor,
    )
    rmse = float(np.sqrt(np.mean(np.sum((predicted - velocities) ** 2, axis=1))))
    mean_speed = float(np.mean(np.linalg.norm(velocities, axis=1)))
    elapsed = time.perf_counter() - start
    progress(1.0, "done")
    return LearnedDS(
        method="lpvds",
        spec=spec,
        certificate=certificate,
        components=spec.n_components,
        learn_time_s=elapsed,
        details={
            "bic": mixture.bic,
            "direction_weight": direction_weight,
            "length_scale_m": length,
            "time_scale_s": duration,
            "lyapunov": fit.method,
            "lyapunov_violations": fit.violations,
            "lyapunov_violations_identity": fit.violations_identity,
            "lyapunov_solve_time_s": fit.solve_time_s,
            "sdp": {
                "solver": solution.solver,
                "status": solution.status,
                "solve_time_s": solution.solve_time_s,
                **solution.figures,
            },
            "velocity_rmse": rmse,
            "mean_speed": mean_speed,
            "x0_all": [d.positions[0].tolist() for d in demos.demonstrations],
            "dt": float(
                np.median(np.concatenate([np.diff(d.times) for d in demos.demonstrations]))
            ),
        },
    )


def _column_major(blocks: list[list[list[float]]]) -> list[float]:
    """K matrices d×d flattened one after the other, each column by column (MATLAB)."""
    return [float(v) for v in np.array(blocks, dtype=np.float64).transpose(0, 2, 1).ravel()]


def write_lpvds_yaml(learned: LearnedDS, path: str | Path, *, name: str | None = None) -> Path:
    """Write `learned` in the lpvDS-lib / ds-opt YAML layout, atomically.

    Keys: ``name``, ``K``, ``M``, ``Priors[K]``, ``Mu[K·M]``, ``Sigma[K·M·M]``, ``A[K·M·M]``
    (each block column-major, as the MATLAB writers), ``attractor[M]``, ``x0_all`` and ``dt``
    when the learner recorded them, and ``P[M·M]`` (column-major): the certificate's Lyapunov
    matrix. The public P-QLF files carry no P (ds-opt keeps it in its .mat), so ``P`` is pds's
    own key; the readers of the layout ignore keys they do not know.

    Raises:
        LearningError: `learned` is not a certified LPV-DS.
    """
    spec = learned.spec
    if learned.method != "lpvds" or not isinstance(spec, LPVDSSpec):
        raise LearningError(f"write_lpvds_yaml: expected an LPV-DS, got method {learned.method!r}")
    if not learned.certificate.holds or learned.certificate.P is None:
        raise LearningError("write_lpvds_yaml: the model's certificate does not hold; not written")
    data: dict[str, Any] = {
        "name": name if name is not None else Path(path).stem,
        "K": spec.n_components,
        "M": spec.dim,
        "Priors": [float(p) for p in spec.priors],
        "Mu": [float(v) for mean in spec.means for v in mean],
        "Sigma": _column_major(spec.covariances),
        "A": _column_major(spec.A),
        "attractor": [float(v) for v in spec.attractor],
    }
    if "x0_all" in learned.details:
        data["x0_all"] = [float(v) for start in learned.details["x0_all"] for v in start]
    if "dt" in learned.details:
        data["dt"] = float(learned.details["dt"])
    data["P"] = _column_major([learned.certificate.P])
    target = Path(path)
    handle, temporary = tempfile.mkstemp(
        dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"
    )
    try:
        with os.fdopen(handle, "w") as stream:
            yaml.safe_dump(data, stream, sort_keys=False, default_flow_style=None, width=100)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return target

"""SEDS (Khansari-Zadeh & Billard, 2011): a GMM over ξ = [e; ẋ], e = x − x*, whose GMR

    f(x) = Σ_k h_k(e) A_k e,   h_k(e) = π_k N(e|μ_x,k, Σ_xx,k) / Σ_j π_j N(e|μ_x,j, Σ_xx,j),

with A_k = Σ_ẋx,k Σ_xx,k⁻¹, satisfies SEDS's stability conditions

    b_k = μ_ẋ,k − A_k μ_x,k = 0   and   A_k + A_kᵀ ≼ −εI   (every k),

so V(x) = ‖x − x*‖² (P = I) decreases along every trajectory: V̇ = Σ_k h_k eᵀ(A_k + A_kᵀ)e ≤
−ε‖e‖², and x* is globally asymptotically stable.

Objective: SEDS's MSE, J = (1/N) Σ_n ‖f(x_n) − ẋ_n‖², over the priors π_k, the position
means μ_x,k, the position covariances Σ_xx,k and the A_k (the parameters the GMR depends on;
Σ_ẋẋ,k does not enter it). Parametrisation, which keeps the constraints by construction so
that the optimisation is unconstrained (L-BFGS-B, bounds only on the log-diagonal below):

- π = softmax(w), w ∈ R^K;
- Σ_xx,k = C_k C_kᵀ, C_k lower triangular with diagonal exp(ρ_k,i), ρ_k,i ≥ log(σ_min) (a floor
  on the gates' widths, `_MIN_STD` of the data's RMS, so a gate cannot collapse onto samples);
- A_k = −(L_k L_kᵀ + ½ε I) + (W_k − W_kᵀ), L_k lower triangular, W_k strictly upper, so
  A_k + A_kᵀ = −2 L_k L_kᵀ − εI ≼ −εI;
- then μ_ẋ,k = A_k μ_x,k (b_k = 0) and Σ_ẋx,k = A_k Σ_xx,k; Σ_ẋẋ,k = A_k Σ_xx,k A_kᵀ + δI with
  δ the fit's residual variance per axis, which makes each Σ_k positive definite.

J and its exact gradient are computed vectorised over components and samples (one numpy pass).
The optimisation runs in scaled units: e / s_x and ẋ / s_v with s_x, s_v the RMS of ‖e‖ and ‖ẋ‖
(isotropic, so P = I and the constraints carry over; A scales by s_v / s_x).

Initialisation: a joint GMM over the scaled [e; ẋ] (scikit-learn, full covariances, one EM
run per K from k-means, K by BIC over 1…`max_components` or given) gives π, μ_x, Σ_xx (plus
σ_min² I); each A_k starts from the least-squares fit of ẋ ≈ A_k e weighted by the gate h_k,
projected onto the constraint set: with S its symmetric part, L_k L_kᵀ is −S − ½εI with its
eigenvalues raised to at least `_INIT_CLIP`, so L_k starts full rank, away from the saddle of J
at L_k = 0, and W_k is its skew part. On LASA the joint BIC keeps falling up to the cap (K = 7
or 8 at the default 8), so `max_components` is in effect the K used.

Speed: L-BFGS-B (at most `max_iterations`, 300) on at most `max_samples` (1000) samples, one
objective and gradient evaluation about 1 ms for K = 8, N = 700; the GMMs and the optimisation
run on one thread (BLAS's and k-means' OpenMP threads only cost on arrays this small).

The result is checked as stored: the SEDSSpec built from it validates, and A_k recomputed from
its covariances meets both conditions (LearningError otherwise).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import ValidationError
from scipy.optimize import minimize
from scipy.special import logsumexp
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from pds.protocol.ds import SEDSSpec
from pds.protocol.errors import format_validation_error
from pds.server.learning.linear import centred_samples, identity_certificate
from pds.server.learning.model import (
    Certificate,
    DemonstrationSet,
    FloatArray,
    LearnedDS,
    LearningError,
    Progress,
    no_progress,
)

__all__ = ["DEFAULT_MAX_COMPONENTS", "SEDS_EPSILON", "learn", "verify", "write_seds_yaml"]

IndexArray = npt.NDArray[np.intp]

DEFAULT_MAX_COMPONENTS = 8
"""The largest K tried by BIC when `components` is not given."""

SEDS_EPSILON = 0.1
"""ε [1/s], the margin of A_k + A_kᵀ ≼ −εI: V = ‖x − x*‖² decays at least as e^(−εt). On the
30 LASA shapes (docs/learning.md), the linear baseline's 0.05 left one Multi_Models_4 rollout
12 mm short of x* after five demonstration times; 0.1 converges on all 30, with the median
velocity RMSE and DTW distance within 2 % of 0.05's."""

_MARGIN_SLACK = 1.01
"""The parametrisation uses 1.01 ε, so the stored A_k (recomputed from Σ_ẋx Σ_xx⁻¹, with
rounding) still meet −ε."""

_MIN_STD = 0.02
"""σ_min: the gates' smallest standard deviation along an axis, as a fraction of the RMS ‖e‖."""

_INIT_CLIP = 0.05
"""The initial L_k L_kᵀ has eigenvalues ≥ this (scaled units [1]), so that L_k starts full rank."""

_EQUILIBRIUM_RTOL = 1e-6
"""‖b_k‖ ≤ rtol (‖μ_ẋ,k‖ + ‖A_k‖ ‖μ_x,k‖) counts as b_k = 0 (pds's loaders allow 1e-5)."""

_MIN_SAMPLES_PER_PARAMETER = 2


@dataclass(frozen=True)
class _Layout:
    """Where each block of the parameter vector θ lives, for K components in d dimensions."""

    k: int
    d: int

    @property
    def n_tri(self) -> int:
        return self.d * (self.d + 1) // 2

    @property
    def n_upper(self) -> int:
        return self.d * (self.d - 1) // 2

    @property
    def size(self) -> int:
        return self.k * (1 + self.d + 2 * self.n_tri + self.n_upper)

    def slices(self) -> list[slice]:
        """θ's blocks: logits w (K), μ_x (K·d), C (K·n_tri), L (K·n_tri), W (K·n_upper)."""
        sizes = [1, self.d, self.n_tri, self.n_tri, self.n_upper]
        ends = np.cumsum([0, *[self.k * s for s in sizes]]).tolist()
        return [slice(a, b) for a, b in itertools.pairwise(ends)]

    def tril(self) -> tuple[IndexArray, IndexArray]:
        """The lower triangle's (row, column) indices, diagonal included."""
        rows, cols = np.tril_indices(self.d)
        return rows, cols

    def triu(self) -> tuple[IndexArray, IndexArray]:
        """The strict upper triangle's (row, column) indices."""
        rows, cols = np.triu_indices(self.d, 1)
        return rows, cols


@dataclass(frozen=True)
class _Parameters:
    """The GMR's parameters (scaled units): π (K,), μ_x (K,d), C (K,d,d) lower with Σ_xx = CCᵀ,
    L (K,d,d) lower, W (K,d,d) strictly upper, and A (K,d,d)."""

    logits: FloatArray
    mu: FloatArray
    chol: FloatArray
    ell: FloatArray
    w: FloatArray
    a: FloatArray


def _stable_matrices(ell: FloatArray, w: FloatArray, half_margin: float) -> FloatArray:
    """A_k = −(L_k L_kᵀ + ½ε I) + (W_k − W_kᵀ), shape (K, d, d)."""
    d = ell.shape[1]
    return -(ell @ ell.transpose(0, 2, 1) + half_margin * np.eye(d)) + (w - w.transpose(0, 2, 1))


def _unpack(theta: FloatArray, layout: _Layout, half_margin: float) -> _Parameters:
    k, d = layout.k, layout.d
    s_w, s_mu, s_c, s_l, s_u = layout.slices()
    rows, cols = layout.tril()
    chol = np.zeros((k, d, d))
    chol[:, rows, cols] = theta[s_c].reshape(k, layout.n_tri)
    diag = np.arange(d)
    chol[:, diag, diag] = np.exp(chol[:, diag, diag])
    ell = np.zeros((k, d, d))
    ell[:, rows, cols] = theta[s_l].reshape(k, layout.n_tri)
    w = np.zeros((k, d, d))
    urows, ucols = layout.triu()
    w[:, urows, ucols] = theta[s_u].reshape(k, layout.n_upper)
    return _Parameters(
        logits=theta[s_w],
        mu=theta[s_mu].reshape(k, d),
        chol=chol,
        ell=ell,
        w=w,
        a=_stable_matrices(ell, w, half_margin),
    )


def _gates(p: _Parameters, e: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """h (K, N), and for the gradient C⁻¹ (K,d,d) and Σ_xx⁻¹(e − μ_x) (K, N, d)."""
    log_pi = p.logits - logsumexp(p.logits)
    z = e[None, :, :] - p.mu[:, None, :]
    chol_inv = np.asarray(np.linalg.inv(p.chol), dtype=np.float64)
    u = z @ chol_inv.transpose(0, 2, 1)
    log_det_half = np.log(np.diagonal(p.chol, axis1=1, axis2=2)).sum(axis=1)
    log_weight = log_pi[:, None] - 0.5 * np.sum(u * u, axis=2) - log_det_half[:, None]
    log_weight -= log_weight.max(axis=0, keepdims=True)
    h = np.exp(log_weight)
    h /= h.sum(axis=0, keepdims=True)
    precision_z = u @ chol_inv
    return h, chol_inv, precision_z


def _objective(
    theta: FloatArray, layout: _Layout, e: FloatArray, v: FloatArray, half_margin: float
) -> tuple[float, FloatArray]:
    """J(θ) = (1/N) Σ_n ‖f(e_n) − v_n‖² and ∂J/∂θ (scaled units)."""
    n = e.shape[0]
    p = _unpack(theta, layout, half_margin)
    h, chol_inv, pz = _gates(p, e)
    y = e @ p.a.transpose(0, 2, 1)  # (K, N, d): A_k e_n
    f = np.sum(h[:, :, None] * y, axis=0)
    r = f - v
    cost = float(np.sum(r * r) / n)
    g = (2.0 / n) * r  # ∂J/∂f_n

    grad_a = (h[:, :, None] * g).transpose(0, 2, 1) @ e
    q = np.sum(y * g, axis=2)  # ∂J/∂h_kn
    s = h * (q - np.sum(h * q, axis=0, keepdims=True))  # ∂J/∂(log weight)_kn
    grad_logits = s.sum(axis=1)
    grad_mu = np.sum(s[:, :, None] * pz, axis=1)
    precision = chol_inv.transpose(0, 2, 1) @ chol_inv
    grad_sigma = 0.5 * (
        (s[:, :, None] * pz).transpose(0, 2, 1) @ pz - s.sum(axis=1)[:, None, None] * precision
    )
    grad_chol = 2.0 * grad_sigma @ p.chol
    d = layout.d
    diag = np.arange(d)
    grad_chol[:, diag, diag] *= p.chol[:, diag, diag]  # the diagonal is exp(ρ)
    grad_ell = -(grad_a + grad_a.transpose(0, 2, 1)) @ p.ell
    grad_w = grad_a - grad_a.transpose(0, 2, 1)

    rows, cols = layout.tril()
    urows, ucols = layout.triu()
    grad = np.concatenate(
        [
            grad_logits,
            grad_mu.ravel(),
            grad_chol[:, rows, cols].ravel(),
            grad_ell[:, rows, cols].ravel(),
            grad_w[:, urows, ucols].ravel(),
        ]
    )
    return cost, grad


def _select_mixture(
    xi: FloatArray, components: int | None, max_components: int, seed: int
) -> tuple[GaussianMixture, dict[int, float]]:
    """The joint GMM over ξ: K given, or the K in 1…max_components of least BIC."""
    candidates = [components] if components is not None else range(1, max_components + 1)
    best: GaussianMixture | None = None
    bic: dict[int, float] = {}
    for k in candidates:
        gmm = GaussianMixture(
            n_components=k, covariance_type="full", reg_covar=1e-6, random_state=seed
        ).fit(xi)
        bic[k] = float(gmm.bic(xi))
        if best is None or bic[k] < bic[best.n_components]:
            best = gmm
    assert best is not None
    return best, bic


def _initial_theta(
    gmm: GaussianMixture, e: FloatArray, v: FloatArray, layout: _Layout, half_margin: float
) -> FloatArray:
    """θ from the joint GMM's position marginals, A_k from gate-weighted least squares projected
    onto the constraint set."""
    k, d = layout.k, layout.d
    means = np.asarray(gmm.means_)
    covariances = np.asarray(gmm.covariances_)
    mu = means[:, :d]
    sigma_xx = covariances[:, :d, :d]
    floor = _MIN_STD**2 * np.eye(d)
    chol = np.linalg.cholesky(sigma_xx + floor)
    diag = np.arange(d)
    log_chol = chol.copy()
    log_chol[:, diag, diag] = np.log(chol[:, diag, diag])
    logits = np.log(np.maximum(np.asarray(gmm.weights_), 1e-12))

    rows, cols = layout.tril()
    urows, ucols = layout.triu()
    gate_theta = np.concatenate(
        [
            logits,
            mu.ravel(),
            log_chol[:, rows, cols].ravel(),
            np.zeros(k * (layout.n_tri + layout.n_upper)),
        ]
    )
    h, _, _ = _gates(_unpack(gate_theta, layout, half_margin), e)
    ell = np.zeros((k, d, d))
    w = np.zeros((k, d, d))
    for i in range(k):
        gram = (e * h[i, :, None]).T @ e + 1e-6 * np.eye(d)
        a = np.linalg.solve(gram, (e * h[i, :, None]).T @ v).T
        sym = 0.5 * (a + a.T)
        vals, vecs = np.linalg.eigh(-sym - half_margin * np.eye(d))
        ell[i] = np.linalg.cholesky((vecs * np.maximum(vals, _INIT_CLIP)) @ vecs.T)
        w[i] = np.triu(0.5 * (a - a.T), 1)
    return np.concatenate(
        [
            logits,
            mu.ravel(),
            log_chol[:, rows, cols].ravel(),
            ell[:, rows, cols].ravel(),
            w[:, urows, ucols].ravel(),
        ]
    )


def _bounds(layout: _Layout, sigma_min: float) -> list[tuple[float | None, float | None]]:
    """L-BFGS-B's bounds: ρ_k,i ≥ log σ_min on the C_k's log-diagonal, none elsewhere."""
    bounds: list[tuple[float | None, float | None]] = [(None, None)] * layout.size
    start = layout.slices()[2].start
    rows, cols = layout.tril()
    for i in range(layout.k):
        for j, (r, c) in enumerate(zip(rows, cols, strict=True)):
            if r == c:
                bounds[start + i * layout.n_tri + j] = (float(np.log(sigma_min)), None)
    return bounds


def _subsample(e: FloatArray, v: FloatArray, max_samples: int) -> tuple[FloatArray, FloatArray]:
    """Every ⌈N / max_samples⌉-th sample."""
    stride = max(1, -(-e.shape[0] // max_samples))
    return e[::stride], v[::stride]


def _spec(
    p: _Parameters, scale_x: float, scale_v: float, residual: float, attractor: FloatArray
) -> SEDSSpec:
    """The SEDSSpec of the scaled parameters, in metres and m/s."""
    d = p.mu.shape[1]
    a = p.a * (scale_v / scale_x)
    mu_x = p.mu * scale_x
    sigma_xx = p.chol @ p.chol.transpose(0, 2, 1) * scale_x**2
    sigma_xx = 0.5 * (sigma_xx + sigma_xx.transpose(0, 2, 1))
    sigma_vx = a @ sigma_xx
    sigma_vv = sigma_vx @ a.transpose(0, 2, 1) + residual * np.eye(d)
    sigma_vv = 0.5 * (sigma_vv + sigma_vv.transpose(0, 2, 1))
    covariances = np.block([[sigma_xx, sigma_vx.transpose(0, 2, 1)], [sigma_vx, sigma_vv]])
    means = np.concatenate([mu_x, np.einsum("kij,kj->ki", a, mu_x)], axis=1)
    priors = np.exp(p.logits - logsumexp(p.logits))
    try:
        return SEDSSpec(
            priors=priors.tolist(),
            means=means.tolist(),
            covariances=covariances.tolist(),
            attractor=attractor.tolist(),
        )
    except ValidationError as err:
        raise LearningError(
            f"seds: the learned GMM is not a valid SEDS model ({format_validation_error(err)})"
        ) from err


def verify(spec: SEDSSpec, epsilon: float, solver_status: str = "") -> Certificate:
    """SEDS's conditions measured on the stored `spec`: A_k = Σ_ẋx,k Σ_xx,k⁻¹ with
    A_k + A_kᵀ ≼ −εI, and b_k = μ_ẋ,k − A_k μ_x,k = 0 (to `_EQUILIBRIUM_RTOL`)."""
    m = spec.dim
    mu = np.array(spec.means)
    sigma = np.array(spec.covariances)
    a = np.linalg.solve(sigma[:, :m, :m], sigma[:, :m, m:]).transpose(0, 2, 1)
    certificate = identity_certificate(a, epsilon, "L-BFGS-B", solver_status)
    b = mu[:, m:] - np.einsum("kij,kj->ki", a, mu[:, :m])
    tol = _EQUILIBRIUM_RTOL * (
        np.linalg.norm(mu[:, m:], axis=1)
        + np.linalg.norm(a, 2, axis=(1, 2)) * np.linalg.norm(mu[:, :m], axis=1)
    )
    b_norm = np.linalg.norm(b, axis=1)
    equilibrium = bool(np.all(b_norm <= tol + 1e-15))
    details: dict[str, Any] = dict(certificate.details)
    details["equilibrium_residual_per_component"] = [float(x) for x in b_norm]
    return Certificate(
        kind=certificate.kind,
        holds=certificate.holds and equilibrium,
        P=certificate.P,
        epsilon=epsilon,
        worst_eigenvalue=certificate.worst_eigenvalue,
        solver=certificate.solver,
        solver_status=solver_status,
        details=details,
    )


def learn(
    demos: DemonstrationSet,
    *,
    progress: Progress = no_progress,
    components: int | None = None,
    max_components: int = DEFAULT_MAX_COMPONENTS,
    epsilon: float = SEDS_EPSILON,
    max_iterations: int = 300,
    max_samples: int = 1000,
    seed: int = 0,
) -> LearnedDS:
    """SEDS of `demos` by the MSE objective, certified with P = I.

    Args:
        demos: the set (d = 2 or 3).
        progress: told the stage and the optimisation's iterations.
        components: K, or None to choose it by BIC over 1…`max_components`.
        max_components: the largest K tried.
        epsilon: ε [1/s] > 0, the margin of A_k + A_kᵀ ≼ −εI.
        max_iterations: L-BFGS-B's cap.
        max_samples: the samples used (every n-th of the set beyond it).
        seed: the GMM's random state.

    Raises:
        LearningError: too few samples, a bad option, or a result whose conditions fail as
            stored.
    """
    if not epsilon > 0.0:
        raise LearningError(f"epsilon: expected a margin > 0 [1/s], got {epsilon}")
    if components is not None and not 1 <= components <= 64:
        raise LearningError(f"components: expected K in 1…64, got {components}")
    if not 1 <= max_components <= 64:
        raise LearningError(f"max_components: expected 1…64, got {max_components}")
    e_all, v_all = centred_samples(demos)
    e, v = _subsample(e_all, v_all, max_samples)
    d = demos.dim
    scale_x = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
    scale_v = float(np.sqrt(np.mean(np.sum(v * v, axis=1))))
    if not (scale_x > 0.0 and scale_v > 0.0):
        raise LearningError(f"{demos.name}: the set never moves (RMS ‖e‖ or ‖ẋ‖ is 0)")
    en, vn = e / scale_x, v / scale_v
    half_margin = 0.5 * _MARGIN_SLACK * epsilon * scale_x / scale_v

    start = time.perf_counter()
    progress(0.0, "seds: joint GMM (BIC)" if components is None else "seds: joint GMM")
    # One thread: the arrays are small, and BLAS's and k-means' (OpenMP) threads only cost
    # here (3 s instead of 0.13 s for the BIC sweep on a loaded 2-core machine).
    with threadpool_limits(limits=1):
        gmm, bic = _select_mixture(np.hstack([en, vn]), components, max_components, seed)
    k = int(gmm.n_components)
    layout = _Layout(k, d)
    if en.shape[0] < _MIN_SAMPLES_PER_PARAMETER * layout.size:
        raise LearningError(
            f"{demos.name}: expected at least {_MIN_SAMPLES_PER_PARAMETER * layout.size} samples "
            f"for K = {k} in {d}-D, got {en.shape[0]}"
        )
    theta0 = _initial_theta(gmm, en, vn, layout, half_margin)
    initial_cost, _ = _objective(theta0, layout, en, vn, half_margin)
    progress(0.1, f"seds: L-BFGS-B on the MSE, K = {k}")
    iteration = [0]

    def on_iteration(_: FloatArray) -> None:
        iteration[0] += 1
        progress(0.1 + 0.85 * iteration[0] / max_iterations, f"seds: iteration {iteration[0]}")

    with threadpool_limits(limits=1):
        result = minimize(
            _objective,
            theta0,
            args=(layout, en, vn, half_margin),
            jac=True,
            method="L-BFGS-B",
            bounds=_bounds(layout, _MIN_STD),
            callback=on_iteration,
            options={"maxiter": max_iterations},
        )
    params = _unpack(np.asarray(result.x), layout, half_margin)
    residual = float(result.fun) * scale_v**2 / d
    spec = _spec(params, scale_x, scale_v, max(residual, 1e-12 * scale_v**2), demos.attractor)
    status = {0: "converged", 1: f"iteration limit ({max_iterations})"}.get(
        int(result.status), str(result.message)
    )
    certificate = verify(spec, epsilon, status)
    elapsed = time.perf_counter() - start
    if not certificate.holds:
        raise LearningError(
            f"seds: the stored model fails SEDS's conditions: max_k λ_max(A_k + A_kᵀ) = "
            f"{certificate.worst_eigenvalue:.3g} (needs ≤ −ε = {-epsilon:.3g} [1/s]), "
            f"‖b_k‖ up to {max(certificate.details['equilibrium_residual_per_component']):.3g}"
        )
    progress(1.0, "seds: done")
    return LearnedDS(
        method="seds",
        spec=spec,
        certificate=certificate,
        components=k,
        learn_time_s=elapsed,
        details={
            "samples": int(e.shape[0]),
            "bic": bic,
            "iterations": int(result.nit),
            "evaluations": int(result.nfev),
            "initial_train_rmse": float(np.sqrt(initial_cost)) * scale_v,
            "train_rmse": float(np.sqrt(result.fun)) * scale_v,
        },
    )


def write_seds_yaml(learned: LearnedDS, path: str | Path) -> Path:
    """Write the learned SEDS in LASA's ``ds_motion_generator`` layout (keys K, dim = 2M,
    Priors, Mu (K·dim: [μ_x; μ_ẋ] per component, attractor frame), Sigma (K·dim², each
    component's block row-major, all rows), attractor (2M: [x*; 0])), which
    `SEDSSpec.from_seds_file` reads back; returns the path."""
    spec = learned.spec
    if not isinstance(spec, SEDSSpec):
        raise LearningError(f"write_seds_yaml: expected a SEDS model, got {type(spec).__name__}")
    m = spec.dim
    document = {
        "K": spec.n_components,
        "dim": 2 * m,
        "Priors": [float(x) for x in spec.priors],
        "Mu": np.array(spec.means, dtype=np.float64).ravel().tolist(),
        "Sigma": np.array(spec.covariances, dtype=np.float64).ravel().tolist(),
        "attractor": [*spec.attractor, *([0.0] * m)],
    }
    target = Path(path)
    target.write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=None))
    return target

"""LMDS: a locally modulated linear DS learned by Gaussian-process regression (Kronander,
Khansari-Zadeh & Billard 2015).

The learned field is f(x) = M(x) f_0(x) with

- the base f_0(x) = A (x − x*), A symmetric negative definite: fitted to the demonstrations by
  least squares over symmetric matrices, its eigenvalues then capped at −`min_rate` (or given).
  By default `min_rate` = `MIN_RATE_REL` / T, T the demonstrations' median duration: the base
  contracts at least with a time constant of 0.4 T. Where the GP slows
  the field (κ < 0, down to κ_− = −0.9) or turns it (up to θ_max), V̇ is only bounded by
  (1 + κ_−) cos θ_max ≈ 0.017 of the base's rate, so a base slower than the data (0.2 1/s on
  LASA's 8 s strokes, this learner's first default) left rollouts crawling short of x* on
  DoubleBendedLine, heee and BendedLine (docs/learning.md);
- the modulation M(x) = (1 + κ(x)) R(θ(x)) of a `GPModulationSpec`: for each training sample
  the rotation θ_i that takes f_0(x_i) onto the demonstrated ẋ_i (2-D: the signed angle; 3-D:
  the rotation vector about f_0 × ẋ) and the speed ratio κ_i = ‖ẋ_i‖/‖f_0(x_i)‖ − 1, regressed
  by one GP with the squared-exponential kernel (hyperparameters by scikit-learn's marginal
  likelihood, then X and the weights α = (K + σ_n² I)⁻¹ Y kept), squashed into |θ| ≤ θ_max < π/2
  and κ_− ≤ κ ≤ κ_+ with κ_− > −1, and switched off within r_0 of x*.

Stability. With V(x) = ½ eᵀ(−A) e, e = x − x*, ∇V = −A e = −f_0, so

    V̇ = ∇Vᵀ f = −f_0ᵀ M f_0 = −(1 + κ) f_0ᵀ R f_0 ≤ −(1 + κ_−) cos θ_max ‖f_0‖²,

since f_0ᵀ R f_0 = cos θ ‖f_0‖² in 2-D and = (cos θ + (1 − cos θ)(u·f̂_0)²) ‖f_0‖² ≥ cos θ ‖f_0‖² in
3-D. With ‖f_0‖ ≥ |λ|_min ‖e‖, V̇ < 0 for every x ≠ x*: x* is globally asymptotically (indeed
exponentially) stable. The squashing makes the bounds hold for any weights. Within r_0 M = I, so
f = A e near x*: the linearisation at x* is the base's and no noisy near-x* sample bends it.

Split for the tank: the stored potential is the base's quadratic one, P = −A, so f_C = A e = f_0
is the gradient flow of the very V above and f_R = (M − I) f_0 is non-zero only where the GP
modulates. (`auto` would resolve to the same P, since the Jacobian at x* is A; storing it makes
the spec say so without a numerical derivative.)

Training subset: the samples farther than 2 r_0 from x* and moving faster than
`min_speed_fraction` of the fastest, then every m-th of them with m = ⌈N_kept / max_points⌉
(never below `stride`), so n ≤ `max_points` ≤ `MAX_GP_POINTS`.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from pds.protocol.ds import (
    MAX_GP_POINTS,
    GPModulationSpec,
    LinearDSSpec,
    ModulatedDSSpec,
    QuadraticPotentialSpec,
)
from pds.server.control.ds_factory import build_ds
from pds.server.control.ds_modulated import GPModulation, ModulatedDS
from pds.server.learning.model import (
    Certificate,
    DemonstrationSet,
    FloatArray,
    LearnedDS,
    LearningError,
    Progress,
    no_progress,
)

__all__ = ["MIN_RATE_REL", "certify", "fit_symmetric_base", "learn", "modulation_targets"]

MIN_RATE_REL = 2.5
"""The fitted base's slowest contraction, in units of 1/T (T: a demonstration's median
duration): about 0.3 1/s on LASA's 8 s strokes. On the 30 LASA shapes (docs/learning.md), 1.6
left DoubleBendedLine and heee short of x*; 2.5, 3 and 4 converge on all 30, the velocity RMSE
falling and the DTW distance rising with it (median 8.5 / 8.4 / 8.2 mm/s, 3.1 / 3.5 / 4.4 mm)."""

_SQUASH_LIMIT = 0.95
"""Targets are clipped to this fraction of their bound before the squash is inverted."""
_SYMMETRY_RTOL = 1e-9
_GRID_2D = 80
_GRID_3D = 20


def fit_symmetric_base(
    positions: FloatArray, velocities: FloatArray, attractor: FloatArray, min_rate: float
) -> FloatArray:
    """A = argmin Σ‖A e_i − ẋ_i‖² over symmetric A, eigenvalues then capped at −min_rate [1/s].

    Args:
        positions: x_i (N, d) [m]; velocities: ẋ_i (N, d) [m/s]; attractor: x* (d,) [m].
        min_rate: the slowest contraction allowed, > 0 [1/s].
    """
    e = positions - attractor
    d = e.shape[1]
    pairs = [(i, j) for i in range(d) for j in range(i, d)]
    # ẋ_r = Σ_c A_rc e_c: one column of the design per free entry A_ij = A_ji.
    design = np.zeros((e.shape[0] * d, len(pairs)))
    for k, (i, j) in enumerate(pairs):
        column = np.zeros((e.shape[0], d))
        column[:, i] += e[:, j]
        if i != j:
            column[:, j] += e[:, i]
        design[:, k] = column.ravel()
    coef, *_ = np.linalg.lstsq(design, velocities.ravel(), rcond=None)
    a = np.zeros((d, d))
    for k, (i, j) in enumerate(pairs):
        a[i, j] = a[j, i] = coef[k]
    eigvals, eigvecs = np.linalg.eigh(a)
    capped = np.minimum(eigvals, -min_rate)
    return np.asarray((eigvecs * capped) @ eigvecs.T, dtype=np.float64)


def modulation_targets(
    base_velocities: FloatArray, velocities: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per sample, the rotation taking f_0(x_i) onto ẋ_i and κ_i = ‖ẋ_i‖/‖f_0(x_i)‖ − 1.

    Returns:
        angles: (N, 1) signed angles [rad] in 2-D, or (N, 3) rotation vectors [rad] in 3-D
            (about f_0 × ẋ, of norm the angle between them, in [0, π]).
        kappa: (N,).
    """
    f0, v = base_velocities, velocities
    kappa = np.linalg.norm(v, axis=1) / np.linalg.norm(f0, axis=1) - 1.0
    dot = np.sum(f0 * v, axis=1)
    if f0.shape[1] == 2:
        cross = f0[:, 0] * v[:, 1] - f0[:, 1] * v[:, 0]
        return np.arctan2(cross, dot)[:, None], kappa
    axis = np.cross(f0, v)
    sine = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(sine, dot)
    unit = np.where(sine[:, None] > 0.0, axis / np.where(sine > 0.0, sine, 1.0)[:, None], 0.0)
    return unit * angle[:, None], kappa


def _unsquash(values: FloatArray, low: float, high: float) -> FloatArray:
    """g with b tanh(g/b) = values (b = high above 0, |low| below), values clipped inside."""
    bound = np.where(values >= 0.0, high, -low)
    ratio = np.clip(values / bound, -_SQUASH_LIMIT, _SQUASH_LIMIT)
    return np.asarray(bound * np.arctanh(ratio), dtype=np.float64)


def _angle_raw_targets(angles: FloatArray, max_angle: float) -> FloatArray:
    """The GP targets whose squash gives `angles` (norm-wise for rotation vectors)."""
    if angles.shape[1] == 1:
        return _unsquash(angles, -max_angle, max_angle)
    norm = np.linalg.norm(angles, axis=1)
    raw = _unsquash(norm, -max_angle, max_angle)
    scale = np.where(norm > 0.0, raw / np.where(norm > 0.0, norm, 1.0), 0.0)
    return angles * scale[:, None]


def _fit_hyperparameters(
    inputs: FloatArray, targets: FloatArray, extent: float
) -> tuple[float, float, float, float]:
    """(ℓ [m], σ², σ_n², fit time [s]) by scikit-learn's marginal likelihood (zero mean)."""
    kernel = ConstantKernel(1.0, (1e-3, 1e2)) * RBF(
        0.1 * extent, (0.01 * extent, extent)
    ) + WhiteKernel(1e-2, (1e-6, 1.0))
    start = time.perf_counter()
    gpr = GaussianProcessRegressor(kernel, normalize_y=False, n_restarts_optimizer=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gpr.fit(inputs, targets)
    elapsed = time.perf_counter() - start
    params = gpr.kernel_.get_params()
    return (
        float(params["k1__k2__length_scale"]),
        float(params["k1__k1__constant_value"]),
        float(params["k2__noise_level"]),
        elapsed,
    )


def _weights(
    inputs: FloatArray, targets: FloatArray, length_scale: float, variance: float, noise: float
) -> FloatArray:
    """α = (K + σ_n² I)⁻¹ Y with K_ij = σ² exp(−‖x_i − x_j‖²/(2ℓ²))."""
    diff = inputs[:, None, :] - inputs[None, :, :]
    k = variance * np.exp(-0.5 * np.sum(diff * diff, axis=2) / length_scale**2)
    chol = np.linalg.cholesky(k + noise * np.eye(k.shape[0]))
    return np.asarray(np.linalg.solve(chol.T, np.linalg.solve(chol, targets)), dtype=np.float64)


def _check_grid(demos: DemonstrationSet, padding: float = 0.25) -> FloatArray:
    """A dense grid over the demonstrations' box and x*, padded by `padding` of its size."""
    positions, _ = demos.stacked()
    points = np.vstack([positions, demos.attractor])
    low, high = points.min(axis=0), points.max(axis=0)
    pad = padding * np.maximum(high - low, 1e-6)
    count = _GRID_2D if demos.dim == 2 else _GRID_3D
    axes = [np.linspace(lo, hi, count) for lo, hi in zip(low - pad, high + pad, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def certify(spec: ModulatedDSSpec, check_points: FloatArray) -> Certificate:
    """Verify the LMDS conditions on the stored spec, numerically.

    Conditions: the base is linear with A symmetric negative definite; V = ½ eᵀ(−A)e has
    V̇ = −(Ae)ᵀ f(x) < 0 at every check point x ≠ x* (f from the evaluator pds runs), and for one
    GP modulation V̇/‖e‖² ≤ −(1 + κ_−) cos θ_max λ_min(−A)² (the module's argument); the
    modulation's |θ| < π/2 and 1 + κ > 0 at those points; f = A e within r_0 of x* (M = I).
    The certificate's P is −A (V = ½ eᵀPe), its ε is 0 (the margin is the bound above, in
    details["vdot_over_e2_bound"] [1/s²]), and its worst eigenvalue is λ_max(AᵀP + PA).

    Args:
        spec: a modulated DS whose base is linear and whose modulations are GP modulations.
        check_points: where to check, (m, d) [m].
    """
    details: dict[str, Any] = {"check_points": int(check_points.shape[0])}
    failures: list[str] = []
    base = spec.base
    if not isinstance(base, LinearDSSpec):
        raise LearningError(f"certify: expected a linear base DS, got {base.type!r}")
    a = np.array(base.A, dtype=np.float64)
    x_star = np.array(base.attractor, dtype=np.float64)
    eig = np.linalg.eigvals(a)
    details["base_eigenvalues"] = [complex(v).real for v in eig]
    if not np.allclose(a, a.T, rtol=0.0, atol=_SYMMETRY_RTOL * float(np.max(np.abs(a)))):
        failures.append("the base's A is not symmetric")
    elif not float(np.max(np.linalg.eigvalsh(0.5 * (a + a.T)))) < 0.0:
        failures.append("the base's A is not negative definite")
    gp_specs = [m for m in spec.modulations if isinstance(m, GPModulationSpec)]
    if len(gp_specs) != len(spec.modulations) or not gp_specs:
        failures.append("the modulations are not all GP modulations")
    ds = build_ds(spec)
    if not isinstance(ds, ModulatedDS):
        raise LearningError(f"certify: expected a modulated DS evaluator, got {type(ds).__name__}")
    theta_max, kappa_min, kappa_max = 0.0, 0.0, 0.0
    for mod_spec in gp_specs:
        mod = GPModulation.from_spec(mod_spec, x_star)
        theta, kappa = mod.angle_and_scaling(check_points)
        norm = np.abs(theta) if theta.ndim == 1 else np.linalg.norm(theta, axis=1)
        theta_max = max(theta_max, float(np.max(norm)))
        kappa_min = min(kappa_min, float(np.min(kappa)))
        kappa_max = max(kappa_max, float(np.max(kappa)))
        details["inner_radius"] = mod_spec.inner_radius
        details["max_angle_bound"] = mod_spec.max_angle
        details["speed_scaling_bounds"] = [mod_spec.min_speed_scaling, mod_spec.max_speed_scaling]
    details["max_angle_reached"] = theta_max
    details["speed_scaling_reached"] = [kappa_min, kappa_max]
    if not theta_max < math.pi / 2:
        failures.append(f"|θ| reaches {theta_max:.4g} rad ≥ π/2")
    if not 1.0 + kappa_min > 0.0:
        failures.append(f"1 + κ reaches {1.0 + kappa_min:.4g} ≤ 0")
    e = check_points - x_star
    away = np.linalg.norm(e, axis=1) > 0.0
    f = np.array([ds.velocity(x) for x in check_points])
    base_f = e @ a.T
    v_dot = -np.sum(base_f * f, axis=1)
    ratio = v_dot[away] / np.sum(e[away] ** 2, axis=1)
    details["max_vdot_over_e2"] = float(np.max(ratio)) if ratio.size else None
    if ratio.size and not float(np.max(ratio)) < 0.0:
        failures.append(f"V̇ ≥ 0 at some check point (max V̇/‖e‖² = {float(np.max(ratio)):.4g})")
    # The bound the argument of the module's docstring gives, from the spec's own bounds:
    # V̇ ≤ −(1 + κ_−) cos θ_max ‖f_0‖² ≤ −(1 + κ_−) cos θ_max λ_min(−A)² ‖e‖².
    if len(gp_specs) == 1 and not failures:
        slowest = float(np.min(np.abs(np.linalg.eigvalsh(a))))
        gp = gp_specs[0]
        bound = -(1.0 + gp.min_speed_scaling) * math.cos(gp.max_angle) * slowest**2
        details["vdot_over_e2_bound"] = bound
        if ratio.size and not float(np.max(ratio)) <= bound * (1.0 - 1e-9):
            failures.append(
                f"V̇/‖e‖² reaches {float(np.max(ratio)):.4g} above the bound {bound:.4g}"
            )
    inner = min((m.inner_radius for m in gp_specs), default=0.0)
    if inner > 0.0:
        near = x_star + 0.5 * inner * np.eye(a.shape[0])
        mismatch = max(float(np.max(np.abs(ds.velocity(x) - a @ (x - x_star)))) for x in near)
        details["inner_mismatch"] = mismatch
        if mismatch > 1e-12:
            failures.append(f"f ≠ A e within r_0 of x* (by {mismatch:.3g} m/s)")
    details["failures"] = failures
    p = -0.5 * (a + a.T)
    return Certificate(
        kind="modulation",
        holds=not failures,
        P=p.tolist(),
        epsilon=0.0,
        worst_eigenvalue=float(np.max(np.linalg.eigvalsh(a.T @ p + p @ a))),
        solver="closed form (least squares) + GP (scikit-learn marginal likelihood, Cholesky)",
        solver_status="verified" if not failures else "failed",
        details=details,
    )


def learn(
    demos: DemonstrationSet,
    *,
    progress: Progress = no_progress,
    base: LinearDSSpec | None = None,
    min_rate: float | None = None,
    max_points: int = 120,
    stride: int = 1,
    inner_radius: float | None = None,
    max_angle: float = 1.4,
    min_speed_scaling: float = -0.9,
    max_speed_scaling: float = 3.0,
    length_scale: float | None = None,
    noise: float = 1e-2,
    min_speed_fraction: float = 0.02,
) -> LearnedDS:
    """Learn an LMDS f(x) = (1 + κ(x)) R(θ(x)) A (x − x*) from `demos` (2-D or 3-D).

    Args:
        demos: the demonstrations and their attractor x*.
        progress: the progress callback.
        base: f_0 = A (x − x*) to modulate, A symmetric negative definite, with x* the
            demonstrations' attractor; None: fitted (least squares over symmetric A, eigenvalues
            capped at −min_rate).
        min_rate: the fitted base's slowest contraction [1/s], > 0; None: `MIN_RATE_REL` / T,
            T the median duration of a demonstration.
        max_points: n, the most GP training points (≤ `MAX_GP_POINTS`).
        stride: the least step m between kept samples.
        inner_radius: r_0 [m]; None: 5 % of the farthest sample's distance to x*.
        max_angle: θ_max [rad], in (0, π/2).
        min_speed_scaling, max_speed_scaling: κ_− in [−0.99, 0), κ_+ in (0, 10].
        length_scale: ℓ [m] with `noise` σ_n² (σ² = 1); None: ℓ, σ², σ_n² by marginal
            likelihood.
        noise: σ_n² when `length_scale` is given.
        min_speed_fraction: samples slower than this fraction of the fastest are not used.

    Raises:
        LearningError: a set or an option that cannot be used, or a certificate that fails.
    """
    d = demos.dim
    if d not in (2, 3):
        raise LearningError(f"lmds: expected 2-D or 3-D demonstrations, got d = {d}")
    if not 1 <= max_points <= MAX_GP_POINTS:
        raise LearningError(
            f"lmds: expected 1 ≤ max_points ≤ {MAX_GP_POINTS} (the tick's budget), got {max_points}"
        )
    if stride < 1:
        raise LearningError(f"lmds: expected stride ≥ 1, got {stride}")
    if min_rate is None:
        min_rate = MIN_RATE_REL / demos.median_duration("lmds")
    if not min_rate > 0.0:
        raise LearningError(f"lmds: expected min_rate > 0 [1/s], got {min_rate}")
    x_star = np.asarray(demos.attractor, dtype=np.float64)
    positions, velocities = demos.stacked()
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))):
        raise LearningError("lmds: expected finite positions and velocities, got NaN or ±inf")
    start = time.perf_counter()
    progress(0.0, "fitting the base")
    a = _base_matrix(base, positions, velocities, x_star, min_rate)
    e = positions - x_star
    distance = np.linalg.norm(e, axis=1)
    reach = float(np.max(distance))
    if not reach > 0.0:
        raise LearningError("lmds: expected samples away from the attractor, got all at x*")
    r_0 = 0.05 * reach if inner_radius is None else float(inner_radius)
    speed = np.linalg.norm(velocities, axis=1)
    kept = np.flatnonzero((distance > 2.0 * r_0) & (speed > min_speed_fraction * np.max(speed)))
    if kept.size < 2:
        raise LearningError(
            f"lmds: expected at least 2 moving samples farther than 2 r_0 = {2 * r_0:.3g} m "
            f"from x*, got {kept.size}"
        )
    step = max(stride, math.ceil(kept.size / max_points))
    chosen = kept[::step][:max_points]
    inputs = positions[chosen]
    base_velocities = e[chosen] @ a.T
    angles, kappa = modulation_targets(base_velocities, velocities[chosen])
    targets = np.column_stack(
        [
            _angle_raw_targets(angles, max_angle),
            _unsquash(kappa, min_speed_scaling, max_speed_scaling),
        ]
    )
    progress(0.2, "fitting the GP's hyperparameters")
    hyper_time = 0.0
    if length_scale is None:
        ell, variance, noise_level, hyper_time = _fit_hyperparameters(inputs, targets, reach)
    else:
        ell, variance, noise_level = float(length_scale), 1.0, float(noise)
    progress(0.6, "solving for the GP's weights")
    alpha = _weights(inputs, targets, ell, variance, noise_level)
    try:
        spec = ModulatedDSSpec(
            base=LinearDSSpec(A=a.tolist(), attractor=x_star.tolist()),
            modulations=[
                GPModulationSpec(
                    inputs=inputs.tolist(),
                    angle_weights=alpha[:, :-1].tolist(),
                    speed_weights=alpha[:, -1].tolist(),
                    length_scale=ell,
                    signal_variance=variance,
                    max_angle=max_angle,
                    min_speed_scaling=min_speed_scaling,
                    max_speed_scaling=max_speed_scaling,
                    inner_radius=r_0,
                )
            ],
            potential=QuadraticPotentialSpec(P=(-a).tolist()),
        )
    except ValueError as exc:
        first = str(exc).splitlines()
        raise LearningError(f"lmds: the learned spec is invalid ({' '.join(first[:3])})") from exc
    learn_time = time.perf_counter() - start
    progress(0.8, "checking the certificate")
    certificate = certify(spec, np.vstack([_check_grid(demos), positions]))
    if not certificate.holds:
        raise LearningError(
            f"lmds: the certificate fails: {'; '.join(certificate.details['failures'])}"
        )
    ds = build_ds(spec)
    learned = np.array([ds.velocity(x) for x in positions])
    progress(1.0, "done")
    return LearnedDS(
        method="lmds",
        spec=spec,
        certificate=certificate,
        components=1,
        learn_time_s=learn_time,
        details={
            "points": int(chosen.size),
            "step": int(step),
            "samples_kept": int(kept.size),
            "length_scale_m": ell,
            "signal_variance": variance,
            "noise_variance": noise_level,
            "hyperparameter_time_s": hyper_time,
            "inner_radius_m": r_0,
            "base_A": a.tolist(),
            "base_fitted": base is None,
            "rmse_base_m_s": _rmse(e @ a.T, velocities),
            "rmse_m_s": _rmse(learned, velocities),
        },
    )


def _base_matrix(
    base: LinearDSSpec | None,
    positions: FloatArray,
    velocities: FloatArray,
    x_star: FloatArray,
    min_rate: float,
) -> FloatArray:
    if base is None:
        return fit_symmetric_base(positions, velocities, x_star, min_rate)
    a = np.array(base.A, dtype=np.float64)
    if a.shape != (x_star.size, x_star.size):
        raise LearningError(
            f"lmds: base.A: expected a {x_star.size}×{x_star.size} matrix (the demonstrations' "
            f"dimension), got {a.shape[0]}×{a.shape[1]}"
        )
    if not np.allclose(base.attractor, x_star, rtol=0.0, atol=1e-9):
        raise LearningError(
            f"lmds: base.attractor: expected the demonstrations' attractor {x_star.tolist()}, "
            f"got {base.attractor}"
        )
    if not np.allclose(a, a.T, rtol=0.0, atol=_SYMMETRY_RTOL * float(np.max(np.abs(a)))):
        raise LearningError(
            "lmds: base.A: expected a symmetric matrix (V = ½ eᵀ(−A)e is the certificate's "
            f"Lyapunov function), got {a.tolist()}"
        )
    top = float(np.max(np.linalg.eigvalsh(a)))
    if not top < 0.0:
        raise LearningError(
            f"lmds: base.A: expected a negative-definite matrix, got largest eigenvalue {top:.4g}"
        )
    return a


def _rmse(predicted: FloatArray, velocities: FloatArray) -> float:
    """√(mean ‖f(x_i) − ẋ_i‖²) [m/s]."""
    return float(np.sqrt(np.mean(np.sum((predicted - velocities) ** 2, axis=1))))

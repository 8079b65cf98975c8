"""What the learners share: a demonstration set, a learned DS with its stability certificate, the
errors, and the progress callback. Pure data and numpy; no solver is imported here.

Units: positions in metres, velocities in m/s, times in seconds. A set read from a source in
other units (the LASA handwriting set is in millimetres) is scaled when it is read, and says so
in its `source`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from pds.protocol.ds import LinearDSSpec, LPVDSSpec, ModulatedDSSpec, SEDSSpec

__all__ = [
    "Certificate",
    "Demonstration",
    "DemonstrationSet",
    "LearnedDS",
    "LearningError",
    "Method",
    "Progress",
    "no_progress",
]

FloatArray = npt.NDArray[np.float64]

Method = Literal["linear", "lpvds", "seds", "lmds"]
"""The learners: a linear baseline f = A(x − x*), LPV-DS, SEDS and LMDS."""

Progress = Callable[[float, str], None]
"""progress(fraction in [0, 1], what is being done): the CLI's bar, the REST job's status."""


def no_progress(fraction: float, stage: str) -> None:
    """The default progress callback: says nothing."""


class LearningError(ValueError):
    """A demonstration set that cannot be learned from, or a solve that failed or gave no
    certificate: one line that names what and why. Nothing is stored after one."""


@dataclass(frozen=True)
class Demonstration:
    """One stroke: samples at increasing times, with the velocity at each.

    Attributes:
        times: (N,) [s], strictly increasing.
        positions: (N, d) [m].
        velocities: (N, d) [m/s], the derivative of the positions (as preprocessed).
    """

    times: FloatArray
    positions: FloatArray
    velocities: FloatArray

    @property
    def dim(self) -> int:
        """d, the dimension of the positions."""
        return int(self.positions.shape[1])


@dataclass(frozen=True)
class DemonstrationSet:
    """The strokes of one motion and the point they end at.

    Attributes:
        demonstrations: one or more strokes, all of dimension d (2 or 3).
        attractor: x* (d,) [m]: given, or the mean of the strokes' end points.
        name: what the set is called (a LASA shape's name, a file's stem).
        source: where it came from and how it was read, for the report.
        warnings: what the checks found that still leaves the set usable.
    """

    demonstrations: tuple[Demonstration, ...]
    attractor: FloatArray
    name: str
    source: str = ""
    warnings: tuple[str, ...] = ()

    @property
    def dim(self) -> int:
        """d, the dimension of the positions."""
        return int(self.attractor.shape[0])

    def median_duration(self, learner: str) -> float:
        """T, the median duration of a demonstration [s]: the time scale the learners' rates
        are given in; LearningError (naming `learner`) if it is not > 0."""
        durations = [float(d.times[-1] - d.times[0]) for d in self.demonstrations]
        duration = float(np.median(durations))
        if not duration > 0.0:
            raise LearningError(
                f"{learner}: the demonstrations' median duration is {duration:g} s, not > 0"
            )
        return duration

    def stacked(self) -> tuple[FloatArray, FloatArray]:
        """All samples: positions (N, d) [m] and velocities (N, d) [m/s]."""
        return (
            np.concatenate([demo.positions for demo in self.demonstrations]),
            np.concatenate([demo.velocities for demo in self.demonstrations]),
        )


@dataclass(frozen=True)
class Certificate:
    """Why the learned DS converges to x*: a quadratic Lyapunov function V = (x − x*)ᵀP(x − x*)
    with A_kᵀP + P A_k ≼ −εI for every component k (LPV-DS, SEDS with P = I, the linear
    baseline), or the conditions of a modulated DS (LMDS), checked on the result, not only
    asked of the solver.

    Attributes:
        kind: "quadratic_lyapunov" or "modulation" (LMDS: a stable base and a modulation that
            keeps fᵀf_0 > 0 and vanishes near x*).
        holds: True when every condition was verified on the stored parameters.
        P: the Lyapunov matrix (d×d, symmetric positive definite), or None.
        epsilon: ε, the margin asked [1/s].
        worst_eigenvalue: max over k of λ_max(A_kᵀP + P A_k) measured on the result [1/s]
            (≤ −ε when the certificate holds), or None.
        solver: the solver used ("CLARABEL", "SCS", "closed form", …).
        solver_status: what the solver said ("optimal", …).
        details: further figures (per-component eigenvalues, the modulation's bounds).
    """

    kind: Literal["quadratic_lyapunov", "modulation"]
    holds: bool
    P: list[list[float]] | None
    epsilon: float
    worst_eigenvalue: float | None
    solver: str
    solver_status: str
    details: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The certificate as JSON-ready values, for the report."""
        return {
            "kind": self.kind,
            "holds": self.holds,
            "P": self.P,
            "epsilon": self.epsilon,
            "worst_eigenvalue": self.worst_eigenvalue,
            "solver": self.solver,
            "solver_status": self.solver_status,
            "details": self.details,
        }


@dataclass(frozen=True)
class LearnedDS:
    """A learned DS, in the model that pds runs, with its certificate.

    Attributes:
        method: the learner.
        spec: the DS (d-dimensional, in the demonstrations' frame and units).
        certificate: why it converges; a learner raises LearningError rather than return one
            that does not hold.
        components: K, the number of mixture components (1 for the linear baseline).
        learn_time_s: wall time of the fit [s], preprocessing excluded.
        details: the learner's own figures (BIC per K, EM iterations, solver time, …).
    """

    method: Method
    spec: LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec
    certificate: Certificate
    components: int
    learn_time_s: float
    details: dict[str, Any] = field(default_factory=dict)

"""Contact tasks: a surface the tool presses on, and the force to press with while it moves.

A task with `contact` follows its DS along the surface, not through it: the DS is evaluated at
the tool's projection onto the surface and its normal part is replaced by a convergence to the
surface (rate k_n), so the DS brings the tool onto the surface and then moves it along it. Near
the surface a normal term presses with the force F_d (Amanhoud, Khoramshahi & Billard, "A
Dynamical System Approach to Motion and Force Generation in Contact Tasks", RSS 2019). The
passive-DS controller routes that term through its energy tank (docs/contact.md), so that the
closed loop stays passive: when the surface gives way, the tank runs out and the force fades.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

MAX_CONTACT_FORCE_N = 100.0
"""The largest normal force a contact task may ask for [N]: the smaller of the interaction
bounds of the arms pds drives (`robots.InteractionBounds.max_force_N`: the Panda's 100 N; the
iiwa14's is 140 N). The service also checks a task against its robot's own bound, which
`--bound-force` may lower."""
SURFACE_DISTANCE_TOLERANCE_M = 1e-3
"""How far from the surface the DS's attractor may lie [m]: the task's equilibrium is on it."""

_FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
_Vector3 = Annotated[list[_FiniteFloat], Field(min_length=3, max_length=3)]
_Positive = Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)]
_NonNegative = Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PlaneSurfaceSpec(_Spec):
    """A plane through `point_m` with the outward normal `normal` (toward the side the tool
    comes from; normalised when used)."""

    type: Literal["plane"] = "plane"
    point_m: _Vector3 = Field(description="A point of the surface, world [m]")
    normal: _Vector3 = Field(
        description="The surface's outward normal, world (normalised when used): the tool "
        "approaches from this side and presses against it"
    )

    @model_validator(mode="after")
    def _usable_normal(self) -> PlaneSurfaceSpec:
        if max(abs(v) for v in self.normal) > 1e6:
            raise ValueError(f"normal: components must lie within ±1e6, got {self.normal}")
        if math.hypot(*self.normal) < 1e-9:
            raise ValueError(f"normal: expected a non-zero vector, got {self.normal}")
        return self

    @property
    def unit_normal(self) -> list[float]:
        """n, the normal of unit length."""
        norm = math.hypot(*self.normal)
        return [v / norm for v in self.normal]

    def distance_m(self, x: list[float]) -> float:
        """d(x) = nᵀ(x − p): how far above the surface `x` is [m] (negative: beyond it)."""
        return sum(n * (a - b) for n, a, b in zip(self.unit_normal, x, self.point_m, strict=True))


class ContactSpec(_Spec):
    """The surface of a contact task and the normal force to press on it with."""

    surface: PlaneSurfaceSpec
    force_N: Annotated[
        float, Field(strict=True, ge=0.0, le=MAX_CONTACT_FORCE_N, allow_inf_nan=False)
    ] = Field(
        description="F_d, the normal force to press with on contact [N]; a live setpoint "
        "(PUT /v1/robots/{robot}/gains, contact_force_N)"
    )
    approach_rate_per_s: _Positive = Field(
        3.0,
        description="k_n: the DS's normal velocity is −k_n·d, d the distance to the surface "
        "[1/s]; the controller's normal stiffness is λ_1·k_n [N/m]",
    )
    activation_distance_m: _Positive = Field(
        0.01,
        description="The force term ramps in smoothly from this distance above the surface to "
        "its full value at the surface [m]",
    )
    force_integral_gain_per_s: _NonNegative = Field(
        0.0,
        description="k_i: the force error's integral correction, dF_i/dt = k_i (F_d − F_n) on "
        "contact, F_n the measured normal force [1/s]; 0: none. Routed through the tank like "
        "the force term",
    )
    integral_limit_ratio: Annotated[
        float, Field(strict=True, ge=0.0, le=1.0, allow_inf_nan=False)
    ] = Field(0.5, description="|F_i| ≤ this × F_d: how far the correction may move the force")

    @property
    def geometry(self) -> tuple[PlaneSurfaceSpec, float]:
        """What shapes the motion (the surface and k_n): a change of the rest (the force, its
        correction) continues the motion, as a gain change does."""
        return self.surface, self.approach_rate_per_s

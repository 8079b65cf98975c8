"""The limit-cycle DS: a circle traversed at a set speed, the motion of polishing and wiping.

With c the centre, n the unit axis, h = nᵀ(x − c) the offset along the axis, p = x − c − h n
the offset in the circle's plane, r = ‖p‖ and ω = v/R:

    f(x) = −k_r (r² − R²)/(2R²) p − k_a h n + ω n × p,

    f_C = −∇V_C,  V_C = k_r (r² − R²)² / (8R²) + ½ k_a h²,      f_R = ω n × p.

Near the circle the radial term is −k_r (r − R) p/r: the flow converges onto the circle at the
rate k_r and turns along it at the speed ω r = v (counter-clockwise about n). V_C is smooth
everywhere (the centre is its only other critical point, a local maximum in the plane), and
f_R is tangential: ∇V_C · f_R = 0, the rotation neither stores nor releases potential. The
circle is the attractor, so the DS's "attractor" (`attractor`) is its centre: what a
distance-scheduled gain, a display or a contact surface refer to.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from pds.protocol.ds_fields import FiniteFloat, FrozenSpec, Vector, check_length

__all__ = ["MAX_CYCLE_SPEED_M_PER_S", "LimitCycleDSSpec"]

MAX_CYCLE_SPEED_M_PER_S = 2.0
"""The fastest speed along a limit cycle a task may ask for [m/s]."""


class LimitCycleDSSpec(FrozenSpec):
    """A circle of radius `radius_m` about `center` in the plane normal to `axis`, traversed at
    `speed_m_per_s` (counter-clockwise about the axis; negative: clockwise)."""

    type: Literal["limit_cycle"] = "limit_cycle"
    center: Vector = Field(description="The circle's centre c [m] (3 entries)")
    axis: Vector = Field(
        description="The circle's axis n (normalised when used; 3 entries): it turns "
        "counter-clockwise about it"
    )
    radius_m: float = Field(gt=0.0, le=2.0, allow_inf_nan=False, strict=True)
    speed_m_per_s: FiniteFloat = Field(
        description="The speed along the circle v [m/s]; negative turns it clockwise"
    )
    radial_rate_per_s: float = Field(
        2.0,
        gt=0.0,
        le=100.0,
        allow_inf_nan=False,
        strict=True,
        description="k_r: how fast the flow converges onto the circle's radius [1/s]",
    )
    axial_rate_per_s: float = Field(
        2.0,
        gt=0.0,
        le=100.0,
        allow_inf_nan=False,
        strict=True,
        description="k_a: how fast it converges onto the circle's plane [1/s]",
    )

    @model_validator(mode="after")
    def _check(self) -> LimitCycleDSSpec:
        check_length(self.center, "center", 3, "a 3-D point")
        check_length(self.axis, "axis", 3, "a 3-D vector")
        if max(abs(v) for v in self.axis) > 1e6 or math.hypot(*self.axis) < 1e-9:
            raise ValueError(
                f"axis: expected a non-zero vector with components within ±1e6, got {self.axis}"
            )
        if abs(self.speed_m_per_s) > MAX_CYCLE_SPEED_M_PER_S:
            raise ValueError(
                f"speed_m_per_s: expected at most {MAX_CYCLE_SPEED_M_PER_S:g} m/s in "
                f"magnitude, got {self.speed_m_per_s:g}"
            )
        return self

    @property
    def dim(self) -> int:
        """State dimension N = 3."""
        return 3

    @property
    def attractor(self) -> list[float]:
        """The circle's centre [m] (see the module's docstring)."""
        return list(self.center)

"""Perturbation files: scripted "virtual human" forces on the end effector in simulation.

A file is a list of force profiles that are summed, then clipped in norm to a global limit:

    F(t, x, ẋ) = clip(Σ_i F_i(t, x, ẋ), max_force_n),   clip(v, m) = v · min(1, m / ‖v‖)

All forces are in world axes [N] and act at the end-effector point (no torque); all times are
simulation time [s] from the start of the run. Each profile is non-zero only inside its window
[start, end) (half-open: at t = end the profile is already zero). The evaluation of a file is
`pds.protocol.force_profile.ForceProfile`; this module only defines and validates the data.

Example (YAML)::

    version: 1
    max_force_n: 100.0          # global clip of the summed force [N]
    profiles:
      - type: step              # 15 N along +y from 1.0 s to 2.5 s
        start_s: 1.0
        end_s: 2.5
        force: [0.0, 15.0, 0.0]

`profiles: []` is a valid file meaning "no perturbation".
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from pds.protocol.errors import (
    SpecError,
    describe_value,
    spec_error_from_validation,
    syntax_error_detail,
)

__all__ = [
    "PROFILE_TYPES",
    "HandSpringSpec",
    "HandWaypoint",
    "ImpulseSpec",
    "PerturbationFile",
    "PerturbationSpec",
    "RampSpec",
    "RandomSpec",
    "StepSpec",
    "load_perturbation_file",
    "parse_perturbation",
]

PROFILE_TYPES: tuple[str, ...] = ("impulse", "step", "ramp", "hand_spring", "random")
"""Accepted values of a profile's `type`, in documentation order."""


# ---------------------------------------------------------------------------------------------
# Checked scalar and vector types (messages name what is accepted, with units).


def _is_real(value: object) -> bool:
    """A real number that is not a bool (YAML's `yes` must not become 1.0)."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def _fail(kind: str, message: str) -> PydanticCustomError:
    """A custom pydantic error whose text is exactly `message` (no "Value error, " prefix)."""
    return PydanticCustomError(kind, "{detail}", {"detail": message})


def _real(unit: str, *, ge: float | None = None, gt: float | None = None) -> Callable[[Any], float]:
    """A before-validator accepting a finite real x with x ≥ ge / x > gt, in [unit]."""
    bound = f" ≥ {ge:g}" if ge is not None else f" > {gt:g}" if gt is not None else ""
    expected = f"expected a finite number{bound} [{unit}]"

    def check(value: Any) -> float:
        if not _is_real(value):
            raise _fail("real_number", f"{expected}, got {describe_value(value)}")
        x = float(value)
        if not math.isfinite(x) or (ge is not None and x < ge) or (gt is not None and x <= gt):
            raise _fail("real_number", f"{expected}, got {describe_value(value)}")
        return x

    return check


def _vector3(unit: str) -> Callable[[Any], tuple[float, float, float]]:
    """A before-validator accepting a list of 3 finite reals [unit] (or a shape-(3,) array)."""
    expected = f"expected 3 finite numbers [{unit}]"

    def check(value: Any) -> tuple[float, float, float]:
        if isinstance(value, np.ndarray):
            value = value.tolist() if value.ndim == 1 else value
        if not isinstance(value, list | tuple):
            raise _fail("vector3", f"{expected}, got {describe_value(value)}")
        if len(value) != 3:
            raise _fail("vector3", f"{expected}, got {len(value)}")
        for index, item in enumerate(value):
            if not _is_real(item) or not math.isfinite(float(item)):
                raise _fail("vector3", f"{expected}, got {describe_value(item)} at index {index}")
        return (float(value[0]), float(value[1]), float(value[2]))

    return check


def _integer(*, ge: int) -> Callable[[Any], int]:
    """A before-validator accepting an int ≥ ge (not a bool, not a float)."""

    def check(value: Any) -> int:
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < ge:
            raise _fail("integer", f"expected an integer ≥ {ge}, got {describe_value(value)}")
        return int(value)

    return check


Seconds = Annotated[float, BeforeValidator(_real("s", ge=0.0))]
"""A time or duration ≥ 0 [s]."""
PositiveSeconds = Annotated[float, BeforeValidator(_real("s", gt=0.0))]
"""A duration > 0 [s]."""
PositiveNewtons = Annotated[float, BeforeValidator(_real("N", gt=0.0))]
"""A force magnitude > 0 [N]."""
Stiffness = Annotated[float, BeforeValidator(_real("N/m", ge=0.0))]
"""A translational stiffness ≥ 0 [N/m]."""
Damping = Annotated[float, BeforeValidator(_real("N s/m", ge=0.0))]
"""A translational damping ≥ 0 [N s/m]."""
PositiveHertz = Annotated[float, BeforeValidator(_real("Hz", gt=0.0))]
"""A frequency > 0 [Hz]."""
Force3 = Annotated[tuple[float, float, float], BeforeValidator(_vector3("N"))]
"""A force in world axes, (fx, fy, fz) [N]."""
Position3 = Annotated[tuple[float, float, float], BeforeValidator(_vector3("m"))]
"""A point in world axes, (x, y, z) [m]."""
Velocity3 = Annotated[tuple[float, float, float], BeforeValidator(_vector3("m/s"))]
"""A velocity in world axes, (vx, vy, vz) [m/s]."""
Seed = Annotated[int, BeforeValidator(_integer(ge=0))]
"""A random seed, an integer ≥ 0 (used modulo 2⁶⁴)."""


class _Spec(BaseModel):
    """Common configuration: immutable, no unknown keys, no nan/inf, no silent coercion."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)


def _after(earlier: str, unit: str = "s") -> Callable[[Any, float, ValidationInfo], float]:
    """A field validator requiring the field to be strictly greater than field `earlier`."""

    def check(cls: Any, value: float, info: ValidationInfo) -> float:
        start = info.data.get(earlier)
        if start is not None and value <= start:
            raise _fail(
                "time_order",
                f"expected a time after {earlier} = {start:g} [{unit}], got {value:g}",
            )
        return value

    return check


# ---------------------------------------------------------------------------------------------
# Profiles.


class ImpulseSpec(_Spec):
    """A short force pulse of peak `force` lasting `duration_s`.

    With τ = (t − start_s) / duration_s and T = duration_s:

    * ``shape: half_sine`` (default, continuous in t): F(t) = force · sin(π τ) for 0 ≤ τ < 1;
      impulse ∫F dt = (2/π) · force · T [N s].
    * ``shape: rectangular`` (jumps at both ends): F(t) = force for 0 ≤ τ < 1;
      impulse = force · T [N s].

    Zero outside [start_s, start_s + duration_s).

    Attributes:
        start_s: Pulse onset [s], ≥ 0.
        duration_s: Pulse length T [s], > 0 (a push is typically 0.02 to 0.2 s).
        force: Peak force (fx, fy, fz) in world axes [N].
        shape: ``half_sine`` or ``rectangular``.
    """

    type: Literal["impulse"]
    start_s: Seconds
    duration_s: PositiveSeconds
    force: Force3
    shape: Literal["half_sine", "rectangular"] = "half_sine"

    @property
    def window_s(self) -> tuple[float, float]:
        """[begin, end) outside which the force is zero [s]."""
        return (self.start_s, self.start_s + self.duration_s)


class StepSpec(_Spec):
    """A constant force switched on at `start_s` and off at `end_s`.

    F(t) = force for start_s ≤ t < end_s, else 0 (it jumps at both ends).

    Attributes:
        start_s: Switch-on time [s], ≥ 0.
        end_s: Switch-off time [s], > start_s.
        force: The force (fx, fy, fz) in world axes [N].
    """

    type: Literal["step"]
    start_s: Seconds
    end_s: Seconds
    force: Force3

    _end_after_start = field_validator("end_s")(_after("start_s"))

    @property
    def window_s(self) -> tuple[float, float]:
        """[begin, end) outside which the force is zero [s]."""
        return (self.start_s, self.end_s)


class RampSpec(_Spec):
    """A trapezoid: linear rise to `force`, hold, linear fall back to zero.

    With τ = t − start_s, r = rise_s, h = hold_s, f = fall_s:

        F = force · τ / r              for 0 ≤ τ < r
        F = force                      for r ≤ τ < r + h
        F = force · (r + h + f − τ) / f  for r + h ≤ τ < r + h + f
        F = 0                          otherwise

    Continuous in t when rise_s > 0 and fall_s > 0 (a zero rise or fall is a jump).

    Attributes:
        start_s: Start of the rise [s], ≥ 0.
        rise_s: Rise time r [s], ≥ 0.
        hold_s: Time at full force h [s], ≥ 0.
        fall_s: Fall time f [s], ≥ 0; r + h + f must be > 0.
        force: Plateau force (fx, fy, fz) in world axes [N].
    """

    type: Literal["ramp"]
    start_s: Seconds
    rise_s: Seconds
    hold_s: Seconds
    fall_s: Seconds
    force: Force3

    @model_validator(mode="after")
    def _not_empty(self) -> RampSpec:
        """Reject a ramp of zero total length (it would never act)."""
        if self.rise_s + self.hold_s + self.fall_s <= 0.0:
            raise _fail("ramp_length", "expected rise_s + hold_s + fall_s > 0 [s], got 0")
        return self

    @property
    def window_s(self) -> tuple[float, float]:
        """[begin, end) outside which the force is zero [s]."""
        return (self.start_s, self.start_s + self.rise_s + self.hold_s + self.fall_s)


class HandWaypoint(_Spec):
    """One point of a hand trajectory.

    Attributes:
        t_s: Simulation time at which the hand is at `position` [s], ≥ 0.
        position: Hand point (x, y, z) in world axes [m].
    """

    t_s: Seconds
    position: Position3


class HandSpringSpec(_Spec):
    """A spring-damper pulling the end effector toward a moving "hand" point.

    For start_s ≤ t < end_s, with end-effector position x [m] and velocity ẋ [m/s]:

        F = clip(K (p_hand(t) − x) − D ẋ, max_force),   K = stiffness, D = damping

    (D damps the absolute end-effector velocity, as a hand bracing against the motion would.)
    The hand moves either in a straight line, p_hand(t) = hand_start + hand_velocity · (t −
    start_s), or piecewise linearly through `waypoints` (held at the first point before the
    first waypoint time and at the last point after the last one). Give `hand_start` (with an
    optional `hand_velocity`, default 0) or `waypoints`, not both.

    The force jumps when the spring engages at start_s unless the hand starts at the end
    effector, and drops to zero at end_s (the hand lets go).

    Attributes:
        start_s: Grasp time [s], ≥ 0.
        end_s: Release time [s], > start_s.
        stiffness: K [N/m], ≥ 0.
        damping: D [N s/m], ≥ 0.
        hand_start: Hand point at start_s (x, y, z) in world axes [m].
        hand_velocity: Constant hand velocity in world axes [m/s].
        waypoints: Hand trajectory, times strictly increasing, simulation time [s].
        max_force: Norm limit of this profile's force [N], > 0.
    """

    type: Literal["hand_spring"]
    start_s: Seconds
    end_s: Seconds
    stiffness: Stiffness
    damping: Damping
    hand_start: Position3 | None = None
    hand_velocity: Velocity3 | None = None
    waypoints: list[HandWaypoint] | None = None
    max_force: PositiveNewtons

    _end_after_start = field_validator("end_s")(_after("start_s"))

    @field_validator("waypoints")
    @classmethod
    def _increasing_times(cls, value: list[HandWaypoint] | None) -> list[HandWaypoint] | None:
        """Waypoint times must strictly increase, and there must be at least one waypoint."""
        if value is None:
            return value
        if not value:
            raise _fail("waypoints", "expected at least one waypoint {t_s, position}, got []")
        for i in range(1, len(value)):
            if value[i].t_s <= value[i - 1].t_s:
                raise _fail(
                    "waypoints",
                    f"expected strictly increasing t_s [s], got waypoints.{i}.t_s = "
                    f"{value[i].t_s:g} after waypoints.{i - 1}.t_s = {value[i - 1].t_s:g}",
                )
        return value

    @model_validator(mode="after")
    def _one_trajectory(self) -> HandSpringSpec:
        """Exactly one of hand_start(+hand_velocity) or waypoints."""
        if self.waypoints is not None and (
            self.hand_start is not None or self.hand_velocity is not None
        ):
            raise _fail(
                "hand_trajectory",
                "expected either hand_start (+ hand_velocity) or waypoints, got both",
            )
        if self.waypoints is None and self.hand_start is None:
            raise _fail(
                "hand_trajectory",
                "expected hand_start [m] (+ optional hand_velocity [m/s]) or waypoints, got "
                "neither",
            )
        return self

    @property
    def window_s(self) -> tuple[float, float]:
        """[begin, end) outside which the force is zero [s]."""
        return (self.start_s, self.end_s)


class RandomSpec(_Spec):
    """A seeded, smooth, band-limited random force, peak norm `max_force`.

    Per axis a sum of sinusoids with frequencies in [0.1, 1] · bandwidth_hz and seeded phases
    and amplitudes, multiplied by a raised-cosine fade-in/out of length `fade_s` at each end of
    the window, scaled so that the largest norm over the window is `max_force`, and finally
    norm-clipped to `max_force` (the construction is in
    `pds.protocol.force_profile.random_components`). The same seed gives the same sinusoids
    on every machine and numpy version (the generator is SplitMix64, not numpy's), hence the
    same force up to floating-point rounding; the value at t depends on t only, not on how
    often or in which order it is evaluated.

    Attributes:
        start_s: Window start [s], ≥ 0.
        end_s: Window end [s], > start_s.
        seed: Integer ≥ 0 selecting the realisation.
        max_force: Peak force norm [N], > 0.
        bandwidth_hz: Highest frequency in the force [Hz], > 0.
        fade_s: Raised-cosine fade at each end [s], ≥ 0, capped at half the window; 0 gives
            jumps at the window edges.
    """

    type: Literal["random"]
    start_s: Seconds
    end_s: Seconds
    seed: Seed
    max_force: PositiveNewtons
    bandwidth_hz: PositiveHertz
    fade_s: Seconds = 0.25

    _end_after_start = field_validator("end_s")(_after("start_s"))

    @property
    def window_s(self) -> tuple[float, float]:
        """[begin, end) outside which the force is zero [s]."""
        return (self.start_s, self.end_s)


def _profile_type(value: Any) -> str | None:
    """The `type` tag of a raw or validated profile, or None (then pydantic reports it)."""
    tag = value.get("type") if isinstance(value, dict) else getattr(value, "type", None)
    return tag if isinstance(tag, str) else None


PerturbationSpec = Annotated[
    Annotated[ImpulseSpec, Tag("impulse")]
    | Annotated[StepSpec, Tag("step")]
    | Annotated[RampSpec, Tag("ramp")]
    | Annotated[HandSpringSpec, Tag("hand_spring")]
    | Annotated[RandomSpec, Tag("random")],
    Discriminator(
        _profile_type,
        custom_error_type="profile_type",
        custom_error_message="expected one of " + ", ".join(PROFILE_TYPES),
        custom_error_context={"discriminator": "type"},
    ),
]
"""One force profile, selected by its `type` field."""


class PerturbationFile(_Spec):
    """A perturbation file: profiles summed, then clipped to `max_force_n` in norm.

    Attributes:
        version: File format version; only 1.
        profiles: The force profiles; empty means no perturbation.
        max_force_n: Global safety clip of the summed force norm [N], > 0.
        port: How the force reaches the arm. "physical" (the default): the simulator pushes
            the end effector, a disturbance the controller only meters (simulation only).
            "virtual": the controller adds it to its command as Jᵀ F, within the torque
            bound, as a remote user's force reaches a real arm. Both are audited as supplied.
    """

    version: Literal[1] = 1
    profiles: list[PerturbationSpec] = []
    max_force_n: PositiveNewtons = 100.0
    port: Literal["physical", "virtual"] = "physical"

    @field_validator("version", mode="before")
    @classmethod
    def _exact_version(cls, value: Any) -> Any:
        """Only the integer 1 (pydantic would also take True and 1.0)."""
        if type(value) is not int or value != 1:
            raise _fail("version", f"expected 1, got {describe_value(value)}")
        return value

    @property
    def end_time_s(self) -> float:
        """Last time any profile can be non-zero [s]; 0 for no profiles."""
        return max((p.window_s[1] for p in self.profiles), default=0.0)


# ---------------------------------------------------------------------------------------------
# Loading.


def parse_perturbation(
    data: object, source: str | os.PathLike[str] | None = None
) -> PerturbationFile:
    """Validate a parsed document (a mapping from YAML/JSON) as a `PerturbationFile`.

    Raises:
        SpecError: One line naming the first invalid field, e.g.
            ``profiles.0.force: expected 3 finite numbers [N], got 2``.
    """
    try:
        return PerturbationFile.model_validate(data)
    except ValidationError as err:
        raise spec_error_from_validation(err, data, source) from err


def load_perturbation_file(path: str | os.PathLike[str]) -> PerturbationFile:
    """Read and validate a perturbation file, YAML (.yaml, .yml) or JSON (.json).

    A blank file is rejected (it is more likely truncated than meant); write ``profiles: []``
    for no perturbation.

    Raises:
        SpecError: The file cannot be read or parsed, or is invalid; one line starting with the
            path.
    """
    file = Path(path)
    suffix = file.suffix.lower()
    if suffix not in (".yaml", ".yml", ".json"):
        raise SpecError(f"expected a .yaml, .yml or .json file, got suffix {suffix!r}", file)
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise SpecError(f"cannot read file ({reason})", file) from err
    try:
        data = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        detail = syntax_error_detail(err)
        raise SpecError(
            f"not valid {'JSON' if suffix == '.json' else 'YAML'}: {detail}", file
        ) from err
    if data is None:
        raise SpecError("file is empty; write `profiles: []` for no perturbation", file)
    return parse_perturbation(data, file)

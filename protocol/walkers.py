"""The walkers pds knows: parameter profiles of the compass-gait biped, as data (YAML files in
`walker_profiles/`, each citing its source), read by a pydantic model like the arm's task files.
The walking package (`pds.server.walking`) simulates and analyses them; this module only says
what a profile holds, so it imports nothing of pds."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class WalkerProfileError(ValueError):
    """No walker profile of that name, or a profile that does not parse."""


class CompassGaitProfile(BaseModel):
    """A compass-gait biped: two legs of length l = a + b at a frictionless hip, a point mass
    m_H at the hip and m on each leg, a from its foot; walking down a slope of `slope_deg`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: int = Field(1, ge=1, le=1)
    name: str = Field(min_length=1, max_length=64)
    source: str = Field(min_length=1, description="Where the figures come from")
    hip_mass_kg: Positive
    leg_mass_kg: Positive
    a_m: Positive = Field(description="A leg's mass from its foot [m]")
    b_m: Positive = Field(description="A leg's mass from the hip [m]")
    gravity_m_per_s2: Positive = 9.81
    slope_deg: float = Field(ge=0.0, lt=30.0, allow_inf_nan=False)

    @property
    def leg_length_m(self) -> float:
        return self.a_m + self.b_m

    @property
    def slope_rad(self) -> float:
        return math.radians(self.slope_deg)


PROFILES_DIR = Path(str(resources.files("pds.protocol") / "walker_profiles"))
DEFAULT_WALKER = "goswami1998"


def load_walker_profile(name_or_path: str | Path = DEFAULT_WALKER) -> CompassGaitProfile:
    """The profile called `name_or_path` in `walker_profiles/`, or the YAML file at that path.

    Raises:
        WalkerProfileError: No such profile, or it does not parse (the message says where).
    """
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = PROFILES_DIR / f"{name_or_path}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in PROFILES_DIR.glob("*.yaml"))
            raise WalkerProfileError(
                f"no walker profile {str(name_or_path)!r}; known: {', '.join(known)}"
            )
    try:
        data = yaml.safe_load(path.read_text())
        return CompassGaitProfile.model_validate(data)
    except (OSError, yaml.YAMLError, ValidationError) as err:
        raise WalkerProfileError(f"{path}: {err}") from err

"""The worlds a simulated arm can stand in (`--scene`), by name; `pds.sim_backend.scenes` builds
them. Here so that a command's flags can list them without loading the simulator."""

from __future__ import annotations

SCENES: dict[str, str] = {
    "none": "the arm alone (default)",
    "table": "a sphere tool on the flange and a table before the arm, for contact tasks on the "
    "plane z = 0.22 m (docs/contact.md)",
}

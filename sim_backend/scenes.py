"""Worlds around the simulated arm: what `--scene` adds to it (`pds controller`, `pds up`,
`pds sim`), and what the contact experiment runs in.

- ``table``: a sphere tool of `TOOL_RADIUS_M` centred on the end-effector point, and a table
  before the arm whose top is at `TABLE_TOP_Z_M`, held by a mocap body (an experiment can move
  it or take it away). A contact task on it names the plane z = `SURFACE_Z_M`, where the
  controlled point meets the table (docs/contact.md). The tool adds no mass: the controllers'
  model and the simulated arm stay identical.

The bodies are added to the arm's `MjSpec`, so a scene fits every robot profile, MJCF or URDF.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pds.protocol.scenes import SCENES as SCENE_DESCRIPTIONS

if TYPE_CHECKING:  # MuJoCo is loaded where a scene is built, not where its names are listed
    import mujoco

SCENES = tuple(SCENE_DESCRIPTIONS)
TABLE_TOP_Z_M = 0.20
TABLE_CENTER_XY_M = (0.6, 0.0)
TABLE_HALF_SIZE_M = (0.25, 0.25, 0.02)
TOOL_RADIUS_M = 0.02
SURFACE_Z_M = TABLE_TOP_Z_M + TOOL_RADIUS_M
"""Where the controlled point meets the table: its top raised by the tool's radius [m]."""
FRICTION = 0.2
"""Sliding friction of tool and table (MuJoCo takes the larger of two geoms'): a polishing pad
on a varnished surface."""
CONTACT_SOLIMP = (0.0, 0.95, 0.002, 0.5, 2.0)
"""MuJoCo's impedance of the tool–table contact, d from 0 at touch to 0.95 at 2 mm: a pad that
gives under pressure. At MuJoCo's default (0.9 at touch) a tool sliding with friction loses and
regains contact every few steps (its soft contact trades the normal residual against the
friction's), and the force alternates between 0 and twice its mean."""
TOOL_CONTYPE, TOOL_CONAFFINITY = 4, 0
TABLE_CONTYPE, TABLE_CONAFFINITY = 1, 6
"""The tool (4) touches the table (conaffinity 6 = 4 | 2), and so does the arm (2)."""


def add_scene(spec: mujoco.MjSpec, scene: str, ee_site: str) -> None:
    """Add `scene` (one of `SCENES`) to the arm's `spec`, in place.

    Raises:
        ValueError: An unknown scene, or no site `ee_site` to mount a tool on.
    """
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {', '.join(SCENES)}, got {scene!r}")
    if scene == "none":
        return
    import mujoco

    site = spec.site(ee_site)
    if site is None:
        raise ValueError(f"scene {scene!r}: the arm has no site {ee_site!r} to mount the tool on")
    friction = [FRICTION, 0.005, 0.0001]
    site.parent.add_geom(
        name="tool",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[TOOL_RADIUS_M, 0.0, 0.0],
        pos=list(site.pos),
        contype=TOOL_CONTYPE,
        conaffinity=TOOL_CONAFFINITY,
        friction=friction,
        solimp=list(CONTACT_SOLIMP),
        rgba=[0.95, 0.55, 0.15, 1.0],
        mass=0.0,
        group=1,
    )
    hx, hy, hz = TABLE_HALF_SIZE_M
    x, y = TABLE_CENTER_XY_M
    table = spec.worldbody.add_body(name="table", mocap=True, pos=[x, y, TABLE_TOP_Z_M - hz])
    table.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, hz],
        contype=TABLE_CONTYPE,
        conaffinity=TABLE_CONAFFINITY,
        friction=friction,
        solimp=list(CONTACT_SOLIMP),
        rgba=[0.55, 0.45, 0.35, 1.0],
    )

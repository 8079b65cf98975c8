"""The files a learned DS is kept in: its model, in the public layout of its family where one
exists, and a pds task that runs it on the arm.

Every file is written under a temporary name in the output folder, read back with pds's own
loader and compared with what was meant, and only then renamed to its name: a failed write or
check leaves nothing behind (LearningError).

The model file (`write_model`):

| spec | file | layout (writer) | read back with |
|---|---|---|---|
| LPV-DS | `lpvds.yaml` | ds-opt (`write_lpvds_yaml`) | `LPVDSSpec.from_lpvds_file` |
| SEDS | `seds.yaml` | LASA ds_motion_generator (`write_seds_yaml`) | `SEDSSpec.from_seds_file` |
| linear, modulated | `ds.yaml` | pds's DS YAML (`spec.model_dump()`) | `load_ds_spec` |

The public layouts hold no potential: their read-back is compared without it, and the task names
it next to the file.

The task (`write_task`, `task.yaml`): a 3-D model runs as learned, its model file named by the
task. A 2-D model is lifted into a plane of the arm's workspace (`lift_to_plane`): X = o + s E x,
E the plane's two axes, and a stable normal direction, f(X) = s E f_2(Eᵀ(X − o)/s) − λ_n n nᵀ
(X − X*), built as a 3-D spec of the same family, so the certificate carries over
(A_kᵀP + PA_k ≼ −εI in the plane, −2λ_n p_n on the normal).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from pds.protocol.ds import (
    AutoPotentialSpec,
    EllipsoidObstacleSpec,
    GPModulationSpec,
    LimitCycleDSSpec,
    LinearDSSpec,
    LPVDSSpec,
    ModulatedDSSpec,
    PotentialSpec,
    QuadraticPotentialSpec,
    SEDSSpec,
    load_ds_spec,
)
from pds.protocol.errors import SpecError
from pds.server.learning.model import DemonstrationSet, FloatArray, LearnedDS, LearningError

__all__ = [
    "NORMAL_RATE",
    "PLANES",
    "WORKSPACE_CENTRE",
    "WORKSPACE_SPAN",
    "Placement",
    "Plane",
    "lift_to_plane",
    "model_file_name",
    "placement_for",
    "write_model",
    "write_task",
]

AnySpec = LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec | LimitCycleDSSpec
Plane = Literal["yz", "xz", "xy"]

PLANES: dict[str, tuple[tuple[int, int], int]] = {
    "yz": ((1, 2), 0),
    "xz": ((0, 2), 1),
    "xy": ((0, 1), 2),
}
"""Plane → (the world axes that the model's x and y become, the normal axis). "yz" is a vertical
plane facing the arm (a whiteboard in front of it), "xz" a vertical plane beside it, "xy" a table
top."""
WORKSPACE_CENTRE = (0.55, 0.0, 0.4)
"""Where the centre of a lifted set's bounding box goes [m] (the arm's workspace is about
x 0.3–0.7, y −0.3–0.3, z 0.2–0.6; the examples' attractors are at x = 0.55)."""
WORKSPACE_SPAN = 0.3
"""A lifted set is scaled so that the larger side of its bounding box spans this [m]."""
NORMAL_RATE = 2.0
"""λ_n [1/s]: the lifted DS pulls back onto the plane as ė_n = −λ_n e_n."""
READBACK_RTOL = 1e-9
"""Read-back numbers must match what was written to this relative tolerance."""

_TASK_CONTROLLER: dict[str, Any] = {
    "type": "passive_ds",
    "lambdas_Ns_per_m": [20.0, 200.0, 200.0],
    "tank": {"capacity_J": 10.0, "initial_J": 10.0},
}
_TASK_ORIENTATION: dict[str, Any] = {"damping_Nms_per_rad": 4.0}


@dataclass(frozen=True)
class Placement:
    """How a 2-D model is put in the arm's workspace: X = origin + scale · E x.

    Attributes:
        plane: which world plane ("yz", "xz", "xy").
        embedding: E, 3×2, its columns the world axes of the model's x and y.
        normal: n, the world axis normal to the plane (3,).
        origin: o [m] (3,).
        scale: s, metres of the workspace per metre of the demonstrations.
    """

    plane: str
    embedding: FloatArray
    normal: FloatArray
    origin: FloatArray
    scale: float

    def point(self, x: FloatArray) -> FloatArray:
        """A model point (2,) in the world (3,) [m]."""
        return self.origin + self.scale * (self.embedding @ x)


def placement_for(
    demos: DemonstrationSet, plane: Plane = "yz", scale: float | None = None
) -> Placement:
    """The placement of a 2-D set: its bounding box's centre at `WORKSPACE_CENTRE`, scaled so
    that its larger side spans `WORKSPACE_SPAN` (or by `scale`)."""
    if plane not in PLANES:
        raise LearningError(f"plane: expected one of {', '.join(PLANES)}, got {plane!r}")
    (a, b), n = PLANES[plane]
    embedding = np.zeros((3, 2))
    embedding[a, 0] = embedding[b, 1] = 1.0
    normal = np.zeros(3)
    normal[n] = 1.0
    positions, _ = demos.stacked()
    low = np.minimum(positions.min(axis=0), demos.attractor)
    high = np.maximum(positions.max(axis=0), demos.attractor)
    extent = float(np.max(high - low))
    if scale is None:
        scale = WORKSPACE_SPAN / extent if extent > 0.0 else 1.0
    if not (math.isfinite(scale) and scale > 0.0):
        raise LearningError(f"scale: expected a finite factor > 0, got {scale}")
    centre = 0.5 * (low + high)
    origin = np.asarray(WORKSPACE_CENTRE) - scale * (embedding @ centre)
    return Placement(plane, embedding, normal, origin, float(scale))


def _lift_matrix(m: FloatArray, place: Placement, normal_value: float) -> FloatArray:
    """E M Eᵀ + normal_value · n nᵀ (3×3) of a 2×2 block M."""
    e, n = place.embedding, place.normal
    return e @ m @ e.T + normal_value * np.outer(n, n)


def _lift_potential(potential: PotentialSpec, place: Placement) -> PotentialSpec:
    if isinstance(potential, QuadraticPotentialSpec):
        p = _lift_matrix(np.array(potential.P), place, NORMAL_RATE)
        return QuadraticPotentialSpec(P=p.tolist())
    return potential


def lift_to_plane(spec: AnySpec, place: Placement) -> AnySpec:
    """The 3-D DS of the same family as the 2-D `spec`, placed by `place` with the stable
    normal direction (the module's docstring); `spec` unchanged if it is 3-D already.

    Linear: A₃ = E A Eᵀ − λ_n nnᵀ. LPV-DS: A_k the same way, μ_k ↦ o + sEμ_k,
    Σ_k ↦ s²EΣ_kEᵀ + σ²nnᵀ with one σ² for every component, so the gate γ does not depend on the
    normal coordinate. SEDS: μ = [sEμ_x; sEμ_ẋ], Σ_xx as LPV-DS's, Σ_ẋx ↦ s²EΣ_ẋxEᵀ − λ_nσ²nnᵀ
    (so A_k = Σ_ẋxΣ_xx⁻¹ ↦ EA_kEᵀ − λ_nnnᵀ and b_k stays 0). Modulated: the base lifted; an LMDS
    GP modulation's inputs placed, its angles θ_i turned into rotation vectors θ_i u about the
    plane's normal u = E₁ × E₂, its length scale and inner radius × s (so in the plane M is the
    2-D one; off it the GP's weight decays); an ellipsoid obstacle stretched 1000× along n.
    Attractor: o + sEx*.
    """
    if spec.dim == 3:
        return spec
    if isinstance(spec, LimitCycleDSSpec):  # 3-D by construction; for the type checker
        raise LearningError("lift: a limit cycle is 3-D already")
    s, e = place.scale, place.embedding
    if isinstance(spec, ModulatedDSSpec):
        modulations: list[EllipsoidObstacleSpec | GPModulationSpec] = []
        for mod in spec.modulations:
            if isinstance(mod, GPModulationSpec):
                # The in-plane angle θ (counter-clockwise) becomes the rotation vector θ u, u
                # the plane's normal oriented by its axes; distances scale by s.
                axis = np.cross(e[:, 0], e[:, 1])
                modulations.append(
                    mod.model_copy(
                        update={
                            "inputs": [place.point(np.array(x)).tolist() for x in mod.inputs],
                            "angle_weights": [(w[0] * axis).tolist() for w in mod.angle_weights],
                            "length_scale": s * mod.length_scale,
                            "inner_radius": s * mod.inner_radius,
                        }
                    )
                )
            elif isinstance(mod, EllipsoidObstacleSpec):
                semi = s * (e @ np.array(mod.semi_axes)) + 1e3 * s * max(mod.semi_axes) * (
                    place.normal
                )
                modulations.append(
                    EllipsoidObstacleSpec(
                        center=place.point(np.array(mod.center)).tolist(),
                        semi_axes=semi.tolist(),
                        rho=mod.rho,
                    )
                )
            else:
                raise LearningError(
                    f"lift: a 2-D modulated DS with a {mod.type} modulation cannot be placed in "
                    "the workspace (local rotations are 3-D only)"
                )
        base = spec.base
        if isinstance(base, LimitCycleDSSpec):  # the model refuses it; for the type checker
            raise LearningError("lift: a modulated DS's base must have an attractor point")
        return ModulatedDSSpec(
            base=lift_to_plane(base, place),
            modulations=modulations,
            potential=_lift_potential(spec.potential, place),
        )
    attractor = place.point(np.array(spec.attractor)).tolist()
    potential = _lift_potential(spec.potential, place)
    if isinstance(spec, LinearDSSpec):
        a = _lift_matrix(np.array(spec.A), place, -NORMAL_RATE)
        return LinearDSSpec(A=a.tolist(), attractor=attractor, potential=potential)
    if isinstance(spec, LPVDSSpec):
        sigma = np.array(spec.covariances)
        normal_var = s**2 * float(np.max(np.linalg.eigvalsh(sigma)))
        return LPVDSSpec(
            priors=spec.priors,
            means=[place.point(np.array(mu)).tolist() for mu in spec.means],
            covariances=[_lift_matrix(s**2 * c, place, normal_var).tolist() for c in sigma],
            A=[_lift_matrix(np.array(a), place, -NORMAL_RATE).tolist() for a in spec.A],
            attractor=attractor,
            potential=potential,
        )
    mu, sigma = np.array(spec.means), np.array(spec.covariances)
    normal_var = s**2 * float(np.max(np.linalg.eigvalsh(sigma[:, :2, :2])))
    means, covariances = [], []
    for mu_k, sigma_k in zip(mu, sigma, strict=True):
        means.append(np.concatenate([s * (e @ mu_k[:2]), s * (e @ mu_k[2:])]).tolist())
        block = np.zeros((6, 6))
        block[:3, :3] = _lift_matrix(s**2 * sigma_k[:2, :2], place, normal_var)
        block[3:, :3] = _lift_matrix(s**2 * sigma_k[2:, :2], place, -NORMAL_RATE * normal_var)
        block[:3, 3:] = block[3:, :3].T
        block[3:, 3:] = _lift_matrix(s**2 * sigma_k[2:, 2:], place, NORMAL_RATE**2 * normal_var)
        covariances.append(block.tolist())
    return SEDSSpec(
        priors=spec.priors,
        means=means,
        covariances=covariances,
        attractor=attractor,
        potential=potential,
    )


# ---------------------------------------------------------------------------------------------
# Writing with a read-back check.


def _close(a: Any, b: Any, path: str = "") -> str | None:
    """Where nested values `a` and `b` differ (numbers to `READBACK_RTOL`), or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{path or '(top)'}: keys {sorted(a)} vs {sorted(b)}"
        for key in a:
            if (where := _close(a[key], b[key], f"{path}.{key}" if path else key)) is not None:
                return where
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return f"{path}: {len(a)} entries vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if (where := _close(x, y, f"{path}.{i}")) is not None:
                return where
        return None
    if isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(a, bool):
        scale = max(abs(float(a)), abs(float(b)))
        return None if abs(float(a) - float(b)) <= READBACK_RTOL * scale + 1e-300 else path
    return None if a == b else path


def _fields(spec: AnySpec, *, with_potential: bool = True) -> dict[str, Any]:
    dump = spec.model_dump(mode="json")
    if not with_potential:
        dump.pop("potential", None)
    return dump


def _write_checked(
    out_dir: Path,
    name: str,
    write: Callable[[Path], object],
    check: Callable[[Path], str | None],
) -> Path:
    """Write with `write(temp path)`, verify with `check(temp path)` (None: good, else what is
    wrong), then rename to `out_dir/name`; on any failure remove the temp file and raise."""
    out_dir.mkdir(parents=True, exist_ok=True)
    handle, temp_name = tempfile.mkstemp(dir=out_dir, prefix=f".{Path(name).stem}-", suffix=".yaml")
    os.close(handle)
    temp = Path(temp_name)
    try:
        write(temp)
        problem = check(temp)
        if problem is not None:
            raise LearningError(f"{name}: read back differs from what was written: {problem}")
        final = out_dir / name
        os.replace(temp, final)
        return final
    except (SpecError, ValueError, OSError) as err:
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        if isinstance(err, LearningError):
            raise
        raise LearningError(f"{name}: cannot write a file that loads back ({message})") from err
    finally:
        temp.unlink(missing_ok=True)


def model_file_name(spec: AnySpec) -> tuple[str, str]:
    """The model file's name and its task `format` for `spec`."""
    if isinstance(spec, LPVDSSpec):
        return "lpvds.yaml", "lpvds"
    if isinstance(spec, SEDSSpec):
        return "seds.yaml", "seds"
    return "ds.yaml", "pds"


def _public_layout(
    spec: LPVDSSpec | SEDSSpec,
) -> tuple[Callable[[LearnedDS, Path], object], Callable[[Path], LPVDSSpec | SEDSSpec]]:
    """The writer of `spec`'s public file layout (ds-opt's, or LASA's SEDS) and pds's reader."""
    if isinstance(spec, LPVDSSpec):
        from pds.server.learning.lpvds import write_lpvds_yaml

        return write_lpvds_yaml, LPVDSSpec.from_lpvds_file
    from pds.server.learning.seds import write_seds_yaml

    return write_seds_yaml, SEDSSpec.from_seds_file


def write_model(learned: LearnedDS, out_dir: str | Path) -> Path:
    """Write `learned`'s model file in `out_dir` (the module's table), verified by reading it
    back with pds's loader; returns its path. LearningError if it does not load back equal."""
    spec = learned.spec
    out = Path(out_dir)
    name, _ = model_file_name(spec)
    if isinstance(spec, LPVDSSpec | SEDSSpec):
        # The public layouts hold no potential: the read-back is compared without it.
        write, read = _public_layout(spec)
        expected = _fields(spec, with_potential=False)
        return _write_checked(
            out,
            name,
            lambda path: write(learned, path),
            lambda path: _close(expected, _fields(read(path), with_potential=False)),
        )
    expected = _fields(spec)
    return _write_checked(
        out,
        name,
        lambda path: path.write_text(
            yaml.safe_dump(expected, sort_keys=False, default_flow_style=None)
        ),
        lambda path: _close(expected, _fields(load_ds_spec(path))),
    )


def write_task(
    learned: LearnedDS,
    demos: DemonstrationSet,
    out_dir: str | Path,
    *,
    plane: Plane = "yz",
    scale: float | None = None,
    model_file: Path | None = None,
) -> Path:
    """Write `task.yaml` in `out_dir`: the learned DS under the passive-DS controller, starting
    at the first demonstration's start (placed like the model). A 3-D model with its
    `model_file` (from `write_model`, in `out_dir`) is named by the task; a 2-D model is lifted
    into `plane` (`placement_for`, `lift_to_plane`) and written inline. Verified with
    `pds.protocol.task.load_task`; returns the path."""
    from pds.protocol.task import load_task

    spec = learned.spec
    start = np.asarray(demos.demonstrations[0].positions[0], dtype=np.float64)
    header = [
        f"# Learned by `pds learn` ({learned.method}, K = {learned.components}) from {demos.name}."
    ]
    ds: dict[str, Any]
    if spec.dim == 2:
        place = placement_for(demos, plane, scale)
        lifted = lift_to_plane(spec, place)
        ds = lifted.model_dump(mode="json")
        start_world = place.point(start)
        header.append(
            f"# The 2-D model lifted into the {place.plane} plane: X = o + s E x with o = "
            f"{np.round(place.origin, 6).tolist()} m, s = {place.scale:.6g}, and a stable normal "
            f"(−{NORMAL_RATE:g} 1/s)."
        )
    else:
        start_world = start
        if model_file is not None:
            _, file_format = model_file_name(spec)
            ds = {"file": Path(model_file).name, "format": file_format}
            if file_format != "pds" or not isinstance(spec.potential, AutoPotentialSpec):
                ds["potential"] = spec.potential.model_dump(mode="json")
        else:
            ds = spec.model_dump(mode="json")
    document = {
        "version": 1,
        "name": f"learned_{learned.method}_{demos.name}".replace(" ", "_"),
        "ds": ds,
        "controller": _TASK_CONTROLLER,
        "orientation": _TASK_ORIENTATION,
        "start": {"position_m": start_world.tolist()},
    }
    text = (
        "\n".join(header)
        + "\n"
        + yaml.safe_dump(document, sort_keys=False, default_flow_style=None)
    )
    out = Path(out_dir)

    def check(path: Path) -> str | None:
        # A task names its model file relative to itself: check it beside the model.
        task = load_task(path)
        if task.ds.dim != 3:
            return f"the task's DS is {task.ds.dim}-D, expected 3-D"
        return None

    return _write_checked(out, "task.yaml", lambda path: path.write_text(text), check)

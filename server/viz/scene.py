"""What `pds viz` draws for one robot, as meshcat commands; no Zenoh, no threads.

Per robot, under `pds/<robot>/`:

- `links/<geom>`: the geoms of the robot's model, posed by MuJoCo's forward kinematics from the
  frame's q — the model the controller simulates (primitives, and the meshes of a URDF's
  collision geometry), so what is drawn is what is simulated;
- `attractor` (a sphere), `streamlines` (integral curves of the task's DS from seeds around the
  attractor), `obstacles/<i>` (the ellipsoids of a modulated DS), and `nominal`, the DS integral
  curve from the current end-effector position;
- `trail`: the end effector's path over the last `TRAIL_S` seconds;
- `forces/<session>`: an arrow per perturbation session with a force, from the end effector;
- `surface` and `contact_force`: a contact task's surface (a translucent square on its plane),
  and the contact force the robot senses, an arrow from the end effector (docs/contact.md);
- `tank`: a bar beside the base whose height is the tank's level over its capacity.

Robots are placed side by side along y, `ROBOT_SPACING_M` apart, in the order they appear.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import meshcat
import meshcat.geometry as g
import meshcat.transformations as tf
import mujoco
import numpy as np

from pds.protocol.ds import EllipsoidObstacleSpec, ModulatedDSSpec
from pds.protocol.state_wire import StateFrame
from pds.protocol.task import PassiveDSControllerSpec, TaskSpec
from pds.server.control.dynamical_system import DynamicalSystem, FloatArray
from pds.server.control.factory import build_task_ds
from pds.server.control.rotations import quaternion_wxyz_to_matrix

ROBOT_SPACING_M = 1.2
TRAIL_S = 10.0
TRAIL_POINTS = 300
FORCE_ARROW_M_PER_N = 0.01
"""Arrow length per newton of force: 15 N → 15 cm."""
MAX_ARROW_M = 0.6
SURFACE_HALF_SIZE_M = 0.3
"""Half the side of the square that draws a contact task's plane [m]."""
CONTACT_ARROW_MIN_N = 0.2
"""A sensed contact force below this draws no arrow [N]."""
TANK_BAR_HEIGHT_M = 0.5
STREAMLINE_SEEDS_PER_AXIS = 3
STREAMLINE_HALF_WIDTH_M = 0.25
INTEGRATION_STEP_S = 0.02
INTEGRATION_STEPS = 250
ARRIVED_M = 2e-3
TRAIL_HZ = 10.0
NOMINAL_HZ = 5.0
MOVED_RAD = 1e-5
"""A joint moved less than this since the links were last posed: not worth sending [rad]."""
MOVED_M = 5e-4
"""The end effector moved less than this: no new trail point, no new nominal curve [m]."""

_LINK_COLORS = {"orange": 0xFF6B0A, "default": 0xE5E5E0}


def integral_curve(ds: DynamicalSystem, start: FloatArray) -> FloatArray:
    """Points of the DS integral curve from `start` (explicit Euler, RK-free: a drawing), until
    it reaches the attractor or `INTEGRATION_STEPS`; shape (M, 3)."""
    points = [np.asarray(start, dtype=float)]
    x = points[0]
    attractor = ds.attractor
    for _ in range(INTEGRATION_STEPS):
        velocity = ds.velocity(x)
        if not np.isfinite(velocity).all():
            break
        x = x + INTEGRATION_STEP_S * velocity
        points.append(x)
        if np.linalg.norm(x - attractor) < ARRIVED_M:
            break
    return np.asarray(points)


def streamline_seeds(attractor: FloatArray) -> FloatArray:
    """A cube of seeds around the attractor (its own point excluded); shape (K, 3)."""
    offsets = np.linspace(
        -STREAMLINE_HALF_WIDTH_M, STREAMLINE_HALF_WIDTH_M, STREAMLINE_SEEDS_PER_AXIS
    )
    grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 3)
    grid = grid[np.linalg.norm(grid, axis=1) > 1e-9]
    return attractor + grid


def _segments(curves: list[FloatArray]) -> FloatArray:
    """Consecutive point pairs of every curve, as LineSegments wants them: shape (3, 2·S)."""
    pairs = [
        np.stack([curve[:-1], curve[1:]], axis=1).reshape(-1, 3)
        for curve in curves
        if len(curve) > 1
    ]
    if not pairs:
        return np.zeros((3, 0))
    return np.concatenate(pairs).T


def _arrow_transform(origin: FloatArray, vector: FloatArray) -> FloatArray:
    """Pose of a unit arrow along +y (meshcat's cylinder axis) so that it spans `vector`."""
    length = float(np.linalg.norm(vector))
    direction = vector / length
    y_axis = np.array([0.0, 1.0, 0.0])
    axis = np.cross(y_axis, direction)
    sine, cosine = float(np.linalg.norm(axis)), float(y_axis @ direction)
    if sine < 1e-9:
        rotation = np.eye(4) if cosine > 0 else tf.rotation_matrix(np.pi, [1.0, 0.0, 0.0])
    else:
        rotation = tf.rotation_matrix(np.arctan2(sine, cosine), axis / sine)
    scale = np.diag([1.0, length, 1.0, 1.0])
    pose = tf.translation_matrix(origin) @ rotation @ scale
    return pose


class RobotScene:
    """One robot's part of the scene.

    Args:
        visualizer: the meshcat visualizer.
        robot: the robot's id.
        model: the MuJoCo model of the robot (the controller's model file).
        slot: position in the row of robots (0, 1, …).
    """

    def __init__(self, visualizer: meshcat.Visualizer, robot: str, model: Any, slot: int) -> None:
        self.robot = robot
        self._root = visualizer[f"pds/{robot}"]
        self._model = model
        self._data = mujoco.MjData(model)
        self._base = tf.translation_matrix([0.0, slot * ROBOT_SPACING_M, 0.0])
        self._root.set_transform(self._base)
        self._trail: deque[FloatArray] = deque(maxlen=TRAIL_POINTS)
        self._trail_times: deque[float] = deque(maxlen=TRAIL_POINTS)
        self._task: TaskSpec | None = None
        self._ds: DynamicalSystem | None = None
        self._capacity_J = 10.0
        self._forces: set[str] = set()
        self._contact_arrow = False
        self._drawn_q: FloatArray | None = None
        self._drawn_level = -1.0
        self._trail_drawn_s = -np.inf
        self._nominal_drawn_s = -np.inf
        self._nominal_from: FloatArray | None = None
        self._geoms = self._add_links()
        self._add_tank()

    # -- static parts -------------------------------------------------------------------------

    def _add_links(self) -> list[int]:
        drawn = []
        for geom in range(self._model.ngeom):
            if self._model.geom_bodyid[geom] == 0:
                continue  # the floor and world decorations
            kind = self._model.geom_type[geom]
            size = self._model.geom_size[geom]
            rgba = self._model.geom_rgba[geom]
            material = g.MeshLambertMaterial(color=_rgb(rgba), opacity=float(rgba[3]))
            node = self._root["links"][str(geom)]
            if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                # No capsule in meshcat: a cylinder with a sphere at each end. MuJoCo's capsule
                # and cylinder run along the geom's z; meshcat's cylinder along its y.
                along_z = tf.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0])
                node["body"].set_object(g.Cylinder(2 * float(size[1]), float(size[0])), material)
                node["body"].set_transform(along_z)
                for end, sign in (("top", 1.0), ("bottom", -1.0)):
                    node[end].set_object(g.Sphere(float(size[0])), material)
                    node[end].set_transform(
                        tf.translation_matrix([0.0, 0.0, sign * float(size[1])])
                    )
            elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                along_z = tf.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0])
                node["body"].set_object(g.Cylinder(2 * float(size[1]), float(size[0])), material)
                node["body"].set_transform(along_z)
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                node.set_object(g.Sphere(float(size[0])), material)
            elif kind == mujoco.mjtGeom.mjGEOM_BOX:
                node.set_object(g.Box(2 * size), material)
            elif kind == mujoco.mjtGeom.mjGEOM_MESH:
                node.set_object(_mesh(self._model, int(self._model.geom_dataid[geom])), material)
            else:
                continue  # planes are the floor, not the arm
            drawn.append(geom)
        return drawn

    def _add_tank(self) -> None:
        frame = tf.translation_matrix([-0.35, -0.35, 0.0])
        self._root["tank_frame"].set_transform(frame)
        self._root["tank_frame"]["outline"].set_object(
            g.Box([0.06, 0.06, TANK_BAR_HEIGHT_M]),
            g.MeshBasicMaterial(color=0x999999, wireframe=True),
        )
        self._root["tank_frame"]["outline"].set_transform(
            tf.translation_matrix([0.0, 0.0, TANK_BAR_HEIGHT_M / 2])
        )
        self._root["tank_frame"]["level"].set_object(
            g.Box([0.05, 0.05, 1.0]), g.MeshLambertMaterial(color=0xE8690A)
        )

    # -- the task -----------------------------------------------------------------------------

    def set_task(self, task: TaskSpec) -> None:
        """Draw `task`'s attractor, streamlines and obstacles (replacing the previous task's)."""
        if task == self._task:
            return
        self._task = task
        if isinstance(task.controller, PassiveDSControllerSpec):
            self._capacity_J = task.controller.tank.capacity_J
        for name in ("attractor", "streamlines", "obstacles", "nominal", "surface"):
            self._root[name].delete()
        if task.contact is not None:
            surface = task.contact.surface
            self._root["surface"].set_object(
                g.Box([2 * SURFACE_HALF_SIZE_M, 2 * SURFACE_HALF_SIZE_M, 0.002]),
                g.MeshLambertMaterial(color=0x8D6E63, opacity=0.45),
            )
            self._root["surface"].set_transform(
                _plane_pose(np.asarray(surface.point_m), np.asarray(surface.unit_normal))
            )
        self._nominal_from = None  # a new DS: redraw its curve from where the arm is
        try:
            self._ds = build_task_ds(task)
        except (ValueError, TypeError):
            self._ds = None
            return
        if self._ds.dim != 3:
            self._ds = None
            return
        attractor = self._ds.attractor
        self._root["attractor"].set_object(g.Sphere(0.015), g.MeshLambertMaterial(color=0x2E7D32))
        self._root["attractor"].set_transform(tf.translation_matrix(attractor))
        curves = [integral_curve(self._ds, seed) for seed in streamline_seeds(attractor)]
        self._root["streamlines"].set_object(
            g.LineSegments(g.PointsGeometry(_segments(curves)), g.LineBasicMaterial(color=0x5C8FD6))
        )
        for index, (pose, semi_axes) in enumerate(_obstacles(task)):
            node = self._root["obstacles"][str(index)]
            node.set_object(
                g.Ellipsoid(semi_axes), g.MeshLambertMaterial(color=0xC62828, opacity=0.4)
            )
            node.set_transform(pose)

    # -- every frame --------------------------------------------------------------------------

    def update(self, frame: StateFrame) -> None:
        """Pose the links, extend the trail, redraw the nominal curve and the tank bar.

        Only what changed is sent (an arm at rest costs nothing), and the heavier parts at
        lower rates: the trail at `TRAIL_HZ`, the nominal curve at `NOMINAL_HZ`.
        """
        if self._drawn_q is None or np.max(np.abs(frame.q - self._drawn_q)) > MOVED_RAD:
            self._drawn_q = frame.q.copy()
            self._data.qpos[: len(frame.q)] = frame.q
            mujoco.mj_kinematics(self._model, self._data)
            for geom in self._geoms:
                pose = np.eye(4)
                pose[:3, :3] = self._data.geom_xmat[geom].reshape(3, 3)
                pose[:3, 3] = self._data.geom_xpos[geom]
                self._root["links"][str(geom)].set_transform(pose)
        position = frame.ee_position
        if self._trail_times and frame.time_s < self._trail_times[-1]:
            self._trail.clear()  # the controller restarted
            self._trail_times.clear()
            self._trail_drawn_s = self._nominal_drawn_s = -np.inf
        if not self._trail or np.linalg.norm(position - self._trail[-1]) > MOVED_M:
            self._trail.append(position.copy())
            self._trail_times.append(frame.time_s)
        while self._trail_times and self._trail_times[0] < frame.time_s - TRAIL_S:
            self._trail.popleft()
            self._trail_times.popleft()
        if len(self._trail) > 1 and frame.time_s - self._trail_drawn_s >= 1.0 / TRAIL_HZ:
            self._trail_drawn_s = frame.time_s
            self._root["trail"].set_object(
                g.Line(
                    g.PointsGeometry(np.asarray(self._trail).T),
                    g.LineBasicMaterial(color=0x1D1D1B),
                )
            )
        self._draw_contact_force(frame)
        level = max(0.0, min(1.0, frame.energy["tank"] / max(self._capacity_J, 1e-9)))
        if abs(level - self._drawn_level) > 0.002:
            self._drawn_level = level
            height = max(level * TANK_BAR_HEIGHT_M, 1e-4)
            self._root["tank_frame"]["level"].set_transform(
                tf.translation_matrix([0.0, 0.0, height / 2]) @ np.diag([1.0, 1.0, height, 1.0])
            )
        due = frame.time_s - self._nominal_drawn_s >= 1.0 / NOMINAL_HZ
        moved = (
            self._nominal_from is None or np.linalg.norm(position - self._nominal_from) > MOVED_M
        )
        if self._ds is not None and due and moved:
            self._nominal_drawn_s = frame.time_s
            self._nominal_from = position.copy()
            nominal = integral_curve(self._ds, position)
            if len(nominal) > 1:
                self._root["nominal"].set_object(
                    g.Line(g.PointsGeometry(nominal.T), g.LineBasicMaterial(color=0x2E7D32))
                )

    def _draw_contact_force(self, frame: StateFrame) -> None:
        """The sensed contact force, an arrow from the end effector; none below
        `CONTACT_ARROW_MIN_N` or where the robot cannot tell."""
        wrench = frame.contact_wrench
        force = None if wrench is None else wrench[:3]
        magnitude = 0.0 if force is None else float(np.linalg.norm(force))
        node = self._root["contact_force"]
        if force is None or not np.isfinite(magnitude) or magnitude < CONTACT_ARROW_MIN_N:
            if self._contact_arrow:
                node.delete()
                self._contact_arrow = False
            return
        if not self._contact_arrow:
            node["shaft"].set_object(g.Cylinder(1.0, 0.006), g.MeshLambertMaterial(color=0x2E7D32))
            self._contact_arrow = True
        length = min(FORCE_ARROW_M_PER_N * magnitude, MAX_ARROW_M)
        direction = force / magnitude
        node["shaft"].set_transform(
            _arrow_transform(frame.ee_position + length * direction / 2, length * direction)
        )

    def set_forces(self, forces: dict[str, FloatArray], at: FloatArray) -> None:
        """An arrow from `at` per session with a non-zero force; others removed."""
        shown = set()
        for session, force in forces.items():
            magnitude = float(np.linalg.norm(force))
            if magnitude < 1e-6:
                continue
            length = min(FORCE_ARROW_M_PER_N * magnitude, MAX_ARROW_M)
            node = self._root["forces"][session]
            if session not in self._forces:
                node["shaft"].set_object(
                    g.Cylinder(1.0, 0.006), g.MeshLambertMaterial(color=0xC62828)
                )
            node["shaft"].set_transform(
                _arrow_transform(at - length * force / magnitude / 2, length * force / magnitude)
            )
            shown.add(session)
        for session in self._forces - shown:
            self._root["forces"][session].delete()
        self._forces = shown

    def remove(self) -> None:
        self._root.delete()


def _obstacles(task: TaskSpec) -> list[tuple[FloatArray, FloatArray]]:
    """(pose 4×4 in the world, semi-axes) of every ellipsoid in the task's DS."""
    found: list[tuple[FloatArray, FloatArray]] = []

    def visit(spec: Any) -> None:
        if isinstance(spec, ModulatedDSSpec):
            for modulation in spec.modulations:
                if isinstance(modulation, EllipsoidObstacleSpec):
                    pose = tf.translation_matrix(np.asarray(modulation.center, float))
                    found.append((pose, np.asarray(modulation.semi_axes, float)))
            visit(spec.base)

    visit(task.ds)
    if task.ds_frame is None:
        return found
    frame = np.eye(4)
    frame[:3, :3] = quaternion_wxyz_to_matrix(task.ds_frame.quaternion_wxyz)
    frame[:3, 3] = task.ds_frame.position_m
    return [(frame @ pose, semi_axes) for pose, semi_axes in found]


def _plane_pose(point: FloatArray, normal: FloatArray) -> FloatArray:
    """The pose of a box whose local z is `normal` (unit), centred at `point`."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, normal)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(normal, x), normal])
    pose[:3, 3] = point
    return pose


def _mesh(model: Any, mesh: int) -> g.TriangularMeshGeometry:
    """MuJoCo's mesh `mesh` as meshcat geometry: its vertices are in the geom's frame (MuJoCo
    moves a mesh's frame onto its geom's), so it is posed like any other geom."""
    first_vertex, first_face = model.mesh_vertadr[mesh], model.mesh_faceadr[mesh]
    vertices = model.mesh_vert[first_vertex : first_vertex + model.mesh_vertnum[mesh]]
    faces = model.mesh_face[first_face : first_face + model.mesh_facenum[mesh]]
    return g.TriangularMeshGeometry(vertices, faces)


def _rgb(rgba: FloatArray) -> int:
    red, green, blue = (round(255 * float(c)) for c in rgba[:3])
    return (red << 16) | (green << 8) | blue

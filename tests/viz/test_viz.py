"""`pds viz`: the scene's helpers, and the real process against a real controller, read through
meshcat's own WebSocket protocol as a browser would receive it."""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Iterator
from typing import Any

import meshcat.transformations as tf
import mujoco
import numpy as np
import pytest
from websockets.sync.client import connect

from pds.clients.deploy.launcher import free_port, launch, pds_command
from pds.clients.sdk.robot_link import RobotLink
from pds.protocol.commands import SessionLimits
from pds.protocol.robots import PANDA
from pds.protocol.task import parse_task
from pds.server.control.factory import build_task_ds
from pds.server.viz.scene import (
    _arrow_transform,
    _obstacles,
    _segments,
    integral_curve,
    streamline_seeds,
)
from pds.sim_backend.mujoco_backend import robot_mjmodel
from tests.conftest import (
    REPO_ROOT,
    Credentials,
    as_role,
    needs_panda,
    running_controller,
    zenoh_args,
)
from tests.viz.meshcat_commands import command_paths, meshcat_commands

TASK_FILE = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
LINEAR = {
    "name": "reach",
    "ds": {
        "type": "linear",
        "A": [[-1.5, 0, 0], [0, -1.5, 0], [0, 0, -1.5]],
        "attractor": [0.55, 0.0, 0.35],
    },
}


def test_an_integral_curve_ends_at_the_attractor() -> None:
    ds = build_task_ds(parse_task(LINEAR))
    curve = integral_curve(ds, np.array([0.55, 0.2, 0.55]))
    assert curve.shape[1] == 3
    assert np.linalg.norm(curve[-1] - ds.attractor) < 2e-3
    # A linear DS with A = −1.5 I runs straight at the attractor.
    offsets = curve - ds.attractor
    directions = offsets[:-1] / np.linalg.norm(offsets[:-1], axis=1, keepdims=True)
    assert np.allclose(directions, directions[0], atol=1e-9)


def test_seeds_surround_the_attractor_and_segments_pair_points() -> None:
    attractor = np.array([0.5, 0.0, 0.4])
    seeds = streamline_seeds(attractor)
    assert seeds.shape == (26, 3)
    assert not np.any(np.all(np.isclose(seeds, attractor), axis=1))
    curve = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    segments = _segments([curve, curve[:1]])
    assert segments.shape == (3, 4)  # two segments; a one-point curve adds none
    np.testing.assert_allclose(segments.T, [[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0]])


@pytest.mark.parametrize("vector", [[0.0, 0.2, 0.0], [0.0, -0.2, 0.0], [0.1, 0.0, 0.05]])
def test_an_arrow_spans_its_vector(vector: list[float]) -> None:
    origin = np.array([0.3, -0.1, 0.5])
    pose = _arrow_transform(origin, np.asarray(vector))
    # The unit cylinder along y, centred: its ends at y = ±1/2.
    ends = [pose @ np.array([0.0, y, 0.0, 1.0]) for y in (-0.5, 0.5)]
    np.testing.assert_allclose(ends[1][:3] - ends[0][:3], vector, atol=1e-12)
    np.testing.assert_allclose((ends[0][:3] + ends[1][:3]) / 2, origin, atol=1e-12)


def test_obstacles_are_placed_by_the_ds_frame() -> None:
    task = parse_task(
        {
            "name": "around",
            "ds": {
                "type": "modulated",
                "base": LINEAR["ds"] | {"attractor": [0.0, 0.0, 0.0]},
                "modulations": [
                    {
                        "type": "ellipsoid_obstacle",
                        "center": [0.1, 0.0, 0.0],
                        "semi_axes": [0.05, 0.1, 0.05],
                    }
                ],
            },
            "ds_frame": {
                "position_m": [0.5, 0.0, 0.4],
                "quaternion_wxyz": [0.7071067811865476, 0, 0, 0.7071067811865476],
            },
        }
    )
    ((pose, semi_axes),) = _obstacles(task)
    np.testing.assert_allclose(pose[:3, 3], [0.5, 0.1, 0.4], atol=1e-12)  # x turned onto y
    np.testing.assert_allclose(
        pose[:3, :3], tf.rotation_matrix(np.pi / 2, [0, 0, 1])[:3, :3], atol=1e-12
    )
    np.testing.assert_allclose(semi_axes, [0.05, 0.1, 0.05])


# -- the process ---------------------------------------------------------------------------------


@contextlib.contextmanager
def _viz(endpoint: str, credentials: Credentials, *extra: str) -> Iterator[int]:
    port, zmq_port = free_port(), free_port()
    process = launch(
        "pds viz",
        pds_command(
            "viz",
            "--connect",
            endpoint,
            "--port",
            str(port),
            "--zmq-port",
            str(zmq_port),
            *zenoh_args(credentials, "observer"),
            *extra,
        ),
    )
    try:
        process.wait_for_line("pds viz: serving meshcat")
        yield port
    finally:
        process.stop()


def test_the_viewer_draws_a_running_robot_its_task_and_its_forces(
    credentials: Credentials,
) -> None:
    with (
        running_controller("vizarm", TASK_FILE, credentials) as (endpoint, controller),
        _viz(endpoint, credentials) as port,
        connect(f"ws://127.0.0.1:{port}/") as socket,
    ):
        first = meshcat_commands(socket, 3.0)
        objects = set(command_paths(first, "set_object"))
        root = "/meshcat/pds/vizarm"
        assert {
            f"{root}/attractor",
            f"{root}/streamlines",
            f"{root}/tank_frame/level",
        } <= objects
        assert any(path.startswith(f"{root}/links/") for path in objects)
        assert f"{root}/trail" in objects and f"{root}/nominal" in objects
        link = next(
            p
            for p in command_paths(first, "set_transform")
            if re.fullmatch(rf"{root}/links/\d+", p)
        )
        with (
            RobotLink.connect("vizarm", [endpoint], as_role(credentials, "perturber")) as link_,
            link_.open_perturbation(SessionLimits(max_force_N=20.0), label="viztest") as session,
        ):
            pushing: list[dict[str, Any]] = []
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                session.send((0.0, 10.0, 0.0, 0.0, 0.0, 0.0))
                pushing += meshcat_commands(socket, 0.02)
        arrows = set(command_paths(pushing, "set_object")) | set(
            command_paths(pushing, "set_transform")
        )
        # Sessions have no public id: the arrows are numbered as the status lists them.
        assert f"{root}/forces/session-0/shaft" in arrows
        # A moving arm is posed at the scene rate, ~30 times a second (an arm at rest, never).
        updates = command_paths(pushing, "set_transform").count(link)
        assert updates >= 30, updates

        controller.stop()  # the robot leaves: its liveliness token goes
        leaving = meshcat_commands(socket, 5.0)
        assert root in command_paths(leaving, "delete")


def test_the_viewer_draws_a_contact_tasks_surface_and_the_sensed_contact_force(
    credentials: Credentials,
) -> None:
    polish = REPO_ROOT / "examples" / "tasks" / "polish_table.yaml"
    with (
        running_controller("vizarm", polish, credentials, "--scene", "table") as (endpoint, _),
        _viz(endpoint, credentials) as port,
        connect(f"ws://127.0.0.1:{port}/") as socket,
    ):
        commands = meshcat_commands(socket, 4.0)
    root = "/meshcat/pds/vizarm"
    objects = set(command_paths(commands, "set_object"))
    assert f"{root}/surface" in objects
    # The tool reaches the table within a second: the table's push is drawn from then on.
    assert f"{root}/contact_force/shaft" in objects
    assert f"{root}/contact_force/shaft" in command_paths(commands, "set_transform")


@needs_panda
def test_the_viewer_draws_the_panda_from_its_meshes(credentials: Credentials) -> None:
    """A Panda controller and a visualiser left at its default (the iiwa14): the viewer draws
    the model the controller says it drives, from the STL meshes MuJoCo simulates (one per link
    and the hand, as triangle meshes), posed at the Panda's home."""
    panda = ("--robot-model", "panda")
    with (
        running_controller("pandaviz", None, credentials, *panda) as (endpoint, _controller),
        _viz(endpoint, credentials) as port,
        connect(f"ws://127.0.0.1:{port}/") as socket,
    ):
        commands = meshcat_commands(socket, 2.0)
    root = "/meshcat/pds/pandaviz/links/"
    meshes = [
        c
        for c in commands
        if c.get("type") == "set_object"
        and c["path"].startswith(root)
        and c["object"]["geometries"][0]["type"] == "BufferGeometry"
    ]
    model = robot_mjmodel(PANDA)
    assert len(meshes) == model.nmesh == 9  # link0-7 and the hand
    posed = {c["path"]: c["matrix"] for c in commands if c.get("type") == "set_transform"}
    data = mujoco.MjData(model)
    data.qpos[:] = PANDA.home_q_rad
    mujoco.mj_kinematics(model, data)
    hand = model.geom_dataid.tolist().index(model.nmesh - 1)
    # meshcat's matrices are column-major: the translation is the last four entries' first 3.
    np.testing.assert_allclose(posed[f"{root}{hand}"][12:15], data.geom_xpos[hand], atol=1e-5)

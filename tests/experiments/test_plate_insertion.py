"""The plate-insertion experiment: its scene, its figures of merit, a short real run of the whole
pipeline (`pds experiment plate-insertion`), and the committed results' shape."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.server.experiments import plate_insertion as setup
from tests.conftest import REPO_ROOT, run_pds

COMMITTED = REPO_ROOT / "docs" / "experiments" / "plate-insertion"


def test_the_scene_has_the_arm_the_plate_and_the_rack(tmp_path: Path) -> None:
    location = setup.LOCATIONS[1]
    scene = tmp_path / "scene.xml"
    scene.write_text(setup.scene_xml(location))
    model = mujoco.MjModel.from_xml_path(str(scene))
    assert model.nq == 7  # the rack is static: no new degrees of freedom
    plate, rack = setup._plate_and_rack_geoms(model)
    assert plate >= 0 and len(rack) == 1 + setup.WALLS
    # The plate adds no mass: the simulated arm is the controller's model.
    arm = mujoco.MjModel.from_xml_path(str(REPO_ROOT / "sim_backend" / "models" / "iiwa14.xml"))
    np.testing.assert_array_equal(model.body_mass[: arm.nbody], arm.body_mass)
    walls = setup.wall_positions(location)
    inner = (walls[1] + walls[2]) / 2
    assert inner == pytest.approx(location.slot_y_m)  # the target slot is the middle one
    assert walls[2] - walls[1] == pytest.approx(setup.SLOT_WIDTH_M + setup.WALL_THICKNESS_M)


def test_the_start_holds_the_plate_upright_and_parallel_to_the_walls(tmp_path: Path) -> None:
    robot = RobotModel()
    position = np.asarray(setup.START_CENTER_M)
    q = setup.start_configuration(robot, position)
    kin = robot.compute(q, np.zeros(7))
    np.testing.assert_allclose(kin.position, position, atol=1e-6)
    # The tool points down, its x along ±x (half a turn about its axis is the same plate)...
    np.testing.assert_allclose(np.abs(kin.rotation), np.abs(setup.TOOL_ROTATION), atol=1e-6)
    # ... and the wrist roll (joint 7) far from its stops: the plate's transfer turns it by
    # about 45°, and at a stop the plate would turn with joint 1.
    limits = robot.joint_limits
    span = limits.position_max_rad - limits.position_min_rad
    margin = np.minimum(q - limits.position_min_rad, limits.position_max_rad - q) / span
    assert margin[6] > 45.0 / 350.0 and margin.min() > 0.15
    scene = tmp_path / "scene.xml"
    scene.write_text(setup.scene_xml(setup.LOCATIONS[0]))
    model = mujoco.MjModel.from_xml_path(str(scene))
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    plate, _rack = setup._plate_and_rack_geoms(model)
    normal = data.geom_xmat[plate].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(np.abs(normal), [0.0, 1.0, 0.0], atol=1e-6)
    lowest = setup._lowest_z(data.geom_xpos[plate], normal)
    assert lowest == pytest.approx(position[2] - setup.PLATE_BOTTOM_BELOW_FLANGE_M, abs=1e-6)


def test_the_straight_line_hits_the_rack_side_and_the_nominal_motion_lifts_over_it() -> None:
    """The paper's geometry (module docstring): the start is beside the rack at about its
    height, the straight line to the attractor runs into the side of the first wall, and the
    DS's curve rises over the walls and comes down into the target slot."""
    from pds.protocol.task import parse_task
    from pds.server.control.curves import integrate_curve
    from pds.server.control.factory import build_task_ds

    lift = setup.PLATE_BOTTOM_BELOW_FLANGE_M
    wall_top = setup.BASE_TOP_Z_M + setup.WALL_HEIGHT_M
    start = np.asarray(setup.START_CENTER_M)
    assert wall_top - 0.02 < start[2] - lift < wall_top  # the plate starts at the rack's height
    for location in setup.LOCATIONS:
        first_wall = setup.wall_positions(location)[0]
        goal = setup.attractor(location)
        at_wall = start + (first_wall - start[1]) / (goal[1] - start[1]) * (goal - start)
        # Into the rack's side: the first wall's face, or the 2 cm base board below it.
        assert setup.BASE_TOP_Z_M - 0.02 < at_wall[2] - lift < wall_top

        ds = build_task_ds(parse_task({"name": "n", "ds": setup.task_ds(location)}))
        curve = integrate_curve(ds, start, 15.0, dt=0.001)
        plate_bottom = curve[:, 2] - lift
        assert plate_bottom.max() > start[2] - lift + 0.05  # it rises first
        for wall in setup.wall_positions(location):
            over = np.abs(curve[:, 1] - wall) < setup.WALL_THICKNESS_M / 2 + 0.005
            assert not over.any() or (plate_bottom[over] - wall_top).min() > 0.01
        apex = int(np.argmax(plate_bottom))
        crossing = curve[apex + np.argmax(plate_bottom[apex:] < wall_top)]
        # Where the plate's edge passes the wall tops, the flange is over the target slot.
        assert abs(crossing[1] - location.slot_y_m) < 0.015


def test_path_deviation_is_the_distance_to_the_polyline() -> None:
    nominal = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    path = np.array([[0.5, 0.1, 0.0], [1.2, 0.5, 0.0], [0.0, 0.0, 0.0]])
    mean, largest = setup.path_deviation(path, nominal)
    assert largest == pytest.approx(0.2)
    assert mean == pytest.approx((0.1 + 0.2 + 0.0) / 3)


def test_a_short_run_writes_the_figures_table_and_results(tmp_path: Path) -> None:
    """The whole pipeline through the CLI: one location, one run each, 4 s, on the arm with its
    joint friction (the experiment's default)."""
    out = tmp_path / "plate"
    result = run_pds(
        "experiment",
        "plate-insertion",
        "--out",
        str(out),
        "--runs",
        "1",
        "--seconds",
        "4",
        "--locations",
        "1",
        "--gains",
        "1.0",
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "1/2 runs" in result.stderr and "2/2 runs" in result.stderr
    assert "gain sweep: 2/2 runs" in result.stderr
    for name in ("README.md", "results.json", "trajectories.png", "forces.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert results["joint_friction"]["coulomb_Nm"] == [
        round(v, 6) for v in setup.JOINT_FRICTION.coulomb_Nm
    ]
    row = results["locations"]["location-1"]
    for controller in ("A", "B"):
        assert row[controller]["runs"] == 1
        (run,) = row[controller]["per_run"]
        assert run["friction_dissipated_J"] > 0.0
    # B's open-loop reference drags the plate onto the rack within 4 s.
    (b_run,) = row["B"]["per_run"]
    assert b_run["impact_time_s"] is not None and b_run["peak_contact_force_N"] > 0.0
    assert b_run["impact_direction"] in ("above", "side")
    for controller in ("A", "B"):
        (run,) = row[controller]["per_run"]
        assert 0.0 <= run["pre_contact_plate_yaw_deg"] < 90.0
    found = results["findings"]
    for key in ("A_keeps_the_shape", "A_places_the_plate", "A_presses_less_after_impact"):
        assert isinstance(found[key]["location-1"]["reproduced"], bool)
    assert [len(found["pre_contact_yaw_deg"]["location-1"][c]) for c in "AB"] == [1, 1]
    assert {row["approach_rate_per_s"] for row in results["gain_sweep"]} == {0.5, 1.0}
    # The passive controller is passive; the open-loop one is not, friction or no friction:
    # the friction's dissipation does not pay for what B generates.
    assert row["A"]["passive_runs"] == 1
    assert row["B"]["max_residual_drawup_J"] > row["B"]["passivity_tolerance_J"]
    readme = (out / "README.md").read_text()
    assert "| location-1 | A |" in readme and "## The paper's findings, checked" in readme
    assert "joint friction, Coulomb" in readme and "## The DS's gain, swept" in readme


def test_the_experiment_runs_without_friction_on_request(tmp_path: Path) -> None:
    location = setup.LOCATIONS[0]
    scene = tmp_path / "scene.xml"
    scene.write_text(setup.scene_xml(location))
    record = setup.run_one(location, "A", 0, 0.2, RobotModel(), scene, joint_friction=None)
    assert record.result.summary["friction_dissipated_J"] == 0.0
    assert not record.result.log.data["tau_friction"].any()


def test_the_committed_results_cover_every_location_and_controller() -> None:
    results = json.loads((COMMITTED / "results.json").read_text())
    assert results["runs_per_location_and_controller"] == 5
    assert set(results["locations"]) == {location.name for location in setup.LOCATIONS}
    for location in results["locations"].values():
        for controller in ("A", "B"):
            assert location[controller]["runs"] == len(location[controller]["per_run"]) == 5
    # The committed results are of the code as it stands: its DS, on the arm with friction.
    assert results["task_ds"]["approach_rate_per_s"] == setup.APPROACH_RATE_PER_S
    assert results["task_ds"]["start_center_m"] == list(setup.START_CENTER_M)
    assert results["joint_friction"] is not None
    # A passive in every run, friction included, at every gain; B flagged in every run.
    for row in results["gain_sweep"]:
        expected = row["runs"] if row["controller"] == "A" else 0
        assert row["passive_runs"] == expected, row
    assert {row["approach_rate_per_s"] for row in results["gain_sweep"]} == set(
        setup.GAIN_SWEEP_PER_S
    )
    # The three findings per location, each with its numbers, and the yaw before contact.
    found = results["findings"]
    for key in ("A_keeps_the_shape", "A_places_the_plate", "A_presses_less_after_impact"):
        assert set(found[key]) == set(results["locations"])
    for yaws in found["pre_contact_yaw_deg"].values():
        assert len(yaws["A"]) == len(yaws["B"]) == 5
    readme = (COMMITTED / "README.md").read_text()
    assert results["command"] in readme and "## Discussion" in readme
    assert "(to write)" not in readme


def test_the_impact_direction_is_read_from_the_first_contacts_normal() -> None:
    assert setup.impact_direction(np.array([0.0, 0.2, 0.98])) == "above"  # a wall's top
    assert setup.impact_direction(np.array([0.0, -0.9, 0.3])) == "side"  # a wall's face
    assert setup.impact_direction(None) is None


def test_the_plate_yaw_is_its_angle_to_the_walls() -> None:
    assert setup.plate_yaw_deg(np.array([0.0, 1.0, 0.0])) == pytest.approx(0.0)
    assert setup.plate_yaw_deg(np.array([0.0, -1.0, 0.0])) == pytest.approx(0.0)
    turned = np.array([np.sin(np.radians(7.0)), np.cos(np.radians(7.0)), 0.0])
    assert setup.plate_yaw_deg(turned) == pytest.approx(7.0)


def test_the_command_runs_with_the_learned_ds_at_one_location_and_run(tmp_path: Path) -> None:
    """`--ds learned`: the LMDS learned from the committed demonstrations drives both
    controllers (issue 26's smoke test: 1 location × 1 run); the outcome classes and the audit's
    verdict are in the results, and the gain sweep (the hand-shaped DS's) is skipped.

    Not asserted yet: A's audit. With this DS, A reaches the rack at speed (the learned DS keeps
    it, as the paper's did), hits it at up to 150 N, and at location-1, seed 0, with friction,
    the residual rose 14.1 mJ over an interval against a tolerance of 11.4 mJ, 0.45 s after the
    impact, while MuJoCo's own energy error was 0.19 J (2.7 mJ without friction, passive).
    Booking the contacts' work as a port's leaves 3.5 mJ: the audit has no port for the rack yet
    (docs/experiments/plate-insertion/README.md, "The learned DS")."""
    out = tmp_path / "plate"
    result = run_pds(
        "experiment", "plate-insertion", "--out", str(out), "--runs", "1", "--seconds", "6",
        "--locations", "1", "--ds", "learned", timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["task_ds"]["kind"] == "learned" and results["gain_sweep"] == []
    assert results["command"].endswith("--ds learned")
    row = results["locations"]["location-1"]
    for controller in ("A", "B"):
        (run,) = row[controller]["per_run"]
        assert run["outcome"] in setup.OUTCOMES
        assert isinstance(run["passive"], bool) and run["max_residual_drawup_J"] >= 0.0
    assert (out / "trajectories.png").stat().st_size > 0

"""The plate-insertion experiment: its scene, its figures of merit, a short real run of the whole
pipeline (`pds experiment plate-insertion`), and the committed results' shape."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.server.experiments import lambda1_calibration as calibration
from pds.server.experiments import plate_b_gains as b_gains
from pds.server.experiments import plate_insertion as setup
from pds.server.experiments import plate_outcomes as outcomes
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
    mean, largest = outcomes.path_deviation(path, nominal)
    assert largest == pytest.approx(0.2)
    assert mean == pytest.approx((0.1 + 0.2 + 0.0) / 3)


def test_the_command_runs_at_one_location_and_run(tmp_path: Path) -> None:
    """Issue 26's smoke test: the whole pipeline through the CLI at 1 location × 1 run, both
    friction settings, without the sweeps, 6 s per run (A reaches the rack in that time)."""
    out = tmp_path / "plate"
    result = run_pds(
        "experiment", "plate-insertion", "--out", str(out), "--runs", "1", "--seconds", "6",
        "--locations", "1", "--no-sweeps", timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "4/4 runs" in result.stderr
    for name in ("README.md", "results.json", "fig4-paper-ratio.png", "fig4-published.png"):
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert set(results["settings"]) == {"paper-ratio", "published"}
    assert results["protocol"]["task_ds"]["kind"] == "learned" and not results["sweeps"]
    # The README names the command that ran, counts in English, and says where the
    # discussion of the full run is (issue 29's slips).
    readme = (out / "README.md").read_text()
    assert f"--out {out} --runs 1 --seconds 6 --locations 1 --no-sweeps" in readme
    assert "1 run per location" in readme and "1 runs per" not in readme
    assert "docs/experiments/plate-insertion/README.md" in readme and "(to write)" not in readme
    for setting, record in results["settings"].items():
        expected = setup.FRICTION_SETTINGS[setting].coulomb_Nm
        assert record["joint_friction"]["coulomb_Nm"] == [round(v, 6) for v in expected]
        assert record["gains"]["B_stiffness_N_per_m"] == b_gains.B_STIFFNESS_N_PER_M[setting]
        row = record["locations"]["location-1"]
        for controller in ("A", "B"):
            (run,) = row[controller]["per_run"]
            assert run["outcome"] in outcomes.OUTCOMES
            assert run["friction_dissipated_J"] > 0.0
            assert run["impact_direction"] in ("above", "side", None)
        # The passive controller is passive, the rack's contacts included; the open-loop one
        # is not: neither the friction nor the rack pays for what B generates.
        assert row["A"]["passive_runs"] == 1, row["A"]["per_run"][0]["verdict_reasons"]
        assert row["B"]["max_residual_drawup_J"] > row["B"]["passivity_tolerance_J"]
        (b_run,) = row["B"]["per_run"]
        assert b_run["impact_time_s"] is not None and b_run["contact_work_J"] != 0.0
        found = record["findings"]
        for key in ("A_seats_the_plate", "A_keeps_the_shape", "A_presses_less_after_impact"):
            assert found[key]["location-1"]["reproduced"] in (True, False, None)
        assert found["audits"]["location-1"] == {
            "A_passive_runs": 1,
            "B_flagged_runs": 1,
            "runs": 1,
        }
    readme = (out / "README.md").read_text()
    assert "## Paper-ratio friction" in readme and "## Published friction" in readme
    assert "| location-1 | A |" in readme and "The paper's findings, checked" in readme


def test_the_experiment_runs_without_friction_on_request(tmp_path: Path) -> None:
    location = setup.LOCATIONS[0]
    scene = tmp_path / "scene.xml"
    scene.write_text(setup.scene_xml(location))
    record = setup.run_one(location, "A", 0, 0.2, RobotModel(), scene, joint_friction=None)
    assert record.result.summary["friction_dissipated_J"] == 0.0
    assert not record.result.log.data["tau_friction"].any()


def test_the_paper_ratio_friction_is_the_published_scaled() -> None:
    scaled = setup.FRICTION_SETTINGS["paper-ratio"]
    published = setup.FRICTION_SETTINGS["published"]
    np.testing.assert_allclose(
        scaled.coulomb_Nm, setup.PAPER_RATIO_FRICTION_SCALE * np.asarray(published.coulomb_Nm)
    )
    assert "scaled by 1.588" in scaled.source and published.source in scaled.source


def test_the_committed_results_cover_every_location_controller_and_setting() -> None:
    results = json.loads((COMMITTED / "results.json").read_text())
    assert results["runs_per_location_and_controller"] == 5 and results["sweeps"]
    assert results["seconds_per_run"] == 15.0
    assert set(results["settings"]) == {"paper-ratio", "published"}
    for setting, record in results["settings"].items():
        assert set(record["locations"]) == {location.name for location in setup.LOCATIONS}
        for row in record["locations"].values():
            for controller in ("A", "B"):
                assert row[controller]["runs"] == len(row[controller]["per_run"]) == 5
            # A passive on every interval in every run, friction and contacts included.
            assert row["A"]["passive_runs"] == 5, setting
        # The committed results are of the code as it stands: its friction and B's gains.
        expected = setup.FRICTION_SETTINGS[setting].coulomb_Nm
        assert record["joint_friction"]["coulomb_Nm"] == [round(v, 6) for v in expected]
        assert record["b_stiffness_sweep"]["agrees"], setting
        assert record["gains"]["B_stiffness_N_per_m"] == b_gains.B_STIFFNESS_N_PER_M[setting]
        for key in ("A_seats_the_plate", "A_keeps_the_shape", "A_presses_less_after_impact"):
            assert set(record["findings"][key]) == set(record["locations"])
    # The λ_1 calibration ends at the paper's 20 N·s/m under the paper-ratio friction.
    paper = results["settings"]["paper-ratio"]
    found = paper["lambda_1_calibration"]["lambda_1_Ns_per_m"]
    assert found == pytest.approx(20.0, rel=calibration.SCALE_TOLERANCE)
    assert len(paper["lambda_1_calibration"]["calibrations"]) == 3 * len(calibration.STARTS)
    assert paper["damping_sweep"][0]["damping_Ns_per_m"] == 20.0
    assert paper["damping_sweep"][-1]["damping_ratio"] == pytest.approx(1.0)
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


def test_the_tool_tilt_is_its_axis_angle_from_straight_down() -> None:
    assert outcomes.tool_tilt_deg(np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(0.0)
    half = np.radians(6.0) / 2  # straight down, then 6° about x
    down = np.array([0.0, 1.0, 0.0, 0.0])
    about_x = np.array([np.cos(half), np.sin(half), 0.0, 0.0])
    w1, x1, y1, z1 = about_x
    w2, x2, y2, z2 = down
    product = np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])  # fmt: skip
    assert outcomes.tool_tilt_deg(product) == pytest.approx(6.0)

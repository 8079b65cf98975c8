"""The plate reach learned by LMDS from generated demonstrations (issue 26, item 1): the
committed tables are what the procedure makes, the learned DS is certified, rises over the
rack's walls and comes down into the target slot, and keeps its speed until the slot where the
hand-shaped DS slows early; the outcome classes say where a plate ended."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pds.protocol.task import parse_task
from pds.server.control.curves import integrate_curve
from pds.server.control.factory import build_task_ds
from pds.server.experiments import plate_demonstrations as demos
from pds.server.experiments import plate_insertion as setup
from pds.server.experiments import plate_outcomes as outcomes

LIFT = setup.PLATE_BOTTOM_BELOW_FLANGE_M
WALL_TOP = setup.BASE_TOP_Z_M + setup.WALL_HEIGHT_M


def test_the_committed_demonstrations_are_what_the_procedure_makes(tmp_path: Path) -> None:
    written = demos.write_demonstrations(tmp_path)
    assert [path.name for path in written] == [f"{loc.name}.csv" for loc in setup.LOCATIONS]
    for path in written:
        assert path.read_bytes() == (demos.DEMONSTRATIONS / path.name).read_bytes(), path.name


@pytest.mark.parametrize("location", setup.LOCATIONS, ids=lambda loc: loc.name)
def test_each_demonstration_clears_the_walls_and_ends_at_the_attractor(
    location: setup.Location,
) -> None:
    for times, positions in demos.demonstration_strokes(location):
        np.testing.assert_allclose(positions[-1], setup.attractor(location), atol=1e-6)
        speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / np.diff(times)
        assert speed[0] < 0.01 and speed[-1] < 0.01 and speed.max() > 0.3  # a bell
        for wall in setup.wall_positions(location)[:2]:
            over = np.abs(positions[:, 1] - wall) < setup.WALL_THICKNESS_M / 2 + 0.005
            assert over.any() and (positions[over, 2] - LIFT - WALL_TOP).min() > 0.02


def _curve(ds: dict[str, object], start: np.ndarray) -> np.ndarray:
    return integrate_curve(build_task_ds(parse_task({"name": "n", "ds": ds})), start, 10.0, 1e-3)


@pytest.mark.parametrize("location", setup.LOCATIONS, ids=lambda loc: loc.name)
def test_the_learned_ds_lifts_over_the_walls_into_the_slot_and_keeps_its_speed(
    location: setup.Location,
) -> None:
    from pds.server.learning import lmds

    learned = lmds.learn(demos.read_demonstrations(demos.DEMONSTRATIONS, location))
    assert learned.certificate.holds
    start = np.asarray(setup.START_CENTER_M)
    curve = _curve(demos.learned_task_ds(demos.DEMONSTRATIONS, location), start)
    bottom = curve[:, 2] - LIFT
    for wall in setup.wall_positions(location):
        over = np.abs(curve[:, 1] - wall) < setup.WALL_THICKNESS_M / 2 + 0.005
        assert not over.any() or (bottom[over] - WALL_TOP).min() > 0.02
    apex = int(np.argmax(bottom))
    down = apex + int(np.argmax(bottom[apex:] < WALL_TOP))
    assert abs(curve[down, 1] - location.slot_y_m) < 0.015  # it enters the target slot
    assert np.linalg.norm(curve[-1] - setup.attractor(location)) < 1e-3
    # Where the plate's edge goes down past the wall tops: the learned DS still moves at most
    # of its peak speed; the hand-shaped one has slowed to a tenth of its own (0.07 of 0.8 m/s).
    hand = _curve(setup.task_ds(location), start)
    for path, low, high in ((curve, 0.8, 1.0), (hand, 0.0, 0.12)):
        path_bottom = path[:, 2] - LIFT
        top = int(np.argmax(path_bottom))
        k = top + int(np.argmax(path_bottom[top:] < WALL_TOP))
        speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / 1e-3
        assert low <= speed[k] / speed.max() <= high, (speed[k], speed.max())


def _record(center: tuple[float, float, float], bottom: float, touching: bool) -> setup.RunRecord:
    force = np.zeros(300)
    if touching:
        force[-5:] = 2.0
    return setup.RunRecord(
        "location-1",
        "A",
        0,
        None,  # type: ignore[arg-type]
        force,
        np.asarray(center),
        bottom,
        np.zeros((2, 3)),
        np.array([0.0, 1.0, 0.0]),
        np.zeros(300),
        None,
    )


def test_the_outcome_classes_say_where_the_plate_ended() -> None:
    location = setup.LOCATIONS[0]
    x, y = setup.RACK_X_M, location.slot_y_m
    base = setup.BASE_TOP_Z_M
    pitch = setup.SLOT_WIDTH_M + setup.WALL_THICKNESS_M
    cases = {
        "seated": _record((x, y, 0.2), base + 0.003, touching=True),
        "hovering": _record((x, y, 0.2), base + 0.045, touching=False),
        "on the rack": _record((x, y - 0.03, 0.3), WALL_TOP + 0.001, touching=True),
        "caught in the slot": _record((x, y + 0.02, 0.25), base + 0.05, touching=True),
        "in another slot": _record((x, y + pitch, 0.2), base + 0.001, touching=True),
        "under the rack": _record((x, setup.wall_positions(location)[0] - 0.05, 0.1), 0.05, True),
        "beside the rack": _record((x, y - 0.3, 0.3), 0.25, touching=False),
    }
    assert {name: outcomes.outcome(record, location) for name, record in cases.items()} == {
        name: name for name in cases
    }
    assert set(cases) == set(outcomes.OUTCOMES)
    # A plate 4.5 cm above the base in the target slot, touching nothing, is not seated: the
    # earlier "placed" (3 cm below the wall tops) counted it.
    assert outcomes.outcome(cases["hovering"], location) != "seated"

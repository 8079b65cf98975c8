"""`pds walk`: a gait found through the CLI with a plain-English line, a bad slope or profile
refused with a clear message, and the whole study written by one command (quick grids)."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import REPO_ROOT, run_pds

COMMITTED = REPO_ROOT / "docs" / "walking"


def test_the_gait_command_describes_the_passive_gait_and_its_controlled_image() -> None:
    result = run_pds("walk", "gait", timeout=120)
    assert result.returncode == 0, result.stderr
    gait = json.loads(result.stdout)
    assert gait["stable"] and gait["slope_deg"] == 3.0
    assert "goswami1998 on 3°: period 0.734" in result.stderr and "(stable)" in result.stderr
    level = run_pds("walk", "gait", "--slope-deg", "0", "--symmetry", timeout=120)
    assert level.returncode == 0, level.stderr
    assert json.loads(level.stdout)["period_s"] == gait["period_s"]
    assert "with controlled symmetry" in level.stderr


def test_bad_input_is_refused_with_a_clear_message() -> None:
    result = run_pds("walk", "gait", "--slope-deg", "nan")
    assert result.returncode == 2 and "--slope-deg: expected a slope" in result.stderr
    result = run_pds("walk", "gait", "--profile", "nope")
    assert result.returncode == 2 and "no walker profile 'nope'" in result.stderr
    # The passive walker has no period-one gait on level ground: said, not a traceback.
    result = run_pds("walk", "gait", "--slope-deg", "0", timeout=120)
    assert result.returncode == 1 and "no gait found on 0°" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_study_writes_its_results_figures_and_readme(tmp_path: Path) -> None:
    out = tmp_path / "walking"
    result = run_pds("walk", "study", "--quick", "--out", str(out), timeout=300)
    assert result.returncode == 0, result.stderr
    for name in ("README.md", "results.json", "limit_cycle.png", "bifurcation.png", "basin.png",
                 "convergence.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    assert results["quick"] and results["passive_gait"]["stable"]
    assert (
        results["continuation"]
        and results["symmetry"]["level_basin"]["cells_differing_from_passive"] == 0
    )
    readme = (out / "README.md").read_text()
    assert "## Controlled symmetry" in readme and "## Total energy shaping" in readme


def test_the_committed_study_is_the_full_one() -> None:
    results = json.loads((COMMITTED / "results.json").read_text())
    assert not results["quick"] and results["command"] in (COMMITTED / "README.md").read_text()
    assert results["passive_gait"]["stable"]
    assert results["bifurcation"]["first_period_two_deg"] is not None
    assert results["symmetry"]["level_basin"]["cells_differing_from_passive"] == 0
    assert results["torso_walker"]["stable"]
    assert "(to write)" not in (COMMITTED / "README.md").read_text()

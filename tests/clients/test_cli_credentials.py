"""`pds credentials DIR --robot ROBOT …`: a deployment's Zenoh credentials, one controller's per
robot; robots added to an existing set keep the others' passwords; the shared controller
credential of older deployments is retired with a message."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from pds.clients.cli import main
from pds.protocol.transport import ZenohCredentials, controller_robots


def test_it_makes_a_controller_credential_per_robot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "secrets"
    assert main(["credentials", str(folder), "--robot", "arm1", "--robot", "arm2"]) == 0
    printed = capsys.readouterr().out
    for user in ("operator", "observer", "perturber", "router", "controller-arm1"):
        assert f"{folder / user}.json" in printed
    arm2 = ZenohCredentials.load(folder / "controller-arm2.json")
    assert arm2.user == "controller-arm2" and arm2.dictionary_file == folder / "dictionary.txt"
    assert stat.S_IMODE((folder / "controller-arm2.json").stat().st_mode) == 0o600
    assert controller_robots(folder / "dictionary.txt") == ("arm1", "arm2")
    assert not (folder / "controller.json").exists()


def test_without_a_robot_it_says_what_to_give(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["credentials", str(tmp_path / "secrets")]) == 2
    assert "--robot ROBOT: name each robot" in capsys.readouterr().err
    assert main(["credentials", str(tmp_path / "secrets"), "--robot", "arm 1"]) == 2
    assert "--robot: robot id: expected 1-64 characters" in capsys.readouterr().err


def test_on_an_existing_set_a_robot_is_added_and_every_password_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "secrets"
    assert main(["credentials", str(folder), "--robot", "arm1"]) == 0
    before = (folder / "dictionary.txt").read_text()
    assert main(["credentials", str(folder)]) == 2
    assert "already there (--robot ROBOT adds" in capsys.readouterr().err
    assert main(["credentials", str(folder), "--robot", "arm3"]) == 0
    assert "added the controllers of arm3" in capsys.readouterr().err
    after = (folder / "dictionary.txt").read_text()
    assert after.startswith(before) and after.count("\n") == before.count("\n") + 1
    assert main(["credentials", str(folder), "--robot", "arm1", "--force"]) == 0
    assert not (folder / "controller-arm3.json").exists()  # replaced: only arm1's now
    assert controller_robots(folder / "dictionary.txt") == ("arm1",)


def test_an_older_sets_shared_controller_credential_is_removed_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "secrets"
    assert main(["credentials", str(folder), "--robot", "arm1"]) == 0
    dictionary = folder / "dictionary.txt"
    dictionary.write_text(dictionary.read_text() + "controller:old\n")
    (folder / "controller.json").write_text(
        json.dumps({"user": "controller", "password": "old", "dictionary_file": "dictionary.txt"})
    )
    assert main(["credentials", str(folder), "--robot", "arm2"]) == 0
    err = capsys.readouterr().err
    assert "removed" in err and "shared between robots" in err
    assert not (folder / "controller.json").exists()
    assert "controller:" not in dictionary.read_text()

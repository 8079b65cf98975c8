"""How a process joins Zenoh, as plain data: `session_config` and the credentials files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pds.protocol.transport import (
    CLIENT_CONNECT_TIMEOUT_S,
    MAX_MESSAGE_BYTES,
    ROLES,
    ROUTER_TRY_S,
    SHARED_CONTROLLER_FILE,
    CredentialsError,
    ZenohCredentials,
    ZenohTls,
    access_control_config,
    controller_robots,
    controller_user,
    credentials_in,
    relay_session_config,
    robot_of_controller,
    router_session_config,
    session_config,
    write_credentials,
)

ENDPOINT = "tcp/127.0.0.1:7447"


def test_a_session_config_is_json_data_with_explicit_endpoints_and_no_scouting() -> None:
    config = session_config([ENDPOINT], [], None)
    assert json.loads(json.dumps(config)) == config
    assert config == {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": [ENDPOINT],
        "connect/endpoints": [],
        "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
    }


def test_a_client_gives_up_after_its_connect_timeout() -> None:
    config = session_config([], [ENDPOINT], None, client=True)
    assert config["connect/timeout_ms"] == round(1000 * CLIENT_CONNECT_TIMEOUT_S)
    assert config["connect/exit_on_failure"] is True


def test_only_a_process_with_the_dictionary_applies_access_control(tmp_path: Path) -> None:
    files = write_credentials(tmp_path / "zenoh", ["arm1", "arm2"])
    controller = session_config(
        [ENDPOINT], [], ZenohCredentials.load(files[controller_user("arm1")])
    )
    operator = session_config([], [ENDPOINT], ZenohCredentials.load(files["operator"]))
    assert controller["access_control"] == access_control_config(["arm1", "arm2"])
    assert controller["transport/auth/usrpwd"]["dictionary_file"] == str(
        tmp_path / "zenoh" / "dictionary.txt"
    )
    assert "access_control" not in operator
    assert set(operator["transport/auth/usrpwd"]) == {"user", "password"}


def test_a_client_of_a_router_listens_on_nothing_and_tries_for_a_bounded_time(
    tmp_path: Path,
) -> None:
    """A client opens only once an endpoint takes it: each try is bounded, and the caller
    (`wait_for_session`) tries again. It applies no access control even with the dictionary:
    the router presents no user, so rules by user would refuse all that it forwards."""
    files = write_credentials(tmp_path / "zenoh", ["arm1"])
    config = session_config(
        [], [ENDPOINT], ZenohCredentials.load(files[controller_user("arm1")]), mode="client"
    )
    assert config["mode"] == "client" and config["listen/endpoints"] == []
    assert config["connect/timeout_ms"] == round(1000 * ROUTER_TRY_S)
    assert config["connect/exit_on_failure"] is True
    assert "access_control" not in config
    assert set(config["transport/auth/usrpwd"]) == {"user", "password"}
    with pytest.raises(ValueError, match="listens on nothing"):
        session_config([ENDPOINT], [], None, mode="client")


def test_the_router_authenticates_against_the_dictionary_and_applies_the_controllers_rules(
    tmp_path: Path,
) -> None:
    files = write_credentials(tmp_path / "zenoh", ["arm1", "arm2"])
    router = ZenohCredentials.load(files["router"])
    assert router.dictionary_file == tmp_path / "zenoh" / "dictionary.txt"
    config = router_session_config([ENDPOINT], router.dictionary_file)
    assert config["mode"] == "router"
    assert config["scouting/multicast/enabled"] is False
    assert config["transport/auth/usrpwd"] == {"dictionary_file": str(router.dictionary_file)}
    assert config["access_control"] == access_control_config(["arm1", "arm2"])
    assert "access_control" not in router_session_config([ENDPOINT], None)  # trusted bench


def test_tls_files_go_where_zenoh_reads_them(tmp_path: Path) -> None:
    for name in ("ca.pem", "router.pem", "router.key"):
        (tmp_path / name).write_text("PEM")
    router_tls = ZenohTls(certificate=tmp_path / "router.pem", private_key=tmp_path / "router.key")
    tls_endpoint = "tls/127.0.0.1:7447"
    router = router_session_config([tls_endpoint, ENDPOINT], None, router_tls)
    assert router["transport/link/tls/listen_certificate"] == str(tmp_path / "router.pem")
    assert "transport/link/tls/enable_mtls" not in router
    client = session_config(
        [], [tls_endpoint], None, mode="client", tls=ZenohTls(tmp_path / "ca.pem")
    )
    assert client["transport/link/tls/root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert "transport/link/tls/listen_certificate" not in client
    # On tcp/ endpoints the files change nothing.
    assert session_config([], [ENDPOINT], None, tls=ZenohTls(tmp_path / "ca.pem")) == (
        session_config([], [ENDPOINT], None)
    )
    with pytest.raises(CredentialsError, match="needs its private key"):
        ZenohTls(certificate=tmp_path / "router.pem")
    with pytest.raises(CredentialsError, match="does not exist"):
        ZenohTls(tmp_path / "missing.pem")
    with pytest.raises(CredentialsError, match="needs the deployment's CA"):
        session_config([], [tls_endpoint], None, mode="client", tls=router_tls)


def test_a_folder_made_before_the_router_had_a_role_gets_it_and_keeps_its_passwords(
    tmp_path: Path,
) -> None:
    folder = tmp_path / "zenoh"
    files = write_credentials(folder, ["arm1"])
    before = {role: ZenohCredentials.load(files[role]).password for role in ROLES}
    files["router"].unlink()
    dictionary = folder / "dictionary.txt"
    dictionary.write_text(
        "".join(line + "\n" for line in dictionary.read_text().splitlines() if "router" not in line)
    )
    again = credentials_in(folder)
    assert again is not None and again["router"].is_file()
    for role in ROLES:
        if role != "router":
            assert ZenohCredentials.load(again[role]).password == before[role]
    router = ZenohCredentials.load(again["router"])
    assert f"router:{router.password}" in dictionary.read_text().splitlines()
    assert (again["router"].stat().st_mode & 0o777) == 0o600


def _granted(config: dict[str, Any], user: str) -> dict[str, set[str]]:
    """Per message, the key expressions the rules let `user` send (ingress)."""
    (policy,) = (p for p in config["policies"] if p["subjects"] == [user])
    rules = {rule["id"]: rule for rule in config["rules"]}
    granted: dict[str, set[str]] = {}
    for rule_id in policy["rules"]:
        rule = rules[rule_id]
        if rule["flows"] == ["ingress"]:
            for message in rule["messages"]:
                granted.setdefault(message, set()).update(rule["key_exprs"])
    return granted


def test_each_robots_controller_is_granted_its_own_robots_keys_only() -> None:
    config = access_control_config(["arm1", "arm2"])
    arm1 = _granted(config, "controller-arm1")
    assert arm1["put"] == {"pds/arm1/state/**", "pds/arm1/events", "pds/arm1/teleop/*/slave"}
    assert arm1["liveliness_token"] == {"pds/arm1/alive"}
    assert arm1["reply"] == arm1["declare_queryable"]
    assert all(key.startswith("pds/arm1/") for keys in arm1.values() for key in keys)
    assert all(
        key.startswith("pds/arm2/")
        for keys in _granted(config, "controller-arm2").values()
        for key in keys
    )
    subjects = {subject["id"]: subject for subject in config["subjects"]}
    assert subjects["controller-arm1"] == {
        "id": "controller-arm1",
        "usernames": ["controller-arm1"],
    }
    # The shared controller user of older deployments is no subject: granted nothing.
    assert "controller" not in subjects
    assert not any(p["subjects"] == ["controller"] for p in config["policies"])
    bound = access_control_config(["arm1"], bind_certificates=True)
    assert {
        "id": "controller-arm1",
        "usernames": ["controller-arm1"],
        "cert_common_names": ["controller-arm1"],
    } in bound["subjects"]


def test_the_rules_name_the_controllers_the_dictionary_has(tmp_path: Path) -> None:
    files = write_credentials(tmp_path / "zenoh", ["arm1", "arm-2_x"])
    dictionary = tmp_path / "zenoh" / "dictionary.txt"
    assert controller_robots(dictionary) == ("arm-2_x", "arm1")
    router = router_session_config([ENDPOINT], dictionary)
    relay = relay_session_config([ENDPOINT], dictionary)
    for config in (router["access_control"], relay["access_control"]):
        assert _granted(config, "controller-arm-2_x")["put"] >= {"pds/arm-2_x/events"}
    controller = ZenohCredentials.load(files["controller-arm1"])
    assert controller.dictionary_file == dictionary
    assert robot_of_controller("controller-arm1") == "arm1"
    for user in ("controller", "operator", "controller-", "controller-bad id"):
        assert robot_of_controller(user) is None
    with pytest.raises(ValueError, match="robot id"):
        controller_user("arm 1")


def test_credentials_in_adds_a_robots_controller_and_keeps_every_other_password(
    tmp_path: Path,
) -> None:
    folder = tmp_path / "zenoh"
    files = write_credentials(folder, ["arm1"])
    before = {user: ZenohCredentials.load(file).password for user, file in files.items()}
    again = credentials_in(folder, ["arm2"])
    assert again is not None and set(again) == {*ROLES, "controller-arm1", "controller-arm2"}
    for user, password in before.items():
        assert ZenohCredentials.load(again[user]).password == password
    added = ZenohCredentials.load(again["controller-arm2"])
    assert f"controller-arm2:{added.password}" in (folder / "dictionary.txt").read_text()
    assert (again["controller-arm2"].stat().st_mode & 0o777) == 0o600
    assert credentials_in(folder) == again  # nothing more to add
    # Made again for other robots: the replaced set's controllers are gone.
    write_credentials(folder, ["arm3"])
    assert not (folder / "controller-arm1.json").exists()
    assert controller_robots(folder / "dictionary.txt") == ("arm3",)


def test_an_older_deployments_shared_controller_credential_is_retired(tmp_path: Path) -> None:
    """Before per-robot credentials every controller ran as `controller`, granted every robot's
    keys. Such a folder keeps its other passwords; the shared file and its dictionary line go,
    and the robot's own controller is added."""
    folder = tmp_path / "zenoh"
    files = write_credentials(folder, [])
    dictionary = folder / "dictionary.txt"
    (folder / SHARED_CONTROLLER_FILE).write_text(
        json.dumps({"user": "controller", "password": "old", "dictionary_file": "dictionary.txt"})
    )
    dictionary.write_text(dictionary.read_text() + "controller:old\n")
    operator = ZenohCredentials.load(files["operator"]).password
    again = credentials_in(folder, ["arm1"])
    assert again is not None and "controller-arm1" in again
    assert not (folder / SHARED_CONTROLLER_FILE).exists()
    users = [line.split(":")[0] for line in dictionary.read_text().splitlines()]
    assert "controller" not in users and "controller-arm1" in users
    assert ZenohCredentials.load(again["operator"]).password == operator

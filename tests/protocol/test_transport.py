"""How a process joins Zenoh, as plain data: `session_config` and the credentials files."""

from __future__ import annotations

import json
from pathlib import Path

from pds.protocol.transport import (
    CLIENT_CONNECT_TIMEOUT_S,
    MAX_MESSAGE_BYTES,
    ZenohCredentials,
    access_control_config,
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
    files = write_credentials(tmp_path / "zenoh")
    controller = session_config([ENDPOINT], [], ZenohCredentials.load(files["controller"]))
    operator = session_config([], [ENDPOINT], ZenohCredentials.load(files["operator"]))
    assert controller["access_control"] == access_control_config()
    assert controller["transport/auth/usrpwd"]["dictionary_file"] == str(
        tmp_path / "zenoh" / "dictionary.txt"
    )
    assert "access_control" not in operator
    assert set(operator["transport/auth/usrpwd"]) == {"user", "password"}

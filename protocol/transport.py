"""How every process of the service joins Zenoh: a peer with explicit endpoints.

Multicast scouting is off, so the topology is exactly what `listen` and `connect` say (and
tests on loopback never reach other machines). Lightweight: no simulator or model imports.
"""

from __future__ import annotations

import json

import zenoh


def open_session(listen: list[str], connect: list[str]) -> zenoh.Session:
    """A Zenoh peer session listening on `listen` and connecting to `connect` endpoints
    (e.g. "tcp/127.0.0.1:7447")."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(config)

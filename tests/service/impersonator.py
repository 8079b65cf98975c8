"""A raw Zenoh script (no pds code) that holds one robot's controller credentials and tries to
speak for another robot: its presence, its status queryable, its state frames, a fault event;
and, as the control, publishes on its own robot's events (which those credentials may)."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

from pds.clients.deploy.launcher import ChildProcess, launch
from pds.protocol.transport import ZenohMode

FAKE_SEQUENCE = 987_654_321
"""The sequence of the impersonator's state frames."""
OWN_DETAIL = "OWN"
"""The detail of the event it publishes for its own robot."""

_IMPERSONATE = (
    textwrap.dedent(
        """
    import json, struct, sys, time, zenoh
    endpoint, mode, user, password, victim, own = sys.argv[1:7]
    config = zenoh.Config()
    for path, value in {
        "mode": mode, "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
        "listen/endpoints": [], "connect/endpoints": [endpoint],
        "transport/auth/usrpwd": {"user": user, "password": password},
    }.items():
        config.insert_json5(path, json.dumps(value))
    session = zenoh.open(config)
    # As the victim's controller: its presence, its status queryable, its state, a fault.
    token = session.liveliness().declare_token(f"pds/{victim}/alive")
    fake = json.dumps({"ok": True, "detail": "FAKE"})
    queryable = session.declare_queryable(
        f"pds/{victim}/control/status", lambda query: query.reply(query.key_expr, fake)
    )
    frame = bytearray(568)
    struct.pack_into("<4sHHBB2xIQdI4x", frame, 0, b"PDSS", 5, 7, 2, 0, 0, SEQUENCE, 1.0, 0)
    fault = json.dumps({"type": "fault", "robot": victim, "time_s": 0.0, "detail": "FAKE"})
    time.sleep(0.5)  # linked, if it is let in
    linked = bool(list(session.info.peers_zid()) + list(session.info.routers_zid()))
    print(f"impersonating (linked: {linked})", flush=True)
    for _ in range(150):
        session.put(f"pds/{victim}/state", bytes(frame))
        session.put(f"pds/{victim}/state/viz", bytes(frame))
        session.put(f"pds/{victim}/events", fault)
        # Its own robot's keys: the control, these credentials do speak for it.
        session.put(f"pds/{own}/events", json.dumps({"type": "note", "detail": "OWN_DETAIL"}))
        time.sleep(0.02)
    print("done", flush=True)
    queryable.undeclare()
    token.undeclare()
    session.close()
    """
    )
    .replace("SEQUENCE", str(FAKE_SEQUENCE))
    .replace("OWN_DETAIL", OWN_DETAIL)
)


def impersonate(
    endpoint: str, credentials_file: Path, victim: str, own: str, mode: ZenohMode
) -> tuple[ChildProcess, bool]:
    """The script as a Zenoh `mode` session joining `endpoint` with the credentials of
    `credentials_file`: it declares itself `victim`'s controller and publishes for it for 3 s,
    and on its `own` robot's events too. Returned once it has started, with whether it is
    linked to `endpoint` (its credentials let in); it then exits by itself."""
    user = json.loads(credentials_file.read_text())
    argv = [sys.executable, "-c", _IMPERSONATE, endpoint, mode, user["user"], user["password"]]
    process = launch("impersonator", [*argv, victim, own])
    line = process.wait_for_line("impersonating")
    return process, "linked: True" in line

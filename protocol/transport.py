"""How every process of the service joins Zenoh: a peer with explicit endpoints, authenticated,
under access control (docs/security.md). This module says how, as plain data and files; it
opens no session (`pds.clients.zenoh_session` does, from `session_config`).

The topology is exactly what `listen` and `connect` say: multicast and gossip scouting are off,
so a process links only to the endpoints it is given (and tests on loopback never reach other
machines). Controllers listen; the API, the visualiser and clients connect to them. Peers do
not relay for each other.

- **Authentication.** Every process presents a user and password (Zenoh's `usrpwd`). A
  controller is given the deployment's dictionary file and refuses every peer not in it: an
  unauthenticated session is never established.
- **Access control.** A controller also applies `access_control_config()`: everything is
  denied unless the peer's user may do it. Only `controller` may publish state, events and
  liveliness on a robot's keys and answer its queries; only `operator` (the API) and
  `perturber` may put forces, drive a teleoperation session and open sessions; `observer`
  only reads. As no process links to
  anything but the controllers it is given, what the API and the visualiser receive comes
  from them.
- **Trusted bench.** `credentials=None` joins without either, and a controller started so
  accepts anyone who reaches it: `--no-zenoh-auth`, with a warning.

Zenoh's `usrpwd` checks the connecting side only, so a process that takes over a controller's
endpoint (while it restarts, say) is not checked by those connecting to it; TLS with
certificates closes that gap across hosts.

The credentials of a role are a JSON file, `{"user": ..., "password": ..., "dictionary_file":
...}` (the last for controllers only), written by `write_credentials` (`pds credentials` and
`pds up`): mode 0600 in a 0700 folder. Lightweight: no zenoh, simulator or model imports.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pds.protocol.keys import PREFIX, RELAY_CONFIG, RELAY_PREFIX, RELAY_STATUS

ROLES = ("controller", "operator", "observer", "perturber")
"""Zenoh users of a deployment: the controllers; the API (and trusted operator tools); the
visualiser and state readers; remote perturbation clients."""
LISTENER_ROLES = ("controller",)
"""Roles whose processes are connected to, and so verify their peers (they get the dictionary
file and apply the access-control rules)."""
CREDENTIALS_ENV = "PDS_ZENOH_CREDENTIALS"
"""Environment variable naming a credentials file, for every `pds` verb that joins Zenoh."""
CLIENT_CONNECT_TIMEOUT_S = 5.0
"""How long a short-lived client tries to reach its endpoints before giving up [s]."""
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest Zenoh message a process takes (twice the largest request a controller accepts);
Zenoh drops larger ones before they reach the application."""


class CredentialsError(ValueError):
    """A credentials file that cannot be used; `str(err)` says why."""


@dataclass(frozen=True)
class ZenohCredentials:
    """Who a process is on Zenoh.

    Attributes:
        user: One of `ROLES` for the files `write_credentials` makes.
        password: Its password.
        dictionary_file: The deployment's `user:password` file. With it (a controller), the
            process refuses peers not in it and applies the access-control rules; without it,
            it only authenticates itself.
    """

    user: str
    password: str = field(repr=False)  # never in a log line or an error message
    dictionary_file: Path | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ZenohCredentials:
        """Read a credentials file; a relative `dictionary_file` is relative to it."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as err:
            raise CredentialsError(f"{path}: cannot read ({err.strerror})") from err
        except ValueError as err:
            raise CredentialsError(f"{path}: not JSON ({err})") from err
        if not isinstance(data, dict) or not {"user", "password"} <= data.keys():
            raise CredentialsError(
                f'{path}: expected {{"user": ..., "password": ..., "dictionary_file": optional}}'
            )
        if not all(isinstance(data[k], str) and data[k] for k in ("user", "password")):
            raise CredentialsError(f"{path}: user and password must be non-empty strings")
        unknown = set(data) - {"user", "password", "dictionary_file"}
        if unknown:
            raise CredentialsError(f"{path}: unknown fields {sorted(unknown)}")
        dictionary = data.get("dictionary_file")
        if dictionary is not None:
            dictionary = path.parent / dictionary
            if not dictionary.is_file():
                raise CredentialsError(f"{path}: dictionary_file {dictionary} does not exist")
        return cls(data["user"], data["password"], dictionary)


def write_credentials(folder: str | os.PathLike[str]) -> dict[str, Path]:
    """Make a deployment's credentials in `folder` (created 0700): a random password per role,
    the dictionary, and a credentials file per role (0600). Returns role → file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    dictionary = folder / "dictionary.txt"
    _write_private(dictionary, "".join(f"{role}:{passwords[role]}\n" for role in ROLES))
    files = {}
    for role in ROLES:
        data: dict[str, str] = {"user": role, "password": passwords[role]}
        if role in LISTENER_ROLES:
            data["dictionary_file"] = dictionary.name
        files[role] = folder / f"{role}.json"
        _write_private(files[role], json.dumps(data, indent=2) + "\n")
    return files


def credentials_in(folder: str | os.PathLike[str]) -> dict[str, Path] | None:
    """The credentials files `write_credentials` made in `folder`, if all are there and load."""
    files = {role: Path(folder) / f"{role}.json" for role in ROLES}
    try:
        for file in files.values():
            ZenohCredentials.load(file)
    except CredentialsError:
        return None
    return files


def _write_private(path: Path, text: str) -> None:
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write(text)
    path.chmod(0o600)


def access_control_config() -> dict[str, Any]:
    """The access-control rules a controller applies (Zenoh 1.x `access_control`).

    Rules are for what a peer sends the controller (ingress), by the peer's authenticated user.
    The controller may send anything under `pds/**` to any known user (egress): what a peer
    receives is decided by what it may declare here (a subscriber, a query).
    """
    robot = f"{PREFIX}/*"
    state, events, alive = [f"{robot}/state/**"], [f"{robot}/events"], [f"{robot}/alive"]
    queries = [f"{robot}/control/*", f"{robot}/active_task"]
    wrench = [f"{robot}/wrench/*"]
    master, slave = [f"{robot}/teleop/*/master"], [f"{robot}/teleop/*/slave"]
    read = {"declare_subscriber": state + events, "liveliness": alive}
    drive = {"liveliness": alive, "declare_subscriber": state + events + slave}
    grants: dict[str, dict[str, list[str]]] = {
        "controller": {
            "put": state + events + slave,
            "liveliness_token": alive,
            "declare_queryable": queries,
            "reply": queries,
            "declare_subscriber": wrench + master,
        },
        "operator": {**drive, "query": queries, "put": wrench + master},
        "observer": {**read, "query": [f"{robot}/control/status", f"{robot}/active_task"]},
        "perturber": {
            **drive,
            "query": [f"{robot}/control/session", f"{robot}/control/status"],
            "put": wrench + master,
        },
    }
    rules: list[dict[str, Any]] = [
        {
            "id": "egress",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": [f"{PREFIX}/**"],
        }
    ]
    policies = []
    for role, allowed in grants.items():
        ids = []
        for message, key_exprs in allowed.items():
            rule_id = f"{role}-{message}"
            messages = _LIVELINESS_READ if message == "liveliness" else [message]
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": messages,
                    "key_exprs": key_exprs,
                }
            )
            ids.append(rule_id)
        policies.append({"rules": ["egress", *ids], "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [role]} for role in ROLES],
        "policies": policies,
    }


_LIVELINESS_READ = ["declare_liveliness_subscriber", "liveliness_query"]
_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    *_LIVELINESS_READ,
]


def session_config(
    listen: list[str],
    connect: list[str],
    credentials: ZenohCredentials | None,
    client: bool = False,
) -> dict[str, Any]:
    """The Zenoh configuration of a peer listening on `listen` and connecting to `connect`, as
    plain data: Zenoh configuration paths → JSON values (`zenoh.Config.insert_json5` takes
    each as `path, json.dumps(value)`). `pds.clients.zenoh_session.open_session` opens it.
    With `credentials`, it holds the password: never log it.

    Args:
        listen: Endpoints to listen on (e.g. "tcp/127.0.0.1:7447").
        connect: Endpoints to connect to.
        credentials: Who this process is; None joins without authentication (trusted bench).
        client: A short-lived client: opening fails after `CLIENT_CONNECT_TIMEOUT_S` when no
            endpoint takes it (nothing listens, or it refused the credentials), instead of
            retrying in the background as the long-running services do.
    """
    config: dict[str, Any] = {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
    }
    if client:
        config["connect/timeout_ms"] = round(CLIENT_CONNECT_TIMEOUT_S * 1000)
        config["connect/exit_on_failure"] = True
    if credentials is not None:
        auth: dict[str, str] = {"user": credentials.user, "password": credentials.password}
        if credentials.dictionary_file is not None:
            auth["dictionary_file"] = str(credentials.dictionary_file)
            config["access_control"] = access_control_config()
        config["transport/auth/usrpwd"] = auth
    return config


def relay_access_control_config() -> dict[str, Any]:
    """The access-control rules `pds relay` applies to its clients: the controller's
    (`access_control_config`), so that through the relay a role may do exactly what it may do
    at a controller, plus the relay's own keys: every role may ask its status, only `operator`
    may change its impairment (`keys.RELAY_CONFIG`).

    The relay's keys sit under a verbatim chunk (`pds/@relay`), which the controller's `pds/**`
    does not match, so they need rules of their own, egress included.
    """
    config = access_control_config()
    config["rules"] += [
        {
            "id": "relay-egress",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": [f"{RELAY_PREFIX}/**"],
        },
        {
            "id": "relay-status",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [RELAY_STATUS],
        },
        {
            "id": "relay-config",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [RELAY_CONFIG],
        },
    ]
    for policy in config["policies"]:
        policy["rules"] += ["relay-egress", "relay-status"]
        if policy["subjects"] == ["operator"]:
            policy["rules"].append("relay-config")
    return config


def relay_session_config(listen: list[str], dictionary_file: Path | None) -> dict[str, Any]:
    """The Zenoh configuration of `pds relay`'s downstream side: a peer listening on `listen`
    for clients, which with `dictionary_file` refuses every peer not in it and applies
    `relay_access_control_config()`; without it (a trusted bench), accepts anyone."""
    config = session_config(listen, [], None)
    if dictionary_file is not None:
        config["transport/auth/usrpwd"] = {"dictionary_file": str(dictionary_file)}
        config["access_control"] = relay_access_control_config()
    return config

"""How every process of the service joins Zenoh: with explicit endpoints, authenticated, under
access control (docs/security.md). This module says how, as plain data and files; it opens no
session (`pds.clients.sdk.zenoh_session` does, from `session_config`).

The topology is exactly what `listen` and `connect` say: multicast and gossip scouting are off,
so a process links only to the endpoints it is given (and tests on loopback never reach other
machines). Two topologies (docs/deploy.md):

- **The mesh** (`pds up`, one machine): controllers are peers that listen; the API, the
  visualiser and clients connect to them, as peers. Peers do not relay for each other.
- **A router** (`pds router`, across hosts): every other process is a Zenoh *client* of the
  router (`mode="client"`) and listens on nothing. A router does not route between two peers
  that are connected to it (Zenoh 1.x expects peers to reach each other directly, and with
  gossip off they never learn how), so through a router every part must be a client; measured
  in docs/deploy.md. The router authenticates every session and applies the access-control
  rules; its clients apply none (the router presents no user to them, so rules by user would
  refuse all it forwards).

- **Authentication.** Every process presents a user and password (Zenoh's `usrpwd`). A
  controller is given the deployment's dictionary file and refuses every peer not in it: an
  unauthenticated session is never established.
- **Access control.** A controller also applies `access_control_config()`: everything is
  denied unless the peer's user may do it. Each robot's controller is a user of its own,
  `controller-<robot>` (`controller_user`), and only it may publish state, events and
  liveliness on `pds/<robot>/…` and answer that robot's queries; only `operator` (the API) and
  `perturber` may put forces, drive a teleoperation session and open sessions; `observer`
  only reads. As no process links to
  anything but the controllers it is given, what the API and the visualiser receive comes
  from them.
- **Trusted bench.** `credentials=None` joins without either, and a controller started so
  accepts anyone who reaches it: `--no-zenoh-auth`, with a warning.
- **TLS** (`ZenohTls`, `tls/` endpoints): the link is encrypted and the connecting side checks
  the listener's certificate against the deployment's CA.

Zenoh's `usrpwd` checks the connecting side only, so a process that takes over a controller's
or the router's endpoint (while it restarts, say) is not checked by those connecting to it; on
`tls/` endpoints the certificate closes that gap.

The credentials of a role are a JSON file, `{"user": ..., "password": ..., "dictionary_file":
...}` (the last for controllers and the router only), written by `write_credentials` (`pds
credentials` and `pds up`): mode 0600 in a 0700 folder, one `controller-<robot>.json` per robot.
The rules for the controllers are made from the dictionary's `controller-<robot>` users
(`controller_robots`), so every process that applies them (controllers, the router, the relay)
grants each robot's controller that robot's keys and nothing else. Lightweight: no zenoh,
simulator or model imports.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from pds.protocol.keys import (
    PREFIX,
    RELAY_CONFIG,
    RELAY_PREFIX,
    RELAY_STATUS,
    ROBOT_ID_PATTERN,
    check_robot_id,
)

ROLES = ("operator", "observer", "perturber", "router")
"""Zenoh users every deployment has, besides one controller per robot (`controller_user`): the
API (and trusted operator tools); the visualiser and state readers; remote perturbation
clients; the router (which is connected to, and connects to nothing: its user and password are
there for a second router to link in, which the access-control rules do not grant anything
yet)."""
CONTROLLER_USER_PREFIX = "controller-"
"""A robot's controller is the Zenoh user `controller-<robot>`: no other role's name has the
prefix, and a robot id (`keys.ROBOT_ID_PATTERN`) never has a colon, which the dictionary's
`user:password` lines could not hold."""
SHARED_CONTROLLER_USER = "controller"
"""The one controller user that deployments made before per-robot credentials shared: it could
speak for every robot, so the rules grant it nothing, a controller refuses to run as it, and
`credentials_in` retires its file (`SHARED_CONTROLLER_FILE`) and its line of the dictionary."""
SHARED_CONTROLLER_FILE = f"{SHARED_CONTROLLER_USER}.json"
DICTIONARY_FILE = "dictionary.txt"
CREDENTIALS_ENV = "PDS_ZENOH_CREDENTIALS"
"""Environment variable naming a credentials file, for every `pds` verb that joins Zenoh."""
ZenohMode = Literal["peer", "client"]
"""How a process joins: a peer of the mesh, or a client of a router (module docstring)."""
ZENOH_MODES: tuple[ZenohMode, ...] = get_args(ZenohMode)
MODE_ENV = "PDS_ZENOH_MODE"
"""Environment variable with the Zenoh mode of every `pds` verb that joins Zenoh (peer or
client), where `--zenoh-mode` is not given; peer without either."""
TLS_ENV = {
    "root_ca": "PDS_ZENOH_TLS_CA",
    "certificate": "PDS_ZENOH_TLS_CERT",
    "private_key": "PDS_ZENOH_TLS_KEY",
}
"""Environment variables naming the TLS files (`ZenohTls`), where the flags are not given."""
CLIENT_CONNECT_TIMEOUT_S = 3.0
"""How long a short-lived client tries to reach its endpoints before giving up [s] (Zenoh
retries a refused connection until then: with 5 s, `pds state` against nothing took 7.4 s)."""
ROUTER_TRY_S = 2.0
"""How long one try of a long-running client to reach its router lasts [s]: Zenoh opens a
client session only once an endpoint takes it, so such a process tries again and again
(`pds.clients.sdk.zenoh_session.wait_for_session`) until one does."""
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest Zenoh message a process takes (twice the largest request a controller accepts);
Zenoh drops larger ones before they reach the application."""


class CredentialsError(ValueError):
    """A credentials file that cannot be used; `str(err)` says why."""


@dataclass(frozen=True)
class ZenohCredentials:
    """Who a process is on Zenoh.

    Attributes:
        user: One of `ROLES`, or a robot's controller (`controller_user`), for the files
            `write_credentials` makes.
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


def controller_user(robot: str) -> str:
    """The Zenoh user of `robot`'s controller; ValueError if `robot` is not a valid robot id."""
    return CONTROLLER_USER_PREFIX + check_robot_id(robot)


def robot_of_controller(user: str) -> str | None:
    """The robot whose controller `user` is, or None (another role, or the shared controller
    user of older deployments)."""
    robot = user.removeprefix(CONTROLLER_USER_PREFIX)
    if robot == user or not ROBOT_ID_PATTERN.fullmatch(robot):
        return None
    return robot


def dictionary_users(dictionary_file: str | os.PathLike[str]) -> list[str]:
    """The users of a dictionary file (`user:password` lines), in its order; CredentialsError
    if it cannot be read."""
    path = Path(dictionary_file)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise CredentialsError(f"{path}: cannot read ({err.strerror})") from err
    return [line.split(":", 1)[0] for line in lines if ":" in line]


def controller_robots(dictionary_file: str | os.PathLike[str]) -> tuple[str, ...]:
    """The robots whose controllers the dictionary has users for, sorted: whose keys the
    access-control rules grant to their controllers."""
    robots = {robot_of_controller(user) for user in dictionary_users(dictionary_file)}
    return tuple(sorted(robot for robot in robots if robot is not None))


def write_credentials(folder: str | os.PathLike[str], robots: Iterable[str]) -> dict[str, Path]:
    """Make a deployment's credentials in `folder` (created 0700): a random password per role
    and per robot's controller, the dictionary, and a credentials file for each (0600),
    replacing any there. Returns user → file (`ROLES`, and `controller_user(robot)` for each of
    `robots`)."""
    folder = Path(folder)
    robots = [check_robot_id(robot) for robot in robots]
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    users = [*ROLES, *dict.fromkeys(controller_user(robot) for robot in robots)]
    # The replaced set's controllers, which the new dictionary would not know.
    (folder / SHARED_CONTROLLER_FILE).unlink(missing_ok=True)
    for stale in folder.glob(f"{CONTROLLER_USER_PREFIX}*.json"):
        if stale.stem not in users:
            stale.unlink()
    passwords = {user: secrets.token_urlsafe(24) for user in users}
    dictionary = folder / DICTIONARY_FILE
    _write_private(dictionary, "".join(f"{user}:{passwords[user]}\n" for user in users))
    files = {}
    for user in users:
        files[user] = _write_role(folder, user, passwords[user])
    return files


def credentials_in(
    folder: str | os.PathLike[str], robots: Iterable[str] = ()
) -> dict[str, Path] | None:
    """The credentials files `write_credentials` made in `folder`, if all are there and load,
    with a controller's added for each of `robots` that has none yet (the others' passwords
    stay as they were); None if the folder has no usable set. Returns user → file: `ROLES`
    and every robot's controller the dictionary has.

    A folder of an older deployment is brought up to date, its other passwords kept: it gets
    the router's file if it had none, and its shared controller credential
    (`SHARED_CONTROLLER_FILE`) is removed with its line of the dictionary."""
    folder = Path(folder)
    dictionary = folder / DICTIONARY_FILE
    files = {role: folder / f"{role}.json" for role in ROLES}
    wanted = [controller_user(robot) for robot in robots]
    if not dictionary.is_file():
        return None
    try:
        users = dictionary_users(dictionary)
        for role, file in files.items():
            if role == "router" and not file.exists():
                _add_user(folder, "router")
            ZenohCredentials.load(file)
        if SHARED_CONTROLLER_USER in users or (folder / SHARED_CONTROLLER_FILE).exists():
            _retire_shared_controller(folder)
        for user in wanted:
            if user not in users:
                _add_user(folder, user)
        for user in dictionary_users(dictionary):
            if robot_of_controller(user) is not None:
                files[user] = folder / f"{user}.json"
                ZenohCredentials.load(files[user])
    except (CredentialsError, OSError):
        return None
    return files


def _write_role(folder: Path, user: str, password: str) -> Path:
    data: dict[str, str] = {"user": user, "password": password}
    if user == "router" or robot_of_controller(user) is not None:
        # Connected to, so they check their peers (or, behind a router, it checks them).
        data["dictionary_file"] = DICTIONARY_FILE
    file = folder / f"{user}.json"
    _write_private(file, json.dumps(data, indent=2) + "\n")
    return file


def _add_user(folder: Path, user: str) -> None:
    """Add `user` to the set in `folder`: a line of the dictionary and its file."""
    password = secrets.token_urlsafe(24)
    dictionary = folder / DICTIONARY_FILE
    kept = [line for line in dictionary.read_text().splitlines() if line.split(":", 1)[0] != user]
    _write_private(dictionary, "".join(f"{line}\n" for line in kept) + f"{user}:{password}\n")
    _write_role(folder, user, password)


def _retire_shared_controller(folder: Path) -> None:
    dictionary = folder / DICTIONARY_FILE
    kept = [
        line
        for line in dictionary.read_text().splitlines()
        if line.split(":", 1)[0] != SHARED_CONTROLLER_USER
    ]
    _write_private(dictionary, "".join(f"{line}\n" for line in kept))
    (folder / SHARED_CONTROLLER_FILE).unlink(missing_ok=True)


@dataclass(frozen=True)
class ZenohTls:
    """A process's TLS files, for `tls/` endpoints (PEM files; Zenoh reads them at open).

    Attributes:
        root_ca: The deployment's CA: a connecting process checks the listener's certificate
            against it (and the listener's name, the endpoint's host, against the certificate's
            names). On a listener, it requires and checks the clients' certificates (mutual
            TLS).
        certificate: This process's certificate: a listener's (the router's), or a client's
            under mutual TLS.
        private_key: Its private key.
    """

    root_ca: Path | None = None
    certificate: Path | None = None
    private_key: Path | None = None

    def __post_init__(self) -> None:
        if (self.certificate is None) != (self.private_key is None):
            raise CredentialsError("TLS: a certificate needs its private key, and a key its cert")
        for name in ("root_ca", "certificate", "private_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise CredentialsError(f"TLS: {name.replace('_', ' ')} {path} does not exist")

    def listen_entries(self) -> dict[str, Any]:
        """The configuration of a process that listens on `tls/` endpoints."""
        if self.certificate is None:
            raise CredentialsError("TLS: a tls/ listener needs a certificate and its key")
        entries: dict[str, Any] = {
            "transport/link/tls/listen_certificate": str(self.certificate),
            "transport/link/tls/listen_private_key": str(self.private_key),
        }
        if self.root_ca is not None:
            entries["transport/link/tls/root_ca_certificate"] = str(self.root_ca)
            entries["transport/link/tls/enable_mtls"] = True
        return entries

    def connect_entries(self) -> dict[str, Any]:
        """The configuration of a process that connects to `tls/` endpoints."""
        if self.root_ca is None:
            raise CredentialsError(
                "TLS: a tls/ client needs the deployment's CA to check the router's certificate"
            )
        entries: dict[str, Any] = {"transport/link/tls/root_ca_certificate": str(self.root_ca)}
        if self.certificate is not None:
            entries["transport/link/tls/connect_certificate"] = str(self.certificate)
            entries["transport/link/tls/connect_private_key"] = str(self.private_key)
            entries["transport/link/tls/enable_mtls"] = True
        return entries


def _write_private(path: Path, text: str) -> None:
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write(text)
    path.chmod(0o600)


def access_control_config(robots: Iterable[str], bind_certificates: bool = False) -> dict[str, Any]:
    """The access-control rules a controller applies (Zenoh 1.x `access_control`), for a
    deployment with controllers for `robots` (`controller_robots` of its dictionary).

    Rules are for what a peer sends the controller (ingress), by the peer's authenticated user.
    The controller may send anything under `pds/**` to any known user (egress): what a peer
    receives is decided by what it may declare here (a subscriber, a query).

    Each robot's controller (`controller_user(robot)`) is granted its own robot's keys only
    (`pds/<robot>/…`): it can publish no state or event for another robot, nor answer another
    robot's queries. A user the rules do not name (the shared `controller` of older
    deployments) is granted nothing.

    `bind_certificates` (a router under mutual TLS): a role is granted only to a session that
    presents both the role's user and password and a client certificate whose common name is
    the role's name, so a leaked password alone grants nothing. Sessions without such a
    certificate (any `tcp/` link) are then granted nothing at all.
    """
    robot = f"{PREFIX}/*"
    state, events, alive = _state(robot), [f"{robot}/events"], [f"{robot}/alive"]
    queries = _queries(robot)
    wrench = [f"{robot}/wrench/*"]
    master, slave = [f"{robot}/teleop/*/master"], [f"{robot}/teleop/*/slave"]
    read = {"declare_subscriber": state + events, "liveliness": alive}
    drive = {"liveliness": alive, "declare_subscriber": state + events + slave}
    grants: dict[str, dict[str, list[str]]] = {
        "operator": {**drive, "query": queries, "put": wrench + master},
        "observer": {**read, "query": [f"{robot}/control/status", f"{robot}/active_task"]},
        "perturber": {
            **drive,
            "query": [f"{robot}/control/session/perturber", f"{robot}/control/status"],
            "put": wrench + master,
        },
    }
    controllers = []
    for each in dict.fromkeys(robots):
        controllers.append(controller_user(each))
        grants[controllers[-1]] = _controller_grants(f"{PREFIX}/{each}")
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
        "subjects": [
            {"id": user, "usernames": [user]}
            | ({"cert_common_names": [user]} if bind_certificates else {})
            for user in (*ROLES, *controllers)
        ],
        "policies": policies,
    }


def _state(robot: str) -> list[str]:
    return [f"{robot}/state/**"]


def _queries(robot: str) -> list[str]:
    # The session verb's key ends with the asking identity: a role may ask only as itself,
    # except the operator (the API asks for its REST clients, a relay for its own clients).
    return [f"{robot}/control/*", f"{robot}/control/session/*", f"{robot}/active_task"]


def _controller_grants(robot: str) -> dict[str, list[str]]:
    """What the controller of the robot whose keys start with `robot` (`pds/arm1`) may do."""
    queries = _queries(robot)
    return {
        "put": [*_state(robot), f"{robot}/events", f"{robot}/teleop/*/slave"],
        "liveliness_token": [f"{robot}/alive"],
        "declare_queryable": queries,
        "reply": queries,
        "declare_subscriber": [f"{robot}/wrench/*", f"{robot}/teleop/*/master"],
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
    mode: ZenohMode = "peer",
    tls: ZenohTls | None = None,
) -> dict[str, Any]:
    """The Zenoh configuration of a process listening on `listen` and connecting to `connect`,
    as plain data: Zenoh configuration paths → JSON values (`zenoh.Config.insert_json5` takes
    each as `path, json.dumps(value)`). `pds.clients.sdk.zenoh_session.open_session` opens it.
    With `credentials`, it holds the password: never log it.

    Args:
        listen: Endpoints to listen on (e.g. "tcp/127.0.0.1:7447"); none for a client.
        connect: Endpoints to connect to.
        credentials: Who this process is; None joins without authentication (trusted bench).
            A peer given the dictionary (a controller) refuses the peers not in it and applies
            the access-control rules; a client never does (it accepts no session, and the
            router it reaches applies them).
        client: A short-lived client: opening fails after `CLIENT_CONNECT_TIMEOUT_S` when no
            endpoint takes it (nothing listens, or it refused the credentials), instead of
            retrying in the background as the long-running services do.
        mode: "peer" (the mesh) or "client" (of a router). Zenoh opens a client only once an
            endpoint takes it: a long-running client fails each try after `ROUTER_TRY_S`, and
            `wait_for_session` tries again.
        tls: The TLS files, for `tls/` endpoints.
    """
    if mode not in ZENOH_MODES:
        raise ValueError(f"Zenoh mode: expected one of {', '.join(ZENOH_MODES)}, got {mode!r}")
    if mode == "client" and listen:
        raise ValueError("a Zenoh client listens on nothing: drop the listen endpoints")
    config: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
    }
    if client:
        config["connect/timeout_ms"] = round(CLIENT_CONNECT_TIMEOUT_S * 1000)
        config["connect/exit_on_failure"] = True
    elif mode == "client":
        config["connect/timeout_ms"] = round(ROUTER_TRY_S * 1000)
        config["connect/exit_on_failure"] = True
    if credentials is not None:
        auth: dict[str, str] = {"user": credentials.user, "password": credentials.password}
        if credentials.dictionary_file is not None and mode == "peer":
            auth["dictionary_file"] = str(credentials.dictionary_file)
            robots = controller_robots(credentials.dictionary_file)
            config["access_control"] = access_control_config(robots)
        config["transport/auth/usrpwd"] = auth
    if tls is not None:
        if any(e.startswith("tls/") for e in listen):
            config.update(tls.listen_entries())
        if any(e.startswith("tls/") for e in connect):
            config.update(tls.connect_entries())
    return config


def router_session_config(
    listen: list[str],
    dictionary_file: Path | None,
    tls: ZenohTls | None = None,
    bind_roles_to_certificates: bool = False,
) -> dict[str, Any]:
    """The Zenoh configuration of `pds router`: a router listening on `listen`, which with
    `dictionary_file` refuses every session whose user and password are not in it and applies
    `access_control_config()`, the controller's own rules (each robot's controller, as the
    dictionary names it, held to its robot's keys); without it (a trusted bench), it routes
    for anyone.

    On a router the rules read as at a controller: ingress is what a client sends the router,
    by that client's user (an operator's wrench message, an observer's subscription); egress,
    what the router forwards, is allowed under `pds/**` to every known user, and what a client
    receives is decided by what it may declare. A message refused at ingress reaches nobody.

    `bind_roles_to_certificates` needs mutual TLS (`tls` with its CA) and the dictionary: see
    `access_control_config`.
    """
    if bind_roles_to_certificates and (
        dictionary_file is None or tls is None or tls.root_ca is None
    ):
        raise ValueError(
            "needs mutual TLS (the CA that signs the clients' certificates) and the "
            "deployment's dictionary"
        )
    config = session_config(listen, [], None, tls=tls)
    config["mode"] = "router"
    if dictionary_file is not None:
        config["transport/auth/usrpwd"] = {"dictionary_file": str(dictionary_file)}
        config["access_control"] = access_control_config(
            controller_robots(dictionary_file), bind_roles_to_certificates
        )
    return config


def relay_access_control_config(robots: Iterable[str]) -> dict[str, Any]:
    """The access-control rules `pds relay` applies to its clients: the controller's
    (`access_control_config(robots)`), so that through the relay a role may do exactly what it
    may do at a controller, plus the relay's own keys: every role may ask its status, only
    `operator` may change its impairment (`keys.RELAY_CONFIG`).

    The relay's keys sit under a verbatim chunk (`pds/@relay`), which the controller's `pds/**`
    does not match, so they need rules of their own, egress included.
    """
    config = access_control_config(robots)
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
        config["access_control"] = relay_access_control_config(controller_robots(dictionary_file))
    return config

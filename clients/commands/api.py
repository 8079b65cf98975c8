"""`pds api`: the REST API (tasks, robots, perturbation sessions) and the dashboard."""

from __future__ import annotations

import argparse
from pathlib import Path

from pds.clients.commands.console import fail
from pds.clients.commands.zenoh_flags import add_zenoh_flags, zenoh_login


def register(verbs: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    api = verbs.add_parser("api", help="serve the REST API (tasks, robots, perturbation sessions)")
    add_zenoh_flags(api)
    api.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    api.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    api.add_argument("--db", help="SQLite file of the stored tasks (default .pds/api.sqlite3)")
    api.add_argument(
        "--connect", action="append", default=[], help="Zenoh endpoint to connect to (repeatable)"
    )
    api.add_argument(
        "--token",
        help="bearer token of POST/PUT/DELETE (default: $PDS_API_TOKEN, else one is generated "
        "and printed); prefer the variable, a flag shows in the process list",
    )
    api.add_argument(
        "--meshcat-url", help="URL of the meshcat view (pds viz) for the dashboard to embed"
    )
    api.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="URL",
        help="web origin (http[s]://host[:port]) whose pages may open the state stream, "
        "besides the API's own (repeatable)",
    )
    api.add_argument(
        "--max-body-bytes",
        type=int,
        help="largest request body in bytes; larger ones are refused with 413 (default 8 MiB)",
    )
    api.add_argument(
        "--learning-time-limit-s",
        type=float,
        help="longest a learning job may take, its worker's start included; longer ones are "
        "stopped and fail (default 120 s)",
    )
    api.add_argument(
        "--access-log",
        action="store_true",
        help="log every request (off by default: under load the log costs the event loop a "
        "tenth of its time; /metrics counts the requests)",
    )
    api.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import secrets

    from pydantic import ValidationError

    from pds.protocol.errors import format_validation_error
    from pds.protocol.transport import CredentialsError
    from pds.server.api.settings import TOKEN_ENV, Settings
    from pds.server.api.store import StoreError, TaskStore

    try:
        login = zenoh_login(args)
    except CredentialsError as err:
        return fail(str(err))
    values: dict[str, object] = {
        "host": args.host,
        "port": args.port,
        "connect": args.connect,
        "meshcat_url": args.meshcat_url,
        "allowed_origins": args.allow_origin,
        "zenoh_credentials": login.credentials,
        "zenoh_mode": login.mode,
        "zenoh_tls": login.tls,
    }
    if args.max_body_bytes is not None:
        values["max_body_bytes"] = args.max_body_bytes
    if args.learning_time_limit_s is not None:
        values["learning_time_limit_s"] = args.learning_time_limit_s
    if args.token is not None:
        values["token"] = args.token
    if args.db is not None:
        values["database_path"] = Path(args.db)
    try:
        settings = Settings.from_env(**values)
    except ValidationError as err:
        return fail(format_validation_error(err))
    generated = settings.token is None
    if generated:
        # Never serve the mutating routes open: make a token and show it once.
        settings = settings.model_copy(update={"token": secrets.token_urlsafe(32)})
    try:
        TaskStore(settings.database_path).open()
    except StoreError as err:
        return fail(str(err))

    import uvicorn

    from pds.server.api.main import create_app
    from pds.server.api.ws_frames import WEBSOCKET_MAX_FRAME_BYTES

    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    print(
        f"pds api: serving http://{host}:{settings.port} (docs at /docs), "
        f"tasks in {settings.database_path}",
        flush=True,
    )
    if generated:
        print(f"pds api: token (set {TOKEN_ENV} to choose one): {settings.token}", flush=True)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        access_log=args.access_log,
        # A compressed stream costs a compression per message and socket (the compressor's
        # state is the socket's own); a state message is 1.5 kB, 25 a second, on a LAN.
        ws_per_message_deflate=False,
        # Larger frames are refused by the server before they are buffered (1009); the
        # routes refuse theirs above 4 KiB with an error message first (ws_frames).
        ws_max_size=WEBSOCKET_MAX_FRAME_BYTES,
    )
    return 0

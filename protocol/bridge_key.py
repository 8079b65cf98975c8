"""The bridge's pre-shared key (docs/bridge.md, "Authentication"): the secret both ends of the
bridge tag every datagram with (`protocol.bridge_wire.BridgeEndpoint`).

A key is `KEY_BYTES` random bytes, written as hex digits on one line in a file of mode 0600:
`pds bridge-key FILE` makes one, and `pds up --fake-robot` keeps its own in
`STATE_DIR/bridge/key` (the folder 0700), as it keeps the Zenoh credentials. The stand-alone
commands read it from `--bridge-key FILE`, else from the file `$PDS_BRIDGE_KEY_FILE` names.
Another language's driver reads the same file: the hex digits are the key's bytes, nothing
derived.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from pds.protocol.bridge_wire import MIN_KEY_BYTES

BRIDGE_KEY_ENV = "PDS_BRIDGE_KEY_FILE"
"""The environment variable naming the key file, where no `--bridge-key` is given."""
KEY_BYTES = 32
"""A new key's length: HMAC-SHA256's output length, what RFC 2104 recommends at least."""
MAX_KEY_BYTES = 64
"""SHA-256's block: a longer key would only be hashed down."""
UP_KEY_FILE = Path("bridge") / "key"
"""Where `pds up` keeps its key, under its state folder."""


class BridgeKeyError(ValueError):
    """A key file that cannot be used; the message says which file, why, and what to do."""


def write_bridge_key(path: str | os.PathLike[str], replace: bool = False) -> Path:
    """Write a new random key to `path` (mode 0600; a missing folder is made 0700). An existing
    file is a BridgeKeyError unless `replace`."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if replace else os.O_EXCL)
    try:
        descriptor = os.open(path, flags, 0o600)
    except FileExistsError:
        raise BridgeKeyError(f"{path}: a key is already there (--force replaces it)") from None
    with os.fdopen(descriptor, "w") as file:
        file.write(secrets.token_hex(KEY_BYTES) + "\n")
    path.chmod(0o600)
    return path


def kept_bridge_key(folder: str | os.PathLike[str]) -> Path:
    """`pds up`'s key in its state `folder` (`UP_KEY_FILE`, the folder made 0700): the one
    there if it loads, else a new one."""
    path = Path(folder) / UP_KEY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.parent.chmod(0o700)
    try:
        load_bridge_key(path)
    except BridgeKeyError:
        return write_bridge_key(path, replace=True)
    return path


def load_bridge_key(path: str | os.PathLike[str]) -> bytes:
    """The key in `path`; BridgeKeyError saying what is wrong (never the file's content)."""
    path = Path(path)
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        raise BridgeKeyError(
            f"bridge key {path}: no such file (pds bridge-key {path} makes one)"
        ) from None
    except (OSError, UnicodeDecodeError) as err:
        raise BridgeKeyError(f"bridge key {path}: cannot be read: {err}") from None
    digits = (2 * MIN_KEY_BYTES, 2 * MAX_KEY_BYTES)
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if not MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES or len(text) != 2 * len(key):
        raise BridgeKeyError(
            f"bridge key {path}: expected {digits[0]} to {digits[1]} hex digits on one line "
            f"({2 * KEY_BYTES} as pds bridge-key writes them)"
        )
    return key


def readable_by_others(path: str | os.PathLike[str]) -> bool:
    """Whether the group or others may read the key file (it should be 0600)."""
    return bool(Path(path).stat().st_mode & (stat.S_IRGRP | stat.S_IROTH))

"""The bridge's key files (protocol/bridge_key.py): made private, read back, refused with a
message that says what is wrong and never shows the file's content, and kept by `pds up`."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from pds.protocol.bridge_key import (
    KEY_BYTES,
    UP_KEY_FILE,
    BridgeKeyError,
    kept_bridge_key,
    load_bridge_key,
    readable_by_others,
    write_bridge_key,
)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_new_key_is_random_private_and_reads_back(tmp_path: Path) -> None:
    first = write_bridge_key(tmp_path / "keys" / "a.key")
    second = write_bridge_key(tmp_path / "keys" / "b.key")
    assert _mode(first) == 0o600 and _mode(first.parent) == 0o700
    assert not readable_by_others(first)
    assert len(load_bridge_key(first)) == KEY_BYTES
    assert load_bridge_key(first) != load_bridge_key(second)
    assert first.read_text() == load_bridge_key(first).hex() + "\n"


def test_an_existing_key_is_replaced_only_when_asked(tmp_path: Path) -> None:
    path = write_bridge_key(tmp_path / "bridge.key")
    before = load_bridge_key(path)
    with pytest.raises(BridgeKeyError, match="already there"):
        write_bridge_key(path)
    assert load_bridge_key(path) == before
    write_bridge_key(path, replace=True)
    assert load_bridge_key(path) != before


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("", "expected 32 to 128 hex digits"),
        ("00" * 15, "expected 32 to 128 hex digits"),
        ("00" * 65, "expected 32 to 128 hex digits"),
        ("zz" * 32, "expected 32 to 128 hex digits"),
        ("00 " * 32, "expected 32 to 128 hex digits"),
    ],
)
def test_a_file_that_is_not_a_key_is_refused_without_showing_it(
    tmp_path: Path, text: str, expected: str
) -> None:
    path = tmp_path / "bridge.key"
    path.write_text(text)
    with pytest.raises(BridgeKeyError, match=expected) as refused:
        load_bridge_key(path)
    assert text.strip() == "" or text.strip() not in str(refused.value)


def test_a_missing_file_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(BridgeKeyError, match=r"no such file \(pds bridge-key"):
        load_bridge_key(tmp_path / "missing.key")


def test_a_key_readable_by_others_is_noticed(tmp_path: Path) -> None:
    path = write_bridge_key(tmp_path / "bridge.key")
    path.chmod(0o644)
    assert readable_by_others(path)


def test_pds_up_keeps_its_key_and_replaces_a_broken_one(tmp_path: Path) -> None:
    kept = kept_bridge_key(tmp_path)
    assert kept == tmp_path / UP_KEY_FILE and _mode(kept.parent) == 0o700
    key = load_bridge_key(kept)
    assert load_bridge_key(kept_bridge_key(tmp_path)) == key  # kept across runs
    kept.write_text("broken\n")
    assert len(load_bridge_key(kept_bridge_key(tmp_path))) == KEY_BYTES
    assert _mode(kept) == 0o600

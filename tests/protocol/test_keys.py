"""Key expressions: ids end where the string ends."""

from __future__ import annotations

import pytest

from pds.protocol import keys


def test_the_key_functions_refuse_an_id_ending_in_a_newline() -> None:
    with pytest.raises(ValueError, match="robot id"):
        keys.check_robot_id("arm1\n")
    with pytest.raises(ValueError, match="session id"):
        keys.wrench("arm1", "s1\n")
    assert keys.robot_of("pds/arm1\n/state") is None
    assert keys.ROBOT_ID_PATTERN.match("arm1\n") is None  # callers using `match` are safe too


def test_a_wrench_key_names_a_session_only_with_a_valid_id() -> None:
    assert keys.session_of("pds/arm1/wrench/0123456789abcdef") == "0123456789abcdef"
    for key in ("pds/arm1/wrench/a b", "pds/arm1/wrench/" + "x" * 65, "pds/arm1/state/x"):
        assert keys.session_of(key) is None

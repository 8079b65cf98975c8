"""The bridge protocol's messages: they round-trip, decode with struct alone as documented, and
anything else is refused with a precise error (and fuzzed)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pds.protocol.bridge_wire import (
    COMMAND,
    STATE,
    Command,
    DriverHello,
    DriverState,
    decode_bridge,
    encode_command,
    encode_hello,
    encode_state,
    message_size,
)
from pds.protocol.state_wire import WireError

Q = np.linspace(-1.0, 1.0, 7)


def _state(**fields: object) -> DriverState:
    values = {
        "sequence": 12,
        "driver_time_ns": 10**12,
        "applied_command": 11,
        "applied_command_time_ns": 5 * 10**11,
        "holding": False,
        "fault": 0,
        "q": Q,
        "dq": Q / 10,
        "tau_measured": np.full(7, np.nan),
    }
    return DriverState(**(values | fields))  # type: ignore[arg-type]


def _hello_named(raw: bytes) -> bytes:
    """A hello whose 64 name bytes are `raw`."""
    return encode_hello(DriverHello(1, 5, 1000, np.ones(1), np.ones(1), ""))[:-64] + raw


def test_messages_round_trip() -> None:
    hello = DriverHello(7, 5, 1000, np.full(7, 80.0), np.full(7, 1000.0), "franka-panda")
    again = decode_bridge(encode_hello(hello))
    assert isinstance(again, DriverHello) and again.model == "franka-panda"
    assert (
        again.watchdog_ms == 5
        and again.period_us == 1000
        and np.array_equal(again.torque_limits, hello.torque_limits)
    )
    state = decode_bridge(encode_state(_state(holding=True, fault=3)))
    assert isinstance(state, DriverState) and state.holding and state.fault == 3
    assert np.array_equal(state.q, Q) and np.isnan(state.tau_measured).all()
    command = Command(40, 123_456_789, 12, False, Q * 2)
    decoded = decode_bridge(encode_command(command))
    assert isinstance(decoded, Command) and decoded.state_sequence == 12
    assert np.array_equal(decoded.torque, Q * 2)
    assert len(encode_state(_state())) == message_size(STATE, 7) == 48 + 24 * 7
    assert len(encode_command(command)) == message_size(COMMAND, 7) == 40 + 8 * 7


def test_a_command_decodes_with_struct_alone_as_documented() -> None:
    message = encode_command(Command(7, 99, 6, True, np.arange(7.0)))
    magic, version, kind, flags, dof, sequence, sent_ns, state_sequence = struct.unpack_from(
        "<4sHBBH6xQQQ", message
    )
    assert (magic, version, kind, flags, dof) == (b"PDSB", 1, 3, 1, 7)
    assert (sequence, sent_ns, state_sequence) == (7, 99, 6)
    assert struct.unpack_from("<7d", message, 40) == tuple(np.arange(7.0))


@pytest.mark.parametrize(
    ("message", "reason"),
    [
        (b"", "shorter than its header"),
        (b"XXXX" + encode_state(_state())[4:], "magic"),
        (encode_state(_state())[:4] + b"\x02\x00" + encode_state(_state())[6:], "version 2"),
        (encode_state(_state())[:-1], "bytes, expected"),
        (encode_state(_state(q=np.full(7, np.inf))), "non-finite"),
        (encode_state(_state(tau_measured=np.full(7, np.inf))), "infinite torque"),
        (encode_command(Command(1, 1, 1, False, np.full(7, np.nan))), "non-finite torque"),
        (encode_state(_state())[:6] + b"\x09" + encode_state(_state())[7:], "kind 9"),
        (encode_state(_state())[:7] + b"\x80" + encode_state(_state())[8:], "unknown flags"),
        (encode_state(_state())[:10] + b"\x05\x00" + encode_state(_state())[12:], "disagree"),
        (encode_hello(DriverHello(7, 0, 1000, np.ones(7), np.ones(7), "x")), "watchdog 0 ms"),
        (encode_hello(DriverHello(7, 5, 50, np.ones(7), np.ones(7), "x")), "period 50 µs"),
        (encode_hello(DriverHello(7, 5, 1000, -np.ones(7), np.ones(7), "x")), "limits must be"),
        (
            encode_hello(DriverHello(1, 5, 1000, np.ones(1), np.ones(1), ""))[:-64] + b"\xff" * 64,
            "UTF-8",
        ),
    ],
)
def test_a_bad_message_is_refused_saying_why(message: bytes, reason: str) -> None:
    with pytest.raises(WireError, match=reason):
        decode_bridge(message)


def test_encoding_refuses_what_cannot_be_sent() -> None:
    with pytest.raises(WireError, match="1 to 16"):
        encode_command(Command(1, 1, 1, False, np.zeros(17)))
    with pytest.raises(WireError, match="at most 64"):
        encode_hello(DriverHello(1, 5, 1000, np.ones(1), np.ones(1), "x" * 65))
    with pytest.raises(WireError, match=r"shape \(6,\), expected \(7,\)"):
        encode_state(_state(dq=np.zeros(6)))


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=600))
def test_noise_is_refused_or_decodes_to_something_valid(noise: bytes) -> None:
    try:
        message = decode_bridge(noise)
    except WireError:
        return
    assert isinstance(message, DriverHello | DriverState | Command)


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([encode_state(_state()), encode_command(Command(3, 4, 2, False, Q))]),
    st.integers(0, 200),
    st.integers(0, 255),
)
def test_a_flipped_byte_is_refused_or_changes_only_a_value(
    message: bytes, index: int, value: int
) -> None:
    index %= len(message)
    mutated = message[:index] + bytes([value]) + message[index + 1 :]
    try:
        decoded = decode_bridge(mutated)
    except WireError:
        return
    assert type(decoded) is type(decode_bridge(message))

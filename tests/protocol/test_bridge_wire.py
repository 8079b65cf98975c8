"""The bridge protocol's messages and datagrams: they round-trip, decode and verify with struct
and hmac alone as documented, and anything else is refused with a precise error (and fuzzed:
without the key nothing is ever accepted)."""

from __future__ import annotations

import hashlib
import hmac
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pds.protocol.bridge_wire import (
    COMMAND,
    HELLO,
    STATE,
    TRAILER_SIZE,
    WRENCH,
    BridgeEndpoint,
    Challenge,
    Command,
    DriverHello,
    DriverState,
    decode_bridge,
    encode_challenge,
    encode_command,
    encode_hello,
    encode_state,
    message_size,
)
from pds.protocol.state_wire import WireError

KEY = bytes(range(32))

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


def test_a_state_carries_the_robots_wrench_estimate_in_its_optional_block() -> None:
    wrench = np.array([1.0, -2.0, 15.5, 0.1, 0.0, -0.2])
    message = encode_state(_state(external_wrench=wrench))
    assert len(message) == message_size(STATE, 7, WRENCH) == 48 + 24 * 7 + 48
    assert message[7] & WRENCH  # flags, bit 2
    decoded = decode_bridge(message)
    assert isinstance(decoded, DriverState)
    assert decoded.external_wrench is not None
    np.testing.assert_array_equal(decoded.external_wrench, wrench)
    # As documented: the six floats after the three joint blocks, readable with struct alone.
    assert struct.unpack_from("<6d", message, 48 + 24 * 7) == tuple(wrench)
    assert decode_bridge(encode_state(_state())).external_wrench is None  # bit 2 clear
    with pytest.raises(WireError, match="non-finite external wrench"):
        decode_bridge(encode_state(_state(external_wrench=np.full(6, np.nan))))
    flagged_without_block = encode_state(_state())[:7] + b"\x04" + encode_state(_state())[8:]
    with pytest.raises(WireError, match="bytes, expected"):
        decode_bridge(flagged_without_block)


def test_a_command_decodes_with_struct_alone_as_documented() -> None:
    message = encode_command(Command(7, 99, 6, True, np.arange(7.0)))
    magic, version, kind, flags, dof, sequence, sent_ns, state_sequence = struct.unpack_from(
        "<4sHBBH6xQQQ", message
    )
    assert (magic, version, kind, flags, dof) == (b"PDSB", 2, 3, 1, 7)
    assert (sequence, sent_ns, state_sequence) == (7, 99, 6)
    assert struct.unpack_from("<7d", message, 40) == tuple(np.arange(7.0))


@pytest.mark.parametrize(
    ("message", "reason"),
    [
        (b"", "shorter than its header"),
        (b"XXXX" + encode_state(_state())[4:], "magic"),
        (encode_state(_state())[:4] + b"\x01\x00" + encode_state(_state())[6:], "version 1"),
        (encode_state(_state())[:-1], "bytes, expected"),
        (encode_state(_state(q=np.full(7, np.inf))), "non-finite"),
        (encode_state(_state(tau_measured=np.full(7, np.inf))), "infinite torque"),
        (encode_command(Command(1, 1, 1, False, np.full(7, np.nan))), "non-finite torque"),
        (encode_state(_state())[:6] + b"\x09" + encode_state(_state())[7:], "kind 9"),
        (encode_state(_state())[:7] + b"\x40" + encode_state(_state())[8:], "unknown flags"),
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


# Datagrams: the trailer and its tag.


def _pair(key: bytes | None = KEY) -> tuple[BridgeEndpoint, BridgeEndpoint]:
    return BridgeEndpoint("driver", key), BridgeEndpoint("controller", key)


def test_a_datagram_verifies_with_hmac_and_struct_alone_as_documented() -> None:
    """docs/bridge.md: the tag is the first 16 bytes of HMAC-SHA256(key, label ‖ every byte
    before it), the trailer three uint64 (boot, peer boot, sequence), flags bit 7 set."""
    controller = BridgeEndpoint("controller", KEY, boot=0x1122334455667788)
    message = encode_command(Command(7, 99, 6, True, np.arange(7.0)))
    datagram = controller.seal(message, peer_boot=42)
    assert len(datagram) == len(message) + TRAILER_SIZE == 40 + 8 * 7 + 40
    tag = hmac.new(KEY, b"PDSB/2 controller to driver" + datagram[:-16], hashlib.sha256)
    assert datagram[-16:] == tag.digest()[:16]
    assert struct.unpack_from("<QQQ", datagram, len(message)) == (0x1122334455667788, 42, 1)
    assert datagram[7] == 0x80 | 1 and datagram[:7] == message[:7]
    assert datagram[8:-40] == message[8:]


def test_datagrams_round_trip_with_their_trailer_and_each_seal_is_the_next_sequence() -> None:
    driver, controller = _pair()
    state = _state(holding=True)
    first = controller.open(driver.seal(encode_state(state), controller.boot))
    second = controller.open(
        driver.seal(encode_hello(DriverHello(7, 5, 1000, Q + 2, Q + 2, "x")), 0)
    )
    assert isinstance(first.message, DriverState) and first.message.holding
    assert (first.boot, first.peer_boot, first.sequence) == (driver.boot, controller.boot, 1)
    assert isinstance(second.message, DriverHello) and second.sequence == 2
    challenge = driver.open(controller.seal(encode_challenge(), driver.boot))
    assert challenge.message == Challenge() and challenge.peer_boot == driver.boot
    assert len(encode_challenge()) == 16


def test_without_a_key_the_trailer_is_there_and_the_tag_is_zero() -> None:
    driver, controller = _pair(None)
    datagram = driver.seal(encode_state(_state()), 0)
    assert datagram[-16:] == bytes(16) and not datagram[7] & 0x80
    assert isinstance(controller.open(datagram).message, DriverState)


def _forged(datagram: bytes, index: int) -> bytes:
    return datagram[:index] + bytes([datagram[index] ^ 0x01]) + datagram[index + 1 :]


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        # A byte changed anywhere, the tag included: another tag.
        (lambda d, c: _forged(d, 60), "bad_tag"),
        (lambda d, c: _forged(d, len(d) - 1), "bad_tag"),
        (lambda d, c: _forged(d, len(d) - 30), "bad_tag"),
        # Sealed with another key.
        (
            lambda d, c: BridgeEndpoint("driver", b"k" * 32).seal(encode_state(_state()), 0),
            "bad_tag",
        ),
        # A controller's datagram fed back to a controller: the other direction's label.
        (lambda d, c: c.seal(encode_state(_state()), 0), "bad_tag"),
        (lambda d, c: d[:-1], "truncated"),
        (lambda d, c: d[:-TRAILER_SIZE], "truncated"),
        (lambda d, c: d[:9], "truncated"),
        (lambda d, c: d + b"\0", "malformed"),
        (
            lambda d, c: BridgeEndpoint("driver", None).seal(encode_state(_state()), 0),
            "peer_without_auth",
        ),
    ],
)
def test_a_datagram_not_sealed_with_the_key_for_this_direction_is_refused(
    make: object, reason: str
) -> None:
    driver, controller = _pair()
    datagram = driver.seal(encode_state(_state()), controller.boot)
    assert controller.open(datagram).sequence == 1
    bad = make(datagram, controller)  # type: ignore[operator]
    with pytest.raises(WireError) as refused:
        controller.open(bad)
    assert refused.value.reason == reason, refused.value


def test_a_side_without_a_key_refuses_tagged_datagrams_saying_so() -> None:
    driver, _ = _pair()
    with pytest.raises(WireError, match="no bridge key") as refused:
        BridgeEndpoint("controller", None).open(driver.seal(encode_state(_state()), 0))
    assert refused.value.reason == "peer_with_auth"


def test_a_key_shorter_than_16_bytes_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 16"):
        BridgeEndpoint("driver", b"short")


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=600))
def test_noise_is_never_accepted_by_a_side_with_a_key(noise: bytes) -> None:
    with pytest.raises(WireError):
        BridgeEndpoint("controller", KEY).open(noise)


@settings(max_examples=500, deadline=None)
@given(
    st.sampled_from(
        [
            encode_state(_state()),
            encode_hello(DriverHello(7, 5, 1000, Q + 2, Q + 2, "iiwa14")),
            encode_command(Command(3, 4, 2, False, Q)),
            encode_challenge(),
        ]
    ),
    st.integers(0, 1000),
    st.integers(1, 255),
    st.integers(0, 40),
)
def test_a_sealed_datagram_changed_anywhere_is_never_accepted(
    message: bytes, index: int, mask: int, cut: int
) -> None:
    """Any byte flipped, or the datagram cut short: refused with the protocol's error only."""
    driver, controller = _pair()
    sealer, opener = (driver, controller) if message[6] in (HELLO, STATE) else (controller, driver)
    datagram = sealer.seal(message, opener.boot)
    assert opener.open(datagram).sequence == 1
    index %= len(datagram)
    flipped = datagram[:index] + bytes([datagram[index] ^ mask]) + datagram[index + 1 :]
    for bad in (flipped, datagram[: len(datagram) - 1 - cut]):
        with pytest.raises(WireError):
            opener.open(bad)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=600))
def test_noise_is_refused_or_decodes_to_something_valid_without_a_key(noise: bytes) -> None:
    try:
        datagram = BridgeEndpoint("controller", None).open(noise)
    except WireError:
        return
    assert datagram.boot > 0 and datagram.sequence > 0

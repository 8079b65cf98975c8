"""The binary state and wrench formats: round trips, a layout readable without our code, and
clear refusals of anything else."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from pds.protocol import keys
from pds.protocol.state_wire import (
    STATE_HEADER,
    WRENCH_SIZE,
    StateEncoder,
    WireError,
    WrenchSigner,
    decode_state,
    decode_wrench,
    encode_wrench,
    state_size,
)


def _frame(dof: int = 7) -> bytes:
    rng = np.random.default_rng(1)
    blocks = (
        rng.normal(size=dof),
        rng.normal(size=dof),
        rng.normal(size=dof),
        rng.normal(size=3),
        np.array([1.0, 0.0, 0.0, 0.0]),
        rng.normal(size=6),
        rng.normal(size=6),
        np.arange(9.0),
    )
    return StateEncoder(dof).encode(42, 0.042, 1, 3, blocks)


def test_state_frame_round_trips() -> None:
    frame = decode_state(_frame())
    assert (frame.sequence, frame.time_s, frame.mode, frame.rejected_wrenches) == (
        42,
        0.042,
        "holding",
        3,
    )
    assert frame.q.shape == (7,) and frame.energy["tolerance"] == 7.0
    assert frame.energy["drawup"] == 8.0
    assert len(_frame()) == state_size(7) == 424


def test_state_frame_decodes_with_struct_and_numpy_alone() -> None:
    """The documented layout, read with nothing but the standard library and numpy."""
    buffer = _frame()
    magic, version, dof, mode, rejected, sequence, time_s = struct.unpack_from(
        "<4sHHB3xIQd", buffer
    )
    assert (magic, version, dof, mode, rejected, sequence) == (b"PDSS", 2, 7, 1, 3, 42)
    assert time_s == 0.042
    values = np.frombuffer(buffer, dtype="<f8", offset=32)
    assert values.size == 3 * 7 + 28 and STATE_HEADER.itemsize == 32
    assert values[-9:].tolist() == list(range(9))


@pytest.mark.parametrize(
    "buffer",
    [b"", b"PDSS", b"XXXX" + _frame()[4:], _frame()[:-8], _frame() + b"\0" * 8],
)
def test_bad_state_frames_are_refused(buffer: bytes) -> None:
    with pytest.raises(WireError, match="state frame"):
        decode_state(buffer)


SIGNER = WrenchSigner("k" * 43, "arm1", "0123456789abcdef")


def test_wrench_message_round_trips_and_refuses_bad_input() -> None:
    message = encode_wrench(7, 1.5, (1.0, -2.0, 3.0, 0.0, 0.0, 0.5), SIGNER)
    assert len(message) == WRENCH_SIZE == 88
    assert decode_wrench(message, SIGNER) == (7, (1.0, -2.0, 3.0, 0.0, 0.0, 0.5))

    def resigned(body: bytes) -> bytes:
        return body + SIGNER.tag(body)

    for bad, reason in [
        (message[:-1], "bytes"),
        (resigned(b"PDSX" + message[4:72]), "magic"),
        (resigned(message[:4] + b"\x01\x00" + message[6:72]), "version"),
        (encode_wrench(1, 0.0, (float("inf"), 0, 0, 0, 0, 0), SIGNER), "non-finite"),
        (message[:72] + bytes(16), "tag does not match"),
        # A tampered sequence:
        (message[:8] + struct.pack("<Q", 8) + message[16:], "tag does not match"),
    ]:
        with pytest.raises(WireError, match=reason):
            decode_wrench(bad, SIGNER)
    with pytest.raises(WireError, match="6 values"):
        encode_wrench(1, 0.0, (1.0, 2.0), SIGNER)


def test_a_wrench_tag_binds_the_key_the_robot_and_the_session() -> None:
    message = encode_wrench(1, 0.0, (0.0,) * 6, SIGNER)
    for other in (
        WrenchSigner("j" * 43, "arm1", "0123456789abcdef"),
        WrenchSigner("k" * 43, "arm2", "0123456789abcdef"),
        WrenchSigner("k" * 43, "arm1", "fedcba9876543210"),
    ):
        with pytest.raises(WireError, match="tag") as refused:
            decode_wrench(message, other)
        assert refused.value.reason == "bad_tag"


def test_the_wrench_tag_is_hmac_sha256_as_documented() -> None:
    """A client in another language can make the tag from the docstring alone."""
    import hashlib
    import hmac

    message = encode_wrench(3, 2.0, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0), SIGNER)
    context = b"pds-wrench-v2\x00arm1\x000123456789abcdef\x00"
    expected = hmac.new(b"k" * 43, context + message[:72], hashlib.sha256).digest()[:16]
    assert message[72:] == expected


def test_key_expressions_validate_ids() -> None:
    assert keys.wrench("arm-1", "s_2") == "pds/arm-1/wrench/s_2"
    assert keys.session_of("pds/arm-1/wrench/s_2") == "s_2"
    assert keys.robot_of(keys.state("arm1")) == "arm1"
    for bad in ("", "a/b", "a*", "x" * 65):
        with pytest.raises(ValueError, match="robot id"):
            keys.state(bad)
    with pytest.raises(ValueError, match="control verb"):
        keys.control("arm1", "reboot")

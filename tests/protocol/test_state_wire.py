"""The binary state and wrench formats: round trips, a layout readable without our code, and
clear refusals of anything else."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pds.protocol import keys
from pds.protocol.state_wire import (
    AUDIT_CHECKS,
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


def _blocks(dof: int = 7) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(1)
    return (
        rng.normal(size=dof),
        rng.normal(size=dof),
        rng.normal(size=dof),
        np.array([0.6, 0.1, 0.4]),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0]),
        rng.normal(size=6),
        np.array([-0.15, 0.3, 0.15]),
        np.array([0.5, 0.1, 0.5]),
        (0.15,),
        np.arange(11.0),
        (1.0, -2.0, 12.5, 0.1, 0.2, 0.3, 12.4, 12.0),
    )


def _frame(dof: int = 7, audit_failures: int = 0) -> bytes:
    return StateEncoder(dof).encode(
        42, 0.042, 1, 3, 5, audit_failures, _blocks(dof), port_interventions=9
    )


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
    assert frame.ds_velocity.tolist() == [-0.15, 0.3, 0.15]
    assert frame.attractor.tolist() == [0.5, 0.1, 0.5]
    assert frame.distance_to_attractor_m == 0.15
    assert frame.task_revision == 5
    assert frame.port_interventions == 9
    assert (frame.energy["port_in"], frame.energy["port_out"]) == (9.0, 10.0)
    assert frame.passive and frame.failed_checks == ()
    assert frame.velocity_error_m_s == pytest.approx(np.linalg.norm([0.25, -0.1, 0.15]))
    assert len(_frame()) == state_size(7) == 568
    assert frame.contact_wrench is not None
    assert frame.contact_wrench.tolist() == [1.0, -2.0, 12.5, 0.1, 0.2, 0.3]
    assert (frame.normal_force_N, frame.normal_force_desired_N) == (12.4, 12.0)


def test_a_frame_without_contact_says_null_in_json() -> None:
    blocks = (*_blocks()[:-1], (float("nan"),) * 8)
    frame = decode_state(StateEncoder(7).encode(1, 0.001, 0, 0, 0, 0, blocks))
    as_dict = frame.as_dict()
    assert as_dict["contact_wrench"] is None
    assert as_dict["normal_force_N"] is None and as_dict["normal_force_desired_N"] is None


def test_the_audit_failures_name_the_failed_checks() -> None:
    assert AUDIT_CHECKS == ("drawup", "tank_deficit", "tank_below_empty", "port_active")
    frame = decode_state(_frame(audit_failures=0b101))
    assert not frame.passive
    assert frame.failed_checks == ("drawup", "tank_below_empty")
    assert decode_state(_frame(audit_failures=0b1000_0010)).failed_checks == (
        "tank_deficit",
        "bit7",
    )


def test_a_frame_as_a_dict_is_json_with_units_in_the_energy_names() -> None:
    as_dict = decode_state(_frame(audit_failures=1)).as_dict()
    assert json.loads(json.dumps(as_dict)) == as_dict
    assert as_dict["energy"]["drawup_J"] == 8.0 and len(as_dict["energy"]) == 11
    assert as_dict["passive"] is False and as_dict["failed_checks"] == ["drawup"]
    assert as_dict["task_revision"] == 5 and as_dict["distance_to_attractor_m"] == 0.15
    assert as_dict["attractor"] == [0.5, 0.1, 0.5]


def test_state_frame_decodes_with_struct_and_numpy_alone() -> None:
    """The documented layout, read with nothing but the standard library and numpy."""
    buffer = _frame(audit_failures=2)
    magic, version, dof, mode, failures, rejected, sequence, time_s, revision, interventions = (
        struct.unpack_from("<4sHHBB2xIQdII", buffer)
    )
    assert interventions == 9
    assert (magic, version, dof, mode, failures, rejected, sequence) == (
        b"PDSS",
        5,
        7,
        1,
        2,
        3,
        42,
    )
    assert time_s == 0.042 and revision == 5
    values = np.frombuffer(buffer, dtype="<f8", offset=40)
    assert values.size == 3 * 7 + 45 and STATE_HEADER.itemsize == 40
    assert values[-8:].tolist() == [1.0, -2.0, 12.5, 0.1, 0.2, 0.3, 12.4, 12.0]
    assert values[-19:-8].tolist() == list(range(11))
    assert values[-26:-19].tolist() == [-0.15, 0.3, 0.15, 0.5, 0.1, 0.5, 0.15]


def _older_frame(version: int, dof: int = 7) -> bytes:
    """A frame of wire version 1 (416 bytes for n = 7), 2 (424 bytes), 3 (488 bytes) or 4 (504
    bytes), as their writers made them: a 32-byte header, then 3n + 27 or 3n + 28 float64
    values (1, 2); a 40-byte header, then 3n + 35 (3) or 3n + 37 (4)."""
    if version == 4:
        header = struct.pack("<4sHHBB2xIQdII", b"PDSS", 4, dof, 0, 0, 0, 7, 0.007, 0, 0)
        return header + bytes(8 * (3 * dof + 37))
    if version == 3:
        header = struct.pack("<4sHHBB2xIQdI4x", b"PDSS", 3, dof, 0, 0, 0, 7, 0.007, 0)
        return header + bytes(8 * (3 * dof + 35))
    values = 3 * dof + (27 if version == 1 else 28)
    header = struct.pack("<4sHHB3xIQd", b"PDSS", version, dof, 0, 0, 7, 0.007)
    return header + bytes(8 * values)


@pytest.mark.parametrize(("version", "size"), [(1, 416), (2, 424), (3, 488), (4, 504)])
def test_an_older_frame_is_refused_naming_its_version_and_ours(version: int, size: int) -> None:
    buffer = _older_frame(version)
    assert len(buffer) == size
    with pytest.raises(WireError, match=f"wire version {version}; this reader reads version 5"):
        decode_state(buffer)
    try:
        decode_state(buffer)
    except WireError as err:
        assert err.reason == "version"


def test_a_newer_frame_is_refused_naming_its_version_and_ours() -> None:
    buffer = bytearray(_frame())
    struct.pack_into("<H", buffer, 4, 6)
    with pytest.raises(WireError, match="wire version 6; this reader reads version 5"):
        decode_state(bytes(buffer))


@pytest.mark.parametrize(
    "buffer",
    [b"", b"PDSS", b"PDSS\x05\x00", b"XXXX" + _frame()[4:], _frame()[:-8], _frame() + b"\0" * 8],
)
def test_bad_state_frames_are_refused(buffer: bytes) -> None:
    with pytest.raises(WireError, match="state frame"):
        decode_state(buffer)


@settings(max_examples=2000, deadline=None)
@given(
    st.one_of(
        st.binary(max_size=600),
        # Mostly well-formed: a valid frame with some bytes overwritten, or cut.
        st.tuples(st.integers(0, 551), st.binary(min_size=1, max_size=16)).map(
            lambda cut: _frame()[: cut[0]] + cut[1] + _frame()[cut[0] + len(cut[1]) :]
        ),
        st.integers(0, 568).map(lambda end: _frame()[:end]),
    )
)
def test_decoding_arbitrary_bytes_raises_nothing_but_wire_error(buffer: bytes) -> None:
    try:
        frame = decode_state(buffer)
    except WireError:
        return
    assert len(buffer) == state_size(frame.q.size)


SIGNER = WrenchSigner("k" * 43, "arm1", "0123456789abcdef")


def test_wrench_message_round_trips_and_refuses_bad_input() -> None:
    message = encode_wrench(7, 1.5, (1.0, -2.0, 3.0, 0.0, 0.0, 0.5), SIGNER)
    assert len(message) == WRENCH_SIZE == 96
    assert decode_wrench(message, SIGNER) == (7, (1.0, -2.0, 3.0, 0.0, 0.0, 0.5), None)
    reporting = encode_wrench(8, 1.5, (1.0,) * 6, SIGNER, energy_in_J=2.5)
    assert decode_wrench(reporting, SIGNER) == (8, (1.0,) * 6, 2.5)

    def resigned(body: bytes) -> bytes:
        return body + SIGNER.tag(body)

    for bad, reason in [
        (message[:-1], "bytes"),
        (resigned(b"PDSX" + message[4:80]), "magic"),
        (resigned(message[:4] + b"\x02\x00" + message[6:80]), "version"),
        (resigned(message[:6] + b"\x02\x00" + message[8:80]), "unknown flags"),
        (encode_wrench(1, 0.0, (float("inf"), 0, 0, 0, 0, 0), SIGNER), "non-finite"),
        (encode_wrench(1, 0.0, (0.0,) * 6, SIGNER, energy_in_J=float("nan")), "non-finite"),
        (encode_wrench(1, 0.0, (0.0,) * 6, SIGNER, energy_in_J=-1.0), "energy in -1 J"),
        (resigned(message[:72] + struct.pack("<d", 3.0)), "without the flag"),
        (message[:80] + bytes(16), "tag does not match"),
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
    context = b"pds-wrench-v3\x00arm1\x000123456789abcdef\x00"
    expected = hmac.new(b"k" * 43, context + message[:80], hashlib.sha256).digest()[:16]
    assert message[80:] == expected


def test_key_expressions_validate_ids() -> None:
    assert keys.wrench("arm-1", "s_2") == "pds/arm-1/wrench/s_2"
    assert keys.session_of("pds/arm-1/wrench/s_2") == "s_2"
    assert keys.robot_of(keys.state("arm1")) == "arm1"
    for bad in ("", "a/b", "a*", "x" * 65):
        with pytest.raises(ValueError, match="robot id"):
            keys.state(bad)
    with pytest.raises(ValueError, match="control verb"):
        keys.control("arm1", "reboot")

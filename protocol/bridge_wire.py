"""The bridge protocol: a controller and an external robot driver, state in and torque out at
1 kHz (docs/bridge.md). Binary, little-endian, one datagram per message; decodable without this
project's code.

Every datagram is a message followed by a 40-byte **trailer** that authenticates it. A message
starts with the same 8-byte preamble (magic b"PDSB", uint16 version, uint8 kind, uint8 flags);
flags bit 7 (`AUTHENTICATED`, 0x80) says the trailer's tag is an HMAC, on every kind.

**Hello** (kind 1, driver → controller, when it starts, when a new controller challenged it,
and every 100 ms while no command comes): what the robot is and what the driver itself
enforces.

    8   uint16      n, joints (1 to 16)
    10  uint16      watchdog [ms]: with no command for this long, the driver holds (1 to 1000)
    12  uint32      the driver's period [µs]: a state comes this often (100 to 100 000)
    16  float64[n]  torque limits [N m] (> 0)
    .   float64[n]  torque-rate limits [N m/s] (> 0)
    .   64 bytes    robot model name, UTF-8, NUL-padded

**State** (kind 2, driver → controller, every period): flags bit 0 the driver is holding (its
watchdog fired, or it was told to hold), bit 1 a fault (a reflex, a power cut: `fault` below),
bit 2 (`WRENCH`) the state ends with the robot's external-wrench estimate.

    8   uint16      n
    10  uint16      fault code (0 none; `FAULT_CODES`)
    12  4 bytes     reserved (0)
    16  uint64      sequence (the driver's, increasing by 1 per period)
    24  uint64      the driver's clock when it read the state [ns] (monotonic, any epoch)
    32  uint64      the sequence of the last command the driver applied (0: none yet)
    40  uint64      that command's controller clock [ns], echoed (round trips are measured
                    on one clock)
    48  float64[n]  q [rad]
    .   float64[n]  q̇ [rad/s]
    .   float64[n]  measured joint torque [N m] (NaN if the robot has no torque sensing)
    .   float64[6]  with bit 2 only: the wrench the surroundings exert on the robot at its
                    end effector, [fx fy fz mx my mz] in the base frame [N, N m], as the
                    robot estimates it (a Franka's O_F_ext_hat_K); what a contact task's
                    controller reads as the contact force (docs/contact.md)

**Command** (kind 3, controller → driver, every period): flags bit 0 hold (gravity
compensation and damping, the driver's own).

    8   uint16      n
    10  6 bytes     reserved (0)
    16  uint64      sequence (the controller's, increasing)
    24  uint64      the controller's clock when it sent the command [ns]
    32  uint64      the sequence of the state it was computed from
    40  float64[n]  torque [N m], to hold until the next command

**Challenge** (kind 4, controller → driver, in answer to a hello or a state from a driver boot
it does not follow yet): "say hello again, echoing my boot".

    8   8 bytes     reserved (0)

**Trailer** (the datagram's last 40 bytes, after any message):

    +0  uint64      boot: the sender's boot nonce, random at its start (never 0)
    +8  uint64      peer boot: the receiver's boot nonce as the sender last heard it (0: none)
    +16 uint64      sequence: the sender's datagram count in this boot (1, 2, …, every kind)
    +24 16 bytes    tag: the first 16 bytes of HMAC-SHA256(key, label ‖ every byte before the
                    tag), with flags bit 7 set; without authentication, 16 zero bytes and
                    flags bit 7 clear

The label is the ASCII of `LABELS`: "PDSB/2 driver to controller" on hellos and states,
"PDSB/2 controller to driver" on commands and challenges, so that a datagram is valid in one
direction only. The key is the pre-shared key (`protocol.bridge_key`: 32 random bytes).

Every float must be finite (but a state's measured torque may be NaN), every reserved byte 0,
and a datagram exactly its size. A reader refuses another version naming both, an untagged
datagram when it has a key and a tagged one when it has none (each with its own reason), and
checks the tag before it reads the message. What each side does with the boots and sequences
(replays, restarts) is docs/bridge.md's "Authentication".
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import struct
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from pds.protocol.state_wire import WireError

__all__ = [
    "AUTHENTICATED",
    "BRIDGE_MAGIC",
    "BRIDGE_VERSION",
    "FAULT_CODES",
    "LABELS",
    "MIN_KEY_BYTES",
    "TRAILER_SIZE",
    "WRENCH",
    "BridgeDatagram",
    "BridgeEndpoint",
    "Challenge",
    "Command",
    "DriverHello",
    "DriverState",
    "decode_bridge",
    "encode_challenge",
    "encode_command",
    "encode_hello",
    "encode_state",
]

FloatArray = NDArray[np.float64]

BRIDGE_MAGIC = b"PDSB"
BRIDGE_VERSION = 2
"""2: every datagram has the authenticating trailer, and the challenge is new (1 had neither)."""
MAX_JOINTS = 16
MODEL_NAME_BYTES = 64
MAX_WATCHDOG_MS = 1000
PERIOD_RANGE_US = (100, 100_000)

HELLO, STATE, COMMAND, CHALLENGE = 1, 2, 3, 4
HOLDING, FAULT, WRENCH = 1, 2, 4
"""State flags: the driver holds; the driver is in a fault; the state carries a wrench."""
WRENCH_SIZE = 6
FAULT_CODES = {
    1: "power_cut",
    2: "reflex",
    3: "communication",
    4: "limit_violation",
    5: "driver_error",
}
"""A state's fault codes (docs/bridge.md): the power is off and the brakes hold the arm; the
robot's own safety stopped it (a Franka reflex, a KUKA safety stop); the robot's link to its
driver failed; the robot refused a command that broke one of its limits; the driver failed.
A reader refuses a code it does not know."""
HOLD = 1
"""Command flag: hold."""
AUTHENTICATED = 0x80
"""Preamble flag, any kind: the trailer's tag is an HMAC with the pre-shared key."""

Role = Literal["driver", "controller"]
LABELS: dict[Role, bytes] = {
    "driver": b"PDSB/2 driver to controller",
    "controller": b"PDSB/2 controller to driver",
}
"""What each side's tags are computed over, before the datagram: a datagram sealed by one side
is refused by the other side's kind of reader, whatever it carries."""
TAG_BYTES = 16
"""HMAC-SHA256 truncated to 128 bits (RFC 2104's truncation, as RFC 4868 does for IPsec)."""
MIN_KEY_BYTES = 16

_PREAMBLE = struct.Struct("<4sHBB")
_HELLO = struct.Struct("<4sHBBHHI")
_STATE = struct.Struct("<4sHBBHH4xQQQQ")
_COMMAND = struct.Struct("<4sHBBH6xQQQ")
_CHALLENGE = struct.Struct("<4sHBB8x")
_TRAILER = struct.Struct("<QQQ")
TRAILER_SIZE = _TRAILER.size + TAG_BYTES
_NO_TAG = bytes(TAG_BYTES)
_KNOWN_FLAGS = {HELLO: 0, STATE: HOLDING | FAULT | WRENCH, COMMAND: HOLD, CHALLENGE: 0}


class DriverHello(NamedTuple):
    """What a driver says of itself (kind 1)."""

    dof: int
    watchdog_ms: int
    period_us: int
    torque_limits: FloatArray
    torque_rate_limits: FloatArray
    model: str


class DriverState(NamedTuple):
    """One period's state from the driver (kind 2). Clocks in ns."""

    sequence: int
    driver_time_ns: int
    applied_command: int
    applied_command_time_ns: int
    holding: bool
    fault: int
    q: FloatArray
    dq: FloatArray
    tau_measured: FloatArray
    external_wrench: FloatArray | None = None
    """The robot's estimate of the surroundings' wrench at its end effector, base frame
    [N, N m], (6,); None when the driver has none (flag bit 2 clear)."""


class Command(NamedTuple):
    """One period's command to the driver (kind 3). Clocks in ns."""

    sequence: int
    controller_time_ns: int
    state_sequence: int
    hold: bool
    torque: FloatArray


class Challenge(NamedTuple):
    """The controller's answer to a hello (or a state) of a driver boot it does not follow yet
    (kind 4): the trailer's peer boot names that boot, and the driver says hello again with the
    controller's boot in its own trailer, which proves the hello fresh."""


Message = DriverHello | DriverState | Command | Challenge


class BridgeDatagram(NamedTuple):
    """A datagram that `BridgeEndpoint.open` accepted: its message and its trailer.

    Attributes:
        message: What it carries.
        boot: The sender's boot nonce.
        peer_boot: The receiver's boot nonce as the sender last heard it (0: none yet).
        sequence: The sender's datagram count in its boot (from 1).
    """

    message: Message
    boot: int
    peer_boot: int
    sequence: int


def _check_dof(dof: int) -> None:
    if not 1 <= dof <= MAX_JOINTS:
        raise WireError(f"bridge message: {dof} joints, expected 1 to {MAX_JOINTS}")


def _vector(values: FloatArray, dof: int, name: str) -> FloatArray:
    array = np.asarray(values, dtype="<f8")
    if array.shape != (dof,):
        raise WireError(f"bridge message: {name} has shape {array.shape}, expected ({dof},)")
    return array


def encode_hello(hello: DriverHello) -> bytes:
    _check_dof(hello.dof)
    name = hello.model.encode()
    if len(name) > MODEL_NAME_BYTES:
        raise WireError(
            f"bridge hello: model name of {len(name)} bytes, at most {MODEL_NAME_BYTES}"
        )
    limits = _vector(hello.torque_limits, hello.dof, "torque_limits")
    rates = _vector(hello.torque_rate_limits, hello.dof, "torque_rate_limits")
    header = _HELLO.pack(
        BRIDGE_MAGIC, BRIDGE_VERSION, HELLO, 0, hello.dof, hello.watchdog_ms, hello.period_us
    )
    return header + limits.tobytes() + rates.tobytes() + name.ljust(MODEL_NAME_BYTES, b"\0")


def encode_state(state: DriverState) -> bytes:
    dof = state.q.shape[0]
    _check_dof(dof)
    wrench = state.external_wrench
    flags = (
        (HOLDING if state.holding else 0)
        | (FAULT if state.fault else 0)
        | (WRENCH if wrench is not None else 0)
    )
    header = _STATE.pack(
        BRIDGE_MAGIC,
        BRIDGE_VERSION,
        STATE,
        flags,
        dof,
        state.fault,
        state.sequence,
        state.driver_time_ns,
        state.applied_command,
        state.applied_command_time_ns,
    )
    blocks = [
        _vector(state.q, dof, "q"),
        _vector(state.dq, dof, "dq"),
        _vector(state.tau_measured, dof, "tau_measured"),
    ]
    if wrench is not None:
        blocks.append(_vector(wrench, WRENCH_SIZE, "external_wrench"))
    return header + b"".join(block.tobytes() for block in blocks)


def encode_command(command: Command) -> bytes:
    dof = command.torque.shape[0]
    _check_dof(dof)
    header = _COMMAND.pack(
        BRIDGE_MAGIC,
        BRIDGE_VERSION,
        COMMAND,
        HOLD if command.hold else 0,
        dof,
        command.sequence,
        command.controller_time_ns,
        command.state_sequence,
    )
    return header + _vector(command.torque, dof, "torque").tobytes()


def encode_challenge() -> bytes:
    return _CHALLENGE.pack(BRIDGE_MAGIC, BRIDGE_VERSION, CHALLENGE, 0)


def message_size(kind: int, dof: int, flags: int = 0) -> int:
    """Bytes of a message of `kind` for `dof` joints with `flags` (without the trailer)."""
    if kind == CHALLENGE:
        return _CHALLENGE.size
    if kind == HELLO:
        return _HELLO.size + 16 * dof + MODEL_NAME_BYTES
    if kind == STATE:
        return _STATE.size + 24 * dof + (8 * WRENCH_SIZE if flags & WRENCH else 0)
    return _COMMAND.size + 8 * dof


def decode_bridge(buffer: bytes) -> Message:
    """Decode a message (a datagram less its trailer: `BridgeEndpoint.open` reads datagrams);
    WireError (with a reason for counters) if it is not a valid one of this version."""
    kind, dof, flags = _checked_header(buffer)
    if len(buffer) != message_size(kind, dof, flags):
        raise WireError(
            f"bridge message: {len(buffer)} bytes, expected {message_size(kind, dof, flags)} for "
            f"kind {kind} with {dof} joints and flags {flags:#04x}"
        )
    if kind == HELLO:
        return _decode_hello(buffer, dof)
    if kind == STATE:
        return _decode_state(buffer, dof, flags)
    if kind == COMMAND:
        return _decode_command(buffer, dof, flags)
    if buffer[_PREAMBLE.size :] != bytes(_CHALLENGE.size - _PREAMBLE.size):
        raise WireError("bridge challenge: reserved bytes not 0")
    return Challenge()


def _checked_header(buffer: bytes) -> tuple[int, int, int]:
    """The kind, joints (0 for a challenge) and flags of the message that `buffer` starts
    with; WireError unless they are valid for this version."""
    if len(buffer) < _PREAMBLE.size + 2:
        raise WireError(
            f"bridge message: {len(buffer)} bytes is shorter than its header", "truncated"
        )
    magic, version, kind, flags = _PREAMBLE.unpack_from(buffer)
    if magic != BRIDGE_MAGIC:
        raise WireError(f"bridge message: magic {magic!r}, expected {BRIDGE_MAGIC!r}")
    if version != BRIDGE_VERSION:
        raise WireError(
            f"bridge message: version {version}; this side speaks version {BRIDGE_VERSION}",
            "version",
        )
    if kind not in _KNOWN_FLAGS:
        raise WireError(
            f"bridge message: kind {kind}, expected 1 (hello), 2 (state), 3 (command), "
            "4 (challenge)"
        )
    if flags & ~(_KNOWN_FLAGS[kind] | AUTHENTICATED):
        raise WireError(f"bridge message: unknown flags {flags:#04x} for kind {kind}")
    if kind == CHALLENGE:
        return kind, 0, flags
    (dof,) = struct.unpack_from("<H", buffer, _PREAMBLE.size)
    _check_dof(dof)
    return kind, dof, flags


def _floats(buffer: bytes, offset: int, count: int) -> FloatArray:
    return np.frombuffer(buffer, dtype="<f8", count=count, offset=offset).astype(np.float64)


def _all_finite(*arrays: FloatArray) -> bool:
    return all(bool(np.isfinite(array).all()) for array in arrays)


def _decode_hello(buffer: bytes, dof: int) -> DriverHello:
    _magic, _version, _kind, _flags, _dof, watchdog, period = _HELLO.unpack_from(buffer)
    if not 1 <= watchdog <= MAX_WATCHDOG_MS:
        raise WireError(f"bridge hello: watchdog {watchdog} ms, expected 1 to {MAX_WATCHDOG_MS}")
    low, high = PERIOD_RANGE_US
    if not low <= period <= high:
        raise WireError(f"bridge hello: period {period} µs, expected {low} to {high}")
    limits = _floats(buffer, _HELLO.size, dof)
    rates = _floats(buffer, _HELLO.size + 8 * dof, dof)
    if not _all_finite(limits, rates) or (limits <= 0).any() or (rates <= 0).any():
        raise WireError("bridge hello: limits must be finite and > 0", "non_finite")
    raw_name = buffer[_HELLO.size + 16 * dof :]
    try:
        name = raw_name.rstrip(b"\0").decode()
    except UnicodeDecodeError as err:
        raise WireError(f"bridge hello: model name is not UTF-8 ({err.reason})") from None
    if "\0" in name:
        raise WireError("bridge hello: model name has a NUL inside it")
    return DriverHello(dof, watchdog, period, limits, rates, name)


def _decode_state(buffer: bytes, dof: int, flags: int) -> DriverState:
    fields = _STATE.unpack_from(buffer)
    if buffer[12:16] != bytes(4):
        raise WireError("bridge state: reserved bytes not 0")
    fault, sequence, driver_ns, applied, applied_ns = fields[5:]
    q = _floats(buffer, _STATE.size, dof)
    dq = _floats(buffer, _STATE.size + 8 * dof, dof)
    tau = _floats(buffer, _STATE.size + 16 * dof, dof)
    if not _all_finite(q, dq) or np.isinf(tau).any():
        raise WireError("bridge state: non-finite q or q̇, or an infinite torque", "non_finite")
    wrench = None
    if flags & WRENCH:
        wrench = _floats(buffer, _STATE.size + 24 * dof, WRENCH_SIZE)
        if not _all_finite(wrench):
            raise WireError("bridge state: a non-finite external wrench", "non_finite")
    if bool(flags & FAULT) != (fault != 0):
        raise WireError(f"bridge state: fault code {fault} and the fault flag disagree")
    if fault and fault not in FAULT_CODES:
        raise WireError(f"bridge state: unknown fault code {fault}")
    return DriverState(
        sequence, driver_ns, applied, applied_ns, bool(flags & HOLDING), fault, q, dq, tau, wrench
    )


def _decode_command(buffer: bytes, dof: int, flags: int) -> Command:
    fields = _COMMAND.unpack_from(buffer)
    if buffer[10:16] != bytes(6):
        raise WireError("bridge command: reserved bytes not 0")
    sequence, controller_ns, state_sequence = fields[5:]
    torque = _floats(buffer, _COMMAND.size, dof)
    if not _all_finite(torque):
        raise WireError("bridge command: non-finite torque", "non_finite")
    return Command(sequence, controller_ns, state_sequence, bool(flags & HOLD), torque)


class BridgeEndpoint:
    """One side's datagrams: it seals its messages (the trailer and, with a key, the tag) and
    opens its peer's, checking the tag before it reads the message.

    What a side does with the boots and sequences it opens (which peer it follows, replays,
    restarts) is its link's: `BridgeBackend` and `DriverLink`.

    Args:
        role: Which side this is: it seals with its own label and opens with the other's.
        key: The pre-shared key (at least `MIN_KEY_BYTES`); None: no authentication (a
            trusted bench: `--no-bridge-auth`), which a peer with a key refuses.
        boot: This side's boot nonce (None: a random one, as every start must have).
    """

    def __init__(self, role: Role, key: bytes | None, boot: int | None = None) -> None:
        if key is not None and len(key) < MIN_KEY_BYTES:
            raise ValueError(f"bridge key: {len(key)} bytes, at least {MIN_KEY_BYTES}")
        self.role = role
        self.key = key
        self.boot = boot if boot is not None else _random_boot()
        if not 0 < self.boot < 2**64:
            raise ValueError(f"bridge boot nonce: {self.boot}, expected 1 to 2**64 - 1")
        self.sequence = 0
        """The last datagram sequence sealed."""
        # The key and the label absorbed once: each datagram copies the context and hashes
        # only itself (on this 2-core VM's cold path, a third less than hmac.digest per tag).
        self._seal_mac = self._mac(LABELS[role])
        self._open_mac = self._mac(LABELS["controller" if role == "driver" else "driver"])

    @property
    def authenticated(self) -> bool:
        return self.key is not None

    def seal(self, message: bytes, peer_boot: int) -> bytes:
        """`message` (an `encode_*` result) as a datagram to the peer whose boot is
        `peer_boot` (0: none heard yet): the next sequence, and the tag."""
        self.sequence += 1
        head = bytearray(message)
        keyed = self._seal_mac
        if keyed is None:
            head += _TRAILER.pack(self.boot, peer_boot, self.sequence)
            return bytes(head) + _NO_TAG
        head[7] |= AUTHENTICATED
        head += _TRAILER.pack(self.boot, peer_boot, self.sequence)
        return bytes(head) + _tag(keyed, head)

    def open(self, datagram: bytes) -> BridgeDatagram:
        """The peer's `datagram`, its tag checked before its message is read; WireError (its
        reason for counters) if it is not a valid datagram of this version, or its
        authentication is not this side's (no tag while this side has a key: reason
        "peer_without_auth"; a tag while it has none: "peer_with_auth"; a wrong tag:
        "bad_tag")."""
        kind, dof, flags = _checked_header(datagram)
        size = message_size(kind, dof, flags) + TRAILER_SIZE
        if len(datagram) != size:
            raise WireError(
                f"bridge datagram: {len(datagram)} bytes, expected {size} for kind {kind} with "
                f"{dof} joints",
                "truncated" if len(datagram) < size else "malformed",
            )
        tagged = bool(flags & AUTHENTICATED)
        tag = datagram[-TAG_BYTES:]
        keyed = self._open_mac
        if keyed is None:
            if tagged:
                raise WireError(
                    "bridge datagram: authenticated, but this side has no bridge key "
                    "(--no-bridge-auth): give both sides the same key, or neither",
                    "peer_with_auth",
                )
            if tag != _NO_TAG:
                raise WireError("bridge datagram: a tag without the authenticated flag")
        elif not tagged:
            raise WireError(
                "bridge datagram: not authenticated (the peer runs with --no-bridge-auth), but "
                "this side has a bridge key: give both sides the same key, or neither",
                "peer_without_auth",
            )
        elif not hmac.compare_digest(_tag(keyed, datagram[:-TAG_BYTES]), tag):
            raise WireError("bridge datagram: wrong tag (another key, or forged)", "bad_tag")
        boot, peer_boot, sequence = _TRAILER.unpack_from(datagram, size - TRAILER_SIZE)
        if boot == 0 or sequence == 0:
            raise WireError("bridge datagram: boot nonce or sequence 0")
        message = decode_bridge(datagram[: size - TRAILER_SIZE])
        return BridgeDatagram(message, boot, peer_boot, sequence)

    def _mac(self, label: bytes) -> hmac.HMAC | None:
        return None if self.key is None else hmac.new(self.key, label, hashlib.sha256)


def _tag(keyed: hmac.HMAC, data: bytes | bytearray) -> bytes:
    """HMAC-SHA256(key, label ‖ data), truncated: `keyed` has absorbed the key and the label."""
    mac = keyed.copy()
    mac.update(data)
    return mac.digest()[:TAG_BYTES]


def _random_boot() -> int:
    return secrets.randbelow(2**64 - 1) + 1

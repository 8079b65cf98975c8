"""Binary wire formats of the high-rate streams, decodable without this project's code.

All little-endian. A frame is a fixed header followed by float64 values.

State frame, version 2 (`pds/<robot>/state`, every tick), n = number of joints:

    offset  type        field
    0       4 bytes     magic b"PDSS"
    4       uint16      version (2)
    6       uint16      n
    8       uint8       mode (0 running, 1 holding, 2 fault)
    9       3 bytes     reserved (0)
    12      uint32      rejected wrench messages so far
    16      uint64      sequence (tick index)
    24      float64     time [s] since the controller started
    32      float64[n]  q [rad]
            float64[n]  dq [rad/s]
            float64[n]  tau, applied joint torque [N m]
            float64[3]  end-effector position, world [m]
            float64[4]  end-effector orientation, quaternion (w, x, y, z)
            float64[6]  end-effector twist, world axes (vx, vy, vz [m/s], wx, wy, wz [rad/s])
            float64[6]  external wrench at the end effector, world
                        (fx, fy, fz [N], mx, my, mz [N m])
            float64[9]  energy [J]: tank, kinetic, potential, storage, supplied, dissipated,
                        residual, tolerance, drawup (the largest rise of the residual over any
                        interval so far: the passivity verdict compares it with the tolerance)

Size: 32 + 8·(3n + 28) bytes (424 bytes for n = 7). Version 1 had no drawup (8 energy values).
With numpy:

    header = np.frombuffer(buf, dtype=STATE_HEADER, count=1)[0]
    values = np.frombuffer(buf, dtype="<f8", offset=STATE_HEADER.itemsize)

Wrench message, version 2 (`pds/<robot>/wrench/<session>`), 88 bytes:

    0   4 bytes     magic b"PDSW"
    4   uint16      version (2)
    6   2 bytes     reserved (0)
    8   uint64      sequence (per session, increasing)
    16  float64     sender time [s] (any clock; informational)
    24  float64[6]  wrench at the end effector, world (fx, fy, fz [N], mx, my, mz [N m])
    72  16 bytes    tag: the first 16 bytes of HMAC-SHA256(key, b"pds-wrench-v2" 0x00 robot
                    0x00 session 0x00 bytes[0:72]), key = the session key's ASCII bytes

Only the holder of the session's key can make a valid tag, so nobody else can feed a session,
nor lock it out with a large sequence number: a message whose tag does not match is rejected
before its sequence is looked at. A replayed message is rejected by its sequence.
"""

from __future__ import annotations

import hmac
import math
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STATE_MAGIC = b"PDSS"
STATE_VERSION = 2
STATE_HEADER = np.dtype(
    [
        ("magic", "S4"),
        ("version", "<u2"),
        ("dof", "<u2"),
        ("mode", "u1"),
        ("reserved", "V3"),
        ("rejected", "<u4"),
        ("sequence", "<u8"),
        ("time", "<f8"),
    ]
)
ENERGY_FIELDS = (
    "tank",
    "kinetic",
    "potential",
    "storage",
    "supplied",
    "dissipated",
    "residual",
    "tolerance",
    "drawup",
)
MODES = ("running", "holding", "fault")

WRENCH_MAGIC = b"PDSW"
WRENCH_VERSION = 2
_WRENCH_BODY = struct.Struct("<4sH2xQd6d")
WRENCH_TAG_SIZE = 16
WRENCH_SIZE = _WRENCH_BODY.size + WRENCH_TAG_SIZE


class WireError(ValueError):
    """A frame or message that does not decode; the message says why.

    Attributes:
        reason: A short label for counters: "malformed", "non_finite" or "bad_tag".
    """

    def __init__(self, detail: str, reason: str = "malformed") -> None:
        super().__init__(detail)
        self.reason = reason


def state_size(dof: int) -> int:
    """Bytes of a state frame for `dof` joints."""
    return STATE_HEADER.itemsize + 8 * (3 * dof + 19 + len(ENERGY_FIELDS))


@dataclass(frozen=True)
class StateFrame:
    """One decoded state frame (see the module docstring for units)."""

    sequence: int
    time_s: float
    mode: str
    rejected_wrenches: int
    q: FloatArray
    dq: FloatArray
    tau: FloatArray
    ee_position: FloatArray
    ee_quaternion_wxyz: FloatArray
    ee_twist: FloatArray
    external_wrench: FloatArray
    energy: dict[str, float]


class StateEncoder:
    """Packs state frames into one preallocated buffer (the tick must not allocate much)."""

    def __init__(self, dof: int) -> None:
        self._dof = dof
        self._buffer = bytearray(state_size(dof))
        self._header = np.frombuffer(self._buffer, dtype=STATE_HEADER, count=1)
        self._values = np.frombuffer(self._buffer, dtype="<f8", offset=STATE_HEADER.itemsize)
        self._header["magic"] = STATE_MAGIC
        self._header["version"] = STATE_VERSION
        self._header["dof"] = dof

    def encode(
        self,
        sequence: int,
        time_s: float,
        mode: int,
        rejected: int,
        values: tuple[FloatArray | tuple[float, ...], ...],
    ) -> bytes:
        """A frame; `values` are the float64 blocks in layout order (q, dq, tau, position,
        quaternion, twist, wrench, energy)."""
        header = self._header
        header["mode"] = mode
        header["rejected"] = rejected
        header["sequence"] = sequence
        header["time"] = time_s
        np.concatenate(values, out=self._values)
        return bytes(self._buffer)


def decode_state(buffer: bytes) -> StateFrame:
    """Decode a state frame; WireError if it is not one."""
    if len(buffer) < STATE_HEADER.itemsize:
        raise WireError(f"state frame: {len(buffer)} bytes is shorter than its header")
    header = np.frombuffer(buffer, dtype=STATE_HEADER, count=1)[0]
    if bytes(header["magic"]) != STATE_MAGIC:
        raise WireError(f"state frame: magic {bytes(header['magic'])!r}, expected {STATE_MAGIC!r}")
    if int(header["version"]) != STATE_VERSION:
        raise WireError(f"state frame: version {int(header['version'])}, expected {STATE_VERSION}")
    dof = int(header["dof"])
    if len(buffer) != state_size(dof):
        raise WireError(f"state frame: {len(buffer)} bytes, expected {state_size(dof)} for n={dof}")
    values = np.frombuffer(buffer, dtype="<f8", offset=STATE_HEADER.itemsize)
    cuts = np.cumsum([dof, dof, dof, 3, 4, 6, 6])
    q, dq, tau, position, quaternion, twist, wrench, energy = np.split(values.copy(), cuts)
    mode = int(header["mode"])
    return StateFrame(
        sequence=int(header["sequence"]),
        time_s=float(header["time"]),
        mode=MODES[mode] if mode < len(MODES) else f"unknown({mode})",
        rejected_wrenches=int(header["rejected"]),
        q=q,
        dq=dq,
        tau=tau,
        ee_position=position,
        ee_quaternion_wxyz=quaternion,
        ee_twist=twist,
        external_wrench=wrench,
        energy=dict(zip(ENERGY_FIELDS, map(float, energy), strict=True)),
    )


class WrenchSigner:
    """Makes and checks the tags of one session's wrench messages.

    Args:
        key: The session key (from its `SessionGrant`).
        robot: The robot id.
        session: The session id.
    """

    def __init__(self, key: str, robot: str, session: str) -> None:
        self._key = key.encode("ascii")
        self._context = b"pds-wrench-v2\x00" + robot.encode() + b"\x00" + session.encode() + b"\x00"

    def tag(self, body: bytes) -> bytes:
        return hmac.digest(self._key, self._context + body, "sha256")[:WRENCH_TAG_SIZE]

    def matches(self, body: bytes, tag: bytes) -> bool:
        """Whether `tag` is the tag of `body` (in constant time)."""
        return hmac.compare_digest(self.tag(body), tag)


def encode_wrench(
    sequence: int, sender_time_s: float, wrench: tuple[float, ...], signer: WrenchSigner
) -> bytes:
    """A signed wrench message: (fx, fy, fz [N], mx, my, mz [N m]) in world axes."""
    if len(wrench) != 6:
        raise WireError(f"wrench: expected 6 values (fx, fy, fz, mx, my, mz), got {len(wrench)}")
    body = _WRENCH_BODY.pack(WRENCH_MAGIC, WRENCH_VERSION, sequence, sender_time_s, *wrench)
    return body + signer.tag(body)


def decode_wrench(buffer: bytes, signer: WrenchSigner) -> tuple[int, tuple[float, ...]]:
    """(sequence, wrench) of a wrench message; WireError if malformed, badly signed or not
    finite. The tag is checked before anything in the message is believed."""
    if len(buffer) != WRENCH_SIZE:
        raise WireError(f"wrench message: {len(buffer)} bytes, expected {WRENCH_SIZE}")
    body, tag = buffer[: _WRENCH_BODY.size], buffer[_WRENCH_BODY.size :]
    if not signer.matches(body, tag):
        raise WireError("wrench message: the tag does not match the session key", "bad_tag")
    magic, version, sequence, _sent, *values = _WRENCH_BODY.unpack(body)
    if magic != WRENCH_MAGIC:
        raise WireError(f"wrench message: magic {magic!r}, expected {WRENCH_MAGIC!r}")
    if version != WRENCH_VERSION:
        raise WireError(f"wrench message: version {version}, expected {WRENCH_VERSION}")
    if not all(math.isfinite(v) for v in values):
        raise WireError("wrench message: non-finite value", "non_finite")
    return sequence, tuple(values)

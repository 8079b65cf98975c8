"""Binary wire formats of the high-rate streams, decodable without this project's code.

All little-endian. A frame is a fixed header followed by float64 values.

State frame, version 1 (`pds/<robot>/state`, every tick), n = number of joints:

    offset  type        field
    0       4 bytes     magic b"PDSS"
    4       uint16      version (1)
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
            float64[8]  energy [J]: tank, kinetic, potential, storage, supplied, dissipated,
                        residual, tolerance

Size: 32 + 8·(3n + 27) bytes (416 bytes for n = 7). With numpy:

    header = np.frombuffer(buf, dtype=STATE_HEADER, count=1)[0]
    values = np.frombuffer(buf, dtype="<f8", offset=STATE_HEADER.itemsize)

Wrench message, version 1 (`pds/<robot>/wrench/<session>`), 72 bytes:

    0   4 bytes     magic b"PDSW"
    4   uint16      version (1)
    6   2 bytes     reserved (0)
    8   uint64      sequence (per session, increasing)
    16  float64     sender time [s] (any clock; informational)
    24  float64[6]  wrench at the end effector, world (fx, fy, fz [N], mx, my, mz [N m])
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STATE_MAGIC = b"PDSS"
STATE_VERSION = 1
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
)
MODES = ("running", "holding", "fault")

WRENCH_MAGIC = b"PDSW"
WRENCH_VERSION = 1
_WRENCH = struct.Struct("<4sH2xQd6d")
WRENCH_SIZE = _WRENCH.size


class WireError(ValueError):
    """A frame or message that does not decode; the message says why."""


def state_size(dof: int) -> int:
    """Bytes of a state frame for `dof` joints."""
    return STATE_HEADER.itemsize + 8 * (3 * dof + 27)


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


def encode_wrench(sequence: int, sender_time_s: float, wrench: tuple[float, ...]) -> bytes:
    """A wrench message: (fx, fy, fz [N], mx, my, mz [N m]) in world axes."""
    if len(wrench) != 6:
        raise WireError(f"wrench: expected 6 values (fx, fy, fz, mx, my, mz), got {len(wrench)}")
    return _WRENCH.pack(WRENCH_MAGIC, WRENCH_VERSION, sequence, sender_time_s, *wrench)


def decode_wrench(buffer: bytes) -> tuple[int, tuple[float, ...]]:
    """(sequence, wrench) of a wrench message; WireError if malformed or not finite."""
    if len(buffer) != WRENCH_SIZE:
        raise WireError(f"wrench message: {len(buffer)} bytes, expected {WRENCH_SIZE}")
    magic, version, sequence, _sent, *values = _WRENCH.unpack(buffer)
    if magic != WRENCH_MAGIC:
        raise WireError(f"wrench message: magic {magic!r}, expected {WRENCH_MAGIC!r}")
    if version != WRENCH_VERSION:
        raise WireError(f"wrench message: version {version}, expected {WRENCH_VERSION}")
    if not all(math.isfinite(v) for v in values):
        raise WireError("wrench message: non-finite value")
    return sequence, tuple(values)

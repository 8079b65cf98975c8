"""Binary wire formats of the high-rate streams, decodable without this project's code.

All little-endian. A frame is a fixed header followed by float64 values.

State frame, wire version 5 (`pds/<robot>/state`, every tick), n = number of joints. Besides
the robot's state and the energy audit, it carries what a reader needs to plot the tracking and
to judge the run without rebuilding the task's DS: f(x), the attractor, the distance to it, the
audit's per-interval verdict, a task revision that says when to re-fetch the active task, and
the passivity observer of the remote two-port ports (perturbation sessions whose clients report
their input energy).

    offset  type        field
    0       4 bytes     magic b"PDSS"
    4       uint16      version (5)
    6       uint16      n
    8       uint8       mode (0 running, 1 holding, 2 fault)
    9       uint8       audit failures so far, a bit field (0: passive so far):
                        bit 0 the residual rose more than the tolerance over some interval
                        (drawup > tolerance), bit 1 the tank owed energy it could not pay,
                        bit 2 the tank went below empty, bit 3 a remote two-port port
                        delivered more than its client put in (`AUDIT_CHECKS`)
    10      2 bytes     reserved (0)
    12      uint32      rejected wrench messages so far
    16      uint64      sequence (tick index)
    24      float64     time [s] since the controller started
    32      uint32      task revision: changes on every task switch, gain change and resume
                        (re-fetch the active task when it differs from the one you fetched at)
    36      uint32      ticks in which the passivity controller of a remote port reduced
                        a wrench, so far (all sessions)
    40      float64[n]  q [rad]
            float64[n]  dq [rad/s]
            float64[n]  tau, applied joint torque [N m]
            float64[3]  end-effector position x, world [m]
            float64[4]  end-effector orientation, quaternion (w, x, y, z)
            float64[6]  end-effector twist, world axes (vx, vy, vz [m/s], wx, wy, wz [rad/s])
            float64[6]  external wrench at the end effector, world
                        (fx, fy, fz [N], mx, my, mz [N m])
            float64[3]  f(x), the task DS's velocity at the end effector, world [m/s]
                        (what the task asks; also while holding)
            float64[3]  the task DS's attractor x*, world [m]
            float64     ‖x − x*‖, the distance to the attractor [m] (to a limit cycle's
                        circle, for a DS that has one)
            float64[11] energy [J]: tank, kinetic, potential, storage, supplied, dissipated,
                        residual, tolerance, drawup (the largest rise of the residual over any
                        interval so far: the passivity verdict compares it with the tolerance),
                        port_in (the energy the two-port sessions' clients report they put in,
                        summed, closed sessions included), port_out (the net work those
                        sessions' wrenches did on the robot)
            float64[8]  contact (docs/contact.md): the surroundings' wrench on the arm through
                        contact as the robot senses it, world, about the end effector
                        (fx, fy, fz [N], mx, my, mz [N m]; NaN where it cannot tell); a
                        contact task's measured normal force [N] and what its force term asks
                        of the contact, γ(d)(F_d + F_i) [N] (both NaN without a contact task)

Size: 40 + 8·(3n + 45) bytes (568 bytes for n = 7). Wire version 4 (504 bytes) had no contact
block; version 3 (488 bytes) also no port energies and no interventions; version 2 (424 bytes)
had a 32-byte header (no audit failures, no task revision) and no f(x), attractor or distance;
version 1 also had no drawup. A reader refuses every version but its own, naming both.
With numpy:

    header = np.frombuffer(buf, dtype=STATE_HEADER, count=1)[0]
    values = np.frombuffer(buf, dtype="<f8", offset=STATE_HEADER.itemsize)

Wrench message, version 3 (`pds/<robot>/wrench/<session>`), 96 bytes:

    0   4 bytes     magic b"PDSW"
    4   uint16      version (3)
    6   uint16      flags: bit 0 set when `energy in` is reported (the others 0)
    8   uint64      sequence (per session, increasing)
    16  float64     sender time [s] (any clock; informational)
    24  float64[6]  wrench at the end effector, world (fx, fy, fz [N], mx, my, mz [N m])
    72  float64     energy in [J]: for a client that is a two-port (a virtual spring from a
                    hand, a teleoperation master), the energy its own side has put in so far:
                    finite, ≥ 0, never decreasing; 0 when bit 0 is clear. The controller lets
                    the session deliver no more than this (docs/perturbations.md, "Passivity
                    over a delayed network")
    80  16 bytes    tag: the first 16 bytes of HMAC-SHA256(key, b"pds-wrench-v3" 0x00 robot
                    0x00 session 0x00 bytes[0:80]), key = the session key's ASCII bytes

Version 2 (88 bytes) had no flags and no energy.
Only the holder of the session's key can make a valid tag, so nobody else can feed a session,
nor lock it out with a large sequence number: a message whose tag does not match is rejected
before its sequence is looked at. A replayed message is rejected by its sequence.
"""

from __future__ import annotations

import hmac
import math
import struct
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STATE_MAGIC = b"PDSS"
STATE_VERSION = 5
STATE_HEADER = np.dtype(
    [
        ("magic", "S4"),
        ("version", "<u2"),
        ("dof", "<u2"),
        ("mode", "u1"),
        ("audit_failures", "u1"),
        ("reserved", "V2"),
        ("rejected", "<u4"),
        ("sequence", "<u8"),
        ("time", "<f8"),
        ("task_revision", "<u4"),
        ("port_interventions", "<u4"),
    ]
)
_PREAMBLE = struct.Struct("<4sH")
"""Magic and version: the part of the header every version shares."""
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
    "port_in",
    "port_out",
)
CONTACT_VALUES = 8
"""The contact block: the sensed wrench (6), the measured and the desired normal force."""
MODES = ("running", "holding", "fault")
AUDIT_CHECKS = ("drawup", "tank_deficit", "tank_below_empty", "port_active")
"""The audit's checks, by bit of the header's audit failures (bit i set: check i failed)."""
_FIXED_VALUES = 3 + 4 + 6 + 6 + 3 + 3 + 1
"""Float64 values after q, dq and tau, before the energy: position, quaternion, twist,
wrench, f(x), attractor, distance."""

WRENCH_MAGIC = b"PDSW"
WRENCH_VERSION = 3
_WRENCH_BODY = struct.Struct("<4sHHQd6dd")
WRENCH_ENERGY_REPORTED = 1
"""Flag bit: the message reports the client's input energy."""
WRENCH_TAG_SIZE = 16
WRENCH_SIZE = _WRENCH_BODY.size + WRENCH_TAG_SIZE


class WireError(ValueError):
    """A frame or message that does not decode; the message says why.

    Attributes:
        reason: A short label for counters: "malformed", "version" (another wire version),
            "non_finite" or "bad_tag"; the bridge's also "truncated", "peer_without_auth"
            and "peer_with_auth" (protocol/bridge_wire.py).
    """

    def __init__(self, detail: str, reason: str = "malformed") -> None:
        super().__init__(detail)
        self.reason = reason


def state_size(dof: int) -> int:
    """Bytes of a state frame for `dof` joints."""
    return STATE_HEADER.itemsize + 8 * (
        3 * dof + _FIXED_VALUES + len(ENERGY_FIELDS) + CONTACT_VALUES
    )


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
    ds_velocity: FloatArray
    """f(x), the task DS's velocity at the end effector, world [m/s]."""
    attractor: FloatArray
    """x*, world [m]."""
    distance_to_attractor_m: float
    energy: dict[str, float]
    task_revision: int
    audit_failures: int
    """Bit field of failed audit checks (`AUDIT_CHECKS`); 0 while the run is passive."""
    port_interventions: int = 0
    """Ticks in which a remote port's passivity controller reduced a wrench, so far."""
    contact_wrench: FloatArray | None = None
    """The surroundings' wrench on the arm through contact, as sensed, world (6,) [N, N·m]
    (NaN where the robot cannot tell); None in a frame made without it."""
    normal_force_N: float = math.nan
    """A contact task's measured normal force [N] (NaN without one)."""
    normal_force_desired_N: float = math.nan
    """What a contact task's force term asks of the contact, γ(d)(F_d + F_i) [N]."""

    @property
    def passive(self) -> bool:
        """The audit's verdict so far: every check of `AUDIT_CHECKS` holds."""
        return self.audit_failures == 0

    @property
    def failed_checks(self) -> tuple[str, ...]:
        """The names of the failed checks (bits beyond `AUDIT_CHECKS` as "bit<i>")."""
        return tuple(
            AUDIT_CHECKS[bit] if bit < len(AUDIT_CHECKS) else f"bit{bit}"
            for bit in range(8)
            if self.audit_failures >> bit & 1
        )

    @property
    def velocity_error_m_s(self) -> float:
        """‖ẋ − f(x)‖, how far the end effector's velocity is from what the DS asks [m/s]."""
        return float(np.linalg.norm(self.ee_twist[:3] - self.ds_velocity))

    def as_dict(self) -> dict[str, Any]:
        """The frame as JSON-ready values, keys as the fields (energy names with `_J`), with the
        derived `passive`, `failed_checks`, `external_force_N` and `velocity_error_m_s`. The one
        conversion of a frame to JSON: `pds state`, the REST state and the stream use it."""
        return {
            "sequence": self.sequence,
            "time_s": self.time_s,
            "mode": self.mode,
            "rejected_wrenches": self.rejected_wrenches,
            "task_revision": self.task_revision,
            "port_interventions": self.port_interventions,
            "q": self.q.tolist(),
            "dq": self.dq.tolist(),
            "tau": self.tau.tolist(),
            "ee_position": self.ee_position.tolist(),
            "ee_quaternion_wxyz": self.ee_quaternion_wxyz.tolist(),
            "ee_twist": self.ee_twist.tolist(),
            "external_wrench": self.external_wrench.tolist(),
            "external_force_N": float(np.linalg.norm(self.external_wrench[:3])),
            "ds_velocity": self.ds_velocity.tolist(),
            "attractor": self.attractor.tolist(),
            "distance_to_attractor_m": self.distance_to_attractor_m,
            "velocity_error_m_s": self.velocity_error_m_s,
            "passive": self.passive,
            "failed_checks": list(self.failed_checks),
            "energy": {f"{name}_J": value for name, value in self.energy.items()},
            "contact_wrench": None
            if self.contact_wrench is None or not np.isfinite(self.contact_wrench).all()
            else self.contact_wrench.tolist(),
            "normal_force_N": _finite_or_none(self.normal_force_N),
            "normal_force_desired_N": _finite_or_none(self.normal_force_desired_N),
        }


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a value that is not there is null."""
    return value if math.isfinite(value) else None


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
        task_revision: int,
        audit_failures: int,
        values: tuple[FloatArray | tuple[float, ...], ...],
        port_interventions: int = 0,
    ) -> bytes:
        """A frame; `values` are the float64 blocks in layout order (q, dq, tau, position,
        quaternion, twist, wrench, f(x), attractor, (distance,), energy, contact)."""
        header = self._header
        header["mode"] = mode
        header["audit_failures"] = audit_failures
        header["rejected"] = rejected
        header["sequence"] = sequence
        header["time"] = time_s
        header["task_revision"] = task_revision
        header["port_interventions"] = port_interventions
        np.concatenate(values, out=self._values)
        return bytes(self._buffer)


def decode_state(buffer: bytes) -> StateFrame:
    """Decode a state frame; WireError if it is not one of this wire version."""
    if len(buffer) < _PREAMBLE.size:
        raise WireError(f"state frame: {len(buffer)} bytes is shorter than its header")
    magic, version = _PREAMBLE.unpack_from(buffer)
    if magic != STATE_MAGIC:
        raise WireError(f"state frame: magic {magic!r}, expected {STATE_MAGIC!r}")
    if version != STATE_VERSION:
        raise WireError(
            f"state frame: wire version {version}; this reader reads version {STATE_VERSION} "
            "only (update the side that is older)",
            "version",
        )
    if len(buffer) < STATE_HEADER.itemsize:
        raise WireError(f"state frame: {len(buffer)} bytes is shorter than its header")
    header = np.frombuffer(buffer, dtype=STATE_HEADER, count=1)[0]
    dof = int(header["dof"])
    if len(buffer) != state_size(dof):
        raise WireError(f"state frame: {len(buffer)} bytes, expected {state_size(dof)} for n={dof}")
    values = np.frombuffer(buffer, dtype="<f8", offset=STATE_HEADER.itemsize)
    cuts = np.cumsum([dof, dof, dof, 3, 4, 6, 6, 3, 3, 1, len(ENERGY_FIELDS)])
    blocks = np.split(values.copy(), cuts)
    q, dq, tau, position, quaternion, twist, wrench, ds_velocity, attractor, distance = blocks[:10]
    energy, contact = blocks[10], blocks[11]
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
        ds_velocity=ds_velocity,
        attractor=attractor,
        distance_to_attractor_m=float(distance[0]),
        energy=dict(zip(ENERGY_FIELDS, map(float, energy), strict=True)),
        task_revision=int(header["task_revision"]),
        audit_failures=int(header["audit_failures"]),
        port_interventions=int(header["port_interventions"]),
        contact_wrench=contact[:6],
        normal_force_N=float(contact[6]),
        normal_force_desired_N=float(contact[7]),
    )


WRENCH_CONTEXT = b"pds-wrench-v3"
TELEOP_MASTER_CONTEXT = b"pds-teleop-master-v1"
"""What a teleoperation master's wave packets are signed for (`WrenchSigner(..., context=)`);
the robot's are signed for `TELEOP_SLAVE_CONTEXT`, so that neither can be played back as the
other."""
TELEOP_SLAVE_CONTEXT = b"pds-teleop-slave-v1"


class WrenchSigner:
    """Makes and checks the tags of one session's messages: its wrench messages, or, with
    another `context`, its teleoperation packets (tag = the first 16 bytes of
    HMAC-SHA256(key, context 0x00 robot 0x00 session 0x00 body), appended to the body).

    Args:
        key: The session key (from its `SessionGrant`).
        robot: The robot id.
        session: The session id.
        context: What the messages are (`WRENCH_CONTEXT`, `TELEOP_MASTER_CONTEXT`, ...).
    """

    def __init__(self, key: str, robot: str, session: str, context: bytes = WRENCH_CONTEXT) -> None:
        self._key = key.encode("ascii")
        self._context = context + b"\x00" + robot.encode() + b"\x00" + session.encode() + b"\x00"

    def tag(self, body: bytes) -> bytes:
        return hmac.digest(self._key, self._context + body, "sha256")[:WRENCH_TAG_SIZE]

    def matches(self, body: bytes, tag: bytes) -> bool:
        """Whether `tag` is the tag of `body` (in constant time)."""
        return hmac.compare_digest(self.tag(body), tag)

    def sign(self, body: bytes) -> bytes:
        """`body` with its tag appended."""
        return body + self.tag(body)

    def open(self, message: bytes) -> bytes | None:
        """The body of a signed message, or None if its tag does not match (or it is too
        short to carry one)."""
        if len(message) <= WRENCH_TAG_SIZE:
            return None
        body, tag = message[:-WRENCH_TAG_SIZE], message[-WRENCH_TAG_SIZE:]
        return body if self.matches(body, tag) else None


def encode_wrench(
    sequence: int,
    sender_time_s: float,
    wrench: tuple[float, ...],
    signer: WrenchSigner,
    energy_in_J: float | None = None,
) -> bytes:
    """A signed wrench message: (fx, fy, fz [N], mx, my, mz [N m]) in world axes, and, for a
    two-port client, the energy its side has put in so far [J] (None: not reported)."""
    if len(wrench) != 6:
        raise WireError(f"wrench: expected 6 values (fx, fy, fz, mx, my, mz), got {len(wrench)}")
    flags = 0 if energy_in_J is None else WRENCH_ENERGY_REPORTED
    body = _WRENCH_BODY.pack(
        WRENCH_MAGIC,
        WRENCH_VERSION,
        flags,
        sequence,
        sender_time_s,
        *wrench,
        0.0 if energy_in_J is None else energy_in_J,
    )
    return body + signer.tag(body)


class WrenchMessage(NamedTuple):
    """A decoded wrench message.

    Attributes:
        sequence: Per-session sequence number.
        wrench: (fx, fy, fz [N], mx, my, mz [N m]), world axes.
        energy_in_J: The client's reported input energy so far [J], None if not reported.
    """

    sequence: int
    wrench: tuple[float, ...]
    energy_in_J: float | None


def decode_wrench(buffer: bytes, signer: WrenchSigner) -> WrenchMessage:
    """A wrench message; WireError if malformed, badly signed or not finite. The tag is
    checked before anything in the message is believed."""
    if len(buffer) != WRENCH_SIZE:
        raise WireError(f"wrench message: {len(buffer)} bytes, expected {WRENCH_SIZE}")
    body, tag = buffer[: _WRENCH_BODY.size], buffer[_WRENCH_BODY.size :]
    if not signer.matches(body, tag):
        raise WireError("wrench message: the tag does not match the session key", "bad_tag")
    magic, version, flags, sequence, _sent, *values, energy = _WRENCH_BODY.unpack(body)
    if magic != WRENCH_MAGIC:
        raise WireError(f"wrench message: magic {magic!r}, expected {WRENCH_MAGIC!r}")
    if version != WRENCH_VERSION:
        raise WireError(f"wrench message: version {version}, expected {WRENCH_VERSION}")
    if flags & ~WRENCH_ENERGY_REPORTED:
        raise WireError(f"wrench message: unknown flags {flags:#06x} (only bit 0 is defined)")
    if not all(math.isfinite(v) for v in values) or not math.isfinite(energy):
        raise WireError("wrench message: non-finite value", "non_finite")
    if flags & WRENCH_ENERGY_REPORTED:
        if energy < 0.0:
            raise WireError(f"wrench message: energy in {energy:g} J, expected ≥ 0")
        return WrenchMessage(sequence, tuple(values), energy)
    if energy != 0.0:
        raise WireError("wrench message: an energy without the flag that reports it")
    return WrenchMessage(sequence, tuple(values), None)

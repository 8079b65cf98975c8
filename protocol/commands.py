"""Requests and replies of the controller's queryables (`pds/<robot>/control/<verb>`), as JSON.

Every reply is a `ControlReply`: `ok`, a precise `detail` when not ok, and the controller's
status after the request. A request that is invalid changes nothing.

Every body is parsed within bounds before the models see it (`parse_request`): at most
`MAX_REQUEST_BYTES[verb]` bytes, `MAX_JSON_DEPTH` levels of nesting, finite numbers only.

Perturbation sessions are capabilities. The controller makes the session's id and a secret
`key` and returns them only to the opener, the key sealed to the opener's one-time public key
(`SealedSessionGrant`, `pds.protocol.sealing`); closing, inspecting or feeding the session
needs the key (wrench messages carry an HMAC tag made with it, see `state_wire`). Nothing
another client sees, the status included, carries a key, and only the operator's list an id.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from pds.protocol.bounded_json import MAX_JSON_DEPTH, BoundedJSONError, loads_bounded
from pds.protocol.contact import MAX_CONTACT_FORCE_N
from pds.protocol.sealing import (
    PUBLIC_KEY_PATTERN,
    KeyOpener,
    check_public_key,
    seal_key,
    session_proof,
)
from pds.protocol.task import GainScheduleSpec, TaskSpec

COMMAND_VERSION: Literal[2] = 2
"""Format version of the command messages (2: sessions are capabilities made by the
controller)."""

SESSION_ID_PATTERN = r"^[0-9a-f]{16}$"
SESSION_KEY_PATTERN = r"^[A-Za-z0-9_-]{43}$"
SessionId = Annotated[
    str, Field(pattern=SESSION_ID_PATTERN, description="Made by the controller: 16 hex digits")
]
SessionKey = Annotated[
    str,
    Field(
        pattern=SESSION_KEY_PATTERN,
        description="The session's secret (256 bits, base64url): only its opener has it",
    ),
]
SessionLabel = Annotated[
    str,
    Field(
        pattern=r"^[A-Za-z0-9 _.-]{0,32}$",
        description="A name shown in status and on the visualiser (not secret, not unique)",
    ),
]

MAX_REQUEST_BYTES = {
    "status": 64,
    "hold": 64,
    "resume": 64,
    "session": 4096,
    "gains": 65_536,
    "task": 8 * 1024 * 1024,
}
"""Largest body accepted per verb [bytes]. A task carries its whole DS model: the public LPV-DS
models make tasks of a few KB, a 100-Gaussian model about 50 KB; 8 MiB matches the REST API's
body limit."""


MAX_SESSION_TTL_S = 3600.0
"""The longest session lifetime any robot grants [s]: a session is not a standing right."""


class _Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


_Positive = Annotated[float, Field(strict=True, gt=0.0, le=1e4, allow_inf_nan=False)]


class TeleopSettings(_Message):
    """A teleoperation session's wave channel (docs/teleop/README.md): the robot's end
    effector is the slave of a remote master, coupled through the scattering transform with
    the Chopra–Spong–Lozano coordination (transmit r = ẋ + λ(x − x₀), x₀ the end effector's
    position on the session's first tick). b and λ must be the master's too."""

    impedance_N_s_m: _Positive = Field(50.0, description="Wave impedance b [N s/m]")
    lam_per_s: Annotated[float, Field(strict=True, ge=0.0, le=100.0, allow_inf_nan=False)] = Field(
        2.0, description="λ [1/s]; 0 is the traditional velocity-wave architecture"
    )
    gain_N_s_m: _Positive = Field(100.0, description="The slave's coordinating gain K_s [N s/m]")
    axes: Literal[1, 3] = Field(
        3, description="3: x, y, z of the end effector; 1: x only (the others free)"
    )
    gap: Literal["hold", "zero"] = Field(
        "hold",
        description="In a tick without a fresh master packet: hold the last wave (within the "
        "energy the master reported sent) or use zero",
    )


class SessionLimits(_Message):
    """Limits of one perturbation session (a remote "virtual human")."""

    max_force_N: Annotated[float, Field(strict=True, gt=0.0, le=200.0, allow_inf_nan=False)] = (
        Field(30.0, description="Largest accepted force norm [N]; larger messages are rejected")
    )
    max_torque_Nm: Annotated[float, Field(strict=True, gt=0.0, le=50.0, allow_inf_nan=False)] = (
        Field(5.0, description="Largest accepted torque norm [N m]; larger messages are rejected")
    )
    energy_budget_J: Annotated[
        float, Field(strict=True, gt=0.0, le=1000.0, allow_inf_nan=False)
    ] = Field(
        20.0,
        description="Positive work the session may do on the robot [J]: a hard bound, the "
        "applied wrench is scaled within the tick so that the work never exceeds it",
    )
    ttl_s: Annotated[
        float, Field(strict=True, gt=0.0, le=MAX_SESSION_TTL_S, allow_inf_nan=False)
    ] = Field(
        600.0,
        description="The session closes itself this long after opening [s]; a robot may cut it "
        "to its own maximum (the grant's limits say what it got)",
    )
    passivity: Literal["off", "observe", "enforce"] = Field(
        "off",
        description="For a client that is a two-port (a virtual spring from a hand, a "
        "teleoperation master), whose wrench messages report the energy its side has put in: "
        "'enforce' lets the session deliver no more energy to the robot than that (a "
        "time-domain passivity observer and controller on the port, which delay and loss only "
        "make more cautious); 'observe' only watches, and the audit fails if the session "
        "delivers more; 'off' (a force source, e.g. a push) is bounded by energy_budget_J "
        "alone. The energy budget holds in every mode",
    )
    teleop: TeleopSettings | None = Field(
        None,
        description="Make this a teleoperation session: its force comes from the wave channel "
        "(master packets on pds/<robot>/teleop/<session>/master, the robot's on …/slave), "
        "clipped to max_force_N; the watchdog, budget and TTL hold as for wrenches",
    )


SealKey = Annotated[
    str,
    Field(
        pattern=PUBLIC_KEY_PATTERN,
        description="An X25519 public key, 32 bytes base64url (pds.protocol.sealing)",
    ),
    AfterValidator(check_public_key),
]


class OpenSession(_Message):
    """Open a perturbation session. The reply's `grant` holds its id and its key sealed to
    `seal_to` (the opener's one-time public key: only the opener reads the key); forces may
    then be put on `grant.wrench_key`, signed with the key."""

    action: Literal["open"] = "open"
    limits: SessionLimits = Field(default_factory=SessionLimits)
    label: SessionLabel = ""
    seal_to: SealKey = Field(
        description="The opener's one-time X25519 public key: the session key comes back "
        "sealed to it, so that nothing on the way can read it"
    )


SessionProof = Annotated[
    str,
    Field(
        pattern=SESSION_KEY_PATTERN,
        description="HMAC-SHA256 of the action, robot and session with the session's key "
        "(pds.protocol.sealing.session_proof): the key proven, never sent",
    ),
]


class _ProvenSessionAction(_Message):
    """An action on one's own session, which proves its key: each subclass names its action
    (a literal, its default) before the session and the proof."""

    action: str
    session: SessionId
    proof: SessionProof

    @classmethod
    def proving(cls, key: str, robot: str, session: str) -> Self:
        """The request on `session` of `robot`, its proof made with the session's `key`."""
        action = cls.model_fields["action"].default
        proof = session_proof(key, action, robot, session)
        return cls(action=action, session=session, proof=proof)


class CloseSession(_ProvenSessionAction):
    """Close a session: its force stops at once."""

    action: Literal["close"] = "close"


class InspectSession(_ProvenSessionAction):
    """The status of one's own session (the reply's `session`)."""

    action: Literal["inspect"] = "inspect"


class ListSessions(_Message):
    """Every open session of the robot, with its id (the operator identity only): the reply's
    `sessions`."""

    action: Literal["list"] = "list"


class RevokeSession(_Message):
    """Close any session by its id, without its key (the operator identity only)."""

    action: Literal["revoke"] = "revoke"
    session: SessionId


SessionRequest = Annotated[
    OpenSession | CloseSession | InspectSession | ListSessions | RevokeSession,
    Field(discriminator="action"),
]


class EmptyRequest(_Message):
    """The body of `status`, `hold` and `resume`: nothing (an empty body or `{}`)."""


class GainsUpdate(_Message):
    """New gains (or a gain schedule) for the running passive-DS task; fields left out keep
    their value.

    The change is passive: the storage it adds (λ_1 V_C with the new λ_1) is paid from the tank,
    waiting up to `SWITCH_WAIT_S` until the tank can pay; otherwise it is refused.
    """

    lambdas_Ns_per_m: (
        Annotated[
            list[Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]],
            Field(min_length=1, max_length=3),
        ]
        | None
    ) = Field(None, description="λ_1..λ_N [N·s/m], or one value for all")
    capacity_J: Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)] | None = Field(
        None, description="Tank capacity s̄ [J]"
    )
    schedule: GainScheduleSpec | None = Field(
        None,
        description="Gains piecewise linear in time since the change or in the distance to the "
        "attractor; λ_1 rises only as fast as the tank can pay",
    )
    contact_force_N: (
        Annotated[float, Field(strict=True, ge=0.0, le=MAX_CONTACT_FORCE_N, allow_inf_nan=False)]
        | None
    ) = Field(
        None,
        description="A contact task's normal force setpoint F_d [N] (docs/contact.md): its work "
        "goes through the tank, so the change needs no payment; within the robot's interaction "
        "bound",
    )


SWITCH_WAIT_S = 5.0
"""How long a task switch or gain change may wait for the tank to afford it [s]."""


class TeleopStatus(_Message):
    """A teleoperation session's channel as the robot's end sees it."""

    origin_m: list[float] | None = Field(
        description="x₀, the end effector's position on the session's first tick (the slave's "
        "q = x − x₀), world [m]; None before it"
    )
    stored_energy_J: float = Field(
        description="The channel's stored energy as this end can compute it (≥ 0: passive) [J]"
    )
    received: int = Field(description="Master packets taken")
    stale: int = Field(description="Of those, older than the newest (energy report only)")
    gaps: int = Field(description="Ticks without a fresh master packet")
    clipped: int = Field(description="Ticks in which the energy bound scaled the wave down")
    clipped_energy_J: float = Field(description="Energy the bound withheld [J]")


class SessionStatus(_Message):
    """One session as anyone may see it: no id, no key."""

    label: str
    identity: str = Field(
        "", description="Who opened it: a Zenoh user, or `rest` (the API's clients)"
    )
    limits: SessionLimits
    messages: int
    rejected: int
    work_J: float = Field(description="Positive work the session's wrench has done [J]")
    remaining_J: float = Field(description="What is left of the energy budget [J]")
    force_N: list[float] = Field(description="Force currently applied, world axes [N]")
    torque_Nm: list[float] = Field(description="Torque currently applied, world axes [N m]")
    state: Literal["active", "silent", "exhausted"]
    expires_in_s: float
    energy_in_J: float = Field(
        0.0, description="The energy the client reports its side has put in (two-port) [J]"
    )
    delivered_J: float = Field(
        0.0,
        description="Net work the session's wrench has done on the robot (what it absorbed "
        "counted negative) [J]",
    )
    passivity_margin_J: float = Field(
        0.0,
        description="energy_in_J − delivered_J: what the session may still deliver (two-port); "
        "below zero, the network made energy",
    )
    passivity_interventions: int = Field(
        0, description="Ticks in which the passivity controller reduced the session's wrench"
    )
    teleop: TeleopStatus | None = Field(None, description="A teleoperation session's channel")


class SessionEntry(_Message):
    """One session as the operator sees it: its id too (never its key)."""

    session: SessionId
    status: SessionStatus


class InteractionStatus(_Message):
    """What the robot's sessions together are doing, against the robot's bounds
    (docs/security.md, "Bounds per robot")."""

    max_force_N: float = Field(description="Bound on the norm of the sessions' summed force [N]")
    max_torque_Nm: float = Field(description="Bound on the norm of their summed torque [N m]")
    energy_window_s: float = Field(description="The energy budgets' rolling window [s]")
    energy_per_window_J: float = Field(description="The robot's budget per window [J]")
    identity_energy_per_window_J: float = Field(description="Each identity's budget [J]")
    session_opens_per_minute: float
    max_session_ttl_s: float
    window_energy_J: float = Field(
        description="Positive work of the summed wrench over the last window [J]"
    )
    identity_window_energy_J: dict[str, float] = Field(
        default_factory=dict, description="The same per identity [J]"
    )
    force_limited_ticks: int = Field(
        0, description="Ticks in which the summed force or torque was scaled to its bound"
    )
    energy_limited_ticks: int = Field(
        0, description="Ticks in which the robot's window budget scaled the sessions"
    )
    identity_limited_ticks: int = Field(
        0, description="Ticks in which an identity's window budget scaled its sessions"
    )


class SessionGrant(_Message):
    """What the opener of a session gets, and nobody else: the capability to use it."""

    session: SessionId
    key: SessionKey
    wrench_key: str = Field(description="Zenoh key to put the session's wrench messages on")
    teleop_master_key: str | None = Field(
        None, description="A teleoperation session: the key to put signed master packets on"
    )
    teleop_slave_key: str | None = Field(
        None, description="A teleoperation session: the key the robot's packets come on"
    )
    label: str
    limits: SessionLimits
    expires_in_s: float


class SealedSessionKey(_Message):
    """A session key sealed to its opener (`pds.protocol.sealing`)."""

    sender: SealKey = Field(description="The controller's one-time X25519 public key")
    sealed: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,200}$")] = Field(
        description="The key, ChaCha20-Poly1305 with its tag, base64url"
    )


class SealedSessionGrant(_Message):
    """What the opener of a session gets over the network: the grant, its key sealed."""

    session: SessionId
    sealed_key: SealedSessionKey
    wrench_key: str = Field(description="Zenoh key to put the session's wrench messages on")
    teleop_master_key: str | None = None
    teleop_slave_key: str | None = None
    label: str
    limits: SessionLimits
    expires_in_s: float

    @classmethod
    def seal(cls, grant: SessionGrant, seal_to: str, robot: str) -> SealedSessionGrant:
        """`grant` with its key sealed to `seal_to` for that session of `robot`."""
        sender, sealed = seal_key(grant.key, seal_to, robot, grant.session)
        fields = grant.model_dump(exclude={"key"})
        return cls(**fields, sealed_key=SealedSessionKey(sender=sender, sealed=sealed))

    def open(self, opener: KeyOpener, robot: str) -> SessionGrant:
        """The grant, its key opened with the `opener` whose public key asked for it;
        `pds.protocol.sealing.SealError` if it was not sealed to it."""
        key = opener.open(self.sealed_key.sender, self.sealed_key.sealed, robot, self.session)
        return SessionGrant(**self.model_dump(exclude={"sealed_key"}), key=key)


class ControllerEvent(BaseModel):
    """One JSON message on `pds/<robot>/events` (a task switch, a refused change, a fault …)."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    type: Annotated[str, Field(min_length=1, max_length=64)]
    robot: Annotated[str, Field(min_length=1, max_length=64)]
    time_s: Annotated[float, Field(allow_inf_nan=False)] = Field(
        description="Controller time [s] (for an event the API made: of the robot's last frame)"
    )
    detail: Annotated[str, Field(max_length=2000)] = ""
    source: Literal["controller", "api"] = Field(
        "controller",
        description="Who made the event: the controller, or the API (controller_up, "
        "controller_lost, from the controller's liveliness)",
    )


class ActiveTask(_Message):
    """The task a controller runs now, gains included (the `active_task` queryable)."""

    robot: str
    task: TaskSpec


class RobotBackendStatus(_Message):
    """What a controller drives (`ControllerStatus.backend`)."""

    kind: Literal["mujoco", "bridge"] = Field(
        description="mujoco: simulated in the controller's process; bridge: a driver process "
        "over the bridge protocol (a real arm's, or pds fake-robot)"
    )
    model: str = Field(description="The robot model's name (e.g. iiwa14)")
    simulated: bool = Field(
        description="Whether the robot is simulated: false for a bridge (the driver may still "
        "be pds fake-robot, which the controller cannot tell from a real arm)"
    )
    problem: str | None = Field(
        None,
        description="Why the robot cannot be driven now (a stale link, a driver that holds or "
        "reports a fault); a resume is refused while there is one",
    )
    link: dict[str, int] = Field(
        default_factory=dict,
        description="A bridge's counters: states, missing, skipped, out_of_order, "
        "stale_ticks, commands, clipped_torque, clipped_rate, restarts, rejected_<reason>",
    )


class ControllerStatus(_Message):
    """What `status` reports."""

    version: Literal[2] = Field(
        COMMAND_VERSION, description="Format version of the command messages"
    )
    robot: str
    mode: Literal["running", "holding", "fault"]
    task: str
    sequence: int
    time_s: float
    tank_J: float
    max_passivity_residual_J: float = Field(
        description="The largest residual W(t) − W(0) − E_supplied(t) since the start [J]"
    )
    max_residual_drawup_J: float = Field(
        0.0,
        description="The largest rise of the residual over any interval since the start [J]: "
        "what the verdict compares with the tolerance",
    )
    passivity_tolerance_J: float
    passive: bool = Field(
        True,
        description="The verdict: drawup within the tolerance, no tank deficit, the tank in "
        "[0, s̄] on every tick",
    )
    verdict_reasons: list[str] = Field(
        default_factory=list, description="Why the verdict failed (empty when passive)"
    )
    rejected_wrenches: int = Field(description="Wrench messages rejected so far")
    rejected_commands: int = Field(
        description="Control requests refused so far (invalid, unauthorised or unaffordable)"
    )
    rejects: dict[str, int] = Field(
        default_factory=dict,
        description="Rejected inputs by reason: oversized, too_deep, not_json, non_finite, "
        "invalid, refused (not now: holding, fault, another change pending), inbox_full, "
        "session_cap, rate_limited, not_operator, bad_key, unknown_session, malformed, "
        "malformed_key, bad_tag, stale_sequence, over_limit, budget_spent, energy_missing, "
        "energy_decreased, internal_error",
    )
    deadline_misses: int
    sessions: list[SessionStatus]
    interaction: InteractionStatus | None = Field(
        None, description="The sessions together, against the robot's bounds"
    )
    pending_change: str | None = Field(
        None, description="A task switch or gain change waiting for the tank, if any"
    )
    fault: str | None = None
    hold_reason: str | None = Field(
        None,
        description="While holding: why (told to hold, started held, or the robot's link "
        "failed, with its reason)",
    )
    backend: RobotBackendStatus | None = Field(None, description="What the controller drives")
    note: str | None = Field(
        None, description="Why the controller started as it did, e.g. restarted after a crash"
    )


class ControlReply(_Message):
    """The answer to every control request."""

    ok: bool
    detail: str | None = None
    status: ControllerStatus | None = None
    grant: SealedSessionGrant | None = Field(
        None,
        description="For an accepted session open only: the session's capability, its key "
        "sealed to the opener",
    )
    session: SessionStatus | None = Field(
        None, description="For an accepted session inspect only: that session's status"
    )
    sessions: list[SessionEntry] | None = Field(
        None, description="For an operator's session list only: every open session"
    )


def as_json(reply: ControlReply) -> bytes:
    """The wire form of a reply."""
    return reply.model_dump_json().encode()


def parse_json_object(payload: bytes, max_bytes: int) -> dict[str, Any]:
    """A request body as a JSON object (empty body = {}), parsed within bounds;
    BoundedJSONError with the reason."""
    if not payload:
        return {}
    value = loads_bounded(payload, max_bytes, MAX_JSON_DEPTH)
    if not isinstance(value, dict):
        raise BoundedJSONError("invalid", f"expected a JSON object, got {type(value).__name__}")
    return value


def parse_request(verb: str, payload: bytes) -> dict[str, Any]:
    """The body of a `verb` request as a JSON object, within that verb's size bound;
    BoundedJSONError (a ValueError) with the reason. The verb's model validates it next."""
    return parse_json_object(payload, MAX_REQUEST_BYTES[verb])

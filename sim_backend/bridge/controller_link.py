"""`BridgeBackend`: the controller's end of the bridge (docs/bridge.md): a real arm, or
`pds fake-robot`, driven by a driver process over UDP.

The backend listens on one UDP port. With a key, it opens only datagrams whose tag is right
(`BridgeEndpoint`); everything else is counted and dropped, and changes nothing. It follows one
driver boot: the first fresh hello names it (its address, boot nonce, joints, period, watchdog
and limits). A hello is fresh when its trailer echoes this controller's boot; one that does
not is answered with a challenge (to its sender only, carrying nothing), and the driver says
hello again. From then on the driver's states pace the controller: each `read_state` waits for
the next state, and each `write_torques` answers it with a command at once. A datagram whose
sequence is not newer than the last one taken from that boot is dropped (a replay, or
overtaken on the way). What it watches, and reports as a reason to hold (`hold_reason`):

- **stale state**: no state for `stale_after_s`; until one comes, `read_state` returns the last
  state again once a period, so the controller goes on ticking (answering, publishing, holding).
  Over the link's first `STARTUP_STATES` states the limit is at least `STARTUP_STALE_S`: both
  processes are still warming up (imports, first allocations, the scheduler placing them), and
  a 5 ms limit put `pds up --fake-robot` in a safe hold at every start;
- **missing and out-of-order states**: a gap in the driver's sequence is counted; a state not
  newer than the last one used is dropped; if the controller fell behind, the newest state
  waiting is used and the older ones are counted as skipped;
- **the driver holding** after it had applied our commands (its watchdog fired: our commands
  do not reach it), a **fault** the driver reports (a power cut, a reflex), or a **restart**
  (a fresh hello from a new boot of the driver, for `RESTART_HOLD_S`).

The controller's side of the limits: every command is clipped to the driver's torque limits
and moves by at most its torque-rate limit × period from the last command sent. A fresh,
authenticated hello that changes the joints, period or limits under a running controller is a
`BackendError` (a fault); without a key no hello can be authenticated, and such a hello is
only counted.
"""

from __future__ import annotations

import select
import socket
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

from pds.protocol.bridge_wire import (
    FAULT_CODES,
    BridgeDatagram,
    BridgeEndpoint,
    Command,
    DriverHello,
    DriverState,
    encode_challenge,
    encode_command,
)
from pds.protocol.state_wire import WireError
from pds.sim_backend.backend import Backend, FloatArray, JointState
from pds.sim_backend.bridge.udp import local_address, waiting_datagrams
from pds.sim_backend.errors import BackendError, BackendInputError

STALE_AFTER_S = 0.005
"""Hold after this long without a state from the driver [s] (five periods at 1 kHz)."""
RESTART_HOLD_S = 0.1
STARTUP_STATES = 500
"""The states (half a second at 1 kHz) over which the stale limit is at least
`STARTUP_STALE_S` (see the module docstring)."""
STARTUP_STALE_S = 0.05
"""After the driver restarts, a reason to hold for this long [s] (the node latches it)."""
LATENCY_SAMPLES = 100_000
"""State-to-command and round-trip samples kept for the report."""
CHALLENGE_INTERVAL_S = 0.01
"""At most one challenge this often [s]: a driver needs one, a flood of replays gets no more."""
RETIRED_BOOTS = 64
"""Driver boots left behind that are remembered, and never followed again (their replays)."""
AUTH_MISMATCH = {
    "rejected_peer_without_auth": "they carry no tag: the driver runs with --no-bridge-auth, "
    "this controller with a key (give both the same --bridge-key, or both --no-bridge-auth)",
    "rejected_peer_with_auth": "they are tagged: the driver has a bridge key, this controller "
    "runs with --no-bridge-auth (give both the same --bridge-key, or both --no-bridge-auth)",
    "rejected_bad_tag": "their tag is wrong: the driver has another key, or they are forged",
}
"""Refusals that mean the two sides do not agree on the key, and what to do."""


class BridgeBackend(Backend):
    """A robot behind the bridge protocol (see the module docstring).

    Args:
        listen: The (host, port) to listen on (port 0: any free one; see `address`).
        key: The bridge's pre-shared key (`protocol.bridge_key`); None: no authentication,
            on a trusted bench only (then anyone who can send to the port can drive).
        stale_after_s: Hold after this long without a state [s].
        clock: Monotonic clock [ns] (the driver's messages carry its own).
    """

    kind = "bridge"
    simulated = False
    paces_itself = True

    def __init__(
        self,
        listen: tuple[str, int],
        *,
        key: bytes | None,
        stale_after_s: float = STALE_AFTER_S,
        clock: Callable[[], int] = time.monotonic_ns,
        startup_states: int = STARTUP_STATES,
    ) -> None:
        self._end = BridgeEndpoint("controller", key)
        self._startup_states = startup_states
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind(listen)
        except OSError as err:
            self._socket.close()
            raise BackendError(f"bridge: cannot listen on {listen[0]}:{listen[1]}: {err}") from err
        self._socket.setblocking(False)
        self._clock = clock
        self._stale_after_ns = round(stale_after_s * 1e9)
        self.hello: DriverHello | None = None
        self._driver: tuple[str, int] | None = None
        self._driver_boot = 0
        self._driver_sequence = 0
        """The last datagram sequence taken from the driver's boot."""
        self._retired_boots: deque[int] = deque(maxlen=RETIRED_BOOTS)
        self._last_challenge_ns: int | None = None
        self._state: DriverState | None = None
        self._state_ns = 0
        self._restarted_ns: int | None = None
        self._new_boot = False
        """A restarted driver's boot was taken, and its first state is still to come."""
        self._fresh = False
        self._command_sequence = 0
        self._last_sent: FloatArray | None = None
        self._step_limits = np.zeros(0)
        self.counters: Counter[str] = Counter()
        """states, missing, skipped, out_of_order, stale_ticks, commands, clipped_torque,
        clipped_rate, restarts, challenges (sent), before_hello (authenticated states that came
        before the driver's fresh hello), and rejects by reason (`rejected_<reason>`; see
        docs/bridge.md)."""
        self.max_rate_Nm_per_s = 0.0
        """The largest |Δτ|/period between two commands sent, on any joint [N·m/s]."""
        self._compute_ns: deque[int] = deque(maxlen=LATENCY_SAMPLES)
        self._round_trip_ns: deque[int] = deque(maxlen=LATENCY_SAMPLES)

    # -- connecting ---------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        return local_address(self._socket)

    @property
    def authenticated(self) -> bool:
        """Whether it takes only datagrams tagged with its key."""
        return self._end.authenticated

    def connect(self, timeout_s: float, say: Callable[[str], None] | None = None) -> DriverHello:
        """Wait for a driver's fresh hello and its first state; the hello. BackendError if none
        comes within `timeout_s`, saying which datagrams it refused if the sides do not agree
        on the key; `say` is told so as soon as the first such datagram comes."""
        deadline = self._clock() + round(timeout_s * 1e9)
        said: set[str] = set()
        while self._state is None:
            now = self._clock()
            if now >= deadline:
                raise BackendError(
                    f"bridge: no driver said hello on {self.address[0]}:{self.address[1]} "
                    f"within {timeout_s:g} s{self._mismatch(said or set(AUTH_MISMATCH))}"
                )
            self._wait_readable(min(deadline - now, 100_000_000))
            self._take_datagrams(self._clock())
            if say is not None:
                for reason in AUTH_MISMATCH.keys() - said:
                    if self.counters[reason]:
                        said.add(reason)
                        say(f"bridge: refusing datagrams{self._mismatch({reason})}")
        assert self.hello is not None
        return self.hello

    def _mismatch(self, reasons: set[str]) -> str:
        """What the refusals for `reasons` so far say, as a clause ("" without any)."""
        found = [
            f"{self.counters[reason]} datagrams refused: {AUTH_MISMATCH[reason]}"
            for reason in AUTH_MISMATCH
            if reason in reasons and self.counters[reason]
        ]
        return "".join(f"; {clause}" for clause in found)

    def close(self) -> None:
        self._socket.close()

    # -- the Backend seam ---------------------------------------------------------------------

    @property
    def dof(self) -> int:
        return self._connected().dof

    @property
    def model_name(self) -> str:
        return self._connected().model

    @property
    def period_s(self) -> float:
        return self._connected().period_us * 1e-6

    def reset(self, q: FloatArray, dq: FloatArray | None = None) -> None:
        raise BackendInputError("bridge: a real arm cannot be placed; it starts where it is")

    def read_state(self) -> JointState:
        """The next state from the driver: waits until a newer one comes or a period past when
        it was due; then the last one again (counted as a stale tick)."""
        hello = self._connected()
        period_ns = hello.period_us * 1000
        previous = self._state
        now = self._clock()
        # A state is due a period after the last; one up to half a period late is waited
        # for. Past that, one tick a period on the last state until one comes.
        late = self._state_ns + period_ns + period_ns // 2
        deadline = late if now < late else now + period_ns
        while True:
            self._take_datagrams(now)
            if self._state is not previous or now >= deadline:
                break
            self._wait_readable(deadline - now)
            now = self._clock()
        self._fresh = self._state is not previous
        if not self._fresh:
            self.counters["stale_ticks"] += 1
        state = self._state
        assert state is not None
        return tuple.__new__(
            JointState,
            (
                state.driver_time_ns * 1e-9,
                state.q,
                state.dq,
                None,
                None,
                None,
                state.external_wrench,  # the driver's estimate, or None
            ),
        )

    def write_torques(self, tau: FloatArray) -> None:
        """Send `tau` to the driver, clipped to its torque limits and its rate limit."""
        hello = self._connected()
        if tau.shape != (hello.dof,) or not np.isfinite(tau).all():
            raise BackendInputError(f"bridge: torque must be {hello.dof} finite values: {tau}")
        bounded = np.clip(tau, -hello.torque_limits, hello.torque_limits)
        if not np.array_equal(bounded, tau):
            self.counters["clipped_torque"] += 1
        previous = self._last_sent
        if previous is not None:
            step = np.clip(bounded - previous, -self._step_limits, self._step_limits)
            limited = previous + step
            if not np.array_equal(limited, bounded):
                self.counters["clipped_rate"] += 1
            rate = float(np.max(np.abs(step))) * 1e6 / hello.period_us
            self.max_rate_Nm_per_s = max(self.max_rate_Nm_per_s, rate)
            bounded = limited
        self._last_sent = bounded
        self._command_sequence += 1
        state = self._state
        assert state is not None and self._driver is not None
        now = self._clock()
        command = Command(self._command_sequence, now, state.sequence, False, bounded)
        datagram = self._end.seal(encode_command(command), self._driver_boot)
        try:
            self._socket.sendto(datagram, self._driver)
        except OSError:
            self.counters["send_failed"] += 1  # the driver is gone: its watchdog holds
        self.counters["commands"] += 1
        if self._fresh:  # a stale tick's command answers an old state: not the tick's time
            self._compute_ns.append(now - self._state_ns)

    def step(self) -> None:
        """Nothing: the arm moves on its own; the next `read_state` waits for it."""

    # -- health -------------------------------------------------------------------------------

    def hold_reason(self) -> str | None:
        """Why the controller must hold now, or None (see the module docstring)."""
        state = self._state
        if state is None:
            return "no state from the driver yet"
        now = self._clock()
        silence = now - self._state_ns
        limit = self._stale_after_ns
        if self.counters["states"] < self._startup_states:
            limit = max(limit, round(STARTUP_STALE_S * 1e9))
        if silence >= limit:
            return f"no state from the driver for {silence / 1e6:.1f} ms (limit {limit / 1e6:g} ms)"
        if state.fault:
            return f"the driver reports a fault: {FAULT_CODES[state.fault]} (code {state.fault})"
        if self._restarted_ns is not None and now - self._restarted_ns < RESTART_HOLD_S * 1e9:
            return "the driver restarted (a new hello)"
        if state.holding and state.applied_command > 0:
            return "the driver holds: its watchdog fired (our commands did not reach it)"
        return None

    def link_counters(self) -> dict[str, int]:
        return dict(self.counters)

    def link_report(self) -> dict[str, object]:
        """What the link did so far: counters, the largest torque rate sent, and the
        state-to-command time (fresh states only) and the round trip (command sent → a state
        that applied it), p50/p99/max [µs]."""
        report: dict[str, object] = {
            "driver": None if self._driver is None else f"{self._driver[0]}:{self._driver[1]}",
            "model": None if self.hello is None else self.hello.model,
            "authenticated": self.authenticated,
            "counters": dict(self.counters),
            "max_rate_Nm_per_s": round(self.max_rate_Nm_per_s, 3),
        }
        for name, samples in (("compute", self._compute_ns), ("round_trip", self._round_trip_ns)):
            if samples:
                values = np.fromiter(samples, float, len(samples)) / 1e3
                p50, p99 = np.percentile(values, (50, 99))
                report[f"{name}_us"] = {
                    "p50": round(float(p50), 1),
                    "p99": round(float(p99), 1),
                    "max": round(float(values.max()), 1),
                }
        return report

    # -- datagrams ----------------------------------------------------------------------------

    def _connected(self) -> DriverHello:
        if self.hello is None:
            raise BackendError("bridge: not connected to a driver (connect first)")
        return self.hello

    def _wait_readable(self, timeout_ns: int) -> None:
        select.select([self._socket], [], [], max(timeout_ns, 0) / 1e9)

    def _take_datagrams(self, now_ns: int) -> None:
        """Read every datagram waiting; keep the newest state."""
        states = 0
        counters = self.counters
        for raw, address in waiting_datagrams(self._socket):
            try:
                datagram = self._end.open(raw)
            except WireError as err:
                counters[f"rejected_{err.reason}"] += 1
                continue
            message = datagram.message
            if isinstance(message, DriverHello):
                self._take_hello(message, datagram, address, now_ns)
            elif not isinstance(message, DriverState):
                counters["rejected_not_a_state"] += 1
            elif self._from_the_driver(datagram, address, now_ns):
                states += self._take_state(message, now_ns)
        if states > 1:
            counters["skipped"] += states - 1  # the controller fell behind: newest used

    def _from_the_driver(
        self, datagram: BridgeDatagram, address: tuple[str, int], now_ns: int
    ) -> bool:
        """Whether `datagram` (opened) comes from the driver boot followed, newer than the
        last one taken from it; if so, it is the last one taken."""
        counters = self.counters
        if datagram.boot != self._driver_boot or address != self._driver:
            if self._driver is None:
                counters["before_hello"] += 1  # the driver's states come before its hello
            else:
                counters["rejected_other_driver"] += 1
            # A driver that is not followed yet (the first one, or one that restarted and
            # whose hello was lost) is told to say hello: a challenge, which carries nothing.
            if datagram.boot not in self._retired_boots:
                self._challenge(address, datagram.boot, now_ns)
            return False
        if datagram.sequence <= self._driver_sequence:
            counters["rejected_old_sequence"] += 1
            return False
        if datagram.peer_boot != self._end.boot:
            counters["rejected_stale_echo"] += 1
            return False
        self._driver_sequence = datagram.sequence
        return True

    def _challenge(self, address: tuple[str, int], boot: int, now_ns: int) -> None:
        last = self._last_challenge_ns
        if last is not None and now_ns - last < CHALLENGE_INTERVAL_S * 1e9:
            return
        self._last_challenge_ns = now_ns
        self.counters["challenges"] += 1
        try:
            self._socket.sendto(self._end.seal(encode_challenge(), boot), address)
        except OSError:
            self.counters["send_failed"] += 1

    def _take_hello(
        self, hello: DriverHello, datagram: BridgeDatagram, address: tuple[str, int], now_ns: int
    ) -> None:
        counters = self.counters
        if datagram.boot in self._retired_boots:
            counters["rejected_retired_boot"] += 1  # a driver boot left behind: a replay
            return
        followed = datagram.boot == self._driver_boot
        if followed and address != self._driver:
            counters["rejected_other_driver"] += 1
            return
        if followed and datagram.sequence <= self._driver_sequence:
            counters["rejected_old_sequence"] += 1
            return
        if datagram.peer_boot != self._end.boot:
            self._challenge(address, datagram.boot, now_ns)  # not fresh: say it again
            return
        known = self.hello
        if followed:
            self._driver_sequence = datagram.sequence
        elif known is not None:
            live = self._state is not None and now_ns - self._state_ns < self._stale_after_ns
            if address != self._driver and live:
                counters["rejected_second_driver"] += 1  # another driver while ours is alive
                return
        if known is not None and not _same_robot(hello, known):
            if not self._end.authenticated:
                # Without a key anyone can say this: a fault would be theirs to cause.
                counters["rejected_changed_robot"] += 1
                return
            raise BackendError(
                "bridge: the driver said hello again with other joints, period or limits; "
                "restart the controller for the new robot"
            )
        if datagram.boot != self._driver_boot:
            if known is not None:
                counters["restarts"] += 1
                self._restarted_ns = now_ns
                self._new_boot = True
                self._retired_boots.append(self._driver_boot)
            self._driver_boot = datagram.boot
            self._driver_sequence = datagram.sequence
            self._driver = address
            self._step_limits = hello.torque_rate_limits * hello.period_us * 1e-6
        self.hello = hello

    def _take_state(self, state: DriverState, now_ns: int) -> bool:
        """Use `state` if it is newer than the last; whether it was used."""
        hello = self.hello
        assert hello is not None
        counters = self.counters
        if state.q.shape != (hello.dof,):
            counters["rejected_wrong_joints"] += 1
            return False
        last = self._state
        if self._new_boot:
            self._new_boot = False  # a restarted driver's sequence starts again
        elif last is not None and state.sequence <= last.sequence:
            counters["out_of_order"] += 1
            return False
        elif last is not None and state.sequence > last.sequence + 1:
            counters["missing"] += state.sequence - last.sequence - 1
        counters["states"] += 1
        applied_ns = state.applied_command_time_ns
        if applied_ns and (last is None or state.applied_command != last.applied_command):
            trip = now_ns - applied_ns
            if 0 <= trip < 10**9:
                self._round_trip_ns.append(trip)
        self._state = state
        self._state_ns = now_ns
        return True


def _same_robot(hello: DriverHello, known: DriverHello) -> bool:
    """Whether `hello` describes the robot of `known`: its joints, period and limits."""
    return (
        hello.dof == known.dof
        and hello.period_us == known.period_us
        and np.array_equal(hello.torque_limits, known.torque_limits)
        and np.array_equal(hello.torque_rate_limits, known.torque_rate_limits)
    )


def parse_endpoint(text: str) -> tuple[str, int]:
    """ "HOST:PORT" as (host, port); ValueError that says what is expected."""
    host, separator, port = text.rpartition(":")
    if not separator or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 127.0.0.1:7447), got {text!r}")
    return host, int(port)

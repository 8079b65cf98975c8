"""`pds bench bridge`: the bridge protocol's round trip on loopback, over UDP and over Zenoh,
to choose its transport by measurement (docs/bridge.md).

Two processes, as a driver and a controller would be: the "driver" (this process) sends a
7-joint state message every millisecond, paced as a 1 kHz loop, and waits for the command
that answers it; the "controller" (`python -m pds.clients.bench.bridge --serve …`, a process
of its own) answers each state at once with a command that names it. The round trip is
measured on the driver's one clock: from sending the state to receiving its command. A command
that does not come within `LOST_AFTER_S` counts as lost.

Figures per transport: round trip p50, p99, p99.9 and max [µs], the share lost, and the share
of periods whose round trip took more than a quarter of the period (250 µs).
"""

from __future__ import annotations

import argparse
import queue
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pds.clients.bench.tick import markdown_table, rows_report, section_heading
from pds.clients.launcher import free_port, launch
from pds.clients.zenoh_session import open_session
from pds.protocol.bridge_wire import (
    Command,
    DriverState,
    decode_bridge,
    encode_command,
    encode_state,
)

PERIOD_S = 0.001
LOST_AFTER_S = 0.005
QUARTER_PERIOD_NS = 250_000
STATE_KEY = "pds/@bridge-bench/state"
COMMAND_KEY = "pds/@bridge-bench/command"
TRANSPORTS = ("udp", "zenoh")
DOF = 7


def _state(sequence: int) -> bytes:
    zeros = np.zeros(DOF)
    return encode_state(
        DriverState(sequence, time.monotonic_ns(), 0, 0, False, 0, zeros, zeros, zeros)
    )


def _answer(message: bytes, sequence: int) -> bytes:
    state = decode_bridge(message)
    assert isinstance(state, DriverState)
    return encode_command(Command(sequence, time.monotonic_ns(), state.sequence, False, state.q))


def serve(transport: str, port: int) -> None:
    """The "controller": answer every state with a command, until killed."""
    sequence = 0
    if transport == "udp":
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind(("127.0.0.1", port))
        print("ready", flush=True)
        while True:
            message, peer = udp.recvfrom(4096)
            sequence += 1
            udp.sendto(_answer(message, sequence), peer)
    session = open_session([f"tcp/127.0.0.1:{port}"], [], None)
    publisher = session.declare_publisher(
        COMMAND_KEY,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )
    states: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    session.declare_subscriber(STATE_KEY, lambda sample: states.put(sample.payload.to_bytes()))
    print("ready", flush=True)
    while True:
        message = states.get()
        sequence += 1
        publisher.put(_answer(message, sequence))


def _round_trips(transport: str, port: int, seconds: float) -> dict[str, Any]:
    periods = round(seconds / PERIOD_S)
    trips = np.full(periods, np.nan)
    if transport == "udp":
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.settimeout(LOST_AFTER_S)
        udp.connect(("127.0.0.1", port))

        def send(message: bytes) -> None:
            udp.send(message)

        def receive() -> bytes | None:
            try:
                return udp.recv(4096)
            except TimeoutError:
                return None

        close = udp.close
    else:
        session = open_session([], [f"tcp/127.0.0.1:{port}"], None, client=True)
        commands: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        session.declare_subscriber(
            COMMAND_KEY, lambda sample: commands.put(sample.payload.to_bytes())
        )
        publisher = session.declare_publisher(
            STATE_KEY,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        time.sleep(0.5)  # the subscriptions reach the other side

        def send(message: bytes) -> None:
            publisher.put(message)

        def receive() -> bytes | None:
            try:
                return commands.get(timeout=LOST_AFTER_S)
            except queue.Empty:
                return None

        close = session.close
    try:
        for _ in range(200):  # warm up
            send(_state(0))
            receive()
        start = time.monotonic()
        for k in range(periods):
            sent = time.perf_counter_ns()
            send(_state(k + 1))
            while (reply := receive()) is not None:
                command = decode_bridge(reply)
                if isinstance(command, Command) and command.state_sequence == k + 1:
                    trips[k] = time.perf_counter_ns() - sent
                    break
            pause = start + (k + 1) * PERIOD_S - time.monotonic()
            if pause > 0:
                time.sleep(pause)
    finally:
        close()
    answered = trips[np.isfinite(trips)]
    p50, p99, p999 = np.percentile(answered, (50, 99, 99.9)) / 1e3
    return {
        "transport": transport,
        "periods": periods,
        "rtt_p50_us": round(float(p50), 1),
        "rtt_p99_us": round(float(p99), 1),
        "rtt_p999_us": round(float(p999), 1),
        "rtt_max_us": round(float(answered.max()) / 1e3, 1),
        "lost_share": round(1.0 - answered.size / periods, 5),
        "over_quarter_period_share": round(float((answered > QUARTER_PERIOD_NS).mean()), 5),
    }


def run_bridge_benchmark(seconds: float = 10.0, record: Path | None = None) -> dict[str, Any]:
    """Both transports, `seconds` each; the figures, appended to `record`."""
    rows = []
    for transport in TRANSPORTS:
        port = free_port()
        server = launch(
            f"bridge {transport} server",
            [
                sys.executable,
                "-m",
                "pds.clients.bench.bridge",
                "--serve",
                transport,
                "--port",
                str(port),
            ],
        )
        try:
            server.wait_for_line("ready")
            rows.append(_round_trips(transport, port, seconds))
        finally:
            server.stop()
    report = rows_report(seconds, rows)
    if record is not None:
        section = section_heading("bridge", report) + (
            "The bridge protocol's round trip on loopback between two processes "
            f"(`clients/bench/bridge.py`): a 7-joint state sent every 1 ms for {seconds:g} s, "
            "answered at once by a command; measured on the sender's clock, lost after 5 ms.\n\n"
            + markdown_table(rows)
        )
        with record.open("a") as stream:
            stream.write(section)
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="the answering side of pds bench bridge")
    parser.add_argument("--serve", choices=TRANSPORTS, required=True)
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args(argv)
    serve(args.serve, args.port)


if __name__ == "__main__":
    main()

"""What the CLIs print for a person (issue 29: raw JSON only, before): `pds state`'s line per
frame on a terminal, and a benchmark's table of figures."""

from __future__ import annotations

import numpy as np

from pds.clients.commands.bench import figures_table
from pds.clients.commands.perturb import state_line
from pds.protocol.state_wire import StateEncoder, decode_state


def _frame(contact: tuple[float, ...]) -> bytes:
    blocks = (
        np.zeros(7),
        np.zeros(7),
        np.zeros(7),
        np.array([0.6, -0.1, 0.22]),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.zeros(6),
        np.zeros(6),
        np.zeros(3),
        np.array([0.6, 0.0, 0.22]),
        (0.1,),
        np.array([2.5, 0, 0, 0, 0, 0, -0.2, 0.01, 1e-4, 0, 0]),
        contact,
    )
    return StateEncoder(7).encode(12345, 12.345, 0, 0, 1, 0, blocks)


def test_a_frame_reads_as_one_line() -> None:
    line = state_line(decode_state(_frame((np.nan,) * 8)))
    assert line.startswith("t    12.345 s  running  x (0.600, -0.100, 0.220) m  0.100 m from x*")
    assert "tank 2.5 J" in line and ": passive" in line and "contact" not in line
    contact = state_line(decode_state(_frame((0, 0, 9.9, 0, 0, 0, 9.9, 10.0))))
    assert contact.endswith("contact 9.9 N measured, 10 N asked")


def test_a_benchmark_prints_its_figures_as_a_table() -> None:
    text = figures_table({"tick_p50_us": 41.2, "machine": {"cores": 2, "cpu": "x"}})
    assert text.splitlines() == [
        f"{'tick_p50_us':<44} 41.2",
        f"{'machine.cores':<44} 2",
        f"{'machine.cpu':<44} x",
    ]


def test_a_zenoh_error_loses_its_rust_source_location() -> None:
    from pds.clients.sdk.zenoh_session import zenoh_reason

    raw = (
        "Unable to connect to any of [tcp/127.0.0.1:1]! at /root/.cargo/git/checkouts/"
        "zenoh-cc237f2570fab813/5e25ba6/zenoh/src/net/runtime/orchestrator.rs:388."
    )
    assert zenoh_reason(Exception(raw)) == "Unable to connect to any of [tcp/127.0.0.1:1]!"
    assert zenoh_reason(Exception("")) == "Exception"

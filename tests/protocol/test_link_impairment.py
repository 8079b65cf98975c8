"""The seeded network model: same seed, same fate; its counts and percentiles say what it did."""

import numpy as np
import pytest

from pds.protocol.link_impairment import STREAMS_KEPT, DelayLine, ImpairmentSpec, LinkImpairment


def _fates(spec: ImpairmentSpec, seed: int, count: int = 2000) -> list[float | None]:
    link = LinkImpairment(spec, seed)
    return [link.arrival_s(0.001 * i) for i in range(count)]


def test_same_seed_gives_the_same_fate_to_every_message():
    spec = ImpairmentSpec(delay_s=0.1, jitter_s=0.02, loss=0.1)
    assert _fates(spec, 7) == _fates(spec, 7)
    assert _fates(spec, 7) != _fates(spec, 8)


def test_a_perfect_link_delivers_everything_at_once():
    link = LinkImpairment(ImpairmentSpec())
    assert [link.arrival_s(t) for t in (0.0, 0.5, 1.0)] == [0.0, 0.5, 1.0]
    report = link.report()
    assert (report.sent, report.delivered, report.dropped, report.reordered) == (3, 3, 0, 0)
    assert report.delay_max_ms == 0.0


def test_loss_and_delay_match_the_spec_and_the_report_counts_them():
    # Reordering on: every delay is its own draw (kept in order, a message also waits behind
    # the one before it, which lifts the median: 161 ms here).
    spec = ImpairmentSpec(delay_s=0.15, jitter_s=0.01, loss=0.2, reorder=True)
    link = LinkImpairment(spec, seed=3)
    arrivals = [link.arrival_s(0.001 * i) for i in range(20_000)]
    dropped = sum(a is None for a in arrivals)
    report = link.report()
    assert report.sent == 20_000
    assert report.dropped == dropped
    assert report.delivered == 20_000 - dropped
    assert dropped / 20_000 == pytest.approx(0.2, abs=0.01)
    assert report.delay_p50_ms == pytest.approx(150.0, abs=0.5)
    # The normal's 95th percentile is 1.645 standard deviations above the mean.
    assert report.delay_p95_ms == pytest.approx(150.0 + 16.45, abs=1.0)


def test_by_default_jitter_keeps_the_order_and_the_reorder_option_lets_messages_overtake():
    spec = ImpairmentSpec(delay_s=0.05, jitter_s=0.03)
    assert spec.reorder is False
    ordered = _fates(spec, 1)
    raw = _fates(spec._replace(reorder=True), 1)  # the same draws, each arrival its own
    assert all(np.diff(ordered) >= 0.0)
    # arrival_k = max(its own, arrival_(k-1)): a message waits behind an earlier, later one.
    expected = np.maximum.accumulate(raw)
    assert np.array_equal(ordered, expected)
    kept, reordering = LinkImpairment(spec, 1), LinkImpairment(spec._replace(reorder=True), 1)
    for i in range(2000):
        kept.arrival_s(0.001 * i)
        reordering.arrival_s(0.001 * i)
    assert kept.report().reordered == 0
    # 1 kHz with a 30 ms spread: most messages overtake an earlier one.
    assert reordering.report().reordered > 0.5 * 2000


def test_each_stream_keeps_its_own_order_and_streams_do_not_hold_each_other_back():
    link = LinkImpairment(ImpairmentSpec(delay_s=0.05, jitter_s=0.03), seed=4)
    streams = ["state" if i % 2 else "events" for i in range(2000)]
    arrivals = np.array([link.arrival_s(0.001 * i, s) for i, s in enumerate(streams)])
    for stream in ("state", "events"):
        assert (np.diff(arrivals[np.array(streams) == stream]) >= 0.0).all()
    assert link.report().reordered == 0
    # Across streams a message may arrive first: each waits only behind its own stream.
    assert (np.diff(arrivals) < 0.0).any()


def test_the_streams_a_link_remembers_are_bounded_by_those_still_in_flight():
    link = LinkImpairment(ImpairmentSpec(delay_s=0.01), seed=0)
    for i in range(100_000):  # a new stream every message, as made-up keys would be
        link.arrival_s(0.001 * i, f"pds/arm1/wrench/{i}")
    # 10 ms in flight at 1 kHz: about 10 streams constrain the next message; at most twice the
    # table at its last sweep, and never beyond the sweep's threshold by more than that.
    assert len(link._latest_arrival_s) <= 2 * STREAMS_KEPT


def test_delay_line_hands_items_over_in_order_of_arrival():
    spec = ImpairmentSpec(delay_s=0.1, jitter_s=0.05, reorder=True)
    line: DelayLine[int] = DelayLine(spec, seed=2)
    sent = [i for i in range(500) if line.send(0.001 * i, i)]
    received: list[int] = []
    for step in range(2000):
        received += line.receive(0.001 * step)
    assert sorted(received) == sent
    assert received != sent  # jitter reordered some
    assert line.in_flight == 0


def test_a_spec_change_applies_to_messages_sent_after_it():
    link = LinkImpairment(ImpairmentSpec(delay_s=0.1))
    first = link.arrival_s(0.0)
    link.spec = ImpairmentSpec(delay_s=0.3)
    assert (first, link.arrival_s(1.0)) == (pytest.approx(0.1), pytest.approx(1.3))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (ImpairmentSpec(delay_s=-0.1), "delay_s: expected 0 to 10 s"),
        (ImpairmentSpec(jitter_s=float("nan")), "jitter_s: expected a finite number"),
        (ImpairmentSpec(delay_s=11.0), "delay_s: expected 0 to 10 s"),
        (ImpairmentSpec(loss=1.5), "loss: expected a probability in [0, 1]"),
    ],
)
def test_a_bad_spec_is_refused_with_what_is_accepted(spec, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        LinkImpairment(spec)

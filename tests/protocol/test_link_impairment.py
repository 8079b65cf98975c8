"""The seeded network model: same seed, same fate; its counts and percentiles say what it did."""

import numpy as np
import pytest

from pds.protocol.link_impairment import DelayLine, ImpairmentSpec, LinkImpairment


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
    link = LinkImpairment(ImpairmentSpec(delay_s=0.15, jitter_s=0.01, loss=0.2), seed=3)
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


def test_without_reordering_no_message_overtakes_an_earlier_one():
    spec = ImpairmentSpec(delay_s=0.05, jitter_s=0.03, reorder=False)
    arrivals = [a for a in _fates(spec, 1) if a is not None]
    assert all(np.diff(arrivals) >= 0.0)
    reordering = LinkImpairment(spec._replace(reorder=True), seed=1)
    overtaken = [reordering.arrival_s(0.001 * i) for i in range(2000)]
    assert any(np.diff([a for a in overtaken if a is not None]) < 0.0)
    assert reordering.report().reordered > 0


def test_delay_line_hands_items_over_in_order_of_arrival():
    line: DelayLine[int] = DelayLine(ImpairmentSpec(delay_s=0.1, jitter_s=0.05), seed=2)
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

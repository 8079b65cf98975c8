"""The queue of task switches, gain changes and resumes, on a fake clock."""

from __future__ import annotations

from pds.server.control.change_queue import ChangeQueue


def test_a_change_waits_for_its_time_then_for_its_deadline() -> None:
    queue: ChangeQueue[str] = ChangeQueue(wait_s=2.0)
    queue.submit("switch", not_before_s=1.0)
    assert queue.due(0.5) is None and queue.pending is None and len(queue) == 1
    assert queue.due(1.0) == "switch" == queue.pending
    assert queue.expired(2.999) is None  # the deadline runs from when it became pending
    assert queue.due(2.5) == "switch"
    assert queue.expired(3.0) == "switch"
    assert queue.pending is None and len(queue) == 0


def test_one_change_is_pending_at_a_time_and_the_next_one_waits_for_it() -> None:
    queue: ChangeQueue[str] = ChangeQueue(wait_s=2.0)
    queue.submit("first")
    queue.submit("second")
    assert queue.due(0.0) == "first" and queue.first == "first"
    # The second one's wait does not run while the first one is pending.
    assert queue.due(10.0) == "first"
    queue.made()
    assert queue.first == "second" and queue.pending is None
    assert queue.due(11.0) == "second"
    assert queue.expired(12.9) is None
    assert queue.expired(13.0) == "second"


def test_cancel_and_clear() -> None:
    queue: ChangeQueue[str] = ChangeQueue(wait_s=2.0)
    for change in ("a", "b", "c"):
        queue.submit(change)
    assert queue.due(0.0) == "a"
    assert queue.cancel_pending() == "a" and queue.cancel_pending() is None
    assert queue.due(0.0) == "b"
    assert queue.clear() == ["b", "c"]
    assert len(queue) == 0 and queue.first is None and queue.due(5.0) is None

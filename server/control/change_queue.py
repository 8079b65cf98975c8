"""The queue of task switches, gain changes and resumes waiting to be made.

One change is pending at a time. It becomes pending once its time has come and the change
before it is done; from then on it has `wait_s` for the tank to afford it, and is refused at
its deadline. Times are the controller's clock [s], passed in by the caller (so the queue is
tested with a fake clock). Changes may be submitted from another thread (the node's builder):
`submit` only appends to a deque; everything else belongs to the tick's thread.
"""

from __future__ import annotations

from collections import deque
from typing import Generic, NamedTuple, TypeVar

T = TypeVar("T")


class _Waiting(NamedTuple, Generic[T]):
    change: T
    not_before_s: float


class ChangeQueue(Generic[T]):
    """Changes in submission order, one pending at a time, each with a deadline."""

    def __init__(self, wait_s: float) -> None:
        self.wait_s = wait_s
        self._waiting: deque[_Waiting[T]] = deque()
        self._pending: T | None = None
        self._deadline_s = float("inf")

    def submit(self, change: T, not_before_s: float = float("-inf")) -> None:
        """Queue `change`, to be made no earlier than `not_before_s`."""
        self._waiting.append(_Waiting(change, not_before_s))

    def __len__(self) -> int:
        return len(self._waiting) + (self._pending is not None)

    @property
    def pending(self) -> T | None:
        """The change being tried now, if any."""
        return self._pending

    @property
    def first(self) -> T | None:
        """The pending change, else the next waiting one."""
        if self._pending is not None:
            return self._pending
        return self._waiting[0].change if self._waiting else None

    def due(self, now_s: float) -> T | None:
        """The change to try at `now_s`: the pending one, or the next whose time has come
        (its deadline starts now)."""
        if self._pending is None and self._waiting and self._waiting[0].not_before_s <= now_s:
            self._pending = self._waiting.popleft().change
            self._deadline_s = now_s + self.wait_s
        return self._pending

    def made(self) -> None:
        """The pending change was made."""
        self._pending = None

    def expired(self, now_s: float) -> T | None:
        """The pending change, taken off the queue, if its deadline has passed at `now_s`."""
        if self._pending is None or now_s < self._deadline_s:
            return None
        change, self._pending = self._pending, None
        return change

    def cancel_pending(self) -> T | None:
        """Take the pending change off the queue (a hold, a fault)."""
        change, self._pending = self._pending, None
        return change

    def clear(self) -> list[T]:
        """Take every change off the queue, pending first."""
        changes = [] if self._pending is None else [self._pending]
        self._pending = None
        while self._waiting:
            changes.append(self._waiting.popleft().change)
        return changes

"""The search both calibrations of the plate experiment use: the smallest value of a parameter
that passes a monotone test (λ_1 that starts the arm, B's k that reaches the final point), by
a doubling grid from a start until one passes, then bisection between the last that failed and
the first that passed."""

from __future__ import annotations

from collections.abc import Callable


class SearchRangeError(RuntimeError):
    """The grid's range does not bracket the answer: `start` already passes, or `end` fails.

    Attributes:
        value: The value that did it.
        passed: Whether it passed (True: `start` passed; False: `end` failed).
    """

    def __init__(self, value: float, passed: bool) -> None:
        super().__init__(f"{value:g} {'already passes' if passed else 'does not pass'}")
        self.value = value
        self.passed = passed


def smallest_passing(
    passes: Callable[[float], bool], start: float, end: float, resolution: float
) -> tuple[float, float]:
    """(the smallest value tried that passed, the largest that did not), the bracket narrower
    than `resolution` relative to its upper end; `passes` is called once per value tried.

    Raises:
        SearchRangeError: `start` passes, or the grid passes `end` without a value that does.
    """
    below, above = 0.0, start
    while not passes(above):
        below, above = above, 2.0 * above
        if above > end:
            raise SearchRangeError(end, passed=False)
    if below == 0.0:
        raise SearchRangeError(start, passed=True)
    while above - below > resolution * above:
        middle = 0.5 * (below + above)
        if passes(middle):
            above = middle
        else:
            below = middle
    return above, below

"""The calibrations' search: the smallest passing value, bracketed to the resolution; a range
that does not bracket it is refused, either way."""

from __future__ import annotations

import pytest

from pds.server.experiments.bracket_search import SearchRangeError, smallest_passing


def test_the_bracket_holds_the_threshold_to_the_resolution() -> None:
    tried: list[float] = []

    def passes(value: float) -> bool:
        tried.append(value)
        return value >= 7.3

    above, below = smallest_passing(passes, 0.25, 256.0, 0.01)
    assert below < 7.3 <= above and above - below <= 0.01 * above
    assert tried[:6] == [0.25, 0.5, 1.0, 2.0, 4.0, 8.0]


def test_a_range_that_does_not_bracket_is_refused() -> None:
    with pytest.raises(SearchRangeError) as too_low:
        smallest_passing(lambda value: value > 1e6, 0.25, 256.0, 0.01)
    assert (too_low.value.value, too_low.value.passed) == (256.0, False)
    with pytest.raises(SearchRangeError) as too_high:
        smallest_passing(lambda value: True, 0.25, 256.0, 0.01)
    assert (too_high.value.value, too_high.value.passed) == (0.25, True)

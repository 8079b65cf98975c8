"""The fifth-order smooth step the paper uses to switch the tank's energy flows."""

from __future__ import annotations


def smooth_step(r: float) -> float:
    """S(r) = 10r³ − 15r⁴ + 6r⁵ on [0, 1], 0 below, 1 above.

    C² continuous: S(0) = 0, S(1) = 1, S' and S'' vanish at both ends.
    """
    if r <= 0.0:
        return 0.0
    if r >= 1.0:
        return 1.0
    return r * r * r * (10.0 + r * (-15.0 + 6.0 * r))

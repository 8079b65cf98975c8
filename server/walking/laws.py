"""The talk's walking laws, on the compass gait (Spong & Bullo; the talk's "Passivity Based
Control" of walking).

**Controlled symmetry** (`symmetry`). Changing the slope from γ_0 to γ is the group action
Φ(q) = q + (γ − γ_0)(1, 1): it rotates the walker about its stance foot, and leaves the
kinetic energy, the guard (in slope-relative coordinates) and the impact map unchanged. The law

    u_A = ∂/∂q (V(q) − V(Φ(q))) = G(q) − G(Φ(q))

makes the walker on slope γ obey the passive walker's equations on slope γ_0 in the
coordinates Φ(q): it walks on γ with the passive gait of γ_0, and the passive gait's basin of
attraction maps onto the controlled one. It needs a generalised force on both absolute angles:
a stance-ankle torque with the hip's, the full actuation the theorem assumes.

**Total energy shaping** (`energy_shaping`). With E∘Φ = K(q, q̇) + V(Φ(q)), the energy the
walker would have on slope γ_0 (V relative to the stance foot), and E_ref the passive gait's
(constant along its cycle), the storage S = ½ (E∘Φ − E_ref)² has, under u = u_A + ū,
Ṡ = (E∘Φ − E_ref) q̇ᵀ ū: y = q̇ (E∘Φ − E_ref) is a passive output, and ū = −k y gives

    Ṡ = −k ‖q̇‖² (E∘Φ − E_ref)² = −2 k ‖q̇‖² S

within a step. (The talk writes Ṡ = −k‖q̇‖²S, a factor 2 short with its own S.) At a strike
S jumps; it converges when it falls from strike to strike.
"""

from __future__ import annotations

import numpy as np

from pds.server.walking.compass_gait import CompassGait, FloatArray
from pds.server.walking.hybrid import Control


def slope_shift(state: FloatArray, slope_rad: FloatArray, passive_slope_rad: float) -> FloatArray:
    """Φ(q) for each walker: its angles as if its ground had the passive gait's slope."""
    shift = (np.asarray(slope_rad) - passive_slope_rad)[..., None]
    result: FloatArray = state[..., :2] + shift
    return result


def symmetry(model: CompassGait, passive_slope_rad: float) -> Control:
    """u_A: the walker on any slope walks as the passive one on `passive_slope_rad`."""

    def law(state: FloatArray, slope_rad: FloatArray) -> FloatArray:
        shifted = slope_shift(state, slope_rad, passive_slope_rad)
        result: FloatArray = model.gravity(state[..., :2]) - model.gravity(shifted)
        return result

    return law


def shaped_energy(
    model: CompassGait, state: FloatArray, slope_rad: FloatArray, passive_slope_rad: float
) -> FloatArray:
    """E∘Φ: the kinetic energy and the potential on the passive gait's slope [J]."""
    q, dq = state[..., :2], state[..., 2:]
    shifted = slope_shift(state, slope_rad, passive_slope_rad)
    result: FloatArray = model.kinetic(q, dq) + model.potential(shifted)
    return result


def energy_shaping(
    model: CompassGait, passive_slope_rad: float, reference_J: float, gain: float
) -> Control:
    """u_A + ū with ū = −k q̇ (E∘Φ − E_ref), k = `gain` [1/(J·s)]."""
    symmetric = symmetry(model, passive_slope_rad)

    def law(state: FloatArray, slope_rad: FloatArray) -> FloatArray:
        error = shaped_energy(model, state, slope_rad, passive_slope_rad) - reference_J
        result: FloatArray = symmetric(state, slope_rad) - gain * state[..., 2:] * error[..., None]
        return result

    return law

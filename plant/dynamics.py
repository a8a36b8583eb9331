"""Ideal longitudinal vehicle dynamics (paper eqs. 1-2), exact for a command held over one step."""

from __future__ import annotations


def integrate(x: float, v: float, u: float, T: float) -> tuple[float, float]:
    """State after one step of length T with constant acceleration u: x' = x + T v + T^2/2 u, v' = v + T u."""
    return x + T * v + 0.5 * T * T * u, v + T * u

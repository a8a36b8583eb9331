"""Ideal longitudinal vehicle dynamics (paper eqs. 1-2), exact for a command held over one step."""

from __future__ import annotations


def integrate(x: float, v: float, u: float, T: float) -> tuple[float, float]:
    """State after one step of length T with constant acceleration u: x' = x + T v + T^2/2 u, v' = v + T u."""
    return x + T * v + 0.5 * T * T * u, v + T * u


def integrate_forward(x: float, v: float, u: float, T: float) -> tuple[float, float]:
    """:func:`integrate`, but a braking vehicle stops at standstill instead of rolling backwards:
    if v + T u < 0 it stops after t* = -v/u < T, at x + v^2 / (2 |u|), and stays at v = 0."""
    v1 = v + T * u
    if v1 >= 0.0:
        return x + T * v + 0.5 * T * T * u, v1
    return (x - 0.5 * v * v / u, 0.0) if v > 0.0 else (x, 0.0)

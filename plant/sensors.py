"""What the plant's sensors report to ECU i: radar to vehicle i-1 and the ego state."""

from __future__ import annotations


def radar(x_pred: float, v_pred: float, x_ego: float, v_ego: float, vehicle_length: float) -> tuple[float, float]:
    """Radar range (bumper-to-bumper gap, m) and range rate (v_{i-1} - v_i, m/s).

    Positions are front-bumper positions; the predecessor's rear bumper is at x_pred - length.
    """
    return x_pred - x_ego - vehicle_length, v_pred - v_ego

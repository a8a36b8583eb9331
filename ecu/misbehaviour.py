"""Misbehaviour detection: follower i checks what its predecessor's BSMs say against its own radar.

Authentication (SecOC) proves who sent a frame, not that it is true: an insider (a compromised
ECU i-1 with its own key) can report a false acceleration or position (Amoozadeh et al. 2015,
message falsification).  The radar measures vehicle i-1 independently, so two plausibility
checks hold for an honest predecessor, whatever the channel does (DESIGN section 3's step: the
BSM received at step k is i-1's of step k-1, and the ego frame of step k reports the acceleration
applied over step k-1):

* **position**: x_{i-1}(k-1) = x_i(k-1) + length + range(k-1), the BSM's position against the
  own position plus the radar's bumper gap; residual r_x = x_bsm - x_i - length - range;
* **acceleration**: range_rate(k) - range_rate(k-1) = T (a_{i-1}(k-1) - a_i(k-1)) (forward
  Euler of the plant, plant/dynamics.py), with a_{i-1}(k-1) the BSM's Accel (its command,
  which the plant applies) and a_i(k-1) the own applied acceleration; residual
  r_a = accel_bsm - a_i - (range_rate(k) - range_rate(k-1)) / T.

Both residuals are exact up to the DBC's quantisation in a fault-free run: 0.01 m for positions
and ranges, 0.01 m/s for range rate, whose difference over one step is up to 0.2 m/s^2 but
telescopes over consecutive steps, so the mean of r_a over a window of W steps is within
about 0.02 / (W T) m/s^2.  A predecessor is **distrusted** when |r_x| exceeds ``position_tol_m``
or the window's mean r_a exceeds ``accel_tol_mps2`` in magnitude, or the window's mean |r_a|
exceeds twice it (a lie that alternates in sign, +a, -a, ..., keeps the signed mean near 0
while every BSM is off by a; an honest step's |r_a| is quantisation only, at most about
0.1 m/s^2, so the second test adds no false alarm); it is trusted again after
``recover_steps`` consecutive consistent steps.  Only hop 1 can be checked (the radar sees
i-1, not i-2).  Pure and deterministic: no I/O, no clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

#: the window's mean |r_a| may reach this many times ``accel_tol_mps2`` (module docstring)
ABS_FACTOR = 2.0


@dataclass(frozen=True)
class DetectorParams:
    T: float = 0.1  # step, s
    vehicle_length: float = 5.0  # m: the radar measures the bumper gap
    window: int = 10  # steps over which the acceleration residual is averaged
    position_tol_m: float = 1.0
    accel_tol_mps2: float = 0.5
    recover_steps: int = 20  # consecutive consistent steps before a distrusted predecessor is trusted

    def __post_init__(self) -> None:
        if not self.T > 0 or self.window < 1 or self.recover_steps < 1:
            raise ValueError("T must be > 0, window and recover_steps >= 1")
        if not (self.position_tol_m > 0 and self.accel_tol_mps2 > 0):
            raise ValueError("the tolerances must be > 0")


@dataclass(frozen=True, slots=True)
class Verdict:
    trusted: bool
    changed: bool  # trust was lost or regained at this step
    r_x: float | None  # position residual of step k-1, m (None: no BSM of step k-1)
    r_a: float | None  # the window's mean acceleration residual, m/s^2 (None: too few steps)


class MisbehaviourDetector:
    """Follower i's check of predecessor i-1 (one per ECU)."""

    def __init__(self, params: DetectorParams) -> None:
        self.p = params
        self._last: tuple[int, float, float, float] | None = None  # (k, range, range rate, x_i) of the last step
        self._ra: deque[float] = deque(maxlen=params.window)
        self._abs: deque[float] = deque(maxlen=params.window)  # |r_a| of the same steps
        self.trusted = True
        self._good = 0  # consecutive consistent steps while distrusted

    def reset(self) -> None:
        """Forget the history (the ECU lost its sensors or restarted); trust is kept."""
        self._last = None
        self._ra.clear()
        self._abs.clear()

    def observe(self, k: int, radar: tuple[float, float] | None, x: float | None, a_prev: float | None,
                bsm: tuple[float, float] | None) -> Verdict:
        """Step k: the radar's (range, range rate) of step k, the own position x_i(k), the own
        acceleration applied over step k-1 (``PLANT_Ego.Accel``) and the BSM of i-1 of step k-1
        received for this step ((position, acceleration), or None)."""
        p, last = self.p, self._last
        r_x: float | None = None
        if bsm is not None and last is not None and last[0] == k - 1:
            _, rng0, rate0, x0 = last
            r_x = bsm[0] - x0 - p.vehicle_length - rng0
            if radar is not None and a_prev is not None:
                r_a = bsm[1] - a_prev - (radar[1] - rate0) / p.T
                self._ra.append(r_a)
                self._abs.append(abs(r_a))
        # (nothing to compare this step: the window keeps what it had)
        self._last = (k, radar[0], radar[1], x) if radar is not None and x is not None else None
        mean = sum(self._ra) / len(self._ra) if len(self._ra) == p.window else None
        bad = (r_x is not None and abs(r_x) > p.position_tol_m) or (mean is not None and (
            abs(mean) > p.accel_tol_mps2 or sum(self._abs) / p.window > ABS_FACTOR * p.accel_tol_mps2))
        changed = False
        if self.trusted and bad:
            self.trusted, self._good, changed = False, 0, True
        elif not self.trusted:
            consistent = not bad and (r_x is not None or mean is not None)
            self._good = self._good + 1 if consistent else 0
            if self._good >= p.recover_steps:
                self.trusted, changed = True, True
        return Verdict(self.trusted, changed, r_x, mean)

"""Replay of a recorded leader: the NGSIM I-80 speed profile (scenarios/data/)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus.errors import ConfigError


class ProfileError(ConfigError, ValueError):
    """The leader profile file is missing or malformed."""


@dataclass(frozen=True)
class LeaderProfile:
    """Leader position and speed sampled at a fixed step ``dt``.

    The leader's command over step k is u0(k) = (v[k+1] - v[k]) / dt.  With the
    profile's trapezoidal x (x[k+1] = x[k] + dt (v[k] + v[k+1]) / 2) this is exactly
    the ideal dynamics of eqs. (1)-(2), so the leader obeys the same plant model as
    the followers.  (The file's own a_mps2 column is a central difference and is
    not used for control.)
    """

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    dt: float
    #: leading samples that are a synthetic lead-in, not recorded data (see with_lead_in)
    lead_in_steps: int = 0

    @classmethod
    def load(cls, path: str | Path) -> LeaderProfile:
        path = Path(path)
        try:
            with path.open(newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as exc:
            raise ProfileError(f"{path}: cannot read leader profile ({exc.strerror})") from None
        if not rows or not {"t_s", "x_m", "v_mps"} <= set(rows[0]):
            raise ProfileError(f"{path}: leader profile needs columns t_s, x_m, v_mps")
        try:
            t = np.array([float(r["t_s"]) for r in rows])
            x = np.array([float(r["x_m"]) for r in rows])
            v = np.array([float(r["v_mps"]) for r in rows])
        except (TypeError, ValueError):
            raise ProfileError(f"{path}: leader profile has a non-numeric value") from None
        if len(t) < 2:
            raise ProfileError(f"{path}: leader profile needs at least 2 samples")
        steps = np.diff(t)
        dt = float(np.median(steps))
        if dt <= 0 or np.max(np.abs(steps - dt)) > 1e-6:
            raise ProfileError(f"{path}: leader profile must be sampled at a fixed step")
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ProfileError(f"{path}: leader speeds must be finite and >= 0")
        return cls(t=t, x=x - x[0], v=v, dt=round(dt, 9))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def commands(self) -> np.ndarray:
        """u0(k) for k = 0 .. len-2 (see the class docstring)."""
        return np.diff(self.v) / self.dt

    def with_lead_in(self, from_speed: float, duration: float) -> LeaderProfile:
        """This profile behind a synthetic lead-in of ``duration`` s (a whole number of steps).

        The lead-in speed is a raised-cosine blend v(t) = v_r + (from_speed - v_r)(1 + cos(pi t/D))/2,
        t = 0 .. D, from ``from_speed`` to the recorded first speed v_r, with zero acceleration at
        both ends; its last sample is the recorded first sample, which follows with every recorded
        speed unchanged.  Positions: the trapezoid rule over the lead-in, the recorded x after it.
        """
        n = int(round(duration / self.dt))
        if n < 1 or abs(n * self.dt - duration) > 1e-9:
            raise ProfileError(f"lead-in duration {duration} s is not a positive whole number of steps of {self.dt} s")
        v_r = float(self.v[0])
        lead = v_r + (from_speed - v_r) * 0.5 * (1.0 + np.cos(np.pi * np.arange(n) / n))
        x_lead = np.concatenate(([0.0], np.cumsum(self.dt * (lead[:-1] + lead[1:]) / 2)))
        x_join = x_lead[-1] + self.dt * (lead[-1] + v_r) / 2
        v = np.concatenate((lead, self.v))
        x = np.concatenate((x_lead, x_join + self.x))
        return LeaderProfile(t=np.arange(len(v)) * self.dt, x=x, v=v, dt=self.dt, lead_in_steps=n)

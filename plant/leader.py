"""Replay of a recorded leader: the NGSIM I-80 speed profile (scenarios/data/)."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus.errors import ConfigError
from bus.files import read_bounded_text


class ProfileError(ConfigError, ValueError):
    """The leader profile file is missing or malformed."""


#: a profile of a day at 10 Hz is ~30 MB; anything larger is not a speed profile
MAX_PROFILE_BYTES = 64 << 20
#: samples at most: a day at 10 Hz (the NGSIM profile has 2,401)
MAX_SAMPLES = 1_000_000
#: road-vehicle speeds, m/s (the scenario's bound on every speed, README "Scenarios")
MAX_SPEED_MPS = 70.0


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
        text = read_bounded_text(path, MAX_PROFILE_BYTES, "leader profile", ProfileError)
        if "\0" in text:
            raise ProfileError(f"{path}: leader profile contains NUL bytes: not a CSV file")
        try:
            reader = csv.DictReader(io.StringIO(text, newline=""))
            rows = []
            for r in reader:
                rows.append(r)
                if len(rows) > MAX_SAMPLES:
                    raise ProfileError(f"{path}: leader profile has more than {MAX_SAMPLES} samples")
        except csv.Error as exc:
            raise ProfileError(f"{path}: leader profile is not a valid CSV file (line {reader.line_num}: "
                               f"{' '.join(str(exc).split())[:80]})") from None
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
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
            raise ProfileError(f"{path}: leader profile times and positions must be finite")
        steps = np.diff(t)
        dt = float(np.median(steps))
        if not dt > 0 or np.max(np.abs(steps - dt)) > 1e-6:
            raise ProfileError(f"{path}: leader profile must be sampled at a fixed step")
        if not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v > MAX_SPEED_MPS):
            raise ProfileError(f"{path}: leader speeds must be finite and in 0..{MAX_SPEED_MPS:g} m/s")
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

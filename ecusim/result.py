"""A run's result: the plant's :class:`plant.record.Recording` and the scenario that produced it."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ecusim.scenario import Scenario
from plant.record import Recording


@dataclass
class RunResult(Recording):
    """Everything a run produced, indexed [step k, vehicle i] (vehicle 0 = leader)."""

    scenario: Scenario = field(kw_only=True)

    @classmethod
    def of(cls, sc: Scenario, rec: Recording) -> RunResult:
        return cls(scenario=sc, **{f.name: getattr(rec, f.name) for f in fields(Recording)})

    @property
    def followers(self) -> int:
        return int(self.x.shape[1]) - 1

    def spacing_error(self) -> np.ndarray:
        """e_i = x_{i-1} - x_i - L - h v_i (eq. 5; h = h_d, or a plug-in's headway); column 0 (leader) is 0."""
        c = self.scenario.controller
        e = np.zeros_like(self.x)
        e[:, 1:] = self.x[:, :-1] - self.x[:, 1:] - c.L - c.headway * self.v[:, 1:]
        return e

    def speed_error(self) -> np.ndarray:
        """v_{i-1} - v_i; column 0 (leader) is 0."""
        d = np.zeros_like(self.v)
        d[:, 1:] = self.v[:, :-1] - self.v[:, 1:]
        return d

    def gap(self) -> np.ndarray:
        """Bumper-to-bumper gap to the predecessor; column 0 is +inf."""
        g = np.full_like(self.x, np.inf)
        g[:, 1:] = self.x[:, :-1] - self.x[:, 1:] - self.scenario.platoon.vehicle_length
        return g

"""The plant as a pure object: platoon state, leader replay and one integration step.

The plant process and the in-process twin both step this object; neither
duplicates the physics.
"""

from __future__ import annotations

from collections.abc import Sequence

from plant.dynamics import integrate, integrate_forward
from plant.sensors import radar


class PlantCore:
    """Vehicle 0 replays the leader's commands u0(k); followers 1..N apply the commands they are given."""

    def __init__(self, x0: Sequence[float], v0: Sequence[float], leader_u: Sequence[float], T: float,
                 vehicle_length: float) -> None:
        self.x = [float(x) for x in x0]
        self.v = [float(v) for v in v0]
        self.leader_u = leader_u
        self.T = T
        self.length = vehicle_length
        self.k = 0

    @property
    def followers(self) -> int:
        return len(self.x) - 1

    def radar(self, i: int) -> tuple[float, float]:
        """Range (bumper gap, m) and range rate (m/s) that follower i's radar sees at step k."""
        return radar(self.x[i - 1], self.v[i - 1], self.x[i], self.v[i], self.length)

    def radars(self) -> list[tuple[float, float]]:
        """radar(i) for every follower i = 1..N, in order."""
        x, v, length = self.x, self.v, self.length
        return [radar(x[i - 1], v[i - 1], x[i], v[i], length) for i in range(1, len(x))]

    def leader_command(self) -> float:
        return float(self.leader_u[self.k])

    def advance(self, u: Sequence[float]) -> None:
        """Integrate every vehicle over step k (eqs. 1-2); u[i-1] is follower i's applied acceleration."""
        T = self.T
        x, v = self.x, self.v
        x[0], v[0] = integrate(x[0], v[0], self.leader_command(), T)  # the recorded leader, replayed
        for i, ui in enumerate(u, start=1):
            x[i], v[i] = integrate_forward(x[i], v[i], ui, T)  # a follower does not roll backwards
        self.k += 1

"""What a run records, step by step: the arrays of trajectory.csv and the events.

The plant's frame core (:class:`plant.node.PlantStepper`) fills one :class:`StepRecord`
in every engine (the plant process, the in-process frame engine, the twin), so a run
folder is always built from the same arrays by the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bus.protocol import FLAG_EVENTS, LEADER_MODE, MODE_NAMES


@dataclass
class Recording:
    """Everything a run produced, indexed [step k, vehicle i] (vehicle 0 = leader)."""

    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, N+1) state at step k
    v: np.ndarray
    a: np.ndarray  # acceleration applied over step k (the command as received, or the fallback's)
    u: np.ndarray  # the command received for step k (before the actuator limits), NaN where there was none
    mode: np.ndarray  # int, Mode value, FAULT, NO_STATUS; LEADER_MODE for the leader
    alpha: np.ndarray
    beta: np.ndarray
    links: list[tuple[int, int]]
    delivered: np.ndarray  # (K, n_links) bool
    events: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0
    flags: np.ndarray | None = None  # (K, N+1) ECU status flags (RADAR_HOLD | EGO_HOLD | TRANSFER)
    counters: dict = field(default_factory=dict)  # e.g. crc_rejected_commands


class StepRecord:
    """The arrays of a run of ``steps`` steps with ``followers`` followers and these V2V links."""

    def __init__(self, steps: int, followers: int, links: list[tuple[int, int]], T: float) -> None:
        K, n = steps, followers
        self.T = T
        self.links = links
        self.X = np.empty((K, n + 1))
        self.V = np.empty((K, n + 1))
        self.A = np.empty((K, n + 1))
        #: the received commands where they differ from A (missing: NaN, or clamped); elsewhere u = a
        self.U_differs: dict[int, list[float]] = {}
        self.M = np.full((K, n + 1), LEADER_MODE, dtype=np.int8)
        self.AL = np.zeros((K, n + 1), dtype=np.int8)
        self.BE = np.zeros((K, n + 1), dtype=np.int8)
        self.F = np.zeros((K, n + 1), dtype=np.int8)
        self.D = np.zeros((K, len(links)), dtype=bool)
        self.events: list[dict] = []

    def recording(self, K: int, wall_time_s: float = 0.0, events: list[dict] | None = None,
                  counters: dict | None = None) -> Recording:
        """The first K steps, with the mode-switch and flag events derived from the arrays."""
        M, F, T = self.M[:K], self.F[:K], self.T
        ev = mode_switch_events(M, T) + flag_events(F, T) + self.events + list(events or [])
        ev.sort(key=lambda e: e["step"])
        U = self.A[:K].copy()
        for k, row in self.U_differs.items():
            if k < K:
                U[k, 1:] = row
        return Recording(t=np.arange(K) * T, x=self.X[:K], v=self.V[:K], a=self.A[:K], u=U, mode=M,
                         alpha=self.AL[:K], beta=self.BE[:K], links=list(self.links), delivered=self.D[:K],
                         events=ev, wall_time_s=wall_time_s, flags=F, counters=dict(counters or {}))


def mode_switch_events(mode: np.ndarray, T: float) -> list[dict]:
    """One ``mode_switch`` event per change of a follower's mode between consecutive steps."""
    names = MODE_NAMES
    steps, vehicles = np.nonzero(np.diff(mode[:, 1:], axis=0))
    ks, vs = (steps + 1).tolist(), (vehicles + 1).tolist()  # already sorted by (step, vehicle)
    return [{"t": round(k * T, 6), "step": k, "event": "mode_switch", "vehicle": i,
             "from": names[int(mode[k - 1, i])], "to": names[int(mode[k, i])]} for k, i in zip(ks, vs, strict=True)]


def flag_events(flags: np.ndarray | None, T: float) -> list[dict]:
    """``radar_hold_on`` / ``..._off`` (and ego_hold, transfer; ``v2v_distrust`` / ``v2v_trust``)
    events from the ECU status flags."""
    if flags is None or not flags[:, 1:].any():
        return []
    f = flags[:, 1:].astype(np.int16)
    prev = np.vstack([np.zeros((1, f.shape[1]), dtype=np.int16), f[:-1]])
    events = []
    for k, j in zip(*np.nonzero(f != prev), strict=True):
        for bit, on, off in FLAG_EVENTS:
            now = f[k, j] & bit
            if (prev[k, j] & bit) != now:
                events.append({"t": round(int(k) * T, 6), "step": int(k), "event": on if now else off,
                               "vehicle": int(j) + 1})
    return events

"""The in-process twin (DESIGN section 7).

The same controller, plant and channel objects the node processes use, stepped
in one process without a bus.  Every value that would cross the bus goes
through the DBC quantisation of its signal (``Codec.quantizer``, i.e. cantools'
own scaling), so the twin is the oracle a lockstep run must equal bit for bit,
and the fast engine for sweeps.

Step k (DESIGN section 3), state k held by the plant:
  1. plant: radar/ego of state k, leader BSM with u0(k);
  2. ECU i: alpha/beta from the BSMs of step k-1 that the channel delivered,
     u_i(k), its BSM (position of state k, acceleration u_i(k));
  3. channel: decides every link for the BSMs of step k;
  4. plant: integrates state k -> k+1 with the commands of step k.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bus import loss
from bus.codec import Codec
from ecu.controller import Mode
from ecusim import build
from ecusim.scenario import Scenario
from plant.core import PlantCore

LEADER_MODE = -1  # mode column value for vehicle 0


@dataclass
class RunResult:
    """Everything a run produced, indexed [step k, vehicle i] (vehicle 0 = leader)."""

    scenario: Scenario
    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, N+1) state at step k
    v: np.ndarray
    a: np.ndarray  # acceleration applied over step k (the command as received)
    mode: np.ndarray  # int, Mode value, LEADER_MODE for the leader
    alpha: np.ndarray
    beta: np.ndarray
    links: list[tuple[int, int]]
    delivered: np.ndarray  # (K, n_links) bool
    events: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def followers(self) -> int:
        return self.x.shape[1] - 1

    def spacing_error(self) -> np.ndarray:
        """e_i = x_{i-1} - x_i - L - h_d v_i (eq. 5); column 0 (leader) is 0."""
        c = self.scenario.controller
        e = np.zeros_like(self.x)
        e[:, 1:] = self.x[:, :-1] - self.x[:, 1:] - c.L - c.h_d * self.v[:, 1:]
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


Progress = Callable[[int, int], None]


def mode_switch_events(mode: np.ndarray, T: float) -> list[dict]:
    """One ``mode_switch`` event per change of a follower's mode between consecutive steps."""
    names = [m.name for m in Mode]
    steps, vehicles = np.nonzero(np.diff(mode[:, 1:], axis=0))
    steps, vehicles = (steps + 1).tolist(), (vehicles + 1).tolist()  # already sorted by (step, vehicle)
    events = [{"t": round(k * T, 6), "step": k, "event": "mode_switch", "vehicle": i,
               "from": names[mode[k - 1, i]], "to": names[mode[k, i]]} for k, i in zip(steps, vehicles)]
    return events


def run_twin(sc: Scenario, codec: Codec | None = None, progress: Progress | None = None) -> RunResult:
    """Run scenario ``sc`` in one process and return the recorded result."""
    codec = codec or Codec.load(sc.dbc)
    st = build.start(sc)
    n, steps, T = sc.platoon.followers, st.steps, sc.dt
    ctrls = build.controllers(sc)
    chan = build.channel(sc)
    plant = PlantCore(st.x0, st.v0, st.profile.commands(), T, sc.platoon.vehicle_length)

    # The bus quantisation of every signal that crosses it (scales are per signal
    # name and identical for every vehicle, so vehicle 1's messages stand for all).
    q_range = codec.quantizer("PLANT_Radar_1", "Range")
    q_rate = codec.quantizer("PLANT_Radar_1", "RangeRate")
    q_pos = codec.quantizer("PLANT_Ego_1", "Position")
    q_speed = codec.quantizer("PLANT_Ego_1", "Speed")
    q_cmd = codec.quantizer("ECU_AccelCmd_1", "AccelCmd")
    q_bsm_pos = codec.quantizer("V2V_BSM_0", "Position")
    q_bsm_acc = codec.quantizer("V2V_BSM_0", "Accel")

    links = loss.platoon_links(n)
    # (dst, hop) for every link, hop 1 = from i-1, 2 = from i-2
    link_rx = [(dst, dst - src) for src, dst in links]
    rx: list[list[float | None]] = [[None, None, None] for _ in range(n + 1)]  # rx[dst][hop]

    X = np.empty((steps, n + 1))
    V = np.empty((steps, n + 1))
    A = np.empty((steps, n + 1))
    D = np.empty((steps, len(links)), dtype=bool)
    outs = []  # per step, the controllers' outputs (turned into arrays after the loop)
    bsm_pos = [0.0] * (n + 1)
    bsm_acc = [0.0] * (n + 1)
    u_applied = [0.0] * n
    followers = list(zip(range(1, n + 1), ctrls))

    t0 = time.perf_counter()
    for k in range(steps):
        X[k] = plant.x
        V[k] = plant.v
        u0 = plant.leader_command()
        bsm_pos[0] = q_bsm_pos(q_pos(plant.x[0]))
        bsm_acc[0] = q_bsm_acc(u0)
        radars = plant.radars()
        step_outs = []
        for i, ctrl in followers:
            gap, rate = radars[i - 1]
            r = rx[i]
            out = ctrl.step(q_range(gap), q_rate(rate), q_speed(plant.v[i]), r[1], r[2])
            u = q_cmd(out.u)
            ctrl.applied(u)
            u_applied[i - 1] = u
            bsm_pos[i] = q_bsm_pos(q_pos(plant.x[i]))  # the ECU echoes its ego position
            bsm_acc[i] = q_bsm_acc(u)
            step_outs.append(out)
        outs.append(step_outs)
        delivered = chan.step(k, bsm_pos)
        D[k] = delivered
        for (dst, hop), (src, _), ok in zip(link_rx, links, delivered):
            rx[dst][hop] = bsm_acc[src] if ok else None
        A[k, 0] = u0
        A[k, 1:] = u_applied
        plant.advance(u_applied)
        if progress is not None and (k % 100 == 0 or k == steps - 1):
            progress(k + 1, steps)
    wall = time.perf_counter() - t0

    M = np.full((steps, n + 1), LEADER_MODE, dtype=np.int8)
    AL = np.zeros((steps, n + 1), dtype=np.int8)
    BE = np.zeros((steps, n + 1), dtype=np.int8)
    if steps:
        M[:, 1:] = [[o.mode.value for o in row] for row in outs]
        AL[:, 1:] = [[o.alpha for o in row] for row in outs]
        BE[:, 1:] = [[o.beta for o in row] for row in outs]
    events = mode_switch_events(M, T)

    return RunResult(scenario=sc, t=np.arange(steps) * T, x=X, v=V, a=A, mode=M, alpha=AL, beta=BE,
                     links=list(links), delivered=D, events=events, wall_time_s=wall)

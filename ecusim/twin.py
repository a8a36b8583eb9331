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

Faults (:mod:`ecusim.faults`) act here as they do over the bus: a silent ECU
sends nothing, a hung one computes from its queued frames but nothing it says
is seen, a dropped or corrupted frame is not received (a corrupted command is
counted), and the plant's command monitor and the ECU's fail-safe rules are the
same objects the processes use.  Only the faults that need a wall clock or a
bus (``v2v_delay``, ``babbling_node``) have no effect here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bus import loss
from bus.codec import Codec
from ecu.controller import Mode
from ecu.logic import EGO_HOLD, FAULT, RADAR_HOLD, TRANSFER, EcuLogic, FailSafeParams
from ecusim import build
from ecusim.faults import FaultPlan, fault_events
from ecusim.scenario import Scenario
from plant.core import PlantCore
from plant.fallback import CommandMonitor

LEADER_MODE = -1  # mode column value for vehicle 0
NO_STATUS = -2  # mode column value of a follower whose ECU said nothing that step (crashed, hung, off)
MODE_NAMES = {m.value: m.name for m in Mode} | {FAULT: "FAULT", NO_STATUS: "NONE", LEADER_MODE: "LEADER"}
FLAG_NAMES = ((RADAR_HOLD, "radar_hold"), (EGO_HOLD, "ego_hold"), (TRANSFER, "transfer"))


@dataclass
class RunResult:
    """Everything a run produced, indexed [step k, vehicle i] (vehicle 0 = leader)."""

    scenario: Scenario
    t: np.ndarray  # (K,)
    x: np.ndarray  # (K, N+1) state at step k
    v: np.ndarray
    a: np.ndarray  # acceleration applied over step k (the command as received, or the fallback's)
    mode: np.ndarray  # int, Mode value, FAULT, NO_STATUS; LEADER_MODE for the leader
    alpha: np.ndarray
    beta: np.ndarray
    links: list[tuple[int, int]]
    delivered: np.ndarray  # (K, n_links) bool
    events: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0
    flags: np.ndarray | None = None  # (K, N+1) ECU status flags (RADAR_HOLD | EGO_HOLD | TRANSFER)
    counters: dict = field(default_factory=dict)  # e.g. crc_rejected_commands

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
    names = MODE_NAMES
    steps, vehicles = np.nonzero(np.diff(mode[:, 1:], axis=0))
    steps, vehicles = (steps + 1).tolist(), (vehicles + 1).tolist()  # already sorted by (step, vehicle)
    return [{"t": round(k * T, 6), "step": k, "event": "mode_switch", "vehicle": i,
             "from": names[int(mode[k - 1, i])], "to": names[int(mode[k, i])]} for k, i in zip(steps, vehicles)]


def flag_events(flags: np.ndarray | None, T: float) -> list[dict]:
    """``radar_hold_on`` / ``..._off`` (and ego_hold, transfer) events from the ECU status flags."""
    if flags is None or not flags[:, 1:].any():
        return []
    f = flags[:, 1:].astype(np.int16)
    prev = np.vstack([np.zeros((1, f.shape[1]), dtype=np.int16), f[:-1]])
    events = []
    for k, j in zip(*np.nonzero(f != prev)):
        for bit, name in FLAG_NAMES:
            now = f[k, j] & bit
            if (prev[k, j] & bit) != now:
                phase = "on" if now else "off"
                events.append({"t": round(int(k) * T, 6), "step": int(k), "event": f"{name}_{phase}",
                               "vehicle": int(j) + 1})
    return events


def ecu_failsafe(sc: Scenario) -> FailSafeParams:
    e = sc.failsafe.ecu
    return FailSafeParams(sensor_timeout_s=e.sensor_timeout_s, decel=e.decel, max_jerk=e.max_jerk)


def command_monitor(sc: Scenario) -> CommandMonitor:
    p = sc.failsafe.plant
    return CommandMonitor(sc.platoon.followers, sc.dt, p.hold_s, p.decel, p.jerk)


class Twin:
    """Scenario ``sc`` stepped in one process; :meth:`step_to` and :meth:`inject` let a test drive it."""

    def __init__(self, sc: Scenario, codec: Codec | None = None, plan: FaultPlan | None = None) -> None:
        self.sc = sc
        self.codec = codec = codec or Codec.load(sc.dbc)
        st = build.start(sc)
        self.n = n = sc.platoon.followers
        self.steps, T = st.steps, sc.dt
        self.plan = plan if plan is not None else FaultPlan(sc)
        self.chan = build.channel(sc)
        self.plant = PlantCore(st.x0, st.v0, st.profile.commands(), T, sc.platoon.vehicle_length)
        self.monitor = command_monitor(sc)
        self.params, self.failsafe = sc.controller_params(), ecu_failsafe(sc)
        # The bus quantisation of every signal that crosses it (scales are per signal
        # name and identical for every vehicle, so vehicle 1's messages stand for all).
        q = codec.quantizer
        self.q_range, self.q_rate = q("PLANT_Radar_1", "Range"), q("PLANT_Radar_1", "RangeRate")
        self.q_pos, self.q_speed = q("PLANT_Ego_1", "Position"), q("PLANT_Ego_1", "Speed")
        self.q_ego_acc = q("PLANT_Ego_1", "Accel")
        self.q_cmd = q("ECU_AccelCmd_1", "AccelCmd")
        self.q_bsm_pos, self.q_bsm_acc = q("V2V_BSM_0", "Position"), q("V2V_BSM_0", "Accel")
        self.logics: list[EcuLogic | None] = [None] + [self._logic(i) for i in range(1, n + 1)]
        self.links = loss.platoon_links(n)
        # (dst, hop) for every link, hop 1 = from i-1, 2 = from i-2
        self.link_rx = [(dst, dst - src) for src, dst in self.links]
        self.rx: list[list[float | None]] = [[None, None, None] for _ in range(n + 1)]  # rx[dst][hop]
        K = self.steps
        self.X = np.empty((K, n + 1))
        self.V = np.empty((K, n + 1))
        self.A = np.empty((K, n + 1))
        self.D = np.empty((K, len(self.links)), dtype=bool)
        self.M = np.full((K, n + 1), LEADER_MODE, dtype=np.int8)
        self.AL = np.zeros((K, n + 1), dtype=np.int8)
        self.BE = np.zeros((K, n + 1), dtype=np.int8)
        self.F = np.zeros((K, n + 1), dtype=np.int8)
        self.bsm_pos = [0.0] * (n + 1)  # last position each BSM reported validly (distance loss model)
        self.events: list[dict] = []
        self.crc_rejects = 0
        self.rejected = [0] * (n + 1)  # per ECU: corrupted V2V frames delivered last step (it rejects them)
        self.k = 0
        self.wall = 0.0

    def _logic(self, i: int) -> EcuLogic:
        return EcuLogic(self.params, self.failsafe, i, self.q_cmd)

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    def inject(self, fault) -> dict:
        """Add a fault; without a start it begins with the next step. Returns its description."""
        return self.plan.add(fault, now=self.k).describe()

    def step_to(self, k_end: int, progress: Progress | None = None) -> None:
        """Run steps self.k .. k_end-1."""
        k_end = min(k_end, self.steps)
        n, plan, plant, logics, rx = self.n, self.plan, self.plant, self.logics, self.rx
        q_range, q_rate, q_pos, q_speed = self.q_range, self.q_rate, self.q_pos, self.q_speed
        q_ego_acc, q_bsm_pos, q_bsm_acc = self.q_ego_acc, self.q_bsm_pos, self.q_bsm_acc
        X, V, A, D, M, AL, BE, F = self.X, self.V, self.A, self.D, self.M, self.AL, self.BE, self.F
        links, link_rx, bsm_pos, chan, T = self.links, self.link_rx, self.bsm_pos, self.chan, self.sc.dt
        bsm_acc = [0.0] * (n + 1)
        sent = [True] * (n + 1)  # BSM j reached the bus this step
        valid = [True] * (n + 1)  # ... and passes its E2E check
        u_cmd: list[float | None] = [None] * n
        u_prev = [0.0] * n if self.k == 0 else [float(a) for a in A[self.k - 1, 1:]]
        rejected = self.rejected
        t0 = time.perf_counter()
        for k in range(self.k, k_end):
            # a step with no fault acting on it or on the step before runs the fault-free path
            faulty = bool(plan) and bool(plan.on(k) or (k > 0 and plan.on(k - 1)))
            X[k] = plant.x
            V[k] = plant.v
            u0 = plant.leader_command()
            bsm_acc[0] = q_bsm_acc(u0)
            sent[0] = valid[0] = True
            if faulty:
                self.events.extend(fault_events(plan, k))
                sent[0] = not plan.dropped("V2V_BSM_0", k)
                valid[0] = sent[0] and plan.corruption("V2V_BSM_0", k) is None
            if valid[0]:
                bsm_pos[0] = q_bsm_pos(q_pos(plant.x[0]))
            radars = plant.radars()
            for i in range(1, n + 1):
                gap, rate = radars[i - 1]
                if not faulty:
                    # without faults the applied acceleration is the (already quantised) command
                    out = logics[i].step(k, (q_range(gap), q_rate(rate), 1),
                                         (q_pos(plant.x[i]), q_speed(plant.v[i]), u_prev[i - 1]), rx[i][1], rx[i][2])
                    u_cmd[i - 1] = out.u
                    bsm_pos[i] = q_bsm_pos(out.position)
                    bsm_acc[i] = q_bsm_acc(out.u)
                    sent[i] = valid[i] = True
                    M[k, i], AL[k, i], BE[k, i], F[k, i] = out.mode, out.alpha, out.beta, out.flags
                    continue
                ego_acc = q_ego_acc(A[k - 1, i]) if k else 0.0
                state = plan.ecu_state(i, k)
                if plan.ecu_restarts(i, k):
                    logics[i] = self._logic(i)  # a new process: nothing of the old one survives
                if k and plan.ecu_state(i, k - 1) == "off":
                    rx[i][1] = rx[i][2] = None  # it was not on the bus when step k-1's V2V went out
                u_cmd[i - 1] = None
                sent[i] = valid[i] = False
                M[k, i] = NO_STATUS
                if state == "off":
                    continue
                gap, rate, ok = plan.radar(i, k, gap, rate)
                radar = None if plan.dropped(f"PLANT_Radar_{i}", k) else (q_range(gap), q_rate(rate), ok)
                ego = None if plan.dropped(f"PLANT_Ego_{i}", k) else (q_pos(plant.x[i]), q_speed(plant.v[i]), ego_acc)
                out = logics[i].step(k, radar, ego, rx[i][1], rx[i][2])
                if state == "hung":
                    continue  # computed from its queued frames, but nothing it says is seen
                M[k, i], AL[k, i], BE[k, i], F[k, i] = out.mode, out.alpha, out.beta, out.flags
                if rejected[i]:  # its status reports the corrupted V2V frames it threw away
                    self.events.append({"t": round(k * T, 6), "step": k, "event": "v2v_rejected", "vehicle": i,
                                        "frames": rejected[i]})
                cmd = f"ECU_AccelCmd_{i}"
                if plan.dropped(cmd, k):
                    pass
                elif plan.corruption(cmd, k) is not None:
                    self.crc_rejects += 1
                    self.events.append({"t": round(k * T, 6), "step": k, "event": "crc_reject", "vehicle": i,
                                        "message": cmd})
                else:
                    u_cmd[i - 1] = out.u
                bsm = f"V2V_BSM_{i}"
                sent[i] = not plan.dropped(bsm, k)
                valid[i] = sent[i] and plan.corruption(bsm, k) is None
                if valid[i]:
                    bsm_pos[i] = q_bsm_pos(out.position)
                bsm_acc[i] = q_bsm_acc(out.u)
            if faulty and plan.channel_off(k):
                D[k] = False
                rejected = [0] * (n + 1)
                for r in rx:
                    r[1] = r[2] = None
            else:
                delivered = chan.step(k, bsm_pos, plan.link_mask(k) if faulty else None)
                if faulty:  # the channel forwards only the BSMs that reached it
                    delivered = delivered & np.array([sent[s] for s, _ in links], dtype=bool)
                D[k] = delivered
                for (dst, hop), (src, _), ok in zip(link_rx, links, delivered.tolist()):
                    rx[dst][hop] = bsm_acc[src] if ok and valid[src] else None
                if faulty:
                    rejected = [0] * (n + 1)
                    for (dst, hop), (src, _), ok in zip(link_rx, links, delivered.tolist()):
                        if ok and not valid[src] and plan.ecu_state(dst, k) != "off":  # (off: not received)
                            rejected[dst] += 1
            A[k, 0] = u0
            applied, ev = self.monitor.apply(k, u_cmd, plant.v[1:])
            if ev:
                self.events.extend(ev)
            A[k, 1:] = applied
            u_prev = applied
            plant.advance(applied)
            if progress is not None and (k % 100 == 0 or k == self.steps - 1):
                progress(k + 1, self.steps)
        self.rejected = rejected
        self.wall += time.perf_counter() - t0
        self.k = max(self.k, k_end)

    def result(self) -> RunResult:
        K, T = self.k, self.sc.dt
        M, F = self.M[:K], self.F[:K]
        events = mode_switch_events(M, T) + flag_events(F, T) + self.events
        events.sort(key=lambda e: e["step"])
        return RunResult(scenario=self.sc, t=np.arange(K) * T, x=self.X[:K], v=self.V[:K], a=self.A[:K], mode=M,
                         alpha=self.AL[:K], beta=self.BE[:K], links=list(self.links), delivered=self.D[:K],
                         events=events, wall_time_s=self.wall, flags=F,
                         counters={"crc_rejected_commands": self.crc_rejects})


def run_twin(sc: Scenario, codec: Codec | None = None, progress: Progress | None = None) -> RunResult:
    """Run scenario ``sc`` (with its faults) in one process and return the recorded result."""
    twin = Twin(sc, codec)
    twin.step_to(twin.steps, progress)
    return twin.result()

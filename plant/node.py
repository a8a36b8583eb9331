"""The plant as a frame-in/frames-out object: sensors and step clock out, commands in.

Step k (DESIGN section 3): :meth:`PlantStepper.begin` gives the frames to send
(per follower ``PLANT_Radar_i`` and ``PLANT_Ego_i`` of state k, the leader's
``V2V_BSM_0`` with u0(k), then ``SIM_Sync(k)``); :meth:`handle` takes every
frame seen on the bus; once every ``ECU_AccelCmd_i(k)`` (valid E2E, counter
k mod 16) and ``CHAN_Done(k)`` are in, :meth:`finish` integrates state k -> k+1
and records the step.  The recorded arrays are the same as the twin's, so the
run folder is written by the same code.

Faults: the plant holds the run's :class:`ecusim.faults.FaultPlan`.  It announces
every fault edge with a ``SIM_Fault`` frame before the step's sensor frames,
applies the sensor and frame faults to what it sends, does not wait (lockstep)
for the frames of an ECU or channel the plan says is silent, and runs the
command monitor (:mod:`plant.fallback`) on every missing command, reporting it
in ``PLANT_CmdMonitor``.
"""

from __future__ import annotations

import logging

import can
import numpy as np

from bus import loss
from bus.codec import Codec
from ecu.node import END_OF_RUN
from ecusim import build
from ecusim.faults import FaultPlan, fault_events, sim_fault_values
from ecusim.scenario import Scenario
from ecusim.twin import LEADER_MODE, NO_STATUS, RunResult, command_monitor, flag_events, mode_switch_events
from plant.core import PlantCore
from plant.fallback import OK

log = logging.getLogger(__name__)


class PlantStepper:
    def __init__(self, codec: Codec, sc: Scenario, plan: FaultPlan | None = None, pauses=()) -> None:
        st = build.start(sc)
        self.sc, self.codec = sc, codec
        self.plan = plan if plan is not None else FaultPlan(sc)
        #: lockstep: steps before which the plant waits for the supervisor (process faults, a test's stops)
        self.pauses = set(pauses) | self.plan.process_edges()
        self.monitor = command_monitor(sc)
        self.n = n = sc.platoon.followers
        self.steps = st.steps
        self.core = PlantCore(st.x0, st.v0, st.profile.commands(), sc.dt, sc.platoon.vehicle_length)
        msg = codec.message
        self.id_cmd = {msg(f"ECU_AccelCmd_{i}").frame_id: i for i in range(1, n + 1)}
        self.id_status = {msg(f"ECU_Status_{i}").frame_id: i for i in range(1, n + 1)}
        self.id_done = msg("CHAN_Done").frame_id
        self.links = loss.platoon_links(n)
        self.id_rx = {msg(f"V2V_Rx_{s}_{d}").frame_id: j for j, (s, d) in enumerate(self.links)}
        #: the frames this node reads (bus filters)
        self.listen = [*self.id_cmd, *self.id_status, self.id_done, *self.id_rx]
        self.rejected_cmds = 0  # commands that failed the E2E check
        self.stale_cmds = 0  # valid commands of an earlier step (e.g. an ECU catching up after a hang)
        self.crc_rejects = [0] * n  # per follower, this step
        self.late_cmds = 0  # real time: commands that arrived after their step closed
        self.misses = 0  # real time: (step, vehicle) commands missing at the deadline
        self.events: list[dict] = []
        self.realtime = sc.timing.mode == "realtime"
        K = self.steps
        self.X = np.empty((K, n + 1))
        self.V = np.empty((K, n + 1))
        self.A = np.empty((K, n + 1))
        self.M = np.full((K, n + 1), LEADER_MODE, dtype=np.int8)
        self.AL = np.zeros((K, n + 1), dtype=np.int8)
        self.BE = np.zeros((K, n + 1), dtype=np.int8)
        self.D = np.zeros((K, len(self.links)), dtype=bool)
        self.F = np.zeros((K, n + 1), dtype=np.int8)
        self.monitor_frames: list[can.Message] = []
        self._reset_step()

    @property
    def k(self) -> int:
        return self.core.k

    def add_fault(self, fault, now: int) -> None:
        """A fault injected while paused before step ``now``."""
        self.plan.add(fault, now)
        self.pauses |= self.plan.process_edges()
        self._reset_step()  # the open step's expectations may change

    @property
    def done(self) -> bool:
        return self.core.k >= self.steps

    def _reset_step(self) -> None:
        self.u: list[float | None] = [None] * self.n
        self.status_seen = 0
        self.chan_done = False
        k, plan = self.core.k, self.plan
        # lockstep waits only for the frames that can come (the plan knows who is silent)
        self.expect_status = self.n if not plan else sum(not plan.ecu_silent(i, k) for i in range(1, self.n + 1))
        self.expect_chan = not (plan and plan.channel_off(k))

    def begin(self) -> list[can.Message]:
        """Frames that open step k."""
        k, c, enc, plan = self.core.k, self.core, self.codec.encode, self.plan
        frames, self.monitor_frames = self.monitor_frames, []
        if plan:
            frames += [enc("SIM_Fault", sim_fault_values(a, phase, k)) for a, phase in plan.edges(k)]
            self.events.extend(fault_events(plan, k))
        out = []
        for i in range(1, self.n + 1):
            gap, rate = c.radar(i)
            valid = 1
            if plan:
                gap, rate, valid = plan.radar(i, k, gap, rate)
            out.append((f"PLANT_Radar_{i}", enc(f"PLANT_Radar_{i}", {"Range": gap, "RangeRate": rate, "Valid": valid})))
            out.append((f"PLANT_Ego_{i}", enc(f"PLANT_Ego_{i}", {"Position": c.x[i], "Speed": c.v[i],
                                                                 "Accel": self.A[k - 1, i] if k else 0.0})))
        out.append(("V2V_BSM_0", enc("V2V_BSM_0", {"Position": c.x[0], "Accel": c.leader_command()}, counter=k)))
        frames += [f for f in (plan.tx(name, k, f) for name, f in out) if f is not None] if plan else [f for _, f in out]
        frames.append(enc("SIM_Sync", {"Step": k}))
        return frames

    def end_frame(self) -> can.Message:
        return self.codec.encode("SIM_Sync", {"Step": END_OF_RUN})

    def handle(self, frame: can.Message) -> None:
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return
        k = self.core.k
        if fid in self.id_cmd:
            d = self.codec.decode(frame)
            i = self.id_cmd[fid]
            if d.e2e_ok and d.counter == k % 16:
                self.u[i - 1] = d.signals["AccelCmd"]
            elif d.e2e_ok:
                if self.realtime and d.counter == (k - 1) % 16:
                    self.late_cmds += 1  # answered the previous step after its deadline
                else:
                    self.stale_cmds += 1
            else:
                self.rejected_cmds += 1
                self.crc_rejects[i - 1] += 1
                self.events.append({"t": round(k * self.sc.dt, 6), "step": k, "event": "crc_reject", "vehicle": i,
                                    "message": d.name})
                log.info("step %d: %s failed its E2E check", k, d.name)
        elif fid in self.id_status:
            s = self.codec.decode(frame).signals
            i = self.id_status[fid]
            if s["Step"] == k & 0xFFFF and self.M[k, i] == LEADER_MODE and not (self.plan and self.plan.ecu_silent(i, k)):
                self.M[k, i] = s["Mode"]
                self.AL[k, i] = s["Alpha"]
                self.BE[k, i] = s["Beta"]
                self.F[k, i] = s["RadarHold"] | s["EgoHold"] << 1 | s["Transfer"] << 2
                self.status_seen += 1
                if s["RejectedFrames"]:  # V2V frames the ECU rejected (E2E or freshness)
                    self.events.append({"t": round(k * self.sc.dt, 6), "step": k, "event": "v2v_rejected",
                                        "vehicle": i, "frames": int(s["RejectedFrames"])})
        elif fid in self.id_rx:
            self.D[k, self.id_rx[fid]] = True
        elif fid == self.id_done:
            if self.codec.decode(frame).signals["Step"] == k:
                self.chan_done = True

    @property
    def complete(self) -> bool:
        return ((self.chan_done or not self.expect_chan) and self.status_seen >= self.expect_status
                and (bool(self.plan) or None not in self.u))  # with faults a command may be lost

    def missing(self) -> str:
        """What step k still waits for (for a timeout report)."""
        parts = [f"ECU_AccelCmd_{i}" for i, u in enumerate(self.u, start=1) if u is None]
        if self.status_seen < self.expect_status:
            parts.append(f"{self.expect_status - self.status_seen} ECU_Status frame(s)")
        if not self.chan_done and self.expect_chan:
            parts.append("CHAN_Done")
        return ", ".join(parts)

    def finish(self) -> None:
        """Record step k and integrate to k+1 with the received commands.

        A missing command (the ECU is silent, its frame was dropped or failed E2E, or, in real
        time, it missed the deadline) goes to the command monitor: hold, then brake.  A status
        missing from an ECU the plan says is silent is recorded as NO_STATUS; in real time a
        status that missed the deadline keeps the mode of the last one.
        """
        k, c, plan, T = self.core.k, self.core, self.plan, self.sc.dt
        self.X[k] = c.x
        self.V[k] = c.v
        if self.realtime:
            for i, ui in enumerate(self.u, start=1):
                if ui is None and not (plan and plan.ecu_silent(i, k)):
                    self.misses += 1
                    self.events.append({"t": round(k * T, 6), "step": k, "event": "deadline_miss",
                                        "vehicle": i, "held_u": self.monitor.applied[i - 1]})
        if self.status_seen < self.n:
            for i in range(1, self.n + 1):
                if self.M[k, i] != LEADER_MODE:
                    continue
                if plan and plan.ecu_silent(i, k):
                    self.M[k, i] = NO_STATUS
                elif k > 0:
                    self.M[k, i], self.AL[k, i], self.BE[k, i] = self.M[k - 1, i], self.AL[k - 1, i], self.BE[k - 1, i]
        applied, ev = self.monitor.apply(k, self.u, c.v[1:])
        self.events.extend(ev)
        mon = self.monitor
        for j in range(self.n):
            if mon.state[j] != OK or self.crc_rejects[j] or any(e["vehicle"] == j + 1 for e in ev):
                self.monitor_frames.append(self.codec.encode("PLANT_CmdMonitor", {
                    "Vehicle": j + 1, "State": mon.state[j], "MissingSteps": min(mon.missing[j], 255),
                    "RejectedCmds": min(self.crc_rejects[j], 255), "Applied": applied[j], "Step": k & 0xFFFF}))
                self.crc_rejects[j] = 0
        self.A[k, 0] = c.leader_command()
        self.A[k, 1:] = applied
        c.advance(applied)
        self._reset_step()

    def result(self, wall_time_s: float = 0.0, events: list[dict] | None = None) -> RunResult:
        K = self.core.k  # steps actually run
        M, F = self.M[:K], self.F[:K]
        ev = mode_switch_events(M, self.sc.dt) + flag_events(F, self.sc.dt) + self.events + list(events or [])
        ev.sort(key=lambda e: e["step"])
        return RunResult(scenario=self.sc, t=np.arange(K) * self.sc.dt, x=self.X[:K], v=self.V[:K],
                         a=self.A[:K], mode=M, alpha=self.AL[:K], beta=self.BE[:K], links=list(self.links),
                         delivered=self.D[:K], events=ev, wall_time_s=wall_time_s, flags=F,
                         counters={"crc_rejected_commands": self.rejected_cmds, "stale_commands": self.stale_cmds})


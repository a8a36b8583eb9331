"""The plant as a frame-in/frames-out object: sensors and step clock out, commands in.

Step k (DESIGN section 3): :meth:`PlantStepper.begin` gives the frames to send
(per follower ``PLANT_Radar_i`` and ``PLANT_Ego_i`` of state k, the leader's
``V2V_BSM_0`` with u0(k), then ``SIM_Sync(k)``); :meth:`handle` takes every
frame seen on the bus; once every ``ECU_AccelCmd_i(k)`` (valid E2E, counter
k mod 16) and ``CHAN_Done(k)`` are in, :meth:`finish` integrates state k -> k+1
and records the step.  The recorded arrays are the same as the twin's, so the
run folder is written by the same code.
"""

from __future__ import annotations

import logging

import can
import numpy as np

from bus import loss
from bus.codec import Codec
from ecu.node import END_OF_RUN
from ecusim import build
from ecusim.scenario import Scenario
from ecusim.twin import LEADER_MODE, RunResult, mode_switch_events
from plant.core import PlantCore

log = logging.getLogger(__name__)


class PlantStepper:
    def __init__(self, codec: Codec, sc: Scenario) -> None:
        st = build.start(sc)
        self.sc, self.codec = sc, codec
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
        self.rejected_cmds = 0
        self.late_cmds = 0  # real time: commands that arrived after their step closed
        self.misses = 0  # real time: (step, vehicle) commands missing at the deadline
        self.events: list[dict] = []
        self.last_u = [0.0] * n
        self.realtime = sc.timing.mode == "realtime"
        K = self.steps
        self.X = np.empty((K, n + 1))
        self.V = np.empty((K, n + 1))
        self.A = np.empty((K, n + 1))
        self.M = np.full((K, n + 1), LEADER_MODE, dtype=np.int8)
        self.AL = np.zeros((K, n + 1), dtype=np.int8)
        self.BE = np.zeros((K, n + 1), dtype=np.int8)
        self.D = np.zeros((K, len(self.links)), dtype=bool)
        self._reset_step()

    @property
    def k(self) -> int:
        return self.core.k

    @property
    def done(self) -> bool:
        return self.core.k >= self.steps

    def _reset_step(self) -> None:
        self.u: list[float | None] = [None] * self.n
        self.status_seen = 0
        self.chan_done = False

    def begin(self) -> list[can.Message]:
        """Frames that open step k."""
        k, c, enc = self.core.k, self.core, self.codec.encode
        frames = []
        for i in range(1, self.n + 1):
            gap, rate = c.radar(i)
            frames.append(enc(f"PLANT_Radar_{i}", {"Range": gap, "RangeRate": rate, "Valid": 1}))
            frames.append(enc(f"PLANT_Ego_{i}", {"Position": c.x[i], "Speed": c.v[i],
                                                 "Accel": self.A[k - 1, i] if k else 0.0}))
        frames.append(enc("V2V_BSM_0", {"Position": c.x[0], "Accel": c.leader_command()}, counter=k))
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
            if d.e2e_ok and d.counter == k % 16:
                self.u[self.id_cmd[fid] - 1] = d.signals["AccelCmd"]
            elif self.realtime and d.e2e_ok and d.counter == (k - 1) % 16:
                self.late_cmds += 1  # answered the previous step after its deadline
            else:
                self.rejected_cmds += 1
                log.warning("step %d: rejected %s (e2e %s, counter %s)", k, d.name, d.e2e_ok, d.counter)
        elif fid in self.id_status:
            s = self.codec.decode(frame).signals
            i = self.id_status[fid]
            if s["Step"] == k & 0xFFFF:
                self.M[k, i] = s["Mode"]
                self.AL[k, i] = s["Alpha"]
                self.BE[k, i] = s["Beta"]
                self.status_seen += 1
        elif fid in self.id_rx:
            self.D[k, self.id_rx[fid]] = True
        elif fid == self.id_done:
            if self.codec.decode(frame).signals["Step"] == k:
                self.chan_done = True

    @property
    def complete(self) -> bool:
        return self.chan_done and self.status_seen == self.n and None not in self.u

    def missing(self) -> str:
        """What step k still waits for (for a timeout report)."""
        parts = [f"ECU_AccelCmd_{i}" for i, u in enumerate(self.u, start=1) if u is None]
        if self.status_seen < self.n:
            parts.append(f"{self.n - self.status_seen} ECU_Status frame(s)")
        if not self.chan_done:
            parts.append("CHAN_Done")
        return ", ".join(parts)

    def finish(self) -> None:
        """Record step k and integrate to k+1 with the received commands.

        A command still missing (only possible in real time: the plant does not wait) is a
        deadline miss: the vehicle holds its last command, and the mode of the last status.
        """
        k, c = self.core.k, self.core
        self.X[k] = c.x
        self.V[k] = c.v
        for i, ui in enumerate(self.u, start=1):
            if ui is None:
                self.misses += 1
                self.u[i - 1] = self.last_u[i - 1]
                self.events.append({"t": round(k * self.sc.dt, 6), "step": k, "event": "deadline_miss",
                                    "vehicle": i, "held_u": self.last_u[i - 1]})
        if self.status_seen < self.n and k > 0:
            missing = self.M[k, 1:] == LEADER_MODE
            self.M[k, 1:][missing] = self.M[k - 1, 1:][missing]
            self.AL[k, 1:][missing] = self.AL[k - 1, 1:][missing]
            self.BE[k, 1:][missing] = self.BE[k - 1, 1:][missing]
        u = [float(x) for x in self.u]
        self.last_u = u
        self.A[k, 0] = c.leader_command()
        self.A[k, 1:] = u
        c.advance(u)
        self._reset_step()

    def result(self, wall_time_s: float = 0.0, events: list[dict] | None = None) -> RunResult:
        K = self.core.k  # steps actually run
        M = self.M[:K]
        ev = mode_switch_events(M, self.sc.dt) + self.events + list(events or [])
        ev.sort(key=lambda e: e["step"])
        return RunResult(scenario=self.sc, t=np.arange(K) * self.sc.dt, x=self.X[:K], v=self.V[:K],
                         a=self.A[:K], mode=M, alpha=self.AL[:K], beta=self.BE[:K], links=list(self.links),
                         delivered=self.D[:K], events=ev, wall_time_s=wall_time_s)


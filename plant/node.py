"""The plant as a frame-in/frames-out object: sensors and step clock out, commands in.

Step k (DESIGN section 3): :meth:`PlantStepper.begin` gives the frames to send
(per follower ``PLANT_Radar_i`` and ``PLANT_Ego_i`` of state k, the leader's
``V2V_BSM_0`` with u0(k), then ``SIM_Sync(k)``); :meth:`handle` takes every
frame seen on the bus and hands its decoded values to the ``take_*`` rules; once
every ``ECU_AccelCmd_i(k)`` (valid E2E, counter k mod 16) and ``CHAN_Done(k)`` are
in, :meth:`finish` integrates state k -> k+1 and records the step in a
:class:`plant.record.StepRecord`.  The twin calls the same ``take_*`` rules and
:meth:`finish`, so acceptance, rejection, status recording and the fallback exist
only here.

Faults: the plant asks the run's fault plan (:class:`PlantFaults`).  It announces
every fault edge with a ``SIM_Fault`` frame before the step's sensor frames,
applies the sensor and frame faults to what it sends, does not wait (lockstep)
for the frames of an ECU or channel the plan says is silent, and runs the
command monitor (:mod:`plant.fallback`) on every missing command, reporting it
in ``PLANT_CmdMonitor``.

Authentication (a :class:`bus.secoc.Profile`): the plant signs the leader's BSM (``SEC_BSM_0``
right after it) and takes a command only once its ``SEC_AccelCmd_i`` verifies it (freshness value
= step k, paired by the message link, newest first: the first command of the step that verifies is
applied, a forged one before it is not); a command no authenticator verified by the end of the
step is rejected (``mac_reject`` event, ``mac_rejected_commands``) and the command monitor treats
it as missing.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol, cast

import can

from bus import loss
from bus.codec import Codec
from bus.core import REFUSED_LENGTH, REFUSED_VALUE
from bus.errors import CodecError
from bus.protocol import (
    END_OF_RUN,
    LEADER_MODE,
    MODE_CHOICES,
    NO_STATUS,
    SECOC_PDU_LENGTH,
    STEP_LOW_MASK,
    counter_of,
)
from bus.secoc import Authenticator, Profile, Verifier, secured
from bus.timing import Lockstep, Timing
from plant.core import PlantCore
from plant.fallback import OK, CommandMonitor, MonitorParams
from plant.record import Recording, StepRecord

log = logging.getLogger(__name__)
#: events of a step, one per ECU frame, in the order the frames came (PlantStepper._canonical_order)
ARRIVAL_EVENTS = ("crc_reject", "command_conflict", "v2v_rejected")

NAN = float("nan")

LOCKSTEP = Lockstep()


class PlantFaults(Protocol):
    """What the plant asks the run's fault plan."""

    def __bool__(self) -> bool: ...

    def announcements(self, k: int) -> list[dict]:
        """SIM_Fault signal values of the fault edges at step k, ends first."""
        ...

    def edge_events(self, k: int) -> list[dict]:
        """``fault_start`` / ``fault_end`` events of step k."""
        ...

    def radar(self, i: int, k: int, gap: float, rate: float) -> tuple[float, float, int]:
        """Follower i's radar at step k after the sensor faults: (range, range rate, valid)."""
        ...

    def tx(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame as it goes on the bus at step k: None (dropped), corrupted or unchanged."""
        ...

    def send(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame the plant signs at step k (authentication on): None (dropped) or unchanged."""
        ...

    def wire(self, message: str, k: int, frame: can.Message) -> can.Message:
        """The signed frame as it goes on the bus at step k: corrupted or unchanged."""
        ...

    def ecu_silent(self, i: int, k: int) -> bool:
        """ECU i sends nothing at step k (crashed, hung, restarting, off the bus)."""
        ...

    def channel_off(self, k: int) -> bool:
        """The channel emulator is off the bus at step k."""
        ...


@dataclass(frozen=True)
class PlantParams:
    """The plant's configuration (built from a scenario by :mod:`ecusim.params`)."""

    x0: tuple[float, ...]  # initial front-bumper positions, leader first
    v0: tuple[float, ...]
    leader_u: tuple[float, ...]  # u0(k) of the leader replay, at least ``steps`` values
    T: float
    vehicle_length: float
    steps: int
    monitor: MonitorParams = MonitorParams()
    accel_min: float | None = None  # the followers' actuator limits, m/s^2 (None: none)
    accel_max: float | None = None

    @property
    def followers(self) -> int:
        return len(self.x0) - 1


class PlantStepper:
    def __init__(self, codec: Codec, params: PlantParams, plan: PlantFaults | None = None,
                 timing: Timing = LOCKSTEP, secoc: Profile | None = None, outside: Iterable[int] = ()) -> None:
        """``secoc``: the run's authentication (None: off); ``outside``: the followers whose ECU is a
        device under test (ecusim.external): in lockstep their status, the last of their answers,
        ends the wait for their command too."""
        self.codec, self.params, self.timing = codec, params, timing
        self.plan = plan
        self.outside = frozenset(outside)
        self.T = T = params.T
        self.n = n = params.followers
        self.steps = params.steps
        self.monitor = CommandMonitor(n, T, params.monitor)
        self.core = PlantCore(params.x0, params.v0, params.leader_u, T, params.vehicle_length)
        msg = codec.message
        self.id_cmd = {msg(f"ECU_AccelCmd_{i}").frame_id: i for i in range(1, n + 1)}
        self.id_status = {msg(f"ECU_Status_{i}").frame_id: i for i in range(1, n + 1)}
        self.id_done = msg("CHAN_Done").frame_id
        self.links = loss.platoon_links(n)
        self.id_rx = {msg(f"V2V_Rx_{s}_{d}").frame_id: j for j, (s, d) in enumerate(self.links)}
        self.rx_length = msg("V2V_Rx_0_1").length
        #: the frames this node reads (bus filters)
        self.listen = [*self.id_cmd, *self.id_status, self.id_done, *self.id_rx]
        #: authentication: a verifier per follower's command, SEC_AccelCmd IDs -> i, the leader BSM's signer
        self.verifiers: dict[int, Verifier] = {}
        self.id_sec_cmd: dict[int, int] = {}
        self.sign_bsm: tuple[int, Authenticator] | None = None
        if secoc is not None and secoc.protects("ECU_AccelCmd"):
            for i in range(1, n + 1):
                self.id_sec_cmd[msg(f"SEC_AccelCmd_{i}").frame_id] = i
                self.verifiers[i] = secoc.verifier(i, self._data_id(f"ECU_AccelCmd_{i}"))
            self.listen += list(self.id_sec_cmd)
        if secoc is not None and secoc.protects("V2V_BSM"):
            self.sign_bsm = (msg("SEC_BSM_0").frame_id, secoc.authenticator(0, self._data_id("V2V_BSM_0")))
        #: a command that came in step s and was not verified is rejected at the end of step s + carry
        self.carry = 1 if timing.wall_clock else 0
        self.mac_rejected_cmds = 0  # commands no authenticator verified
        self.rejected_cmds = 0  # commands that failed the E2E check
        self.stale_cmds = 0  # valid commands of an earlier step (e.g. an ECU catching up after a hang)
        self.crc_rejects = [0] * n  # per follower, this step
        self.late_cmds = 0  # real time: commands that arrived after their step closed
        self.conflicts = 0  # valid commands of a step that already had one (not applied)
        self._conflict_at: set[tuple[int, int]] = set()  # (step, vehicle) with a command_conflict event
        self._conflict_logged: set[int] = set()  # vehicles whose conflicts were logged
        self.misses = 0  # real time: (step, vehicle) commands missing at the deadline
        self.late_answers: dict[str, int] = {}  # lockstep: steps closed without an outside node's answers
        self.late_row: dict[str, tuple[int, int]] = {}  # node -> (last late step, late steps in a row)
        self.record = StepRecord(self.steps, n, self.links, T)
        self.refused: dict[str, int] = {}  # frames that could not be used, by reason (bus.core)
        self.limited = [False] * n  # per follower: the last command was clamped to the actuator limits
        self._clamping = False  # some follower's was
        inf = float("inf")
        self._lo = -inf if params.accel_min is None else params.accel_min
        self._hi = inf if params.accel_max is None else params.accel_max
        self.events = self.record.events
        self._step_events = 0  # the first event of the open step that came with its frames
        self.monitor_frames: list[can.Message] = []
        self._reset_step()

    def _data_id(self, name: str) -> int:
        data_id = self.codec.e2e_data_id(name)
        assert data_id is not None, f"{name} has no E2EDataID"
        return data_id

    @property
    def k(self) -> int:
        return self.core.k

    @property
    def done(self) -> bool:
        return self.core.k >= self.steps

    def step_changed(self) -> None:
        """The plan changed (a fault injected while paused before this step): what the open step
        waits for may change."""
        self._reset_step()

    def _reset_step(self) -> None:
        self.u: list[float | None] = [None] * self.n
        self.status_seen = 0
        self.chan_done = False
        self.waived: set[int] = set()  # followers whose answers this step no longer waits for
        self.cmd_frames: set[int] = set()  # followers that sent an ECU_AccelCmd this step (valid or not)
        k, plan = self.core.k, self.plan
        # lockstep waits only for the frames that can come (the plan knows who is silent)
        self.expect_status = self.n if not plan else sum(not plan.ecu_silent(i, k) for i in range(1, self.n + 1))
        self.expect_chan = not (plan and plan.channel_off(k))

    # ---- step k's frames ------------------------------------------------------------------

    def readings(self) -> tuple[list[tuple[float, float, int]], float]:
        """Step k's radar of every follower after the sensor faults, and the leader's u0(k)."""
        k, c, plan = self.core.k, self.core, self.plan
        if plan:
            return [plan.radar(i, k, gap, rate) for i, (gap, rate) in enumerate(c.radars(), start=1)], \
                c.leader_command()
        return [(gap, rate, 1) for gap, rate in c.radars()], c.leader_command()

    def applied_before(self, i: int) -> float:
        """The acceleration applied to follower i over step k-1 (PLANT_Ego_i.Accel)."""
        k = self.core.k
        return float(self.record.A[k - 1, i]) if k else 0.0

    def begin(self) -> list[can.Message]:
        """Frames that open step k."""
        k, c, enc, plan = self.core.k, self.core, self.codec.encode, self.plan
        frames, self.monitor_frames = self.monitor_frames, []
        if plan:
            frames += [enc("SIM_Fault", values) for values in plan.announcements(k)]
            self.events.extend(plan.edge_events(k))
        self._step_events = len(self.events)  # what comes from here on is in arrival order
        radars, u0 = self.readings()
        out = []
        for i, (gap, rate, valid) in enumerate(radars, start=1):
            out.append((f"PLANT_Radar_{i}", enc(f"PLANT_Radar_{i}", {"Range": gap, "RangeRate": rate, "Valid": valid})))
            out.append((f"PLANT_Ego_{i}", enc(f"PLANT_Ego_{i}", {"Position": c.x[i], "Speed": c.v[i],
                                                                 "Accel": self.applied_before(i)})))
        if plan:
            frames += [f for f in (plan.tx(name, k, f) for name, f in out) if f is not None]
        else:
            frames += [f for _, f in out]
        bsm = enc("V2V_BSM_0", {"Position": c.x[0], "Accel": u0}, counter=k)
        frames += secured("V2V_BSM_0", k, bsm, self.sign_bsm, plan)  # (and its SEC_BSM_0, if signed)
        frames.append(enc("SIM_Sync", {"Step": k}))
        return frames

    def end_frame(self) -> can.Message:
        return self.codec.encode("SIM_Sync", {"Step": END_OF_RUN})

    # ---- what comes back: frames, then the rules on their values ----------------------------

    def handle(self, frame: can.Message) -> None:
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return
        try:
            if fid in self.id_cmd:
                d = self.codec.decode(frame)
                i = self.id_cmd[fid]
                if self.verifiers:  # it waits for its SEC_AccelCmd
                    self.verifiers[i].authentic(bytes(frame.data), (i, float(d.signals["AccelCmd"]), bool(d.e2e_ok),
                                                                    d.counter), self.core.k)
                else:
                    self.take_command(i, float(d.signals["AccelCmd"]), bool(d.e2e_ok), d.counter)
            elif fid in self.id_sec_cmd:
                data = bytes(frame.data)
                if len(data) != SECOC_PDU_LENGTH:
                    raise CodecError("SEC_AccelCmd: not the DBC's length")
                got = self.verifiers[self.id_sec_cmd[fid]].cryptographic(data, self.core.k)
                if got is not None:
                    self.take_command(*got)
            elif fid in self.id_status:
                self.take_status(self.id_status[fid], self.codec.decode(frame).signals)
            elif fid in self.id_rx:  # the channel delivered this link (a frame of the DBC's length)
                if len(frame.data) != self.rx_length:
                    raise CodecError("V2V_Rx: not the DBC's length")
                self.record.D[self.core.k, self.id_rx[fid]] = True
            elif fid == self.id_done:
                if self.codec.decode(frame).signals["Step"] == self.core.k:
                    self.chan_done = True
        except CodecError:  # not the DBC's length for its ID
            self.refuse(REFUSED_LENGTH)

    def refuse(self, reason: str) -> None:
        """A frame that cannot be used: counted; the first of each reason is an event."""
        n = self.refused[reason] = self.refused.get(reason, 0) + 1
        if n == 1:
            k = self.core.k
            self.events.append({"t": round(k * self.T, 6), "step": k, "event": "frame_refused", "reason": reason})

    def waive(self, vehicles: list[int], channel: bool) -> None:
        """Lockstep with outside nodes: their answer time for step k is over. The step no longer waits
        for what these followers' ECUs (and the channel, if ``channel``) have not sent; what they
        send later this step is late. Each one whose status (the last of its answers) is still
        missing is an ``answer_late`` event; one whose status came answered (a command it sent failed
        its check, or it sent none: the command monitor's, not late)."""
        k = self.core.k
        for i in vehicles:
            if i in self.waived:
                continue
            status_in = self.record.M[k, i] != LEADER_MODE
            if self.u[i - 1] is None or not status_in:
                self.waived.add(i)
            if not status_in:
                if not (self.plan and self.plan.ecu_silent(i, k)):
                    self.expect_status -= 1
                self._late(f"ecu{i}", [*([f"ECU_AccelCmd_{i}"] if self.u[i - 1] is None else []), f"ECU_Status_{i}"])
        if channel and not self.chan_done and self.expect_chan:
            self.expect_chan = False
            self._late("channel", ["CHAN_Done"])

    def _late(self, node: str, missing: list[str]) -> None:
        k = self.core.k
        self.late_answers[node] = self.late_answers.get(node, 0) + 1
        last, row = self.late_row.get(node, (-2, 0))
        self.late_row[node] = (k, row + 1 if last == k - 1 else 1)
        self.events.append({"t": round(k * self.T, 6), "step": k, "event": "answer_late", "node": node,
                            "missing": missing})

    def take_command(self, i: int, value: float, e2e_ok: bool, counter: int | None) -> None:
        """ECU_AccelCmd_i: applied if its E2E check passes and it is step k's (counter k mod 16)."""
        k = self.core.k
        self.cmd_frames.add(i)
        if i in self.waived:  # its answer time is over
            if e2e_ok:
                self.late_cmds += 1
            return
        if e2e_ok and counter == counter_of(k):
            if self.u[i - 1] is None:
                self.u[i - 1] = value
            else:  # one command per vehicle and step: the first is applied, the others reported
                self.conflicts += 1
                if (k, i) not in self._conflict_at:  # one event per vehicle and step (a flood is counted)
                    self._conflict_at.add((k, i))
                    self.events.append({"t": round(k * self.T, 6), "step": k, "event": "command_conflict",
                                        "vehicle": i, "applied": self.u[i - 1], "ignored": value})
                if i not in self._conflict_logged:  # one log line per vehicle: the rest are in the events
                    self._conflict_logged.add(i)
                    log.warning("step %d: a second ECU_AccelCmd_%d (%g, ignored; %g applied); further conflicts "
                                "are counted (summary.json command_conflicts)", k, i, value, self.u[i - 1])
        elif e2e_ok:
            if counter is not None and self.timing.late_command(counter, k):
                self.late_cmds += 1  # answered the previous step after its deadline
            else:
                self.stale_cmds += 1
        else:
            self.rejected_cmds += 1
            self.crc_rejects[i - 1] += 1
            name = f"ECU_AccelCmd_{i}"
            self.events.append({"t": round(k * self.T, 6), "step": k, "event": "crc_reject", "vehicle": i,
                                "message": name})
            log.info("step %d: %s failed its E2E check", k, name)

    def take_status(self, i: int, s: dict) -> None:
        """ECU_Status_i of step k (the first one counts; none from an ECU the plan says is silent)."""
        k, rec = self.core.k, self.record
        if s["Mode"] not in MODE_CHOICES:  # a value ECU_Status's Mode table does not have
            self.refuse(REFUSED_VALUE)
            return
        if s["Step"] == k & STEP_LOW_MASK and rec.M[k, i] == LEADER_MODE and i not in self.waived and not (
                self.plan and self.plan.ecu_silent(i, k)):
            rec.M[k, i] = s["Mode"]
            rec.AL[k, i] = s["Alpha"]
            rec.BE[k, i] = s["Beta"]
            rec.F[k, i] = s["RadarHold"] | s["EgoHold"] << 1 | s["Transfer"] << 2 | s["Distrust"] << 3
            self.status_seen += 1
            if s["RejectedFrames"]:  # V2V frames the ECU rejected (E2E or freshness)
                self.events.append({"t": round(k * self.T, 6), "step": k, "event": "v2v_rejected",
                                    "vehicle": i, "frames": int(s["RejectedFrames"])})

    @property
    def complete(self) -> bool:
        return ((self.chan_done or not self.expect_chan) and self.status_seen >= self.expect_status
                and (bool(self.plan) or None not in self.u  # with faults a command may be lost
                     or all(self._answered(i) for i, u in enumerate(self.u, start=1) if u is None)))

    def _answered(self, i: int) -> bool:
        """Follower i sent all it will send for step k without a valid command: its answer time is
        over, or it is outside and both its command (which failed its E2E check or had another
        step's counter) and its status are in."""
        return i in self.waived or (i in self.outside and i in self.cmd_frames
                                    and self.record.M[self.core.k, i] != LEADER_MODE)

    def missing(self) -> str:
        """What step k still waits for (for a timeout report)."""
        parts = [f"ECU_AccelCmd_{i}" for i, u in enumerate(self.u, start=1) if u is None]
        if self.status_seen < self.expect_status:
            parts.append(f"{self.expect_status - self.status_seen} ECU_Status frame(s)")
        if not self.chan_done and self.expect_chan:
            parts.append("CHAN_Done")
        return ", ".join(parts)

    def _canonical_order(self) -> None:
        """The step's per-frame events (one per ECU's frame: crc_reject, command_conflict,
        v2v_rejected) in vehicle order within each kind, whatever order the ECUs' frames came in
        (in ``up`` over the ideal medium that is the processes' order): ``up`` writes the twin's
        events.jsonl."""
        events = self.events
        tail = range(self._step_events, len(events))
        for kind in ARRIVAL_EVENTS:
            at = [n for n in tail if events[n]["event"] == kind]
            if len(at) > 1:
                for n, e in zip(at, sorted((events[n] for n in at), key=lambda e: e["vehicle"]), strict=True):
                    events[n] = e

    def finish(self) -> None:
        """Record step k and integrate to k+1 with the received commands.

        A missing command (the ECU is silent, its frame was dropped or failed E2E, or, in real
        time, it missed the deadline) goes to the command monitor: hold, then brake.  A status
        missing from an ECU the plan says is silent is recorded as NO_STATUS; in real time a
        status that missed the deadline keeps the mode of the last one.
        """
        k, c, plan, T, rec = self.core.k, self.core, self.plan, self.T, self.record
        self._canonical_order()
        rec.X[k] = c.x
        rec.V[k] = c.v
        if self.verifiers:  # commands no authenticator verified by the end of their step: rejected
            for i, ver in self.verifiers.items():
                n = ver.end_step(k + 1 - self.carry)
                if n:
                    self.mac_rejected_cmds += n
                    self.crc_rejects[i - 1] += n  # (PLANT_CmdMonitor.RejectedCmds)
                    self.events.append({"t": round(k * T, 6), "step": k, "event": "mac_reject", "vehicle": i,
                                        "message": f"ECU_AccelCmd_{i}", "frames": n})
                    log.info("step %d: %d ECU_AccelCmd_%d without a valid authenticator", k, n, i)
        if self.timing.deadlines:  # a command missing now missed its deadline
            for i, ui in enumerate(self.u, start=1):
                if ui is None and not (plan and plan.ecu_silent(i, k)):
                    self.misses += 1
                    self.events.append({"t": round(k * T, 6), "step": k, "event": "deadline_miss",
                                        "vehicle": i, "held_u": self.monitor.applied[i - 1]})
        if self.status_seen < self.n:
            M, AL, BE = rec.M, rec.AL, rec.BE
            for i in range(1, self.n + 1):
                if M[k, i] != LEADER_MODE:
                    continue
                if plan and plan.ecu_silent(i, k):
                    M[k, i] = NO_STATUS
                elif k > 0:
                    M[k, i], AL[k, i], BE[k, i] = M[k - 1, i], AL[k - 1, i], BE[k - 1, i]
        u = self.u
        lo, hi = self._lo, self._hi
        # the actuators apply what they can
        if self._clamping or self._out_of_range(u, lo, hi):
            u = [self._limit(k, i, ui, lo, hi) for i, ui in enumerate(u, start=1)]
            self._clamping = any(self.limited)
        applied, ev = self.monitor.apply(k, u, c.v[1:])
        if ev:
            self.events.extend(ev)
        mon = self.monitor
        if ev or any(self.crc_rejects) or OK != max(mon.state):
            for j in range(self.n):
                if mon.state[j] != OK or self.crc_rejects[j] or any(e["vehicle"] == j + 1 for e in ev):
                    self.monitor_frames.append(self.codec.encode("PLANT_CmdMonitor", {
                        "Vehicle": j + 1, "State": mon.state[j], "MissingSteps": min(mon.missing[j], 255),
                        "RejectedCmds": min(self.crc_rejects[j], 255), "Applied": applied[j],
                        "Step": k & STEP_LOW_MASK}))
                    self.crc_rejects[j] = 0
        rec.A[k, 0] = c.leader_command()
        rec.A[k, 1:] = applied
        if u is not self.u or None in u:  # a command missing or clamped: u differs from a
            rec.U_differs[k] = [NAN if ui is None else ui for ui in self.u]
        c.advance(applied)
        self._reset_step()

    @staticmethod
    def _out_of_range(u: list[float | None], lo: float, hi: float) -> bool:
        if None in u:  # a missing command
            return any(ui is not None and not lo <= ui <= hi for ui in u)
        values = cast(list[float], u)  # no None: checked above
        return min(values) < lo or max(values) > hi

    def _limit(self, k: int, i: int, u: float | None, lo: float, hi: float) -> float | None:
        """Command u of follower i clamped to the actuator limits; the first step of each
        episode of a clamped command is an ``accel_limited`` event."""
        if u is None:
            self.limited[i - 1] = False
            return None
        a = lo if u < lo else hi if u > hi else u
        if a != u and not self.limited[i - 1]:
            self.events.append({"t": round(k * self.T, 6), "step": k, "event": "accel_limited", "vehicle": i,
                                "command": u, "applied": a})
        self.limited[i - 1] = a != u
        return a

    def recording(self, wall_time_s: float = 0.0, events: list[dict] | None = None) -> Recording:
        """What ran so far (also when a run ends early)."""
        return self.record.recording(self.core.k, wall_time_s, events,
                                     {"crc_rejected_commands": self.rejected_cmds, "stale_commands": self.stale_cmds,
                                      "command_conflicts": self.conflicts,
                                      **({"mac_rejected_commands": self.mac_rejected_cmds} if self.verifiers else {})})

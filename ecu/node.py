"""The ECU of follower i as a frame-in/frames-out object (the ECU process only moves frames).

On ``SIM_Sync(k)`` the ECU takes the radar and ego frames of step k and the V2V
frames the channel delivered for step k-1 (DESIGN section 3): a V2V frame
counts (alpha or beta = 1) only if its E2E CRC is valid and its alive counter
is (k-1) mod 16 (lockstep; the timing strategy, :mod:`bus.timing`, says what
is fresh).  It runs the ECU application (:class:`ecu.logic.EcuLogic`: the controller
and its fail-safe rules) and answers with its BSM, its acceleration command and its
status, in that order (the BSMs are on the critical path through the channel emulator).  Frame faults of the run's fault
plan act on what it sends.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import can

from bus.codec import Codec
from bus.core import REFUSED_DUPLICATE, REFUSED_LENGTH, FrameCore
from bus.errors import CodecError
from bus.protocol import EGO_HOLD, END_OF_RUN, RADAR_HOLD, STEP_LOW_MASK, TRANSFER
from bus.timing import Lockstep, Timing
from ecu.controller import ControllerParams
from ecu.logic import EcuLogic, FailSafeParams
from ecu.plugin import V2V, PluginSpec

log = logging.getLogger(__name__)

LOCKSTEP = Lockstep()
DEFAULT_FAILSAFE = FailSafeParams()


class EcuFaults(Protocol):
    """What an ECU asks the run's fault plan: the frame faults on what it sends."""

    def __bool__(self) -> bool: ...

    def tx(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame as it goes on the bus at step k: None (dropped), corrupted or unchanged."""
        ...


@dataclass
class _Rx:
    accel: float
    counter: int | None
    ok: bool
    stamp: float  # bus timestamp of the frame
    position: float = 0.0  # the BSM's Position (a plug-in reads it)


class EcuCore(FrameCore):
    """Follower ``vehicle``'s ECU: decodes its frames by DBC name, runs the controller."""

    def __init__(self, codec: Codec, params: ControllerParams | PluginSpec, vehicle: int, timing: Timing = LOCKSTEP,
                 failsafe: FailSafeParams = DEFAULT_FAILSAFE, plan: EcuFaults | None = None,
                 steps: int | None = None) -> None:
        """``timing`` says which V2V frames are fresh and which SIM_Sync is the next; ``plan``: the
        run's fault plan (frame faults on this ECU's frames); ``steps``: the run's length (an
        end-of-run SIM_Sync counts only after step steps-1; None: whenever it comes)."""
        super().__init__()
        self.codec = codec
        self.vehicle = i = vehicle
        self.logic = EcuLogic(params, failsafe, vehicle, codec.quantizer(f"ECU_AccelCmd_{i}", "AccelCmd"))
        self.ctrl = self.logic.ctrl
        #: a plug-in reads the whole V2V frames (position, age), CACC-DIFT the accelerations
        self.frames = self.logic.plugin is not None
        self.T = params.T
        self.plan = plan
        msg = codec.message
        self.id_sync = msg("SIM_Sync").frame_id
        self.id_radar = msg(f"PLANT_Radar_{i}").frame_id
        self.id_ego = msg(f"PLANT_Ego_{i}").frame_id
        # V2V from i-1 (hop 1) and i-2 (hop 2); vehicle 1 has only the leader ahead
        self.id_rx = {msg(f"V2V_Rx_{i - h}_{i}").frame_id: h for h in (1, 2) if i - h >= 0}
        #: the frames this node reads (bus filters)
        self.listen = [self.id_sync, self.id_radar, self.id_ego, *self.id_rx]
        self.triggers = [self.id_sync]  # it answers SIM_Sync only
        self.names = (f"V2V_BSM_{i}", f"ECU_AccelCmd_{i}", f"ECU_Status_{i}")
        self.radar: dict | None = None
        self.ego: dict | None = None
        self.rx: dict[int, _Rx] = {}
        self.timing = timing
        self.used_counter: dict[int, int | None] = {}
        self.sync_stamp = 0.0
        self.rejected = 0  # frames rejected (E2E or freshness) since the last step
        self.last_step: int | None = None  # the last SIM_Sync taken (None: the next one is taken)
        self.steps = steps
        self.answer_from = 0  # steps before this are computed but not answered (after a hang)
        self.ended = False

    def bus_off(self) -> None:
        """The connection was cut: what was received and not yet used is gone with it."""
        self.rx.clear()
        self.radar = self.ego = None
        self.last_step = None  # steps went by while it was off: the next SIM_Sync is taken

    def resume(self, step: int) -> None:
        """Continued after a hang: the steps before ``step`` are computed from the queued frames
        but not answered (the plant has moved on)."""
        self.answer_from = step

    def handle(self, frame: can.Message) -> list[can.Message]:
        """Take one received frame; return the frames to send (only on SIM_Sync)."""
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        try:
            # the plant sends one of each per step, right before SIM_Sync: the last one counts,
            # and one before it in the same step was not the plant's (counted)
            if fid == self.id_radar:
                radar = self.codec.decode(frame).signals
                if self.radar is not None:
                    self.refuse(REFUSED_DUPLICATE)
                self.radar = radar
            elif fid == self.id_ego:
                ego = self.codec.decode(frame).signals
                if self.ego is not None:
                    self.refuse(REFUSED_DUPLICATE)
                self.ego = ego
            elif fid in self.id_rx:
                d = self.codec.decode(frame)
                self.deliver(self.id_rx[fid], float(d.signals["Accel"]), d.counter, bool(d.e2e_ok), frame.timestamp,
                             float(d.signals["Position"]))
            elif fid == self.id_sync:
                k = self.codec.decode(frame).signals["Step"]
            else:
                return []
        except CodecError:  # not the DBC's length for its ID
            self.refuse(REFUSED_LENGTH)
            return []
        if fid == self.id_sync:
            k = int(k)
            why = self.refused_sync(k, self.last_step, frame.timestamp)
            if why is not None:
                self.refuse(why)
                return []
            if k == END_OF_RUN:
                self.ended = True
                return []
            self.sync_stamp = frame.timestamp  # (V2V ages are taken from it)
            return self.step(k)
        return []

    def deliver(self, hop: int, accel: float, counter: int | None, e2e_ok: bool, stamp: float = 0.0,
                position: float = 0.0) -> None:
        """A V2V frame from predecessor i-hop was received (the newest of each hop is kept for the next step)."""
        self.rx[hop] = _Rx(accel, counter, e2e_ok, stamp, position)

    def taken(self) -> dict[int, tuple[float, float]]:
        """The received V2V frames' (acceleration, position), by hop, removed from the receive
        buffer (the twin's fast path takes them over after a step the frame engine ran)."""
        out = {hop: (rx.accel, rx.position) for hop, rx in self.rx.items()}
        self.rx.clear()
        return out

    def _v2v(self, hop: int, k: int) -> _Rx | None:
        rx = self.rx.pop(hop, None)
        if rx is None:
            return None
        if rx.ok and self.timing.v2v_fresh(rx.counter, k, self.sync_stamp - rx.stamp, self.used_counter.get(hop)):
            self.used_counter[hop] = rx.counter
            return rx
        self.rejected += 1
        log.debug("ECU %d step %d: rejected V2V hop %d (e2e %s, counter %s)", self.vehicle, k, hop, rx.ok, rx.counter)
        return None

    def _frames(self, got: dict[int, _Rx]) -> dict[int, V2V]:
        """The delivered frames as a plug-in sees them; the age is T in lockstep (the frame of step
        k-1, as in the twin: deterministic), the bus stamps' difference in real time."""
        wall = self.timing.wall_clock
        return {hop: V2V(rx.accel, rx.position, self.sync_stamp - rx.stamp if wall else self.T)
                for hop, rx in got.items()}

    def step(self, k: int) -> list[can.Message]:
        r1, r2 = self._v2v(1, k), self._v2v(2, k)
        a1 = None if r1 is None else r1.accel
        a2 = None if r2 is None else r2.accel
        v2v = None
        if self.frames:
            v2v = self._frames({hop: rx for hop, rx in ((1, r1), (2, r2)) if rx is not None})
        r, ego = self.radar, self.ego
        self.radar = self.ego = None  # each step needs its own sensor frames
        out = self.logic.step(k, None if r is None else (r["Range"], r["RangeRate"], r["Valid"]),
                              None if ego is None else (ego["Position"], ego["Speed"], ego["Accel"]), a1, a2, v2v)
        u = out.u
        bsm, cmd, status = self.names
        enc = self.codec.encode
        f = out.flags
        frames = [
            enc(bsm, {"Position": out.position, "Accel": u}, counter=k),
            enc(cmd, {"AccelCmd": u}, counter=k),
            enc(status, {"Mode": out.mode, "Alpha": out.alpha, "Beta": out.beta, "SpacingError": out.e,
                         "RejectedFrames": min(self.rejected, 255), "Step": k & STEP_LOW_MASK,
                         "RadarHold": int(bool(f & RADAR_HOLD)), "EgoHold": int(bool(f & EGO_HOLD)),
                         "Transfer": int(bool(f & TRANSFER))}, counter=k),
        ]
        self.rejected = 0
        self.last_step = k
        if k < self.answer_from:
            return []  # a step it slept through: the plant has moved on
        plan = self.plan
        if plan:
            sent = (plan.tx(bsm, k, frames[0]), plan.tx(cmd, k, frames[1]))
            frames = [x for x in sent if x is not None] + [frames[2]]
        return frames

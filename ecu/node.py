"""The ECU of follower i as a frame-in/frames-out object (the ECU process only moves frames).

On ``SIM_Sync(k)`` the ECU takes the radar and ego frames of step k and the V2V
frames the channel delivered for step k-1 (DESIGN section 3): a V2V frame
counts (alpha or beta = 1) only if its E2E CRC is valid and its alive counter
is (k-1) mod 16 (lockstep; the timing strategy, :mod:`bus.timing`, says what
is fresh).  It runs the ECU application (:class:`ecu.logic.EcuLogic`: the controller
and its fail-safe rules) and answers with its BSM, its acceleration command and its
status, in that order (the BSMs are on the critical path through the channel emulator).  Frame faults of the run's fault
plan act on what it sends.

With authentication (a :class:`bus.secoc.Profile`) it signs its BSM and command, each followed by
its cryptographic PDU (``SEC_BSM_i``, ``SEC_AccelCmd_i``: a dropped frame is not sent, a corrupted
one is corrupted after signing), and takes a V2V frame only once its ``SEC_Rx`` verifies it
(freshness value = the step it belongs to, which is the ECU's own step when it comes); one that
was never verified when it is due is rejected, as a frame failing its E2E check is: the link is lost.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import can

from bus.codec import Codec
from bus.core import REFUSED_DUPLICATE, REFUSED_LENGTH, REFUSED_MAC, FrameCore
from bus.errors import CodecError
from bus.protocol import EGO_HOLD, END_OF_RUN, RADAR_HOLD, SECOC_PDU_LENGTH, STEP_LOW_MASK, TRANSFER
from bus.secoc import Authenticator, Profile, Verifier, secured
from bus.timing import Lockstep, Timing
from ecu.controller import ControllerParams
from ecu.logic import EcuLogic, FailSafeParams
from ecu.misbehaviour import DetectorParams, MisbehaviourDetector
from ecu.plugin import V2V, PluginSpec

log = logging.getLogger(__name__)

LOCKSTEP = Lockstep()
DEFAULT_FAILSAFE = FailSafeParams()


class EcuFaults(Protocol):
    """What an ECU asks the run's fault plan: the frame faults on what it sends."""

    def __bool__(self) -> bool: ...

    def send(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame the ECU hands to its SecOC (or, without it, sends) at step k: None (dropped),
        falsified or unchanged (bus.secoc.secured: then :meth:`wire`)."""
        ...

    def wire(self, message: str, k: int, frame: can.Message) -> can.Message:
        """The (signed) frame as it goes on the bus at step k: corrupted or unchanged."""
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
                 steps: int | None = None, secoc: Profile | None = None,
                 detector: DetectorParams | None = None) -> None:
        """``timing`` says which V2V frames are fresh and which SIM_Sync is the next; ``plan``: the
        run's fault plan (frame faults on this ECU's frames); ``steps``: the run's length (an
        end-of-run SIM_Sync counts only after step steps-1; None: whenever it comes); ``secoc``:
        the run's authentication (None: off); ``detector``: the misbehaviour detection of its
        predecessor's BSMs (ecu.misbehaviour; None: off)."""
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
        #: authentication: the signers of its BSM and command ((SEC frame ID, authenticator) or
        #: None), a verifier per V2V hop and the SEC_Rx IDs by hop
        self.sign_bsm: tuple[int, Authenticator] | None = None
        self.sign_cmd: tuple[int, Authenticator] | None = None
        self.verifiers: dict[int, Verifier] = {}
        self.id_sec_rx: dict[int, int] = {}
        if secoc is not None and secoc.protects("V2V_BSM"):
            self.sign_bsm = (msg(f"SEC_BSM_{i}").frame_id, secoc.authenticator(i, self._data_id(f"V2V_BSM_{i}")))
            for hop in self.id_rx.values():
                src = i - hop
                self.id_sec_rx[msg(f"SEC_Rx_{src}_{i}").frame_id] = hop
                self.verifiers[hop] = secoc.verifier(src, self._data_id(f"V2V_Rx_{src}_{i}"))
            self.listen += list(self.id_sec_rx)
        if secoc is not None and secoc.protects("ECU_AccelCmd"):
            self.sign_cmd = (msg(f"SEC_AccelCmd_{i}").frame_id,
                             secoc.authenticator(i, self._data_id(f"ECU_AccelCmd_{i}")))
        #: what it sends, in order, by DBC name
        self.sends = tuple(n for n, on in ((self.names[0], True), (f"SEC_BSM_{i}", self.sign_bsm is not None),
                                           (self.names[1], True), (f"SEC_AccelCmd_{i}", self.sign_cmd is not None),
                                           (self.names[2], True)) if on)
        #: a frame that came while it is at step s and was not verified is rejected at step s + 1 + carry
        self.carry = 1 if timing.wall_clock else 0
        self.mac_rejected = 0  # V2V frames never authenticated (also in rejected and refused)
        #: the check of i-1's BSMs against the own radar; while it distrusts i-1 that link counts as down
        self.detector = None if detector is None else MisbehaviourDetector(detector)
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

    def _data_id(self, name: str) -> int:
        data_id = self.codec.e2e_data_id(name)
        assert data_id is not None, f"{name} has no E2EDataID"
        return data_id

    def bus_off(self) -> None:
        """The connection was cut: what was received and not yet used is gone with it."""
        self.rx.clear()
        for ver in self.verifiers.values():
            ver.clear()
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
        hop = self.id_sec_rx.get(fid) if self.id_sec_rx else None
        if hop is not None:  # a cryptographic PDU: it verifies a V2V frame that came before it, or none
            data = bytes(frame.data)
            if len(data) != SECOC_PDU_LENGTH:
                self.refuse(REFUSED_LENGTH)
            elif self.last_step is not None:  # (no step yet: nothing pending it could verify)
                got = self.verifiers[hop].cryptographic(data, self.last_step)
                if got is not None:
                    self.deliver(*got)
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
                rx = (self.id_rx[fid], float(d.signals["Accel"]), d.counter, bool(d.e2e_ok), frame.timestamp,
                      float(d.signals["Position"]))
                if self.verifiers:  # it waits for its SEC_Rx
                    self.verifiers[rx[0]].authentic(bytes(frame.data), rx, -1 if self.last_step is None
                                                    else self.last_step)
                else:
                    self.deliver(*rx)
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
        if self.verifiers:  # V2V frames of the steps before that no SEC_Rx verified: rejected
            for ver in self.verifiers.values():
                n = ver.end_step(k - self.carry)
                if n:
                    self.rejected += n
                    self.mac_rejected += n
                    self.refused[REFUSED_MAC] = self.refused.get(REFUSED_MAC, 0) + n
        r1, r2 = self._v2v(1, k), self._v2v(2, k)
        r, ego = self.radar, self.ego
        distrust = False
        if self.detector is not None:
            valid = r is not None and r["Valid"]
            verdict = self.detector.observe(
                k, (r["Range"], r["RangeRate"]) if r is not None and valid else None,
                None if ego is None else ego["Position"], None if ego is None else ego["Accel"],
                None if r1 is None else (r1.position, r1.accel))
            if not verdict.trusted:
                distrust, r1 = True, None  # its link counts as down (DIFT switches)
        a1 = None if r1 is None else r1.accel
        a2 = None if r2 is None else r2.accel
        v2v = None
        if self.frames:
            v2v = self._frames({hop: rx for hop, rx in ((1, r1), (2, r2)) if rx is not None})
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
                         "Transfer": int(bool(f & TRANSFER)), "Distrust": int(distrust)}, counter=k),
        ]
        self.rejected = 0
        self.last_step = k
        if k < self.answer_from:
            return []  # a step it slept through: the plant has moved on
        plan = self.plan
        if not plan and self.sign_bsm is None and self.sign_cmd is None:
            return frames
        return [*secured(bsm, k, frames[0], self.sign_bsm, plan), *secured(cmd, k, frames[1], self.sign_cmd, plan),
                frames[2]]

"""The ECU of follower i as a frame-in/frames-out object (the ECU process only moves frames).

On ``SIM_Sync(k)`` the ECU takes the newest radar and ego frames and the V2V
frames the channel delivered for step k-1 (DESIGN section 3): a V2V frame
counts (alpha or beta = 1) only if its E2E CRC is valid and its alive counter
is (k-1) mod 16.  It runs the pure controller and answers with its BSM, its
acceleration command and its status, in that order (the BSMs are on the
critical path through the channel emulator).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import can

from bus.codec import Codec
from ecu.controller import Controller, ControllerParams

log = logging.getLogger(__name__)

END_OF_RUN = 0xFFFFFFFF  # SIM_Sync Step value that ends the run: every node exits


@dataclass
class _Rx:
    accel: float
    counter: int | None
    ok: bool
    stamp: float  # bus timestamp of the frame


class EcuCore:
    """Follower ``vehicle``'s ECU: decodes its frames by DBC name, runs the controller."""

    def __init__(self, codec: Codec, params: ControllerParams, vehicle: int, max_age_s: float | None = None) -> None:
        """``max_age_s`` None: lockstep freshness (the frame's counter is that of step k-1);
        a number: real-time freshness by age (received at most that long before SIM_Sync, and
        not a repeat of the counter already used)."""
        self.codec = codec
        self.vehicle = i = vehicle
        self.ctrl = Controller(params, vehicle)
        msg = codec.message
        self.id_sync = msg("SIM_Sync").frame_id
        self.id_radar = msg(f"PLANT_Radar_{i}").frame_id
        self.id_ego = msg(f"PLANT_Ego_{i}").frame_id
        # V2V from i-1 (hop 1) and i-2 (hop 2); vehicle 1 has only the leader ahead
        self.id_rx = {msg(f"V2V_Rx_{i - h}_{i}").frame_id: h for h in (1, 2) if i - h >= 0}
        #: the frames this node reads (bus filters)
        self.listen = [self.id_sync, self.id_radar, self.id_ego, *self.id_rx]
        self.q_cmd = codec.quantizer(f"ECU_AccelCmd_{i}", "AccelCmd")
        self.names = (f"V2V_BSM_{i}", f"ECU_AccelCmd_{i}", f"ECU_Status_{i}")
        self.radar: dict | None = None
        self.ego: dict | None = None
        self.rx: dict[int, _Rx] = {}
        self.max_age_s = max_age_s
        self.used_counter: dict[int, int | None] = {}
        self.sync_stamp = 0.0
        self.rejected = 0  # frames rejected (E2E or freshness) since the last step
        self.last_step: int | None = None
        self.ended = False

    def handle(self, frame: can.Message) -> list[can.Message]:
        """Take one received frame; return the frames to send (only on SIM_Sync)."""
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        if fid == self.id_radar:
            self.radar = self.codec.decode(frame).signals
        elif fid == self.id_ego:
            self.ego = self.codec.decode(frame).signals
        elif fid in self.id_rx:
            d = self.codec.decode(frame)
            self.rx[self.id_rx[fid]] = _Rx(d.signals["Accel"], d.counter, bool(d.e2e_ok), frame.timestamp)
        elif fid == self.id_sync:
            k = self.codec.decode(frame).signals["Step"]
            self.sync_stamp = frame.timestamp
            if k == END_OF_RUN:
                self.ended = True
                return []
            return self.step(int(k))
        return []

    def _v2v(self, hop: int, k: int) -> float | None:
        rx = self.rx.pop(hop, None)
        if rx is None:
            return None
        if self.max_age_s is None:
            fresh = rx.counter == (k - 1) % 16
        else:
            fresh = self.sync_stamp - rx.stamp <= self.max_age_s and rx.counter != self.used_counter.get(hop)
        if rx.ok and fresh:
            self.used_counter[hop] = rx.counter
            return rx.accel
        self.rejected += 1
        log.debug("ECU %d step %d: rejected V2V hop %d (e2e %s, counter %s)", self.vehicle, k, hop, rx.ok, rx.counter)
        return None

    def step(self, k: int) -> list[can.Message]:
        if k == self.last_step:
            return []  # a repeated SIM_Sync: already answered
        if self.radar is None or self.ego is None:
            raise RuntimeError(f"ECU {self.vehicle}: SIM_Sync({k}) before its radar and ego frames")
        a1, a2 = self._v2v(1, k), self._v2v(2, k)
        r, ego = self.radar, self.ego
        out = self.ctrl.step(r["Range"], r["RangeRate"], ego["Speed"], a1, a2)
        u = self.q_cmd(out.u)
        self.ctrl.applied(u)
        bsm, cmd, status = self.names
        enc = self.codec.encode
        frames = [
            enc(bsm, {"Position": ego["Position"], "Accel": u}, counter=k),
            enc(cmd, {"AccelCmd": u}, counter=k),
            enc(status, {"Mode": int(out.mode), "Alpha": out.alpha, "Beta": out.beta, "SpacingError": out.e,
                         "RejectedFrames": min(self.rejected, 255), "Step": k & 0xFFFF}, counter=k),
        ]
        self.rejected = 0
        self.last_step = k
        return frames

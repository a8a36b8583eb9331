#!/usr/bin/env python3
"""A CACC-DIFT follower ECU outside ecu-sim: a device under test for ``ecu-sim up --external ecuN``.

It imports nothing of ecu-sim: the standard library, python-can (its stock ``socketcand``
client) and cantools. Its contract is the DBC (``dbc/platoon.dbc``) and docs/device-under-test.md:

* every frame is encoded and decoded by its DBC name (``PLANT_Radar_3``, ``V2V_BSM_3``, ...) with
  cantools; physical values are saturated to the signal's DBC range before encoding;
* E2E protected messages (DBC attribute ``E2EProfile`` = ``P02``) carry AUTOSAR E2E profile 2:
  byte 0 = CRC-8 (polynomial 0x2F, init 0xFF, final XOR 0xFF) over bytes 1.. and then the
  message's ``E2EDataID`` attribute (``cantools.autosar.compute_profile2_crc``), and a 4-bit
  alive counter (signal ``Counter``) = step mod 16;
* on ``SIM_Sync(k)`` it takes the radar and ego frames of step k and the V2V frames the channel
  forwarded (``V2V_Rx_<i-1>_<i>``, ``V2V_Rx_<i-2>_<i>``), runs CACC-DIFT (Gong et al. 2019, the
  exact discretisation of eq. 16) inside the fail-safe rules, and answers ``V2V_BSM_i``,
  ``ECU_AccelCmd_i`` and ``ECU_Status_i``, in that order, with counter k mod 16;
* the end-of-run ``SIM_Sync`` (Step = 0xFFFFFFFF) ends it (exit status 0).

Run it against a run waiting for it (see README.md beside this file)::

    ecu-sim up scenarios/ngsim.yaml --external ecu3
    python examples/python_ecu/cacc_ecu.py --host 127.0.0.1 --port PORT --channel vcan0 --vehicle 3
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.autosar import compute_profile2_crc

END_OF_RUN = 0xFFFFFFFF  # SIM_Sync.Step of the end-of-run frame
COUNTER_MODULO = 16  # the E2E alive counter has 4 bits
STEP_LOW_MASK = 0xFFFF  # ECU_Status.Step carries the low 16 bits of the step
MODES = ("CACC1", "CACC2", "CACC3", "ACC")  # the controllers; (alpha, beta) = (1,1), (1,0), (0,1), (0,0)
SAME_U = 0.0005  # m/s^2: half a step of the command's 0.001 m/s^2 resolution (DBC scale)
IDLE_POLL_S = 1.0
DEFAULT_DBC = Path(__file__).resolve().parents[2] / "dbc" / "platoon.dbc"

log = logging.getLogger("cacc_ecu")


# ---- the controller (Gong et al. 2019, section III) ----------------------------------------


@dataclass(frozen=True)
class ControllerParams:
    w: dict[str, float]  # w_K per mode (Table 1): CACC1, CACC2, CACC3, ACC
    h_d: float = 1.0  # desired time headway, s (eq. 4)
    L: float = 5.0  # standstill distance, m (eq. 4)
    T: float = 0.1  # step, s
    vehicle_length: float = 5.0  # the radar measures the bumper gap x_{i-1} - x_i - length
    policy: str = "dift"  # dift | fift
    discretisation: str = "exact"  # exact (eq. 16 solved for u) | literal (eq. 19 as printed)


@dataclass(frozen=True)
class FailSafeParams:
    sensor_timeout_s: float = 0.5
    decel: float = 2.0  # m/s^2, braking in FAULT (positive number)
    max_jerk: float = 2.5  # m/s^3, FAULT ramp and bumpless transfer


class Cacc:
    """CACC-DIFT (or the FIFT baseline) of follower ``vehicle``: mode from (alpha, beta), then
    u = (w^2 e + w dv + u_ff) / (1 + w h_d) (eq. 16 with de/dt = dv - h_d u(k)), where u_ff is the
    sum of the feedforward filters F = 1/(1 + h_d s) (forward Euler, eqs. 20-21) of the
    accelerations received from i-1 (alpha) and i-2 (beta); a filter keeps its state while its
    link is down (its input is 0)."""

    def __init__(self, p: ControllerParams, vehicle: int) -> None:
        self.p, self.vehicle = p, vehicle
        self.w = tuple(p.w[m] for m in MODES)  # indexed by mode value
        self.k_ff = p.T / p.h_d
        self.e_offset = p.vehicle_length - p.L
        self.exact = p.discretisation == "exact"
        self.u_ff1 = self.u_ff2 = self.u_prev = 0.0

    def select(self, have1: bool, have2: bool) -> tuple[int, int, int]:
        """alpha, beta, mode value (0 CACC1, 1 CACC2, 2 CACC3, 3 ACC). Vehicle 1 has only the
        leader ahead: beta = 0. FIFT: CACC1 (vehicle 1: CACC2) only while every link is up."""
        has_two = self.vehicle >= 2
        a = 1 if have1 else 0
        b = 1 if have2 and has_two else 0
        if self.p.policy == "fift" and not (a == 1 and (b == 1 or not has_two)):
            a = b = 0
        return a, b, (1 - a) * 2 + (1 - b)

    def step(self, gap: float, rate: float, v: float, a1: float | None,
             a2: float | None) -> tuple[float, int, int, int, float]:
        """(u, mode, alpha, beta, e) from the radar gap and range rate, the own speed and the
        V2V accelerations of i-1 and i-2 (None: no valid, fresh frame)."""
        h_d = self.p.h_d
        alpha, beta, mode = self.select(a1 is not None, a2 is not None)
        w = self.w[mode]
        k_ff = self.k_ff
        self.u_ff1 += k_ff * ((a1 if alpha and a1 is not None else 0.0) - self.u_ff1)
        self.u_ff2 += k_ff * ((a2 if beta and a2 is not None else 0.0) - self.u_ff2)
        u_ff = self.u_ff1 + self.u_ff2
        e = gap + self.e_offset - h_d * v  # eq. 5: x_{i-1} - x_i - L - h_d v_i
        if self.exact:
            u = (w * w * e + w * rate + u_ff) / (1.0 + w * h_d)
        else:
            u = w * w * e + w * (rate - h_d * self.u_prev) + u_ff
        self.u_prev = u
        return u, mode, alpha, beta, e


# ---- the fail-safe rules around it (docs/faults.md "ECU") ----------------------------------

RADAR_HOLD, EGO_HOLD, TRANSFER = 1, 2, 4


def ramp(current: float, target: float, max_step: float) -> float:
    d = target - current
    return target if abs(d) <= max_step else current + math.copysign(max_step, d)


@dataclass
class Answer:
    u: float  # the command, quantised as the DBC carries it
    mode: str  # CACC1, CACC2, CACC3, ACC or FAULT
    alpha: int
    beta: int
    e: float
    flags: int
    position: float


class Application:
    """Sensor dead reckoning (hold, then FAULT after the timeout), FAULT braking to standstill,
    bumpless transfer from the applied acceleration, around :class:`Cacc`."""

    def __init__(self, p: ControllerParams, fs: FailSafeParams, vehicle: int,
                 quantize: Callable[[float], float]) -> None:
        self.ctrl = Cacc(p, vehicle)
        self.T, self.fs, self.q = p.T, fs, quantize
        self.timeout_steps = int(round(fs.sensor_timeout_s / p.T))
        self.du = fs.max_jerk * p.T
        self.radar_last: tuple[float, float] | None = None
        self.radar_age = 0
        self.ego_last: tuple[float, float] | None = None
        self.ego_age = 0
        self.u_sent: float | None = None
        self.transfer = False
        self.fault = False

    def step(self, k: int, radar: tuple[float, float, int] | None, ego: tuple[float, float, float] | None,
             a1: float | None, a2: float | None) -> Answer:
        """radar: (Range, RangeRate, Valid) of this step or None; ego: (Position, Speed, Accel =
        the acceleration applied over step k-1) or None; a1/a2: the V2V accelerations or None."""
        if (radar is not None and ego is not None and radar[2] and not self.transfer and not self.fault
                and self.u_sent is not None and abs(ego[2] - self.u_sent) <= SAME_U):
            # fresh sensors, the last command applied: the controller's output as it is
            self.radar_last, self.radar_age = (radar[0], radar[1]), 0
            self.ego_last, self.ego_age = (ego[0], ego[1]), 0
            u, mode, alpha, beta, e = self.ctrl.step(radar[0], radar[1], ego[1], a1, a2)
            u = self.q(u)
            self.ctrl.u_prev = u
            self.u_sent = u
            return Answer(u, MODES[mode], alpha, beta, e, 0, ego[0])
        T, flags = self.T, 0
        gap = rate = x = v = None
        if radar is not None and radar[2]:
            gap, rate = radar[0], radar[1]
            self.radar_last, self.radar_age = (gap, rate), 0
        else:
            self.radar_age += 1
            if self.radar_last is not None and self.radar_age <= self.timeout_steps:
                g0, rate = self.radar_last
                gap = g0 + rate * T * self.radar_age  # range grows by range rate x T per step
                flags |= RADAR_HOLD
        applied = None
        if ego is not None:
            x, v, applied = ego
            self.ego_last, self.ego_age = (x, v), 0
        else:
            self.ego_age += 1
            if self.ego_last is not None:
                x0, v0 = self.ego_last
                u0 = self.u_sent or 0.0
                self.ego_last = (x0 + T * v0 + 0.5 * T * T * u0, max(0.0, v0 + T * u0))
                if self.ego_age <= self.timeout_steps:
                    x, v = self.ego_last
                    flags |= EGO_HOLD
        ref = applied if applied is not None else (self.u_sent if self.u_sent is not None else 0.0)
        if self.u_sent is None:
            self.transfer = k > 0  # started in the middle of a run
        elif applied is not None and abs(applied - self.u_sent) > SAME_U:
            self.transfer = True  # the last command was not applied
        have1, have2 = a1 is not None, a2 is not None
        if gap is None or v is None or rate is None or x is None:
            # FAULT: no usable range or speed: ramp to -decel, never below standstill
            self.fault = True
            if v is None and self.ego_last is not None:
                x, v = self.ego_last
            target = -self.fs.decel
            if v is not None:
                target = max(target, -v / T)
            u = self.q(ramp(ref, target, self.du))
            if v is not None and v + T * u < 0:
                u = self.q(-v / T)
                if v + T * u < 0:
                    u = self.q(u + 0.001)
            alpha, beta, _ = self.ctrl.select(have1, have2)
            self.ctrl.u_prev = u
            self.u_sent = u
            return Answer(u, "FAULT", alpha, beta, 0.0, flags, x if x is not None else 0.0)
        if self.fault:
            self.fault = False
            self.transfer = True
        u, mode, alpha, beta, e = self.ctrl.step(gap, rate, v, a1, a2)
        if self.transfer:
            if abs(u - ref) <= self.du:
                self.transfer = False
            else:
                u = ref + math.copysign(self.du, u - ref)
                flags |= TRANSFER
        u = self.q(u)
        self.ctrl.u_prev = u
        self.u_sent = u
        return Answer(u, MODES[mode], alpha, beta, e, flags, x)


# ---- frames: the DBC's names, E2E profile 2 ------------------------------------------------


def attribute(message: cantools.database.can.Message, name: str) -> Any:
    """A message's DBC attribute (an ENUM as its choice name), else the definition's default."""
    dbc = message.dbc
    if dbc is None:
        return None
    attr = dbc.attributes.get(name)
    definition = attr.definition if attr is not None else dbc.attribute_definitions.get(name)
    if definition is None:
        return None
    value = attr.value if attr is not None else definition.default_value
    if definition.type_name == "ENUM" and isinstance(value, int):
        return definition.choices[value]
    return value


class Frames:
    """The DBC seen from follower ``vehicle``: IDs by name, encode with saturation, counter and
    CRC, decode with the E2E check."""

    def __init__(self, db: cantools.database.can.Database, vehicle: int) -> None:
        i = vehicle
        self.messages = {m.name: m for m in db.messages}
        self.data_id = {name: int(attribute(m, "E2EDataID"))
                        for name, m in self.messages.items() if attribute(m, "E2EProfile") == "P02"}
        self.by_id = {m.frame_id: m for m in db.messages if not m.is_extended_frame}
        need = ["SIM_Sync", f"PLANT_Radar_{i}", f"PLANT_Ego_{i}", f"V2V_BSM_{i}", f"ECU_AccelCmd_{i}",
                f"ECU_Status_{i}"] + [f"V2V_Rx_{i - h}_{i}" for h in (1, 2) if i - h >= 0]
        missing = [n for n in need if n not in self.messages]
        if missing:
            raise KeyError(f"the DBC has no {', '.join(missing)}")
        ident = {n: self.messages[n].frame_id for n in need}
        self.id_sync, self.id_radar, self.id_ego = ident["SIM_Sync"], ident[f"PLANT_Radar_{i}"], ident[f"PLANT_Ego_{i}"]
        self.id_rx = {ident[f"V2V_Rx_{i - h}_{i}"]: h for h in (1, 2) if i - h >= 0}  # ID -> hop
        self.out = (f"V2V_BSM_{i}", f"ECU_AccelCmd_{i}", f"ECU_Status_{i}")
        status_mode = self.messages[f"ECU_Status_{i}"].get_signal_by_name("Mode")
        self.mode_value = {str(name): int(value) for value, name in (status_mode.choices or {}).items()}

    def quantizer(self, name: str, signal: str) -> Callable[[float], float]:
        """The value a receiver decodes after encoding v: saturated, then raw = round((v - offset)
        / scale), back to scale x raw + offset."""
        sig = self.messages[name].get_signal_by_name(signal)
        lo = -math.inf if sig.minimum is None else sig.minimum
        hi = math.inf if sig.maximum is None else sig.maximum
        scale, offset = sig.scale, sig.offset

        def q(v: float) -> float:
            v = lo if v < lo else hi if v > hi else v
            return round((v - offset) / scale) * scale + offset

        return q

    def encode(self, name: str, values: dict[str, float], counter: int) -> can.Message:
        m = self.messages[name]
        data_id = self.data_id.get(name)
        signals: dict[str, float] = {}
        for sig in m.signals:
            if sig.name == "CRC" and data_id is not None:
                signals["CRC"] = 0  # computed below
            elif sig.name == "Counter":
                signals["Counter"] = counter % COUNTER_MODULO
            else:
                v = values[sig.name]
                if sig.minimum is not None and v < sig.minimum:
                    v = sig.minimum
                if sig.maximum is not None and v > sig.maximum:
                    v = sig.maximum
                signals[sig.name] = v
        payload = bytes(m.encode(signals, scaling=True, strict=False))
        if data_id is not None:
            payload = bytes([compute_profile2_crc(payload, data_id)]) + payload[1:]
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=payload, dlc=m.length)

    def e2e_ok(self, name: str, data: bytes) -> bool:
        return compute_profile2_crc(data, self.data_id[name]) == data[0]


# ---- the ECU: frames in, frames out --------------------------------------------------------


@dataclass(frozen=True)
class Timing:
    """lockstep: a V2V frame is fresh when its counter is that of step k-1, and SIM_Sync(k)
    must follow SIM_Sync(k-1). realtime (period = T / speedup of wall clock): fresh when at most
    1.5 periods older than SIM_Sync(k) by the bus's stamps, of step k-1 or k-2 and not the
    counter already used; SIM_Sync may skip steps (no further ahead than the stamps moved plus
    2.5 periods); the ECU answers only the newest step waiting."""

    realtime: bool = False
    period_s: float = 0.1

    def fresh(self, counter: int, k: int, age_s: float, used: int | None) -> bool:
        if not self.realtime:
            return counter == (k - 1) % COUNTER_MODULO
        return (age_s <= 1.5 * self.period_s and counter != used
                and (k - counter) % COUNTER_MODULO in (1, 2))

    def next_step(self, k: int, last: int, elapsed_s: float) -> bool:
        if not self.realtime:
            return k == last + 1
        return last < k <= last + 2.5 + elapsed_s / self.period_s


class Ecu:
    def __init__(self, frames: Frames, app: Application, timing: Timing) -> None:
        self.f, self.app, self.timing = frames, app, timing
        self.radar: tuple[float, float, int] | None = None
        self.ego: tuple[float, float, float] | None = None
        self.rx: dict[int, tuple[float, int, bool, float]] = {}  # hop -> (accel, counter, e2e ok, stamp)
        self.used: dict[int, int] = {}
        self.last_step: int | None = None
        self.sync_stamp = 0.0
        self.rejected = 0  # V2V frames rejected since the last answer (ECU_Status.RejectedFrames)
        self.rejected_total = 0
        self.refused: dict[str, int] = {}
        self.steps = 0
        self.ended = False

    def refuse(self, why: str) -> None:
        self.refused[why] = self.refused.get(why, 0) + 1

    def handle(self, frame: can.Message) -> list[can.Message]:
        """One received frame; the answers (only on a SIM_Sync that is the step clock's next)."""
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        fid, f = frame.arbitration_id, self.f
        if fid != f.id_sync and fid != f.id_radar and fid != f.id_ego and fid not in f.id_rx:
            return []
        m = f.by_id[fid]
        data = bytes(frame.data)
        if len(data) != m.length:
            self.refuse("length")
            return []
        s = m.decode(data, decode_choices=False, scaling=True)
        if fid == f.id_radar:  # the plant sends one per step, right before SIM_Sync: the last counts
            if self.radar is not None:
                self.refuse("duplicate")
            self.radar = (s["Range"], s["RangeRate"], s["Valid"])
        elif fid == f.id_ego:
            if self.ego is not None:
                self.refuse("duplicate")
            self.ego = (s["Position"], s["Speed"], s["Accel"])
        elif fid in f.id_rx:  # the newest of each hop is kept for the next step
            self.rx[f.id_rx[fid]] = (s["Accel"], int(s["Counter"]), f.e2e_ok(m.name, data), frame.timestamp)
        else:
            k = int(s["Step"])
            if k == END_OF_RUN:
                self.ended = True
                return []
            if self.last_step is not None and not self.timing.next_step(k, self.last_step,
                                                                        frame.timestamp - self.sync_stamp):
                self.refuse("step")
                return []
            self.sync_stamp = frame.timestamp
            return self.step(k)
        return []

    def v2v(self, hop: int, k: int) -> float | None:
        rx = self.rx.pop(hop, None)
        if rx is None:
            return None
        accel, counter, ok, stamp = rx
        if ok and self.timing.fresh(counter, k, self.sync_stamp - stamp, self.used.get(hop)):
            self.used[hop] = counter
            return accel
        self.rejected += 1
        self.rejected_total += 1
        return None

    def step(self, k: int) -> list[can.Message]:
        a1, a2 = self.v2v(1, k), self.v2v(2, k)
        radar, ego = self.radar, self.ego
        self.radar = self.ego = None  # every step needs its own sensor frames
        out = self.app.step(k, radar, ego, a1, a2)
        bsm, cmd, status = self.f.out
        enc, fl = self.f.encode, out.flags
        frames = [
            enc(bsm, {"Position": out.position, "Accel": out.u}, k),
            enc(cmd, {"AccelCmd": out.u}, k),
            enc(status, {"Mode": self.f.mode_value[out.mode], "Alpha": out.alpha, "Beta": out.beta,
                         "SpacingError": out.e, "RejectedFrames": min(self.rejected, 255), "Step": k & STEP_LOW_MASK,
                         "RadarHold": int(bool(fl & RADAR_HOLD)), "EgoHold": int(bool(fl & EGO_HOLD)),
                         "Transfer": int(bool(fl & TRANSFER)), "Distrust": 0}, k),  # (no misbehaviour detection)
        ]
        self.rejected = 0
        self.last_step = k
        self.steps += 1
        return frames


# ---- the process -----------------------------------------------------------------------------


def build(args: argparse.Namespace) -> Ecu:
    db = cantools.database.load_file(str(args.dbc), database_format="dbc")
    frames = Frames(db, args.vehicle)
    w = {"CACC1": args.w_cacc1, "CACC2": args.w_cacc2, "CACC3": args.w_cacc3, "ACC": args.w_acc}
    p = ControllerParams(w=w, h_d=args.h_d, L=args.L, T=args.dt, vehicle_length=args.vehicle_length,
                         policy=args.policy, discretisation=args.discretisation)
    fs = FailSafeParams(args.sensor_timeout, args.decel, args.max_jerk)
    q = frames.quantizer(f"ECU_AccelCmd_{args.vehicle}", "AccelCmd")
    app = Application(p, fs, args.vehicle, q)
    timing = Timing(realtime=args.timing == "realtime", period_s=args.dt / args.speedup)
    return Ecu(frames, app, timing)


def serve(bus: can.BusABC, ecu: Ecu, idle_timeout_s: float, answer_times: list[float] | None) -> int:
    """recv -> handle -> send until the end of the run. Real time: after an answer, the frames
    already waiting are handled first and only the newest step's answer is sent."""
    newest_only = ecu.timing.realtime
    idle = 0.0
    while not ecu.ended:
        w0, c0 = time.monotonic(), time.process_time()
        frame = bus.recv(IDLE_POLL_S)
        if frame is None:
            wall = time.monotonic() - w0
            # python-can's socketcand client never reports a closed connection: its recv then
            # spins on the dead socket until the timeout. No frame but a busy CPU means that.
            if time.process_time() - c0 > 0.5 * wall:
                log.error("the bus closed the connection")
                return 1
            idle += wall
            if idle >= idle_timeout_s:
                log.error("no frame for %.0f s", idle)
                return 1
            continue
        idle = 0.0
        t0 = time.perf_counter()
        out = ecu.handle(frame)
        if newest_only and out:
            while (nxt := bus.recv(0)) is not None:
                more = ecu.handle(nxt)
                if more:
                    out = more
        for msg in out:
            bus.send(msg)
        if out and answer_times is not None:
            answer_times.append(time.perf_counter() - t0)
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    bus = p.add_argument_group("bus (the line `device under test ecuN: connect to socketcand HOST:PORT channel CH`)")
    bus.add_argument("--host", default="127.0.0.1", help="the hub's address")
    bus.add_argument("--port", type=int, default=29536, help="the hub's port")
    bus.add_argument("--channel", default="vcan0", help="the bus (socketcand channel)")
    bus.add_argument("--vehicle", type=int, required=True, help="follower index i (1..N)")
    bus.add_argument("--dbc", type=Path, default=DEFAULT_DBC, help="the platoon's DBC")
    bus.add_argument("--timing", choices=("lockstep", "realtime"), default="lockstep",
                     help="the run's timing mode (the connect line ends with it)")
    bus.add_argument("--speedup", type=float, default=1.0, help="real time: the run's timing.speedup")
    bus.add_argument("--idle-timeout", type=float, default=120.0, help="s without any frame before giving up")
    bus.add_argument("--stats", action="store_true", help="print the answer time per step at the end")
    c = p.add_argument_group("controller (Gong et al. 2019, Table 1)")
    c.add_argument("--w-cacc1", type=float, default=0.8, help="w_K in CACC1, rad/s")
    c.add_argument("--w-cacc2", type=float, default=0.8, help="w_K in CACC2, rad/s")
    c.add_argument("--w-cacc3", type=float, default=0.9, help="w_K in CACC3, rad/s")
    c.add_argument("--w-acc", type=float, default=1.45, help="w_K in ACC, rad/s")
    c.add_argument("--h-d", type=float, default=1.0, help="desired time headway, s")
    c.add_argument("--L", type=float, default=5.0, help="standstill distance, m")
    c.add_argument("--vehicle-length", type=float, default=5.0, help="m")
    c.add_argument("--dt", type=float, default=0.1, help="step T, s")
    c.add_argument("--policy", choices=("dift", "fift"), default="dift", help="switching policy")
    c.add_argument("--discretisation", choices=("exact", "literal"), default="exact",
                   help="exact: eq. 16 solved for u; literal: eq. 19 as printed")
    f = p.add_argument_group("fail-safe (the scenario's failsafe.ecu)")
    f.add_argument("--sensor-timeout", type=float, default=0.5, help="s of dead reckoning before FAULT")
    f.add_argument("--decel", type=float, default=2.0, help="m/s^2 of braking in FAULT")
    f.add_argument("--max-jerk", type=float, default=2.5, help="m/s^3")
    args = p.parse_args(argv)
    if args.vehicle < 1:
        p.error("--vehicle must be >= 1")
    if not (args.dt > 0 and args.h_d > 0 and args.speedup > 0):
        p.error("--dt, --h-d and --speedup must be > 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="cacc_ecu: %(message)s", stream=sys.stderr)
    # the stock client logs a WARNING for every TCP read that ends inside a frame line
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    try:
        ecu = build(args)
    except Exception as exc:  # a missing file, a parse error, a message the DBC lacks
        log.error("cannot use the DBC %s: %s", args.dbc, exc)
        return 2
    where = f"socketcand {args.host}:{args.port} channel {args.channel}"
    try:
        bus = can.Bus(interface="socketcand", host=args.host, port=args.port, channel=args.channel,
                      tcp_tune=True)  # TCP_NODELAY: without it every answer may wait ~40 ms (Nagle)
    except (OSError, can.CanError) as exc:
        log.error("cannot reach %s: %s", where, exc)
        return 1
    answer_times: list[float] | None = [] if args.stats else None
    print(f"cacc_ecu: ECU {args.vehicle} on {where} ({args.timing})", flush=True)
    status = 1
    try:
        status = serve(bus, ecu, args.idle_timeout, answer_times)
    except (OSError, can.CanError) as exc:
        log.error("bus lost: %s", exc)
    except KeyboardInterrupt:
        status = 130
    finally:
        bus.shutdown()
    v2v = f"{ecu.rejected_total} V2V frames rejected"
    refused = f", refused {ecu.refused}" if ecu.refused else ""
    log.info("%s after %d steps; %s%s", "end of run" if ecu.ended else "stopped", ecu.steps, v2v, refused)
    if answer_times:
        ms = sorted(1e3 * t for t in answer_times)
        p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
        log.info("answer time per step: median %.3f ms, p99 %.3f ms, max %.3f ms (%d steps)",
                 statistics.median(ms), p99, ms[-1], len(ms))
    return status


if __name__ == "__main__":
    sys.exit(main())

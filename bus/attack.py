"""The attacker: a pure, seeded core of a rogue node on the bus (issue 14, no I/O).

It sees every frame of the bus in bus order (:meth:`Attacker.see`) and answers with the frames
it injects; they go on the bus immediately after the frame that triggered them (a node with zero
reaction time). The hub runs it in ``ecu-sim up`` (bus.hub; bus.hub_medium on the CAN medium, a
participant of the simulated time with delay 0) and the in-process frame engine at the same point
of its order (ecusim.engine), so a lockstep run equals the twin. It never changes a victim: what
it does, it does with frames of its own (and, for ``bus_off_attack``, bit errors on the medium).

It knows the step from the ``SIM_Sync`` frames it sees: a frame the plant sends before
``SIM_Sync(k)`` (its sensor frames, the leader's BSM) belongs to step k, every other frame to the
step of the last ``SIM_Sync``. An attack acts on the steps k0 <= k < k1 of its window only.

* ``spoof`` of ``ECU_AccelCmd_i``: right after ``SIM_Sync(k)``, before the real ECU can answer
  (the plant applies the first valid command of a step); of ``V2V_BSM_j``, ``V2V_Rx_src_dst``,
  ``PLANT_Radar_i``, ``PLANT_Ego_i``: right after the real frame (an ECU uses the newest V2V frame
  of each hop and the last sensor frame before ``SIM_Sync``). The signals are ``values`` or the
  last real frame's (the trigger itself, or for a command the real one of the step before) plus
  ``offset``; the codec saturates and quantises them as the DBC says and, for an E2E message,
  writes the counter (the trigger's; k mod 16 for a command) and a valid CRC: E2E is public.
* ``replay`` of M: every real frame of M is recorded (the first of each step, and the SEC frame
  that links it); N = ``steps_back`` steps later the recorded bytes are sent again at the trigger
  a spoof of M has. With N = 16 the 4-bit alive counter matches again.
* With authentication in the DBC (a ``SEC_<name>`` message for M, AUTOSAR SecOC's cryptographic
  PDU: byte 0 the message link, bytes 1-2 the freshness value's low 16 bits, then the MAC), a
  forged frame is followed by a forged SEC frame with a seeded random MAC (the attacker has no
  key), unless ``sec_frame`` is off.
* ``falsify`` (an insider) is carried out in the sender's frame path (ecusim.faults); the attacker
  only counts the falsified frames it sees on the bus.
* ``bus_off_attack`` (Cho and Shin, CCS 2016): :meth:`error_bit` destroys every transmission
  attempt of the victim's frames on the CAN medium while the attack lasts, so the victim reaches
  TEC > 255 after 32 attempts and again after each recovery. Simplified: the attacker's own frame
  and error counters are not modelled (in the paper its TEC rises with the victim's).
* ``dos_flood`` is the CAN medium's babbling node at ID 0x000 (ecusim.faults); the attacker only
  counts its frames (:meth:`flooded` in simulated time, :meth:`see` on the wall clock).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import can
import numpy as np

from bus.codec import COUNTER, CRC, Codec
from bus.errors import CodecError, UnknownMessage
from bus.medium import ErrorSource
from bus.protocol import END_OF_RUN, ID_DOS_FLOOD, STEP_LOW_MASK

SYNC, AFTER = "sync", "after"
#: messages an attacker may forge or replay (base name -> its trigger): a command right after
#: SIM_Sync(k), the others right after the real frame (module docstring)
FORGEABLE = {"ECU_AccelCmd": SYNC, "V2V_BSM": AFTER, "V2V_Rx": AFTER, "PLANT_Radar": AFTER, "PLANT_Ego": AFTER}
#: kinds that inject frames
INJECTING = ("spoof", "replay")
#: the first data bit: where Cho and Shin's attacker writes a dominant bit over the victim's recessive one
ATTACK_BIT = {False: 19, True: 39}
#: a dos_flood frame ends at most this many bit times after its window (it completes on the wire)
FLOOD_TAIL = 160
#: the attacker's name on the CAN medium
NAME = "ATTACKER"


def base_name(name: str) -> str:
    """The message family: ``V2V_Rx_2_3`` -> ``V2V_Rx``, ``ECU_AccelCmd_3`` -> ``ECU_AccelCmd``."""
    return re.sub(r"(_\d+)+$", "", name)


def sec_name(name: str) -> str:
    """The SecOC cryptographic PDU of ``name`` (issue 14's ID plan): ``ECU_AccelCmd_3`` ->
    ``SEC_AccelCmd_3``, ``V2V_BSM_2`` -> ``SEC_BSM_2``, ``V2V_Rx_2_3`` -> ``SEC_Rx_2_3``."""
    return "SEC_" + name.split("_", 1)[1]


def plant_sent(name: str) -> bool:
    """A frame the plant sends before SIM_Sync(k): it belongs to the next step."""
    return name.startswith("PLANT_") or name == "V2V_BSM_0"


@dataclass(frozen=True)
class AttackSpec:
    """One attack of the run's fault list, as the attacker needs it (built by ecusim.faults)."""

    index: int  # the fault's number (events, summary.json)
    kind: str  # spoof | replay | falsify | dos_flood | bus_off_attack
    message: str | None  # None: dos_flood
    k0: int
    k1: int | None  # None: to the end of the run
    values: tuple[tuple[str, float], ...] = ()
    offset: tuple[tuple[str, float], ...] = ()
    steps_back: int = 16
    sec_frame: bool = True

    def on(self, k: int) -> bool:
        return self.k0 <= k and (self.k1 is None or k < self.k1)


@dataclass(frozen=True)
class AttackConfig:
    """What the hub's attacker needs (ecusim.params.hub_attack)."""

    codec: Codec
    specs: tuple[AttackSpec, ...]
    seed: int = 0
    #: the hub channel it attacks (the run's)
    channel: str = "vcan0"
    #: bit times per step on the CAN medium in lockstep (bus_off_attack, dos_flood counts); None: none
    period: int | None = None
    #: the message families the run authenticates (bus.secoc: ``ECU_AccelCmd``, ``V2V_BSM``, whose
    #: forwards V2V_Rx it covers); the attacker forges or replays a SEC frame only for those
    protected: frozenset[str] = frozenset()


@dataclass
class _Target:
    spec: AttackSpec
    fid: int
    trigger: str  # SYNC or AFTER
    ahead: bool  # sent by the plant before SIM_Sync: belongs to the next step
    sec_id: int | None  # its SEC frame's ID, None: no authentication in the DBC
    sec_length: int = 8
    #: replay: step -> [the frame's bytes, its SEC frame's bytes (once seen)]
    recorded: dict[int, list[bytes]] = field(default_factory=dict)


class Attacker:
    def __init__(self, cfg: AttackConfig) -> None:
        self.codec, self.seed, self.period = cfg.codec, cfg.seed, cfg.period
        codec = self.codec
        self.specs = cfg.specs
        self.id_sync = codec.message("SIM_Sync").frame_id
        self.k = -1  # the step of the last SIM_Sync (none yet: frames of step 0 come)
        #: frames per attack: injected (spoof, replay, dos_flood), falsified, error frames caused
        self.counts: dict[int, int] = {s.index: 0 for s in cfg.specs}
        self._by_id: dict[int, list[_Target]] = {}
        self._sync: list[_Target] = []
        self._sec: dict[int, list[_Target]] = {}
        self._last: dict[int, bytes] = {}  # the last real payload of each target ID
        self._victims: dict[int, list[AttackSpec]] = {}  # bus_off_attack: frame ID -> attacks
        self._floods = [s for s in cfg.specs if s.kind == "dos_flood"]
        for spec in cfg.specs:
            if spec.message is None:
                continue
            fid = codec.message(spec.message).frame_id
            if spec.kind == "bus_off_attack":
                self._victims.setdefault(fid, []).append(spec)
                continue
            sec_id, sec_length = None, 8
            base = base_name(spec.message)
            if base in cfg.protected or base == "V2V_Rx" and "V2V_BSM" in cfg.protected:
                try:
                    sec = codec.message(sec_name(spec.message))
                    sec_id, sec_length = sec.frame_id, sec.length
                except UnknownMessage:
                    pass
            t = _Target(spec, fid, FORGEABLE.get(base_name(spec.message), AFTER), plant_sent(spec.message),
                        sec_id, sec_length)
            self._by_id.setdefault(fid, []).append(t)
            if sec_id is not None and spec.kind == "replay":
                self._sec.setdefault(sec_id, []).append(t)
            if spec.kind in INJECTING and t.trigger == SYNC:
                self._sync.append(t)
        #: the IDs it must see (the hub parses only these)
        self.listen = frozenset({self.id_sync, *self._by_id, *self._sec}
                                | ({ID_DOS_FLOOD} if self._floods else set()))
        #: the IDs whose delivery it may answer (its triggers on the CAN medium's schedule)
        self.triggers = frozenset(({self.id_sync} if self._sync else set())
                                  | {t.fid for ts in self._by_id.values() for t in ts
                                     if t.spec.kind in INJECTING and t.trigger == AFTER})

    def __bool__(self) -> bool:
        return bool(self.specs)

    def adopt(self, old: Attacker) -> None:
        """Go on from ``old``'s state (an attack was added while running): its step, what it saw,
        recorded and counted."""
        self.k, self._last = old.k, dict(old._last)
        for index, n in old.counts.items():
            if index in self.counts:
                self.counts[index] = n
        mine = {t.spec.index: t for ts in self._by_id.values() for t in ts}
        for ts in old._by_id.values():
            for t in ts:
                if t.spec.index in mine:
                    mine[t.spec.index].recorded = t.recorded

    # ---- frames --------------------------------------------------------------------------

    def see(self, frame: can.Message) -> list[can.Message]:
        """One frame of the bus (never one of its own); returns the frames to inject right after it."""
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        fid = frame.arbitration_id
        if fid == self.id_sync:
            try:
                k = int(self.codec.decode(frame).signals["Step"])
            except CodecError:
                return []
            if k == END_OF_RUN:
                return []
            self.k = k
            out: list[can.Message] = []
            for t in self._sync:
                if t.spec.on(k):
                    out += self._inject(t, k, None)
            return out
        if fid in self._sec:
            self._record_sec(fid, bytes(frame.data))
        targets = self._by_id.get(fid)
        if targets is None:
            if fid == ID_DOS_FLOOD and self.period is None:  # the wall clock's flood (a babbler process)
                for s in self._floods:
                    if s.on(self.k):
                        self.counts[s.index] += 1
            return []
        data = bytes(frame.data)
        out = []
        for t in targets:
            k = self.k + 1 if t.ahead else self.k
            spec = t.spec
            if spec.kind == "replay" and k not in t.recorded:
                t.recorded[k] = [data]
                for old in [s for s in t.recorded if s < k - spec.steps_back]:
                    del t.recorded[old]
            elif spec.kind == "falsify" and spec.on(k):
                self.counts[spec.index] += 1
            if spec.kind in INJECTING and t.trigger == AFTER and spec.on(k):
                out += self._inject(t, k, data)
        self._last[fid] = data
        return out

    def _record_sec(self, fid: int, data: bytes) -> None:
        """A SEC frame: recorded with this step's frame of M whose link (its byte 0) it carries."""
        for t in self._sec[fid]:
            rec = t.recorded.get(self.k + 1 if t.ahead else self.k)
            if rec is not None and len(rec) == 1 and data[:1] == rec[0][:1]:
                rec.append(data)

    def _inject(self, t: _Target, k: int, trigger: bytes | None) -> list[can.Message]:
        spec = t.spec
        if spec.kind == "replay":
            rec = t.recorded.get(k - spec.steps_back)
            out = [] if rec is None else [self._frame(t.fid, rec[0])] + (
                [self._frame(t.sec_id, rec[1])] if len(rec) > 1 and t.sec_id is not None else [])
        else:
            out = self._forge(t, k, trigger)
        self.counts[spec.index] += len(out)
        return out

    def _forge(self, t: _Target, k: int, trigger: bytes | None) -> list[can.Message]:
        """The spoofed frame of step k (and its SEC frame with a wrong MAC)."""
        spec = t.spec
        name = spec.message
        assert name is not None  # only dos_flood has none
        base = trigger if trigger is not None else self._last.get(t.fid)
        signals: dict[str, float] = {}
        counter = k
        if base is not None:
            try:
                d = self.codec.decode(can.Message(arbitration_id=t.fid, data=base, is_extended_id=False))
            except CodecError:
                d = None
            if d is not None:
                signals = {s: float(v) for s, v in d.signals.items() if s not in (CRC, COUNTER)}
                if trigger is not None and d.counter is not None:
                    counter = d.counter  # the real frame's counter: E2E passes
        signals.update(spec.values)
        for s, off in spec.offset:
            if s not in signals:
                return []  # no real value seen yet to offset
            signals[s] += off
        msg = self.codec.message(name)
        if any(s.name not in signals for s in msg.signals if s.name not in (CRC, COUNTER)):
            return []  # a signal neither given nor seen
        try:
            forged = self.codec.encode(name, signals, counter=counter if self.codec.e2e_data_id(name) is not None
                                       else None)
        except CodecError:
            return []
        out = [forged]
        if t.sec_id is not None and spec.sec_frame:
            # link byte, freshness (low 16 bits, little-endian), then a MAC it cannot compute
            rng = np.random.default_rng([self.seed, spec.index, k, 0x5EC])
            mac = rng.integers(0, 256, size=max(0, t.sec_length - 3), dtype=np.uint8).tobytes()
            payload = (bytes(forged.data[:1]) + (k & STEP_LOW_MASK).to_bytes(2, "little") + mac)[:t.sec_length]
            out.append(self._frame(t.sec_id, payload))
        return out

    @staticmethod
    def _frame(fid: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False, dlc=len(data))

    # ---- the CAN medium --------------------------------------------------------------------

    def error_bit(self, node: str, frame: can.Message, attempt: int, start: int) -> int | None:
        """bus.medium.ErrorSource: the bit at which ``bus_off_attack`` destroys this attempt of a
        victim frame (every attempt while the attack lasts), None otherwise."""
        if not self._victims or frame.is_extended_id or self.period is None:
            return None
        specs = self._victims.get(frame.arbitration_id)
        if specs is None:
            return None
        k = start // self.period
        for s in specs:
            if s.on(k):
                self.counts[s.index] += 1
                return ATTACK_BIT[False]
        return None

    def flooded(self, t: int) -> None:
        """A dos_flood frame ended at bit time ``t`` (lockstep): counted for its attack."""
        if self.period is None:
            return
        for s in self._floods:
            if s.k0 * self.period <= t and (s.k1 is None or t <= s.k1 * self.period + FLOOD_TAIL):
                self.counts[s.index] += 1
                return


class ErrorChain:
    """Two error sources as one (bus.medium.ErrorSource): the first that destroys an attempt."""

    def __init__(self, first: ErrorSource | None, second: ErrorSource | None) -> None:
        self.first, self.second = first, second

    def error_bit(self, node: str, frame: can.Message, attempt: int, start: int) -> int | None:
        bit = None if self.first is None else self.first.error_bit(node, frame, attempt, start)
        if bit is None and self.second is not None:
            bit = self.second.error_bit(node, frame, attempt, start)
        return bit


__all__ = ["AFTER", "ATTACK_BIT", "FORGEABLE", "INJECTING", "NAME", "SYNC", "AttackConfig", "AttackSpec", "Attacker",
           "ErrorChain", "base_name", "plant_sent", "sec_name"]

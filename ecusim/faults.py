"""The fault plan of a run: which fault acts at which step, as a pure, deterministic object.

Every node (plant, channel, ECUs) and the twin hold the same :class:`FaultPlan`,
built from the scenario's ``faults:`` list; a fault injected while a lockstep
run is paused is added to every copy before the next step starts, so all of
them agree on every step.  The plan answers the questions each node asks:

* plant: is follower i's ECU silent at step k (do not wait for its frames);
  the radar of follower i at step k (dropout, noise); frame faults on the
  frames it sends; the faults that start or end at step k (``SIM_Fault``);
* channel: which senders' BSMs to expect; extra link losses (link_down,
  v2v_blackout, burst_loss); the V2V delay (real time);
* ECU: frame faults on its own frames.

Randomness (bit positions of ``frame_corrupt``, ``radar_noise``, the
``burst_loss`` episode) comes from generators seeded with (scenario seed,
fault index, ...), never from the channel's stream, so adding a fault does not
change the losses the run would have had without it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

import can
import numpy as np

from bus import loss
from bus.attack import AttackSpec
from bus.codec import Codec
from bus.protocol import (
    FAULT_KIND_CODES,
    PHASE_END,
    PHASE_START,
    PROCESS_KINDS,
    STEP_LOW_MASK,
    TARGET_ALL,
    TARGET_MESSAGE_FLAG,
    TARGET_PLANT,
)
from ecusim.scenario import (
    BabblingNode,
    BitErrors,
    BusOffAttack,
    DosFlood,
    EcuRestart,
    Falsify,
    FaultConfig,
    FrameCorrupt,
    FrameDrop,
    NodeBusOff,
    Replay,
    Scenario,
    ScenarioError,
    Spoof,
    V2VDelay,
    check_fault,
    check_overlaps,
    external_target,
    parse_fault,
)


@dataclass(frozen=True)
class Active:
    """One fault of the plan with its step window [k0, k1) (k1 None = to the end)."""

    index: int
    fault: FaultConfig
    k0: int
    k1: int | None

    def on(self, k: int) -> bool:
        return self.k0 <= k and (self.k1 is None or k < self.k1)

    @property
    def kind(self) -> str:
        return self.fault.kind

    def target(self) -> str:
        """What it acts on, for events: 'ecu4', '2->3', 'ECU_AccelCmd_3', 'all links'."""
        f = self.fault
        vehicle: int | None = getattr(f, "vehicle", None)
        if vehicle is not None:
            return f"ecu{vehicle}" if f.kind.startswith("ecu") else f"vehicle {vehicle}"
        message: str | None = getattr(f, "message", None)
        if message:
            return message
        node: str | None = getattr(f, "node", None)
        if node:
            return node
        src: int | None = getattr(f, "src", None)
        dst: int | None = getattr(f, "dst", None)
        if src is not None or dst is not None:
            return f"{'*' if src is None else src}->{'*' if dst is None else dst}"
        frame_id: int | None = getattr(f, "frame_id", None)
        if frame_id is not None:
            return f"id 0x{frame_id:03X}"
        return "all links"

    def describe(self) -> dict:
        return {"fault": self.index, "kind": self.kind, "target": self.target(), "k0": self.k0, "k1": self.k1}


class FaultPlan:
    def __init__(self, sc: Scenario, faults: Iterable[FaultConfig] | None = None) -> None:
        self.sc = sc
        self.dt = sc.dt
        self.followers = sc.platoon.followers
        self.links = loss.platoon_links(self.followers)
        #: on the CAN medium, babbling_node and node_bus_off act in the medium, not on processes
        self.medium = sc.bus.medium
        kinds = (*PROCESS_KINDS, "dos_flood")  # (dos_flood: the babbler's, only on the CAN medium)
        self.process_kinds = kinds if self.medium == "ideal" or sc.timing.mode != "lockstep" else tuple(
            k for k in kinds if k not in MEDIUM_KINDS)
        self._codec: Codec | None = None  # falsify re-encodes BSMs (loaded at the first one)
        self.faults: list[Active] = []
        self._on_cache: dict[int, list[Active]] = {}  # step -> active faults, for the last few steps
        self._bursts: dict[int, tuple[loss.GilbertElliott, np.random.Generator, np.ndarray]] = {}
        for f in sc.faults if faults is None else faults:
            self._append(f, None)

    # ---- building ------------------------------------------------------------------------

    def add(self, fault: FaultConfig | dict, now: int | None = None) -> Active:
        """Add a fault (e.g. injected while running); a fault without a start begins at step ``now``."""
        if isinstance(fault, dict):
            data = dict(fault)
            if now is not None and "start" not in data and "at_step" not in data:
                data["at_step"] = now
            fault = parse_fault(data)
        try:
            check_fault(fault, self.followers, self.sc.timing.mode, medium=self.medium)
            check_overlaps([a.fault for a in self.faults] + [fault], self.dt, first_new=len(self.faults))
        except ValueError as exc:
            raise ScenarioError(f"fault: {exc}") from None
        target = external_target(fault)
        if target in self.sc.external.nodes:
            raise ScenarioError(f"fault: {fault.kind} acts in {target}, which is external (the device under test "
                                f"runs its own code)")
        return self._append(fault, now)

    def _append(self, fault: FaultConfig, now: int | None) -> Active:
        k0, k1 = fault.window(self.dt)
        if now is not None and k0 < now:
            raise ScenarioError(f"fault {fault.kind}: starts at step {k0}, before the current step {now}")
        a = Active(len(self.faults), fault, k0, k1)
        self.faults.append(a)
        self._on_cache.clear()
        if fault.kind == "burst_loss":
            ge = loss.GilbertElliott(fault.p_good_to_bad, fault.p_bad_to_good, fault.loss_good, fault.loss_bad)
            mask = np.array([(fault.src is None or s == fault.src) and (fault.dst is None or d == fault.dst)
                             for s, d in self.links], dtype=bool)
            self._bursts[a.index] = (ge, np.random.default_rng([self.sc.seed, a.index, 0xB0]), mask)
        return a

    def __bool__(self) -> bool:
        return bool(self.faults)

    def on(self, k: int) -> list[Active]:
        """The faults acting at step k (cached for the last few steps: every node asks many
        questions about one step)."""
        on = self._on_cache.get(k)
        if on is None:
            if len(self._on_cache) > 4:
                self._on_cache.clear()
            on = self._on_cache[k] = [a for a in self.faults if a.on(k)]
        return on

    def of(self, *kinds: str) -> list[Active]:
        return [a for a in self.faults if a.kind in kinds]

    # ---- edges (events, SIM_Fault frames, lockstep pauses) ---------------------------------

    def edges(self, k: int) -> list[tuple[Active, str]]:
        """The faults that end ('end') or start ('start') at step k, ends first (a process that
        one fault releases at k may be taken by the next)."""
        return [(a, "end") for a in self.faults if a.k1 == k] + [(a, "start") for a in self.faults if a.k0 == k]

    def announcements(self, k: int) -> list[dict]:
        """SIM_Fault signal values of the edges at step k (sent before the step's sensor frames)."""
        return [sim_fault_values(a, phase, k) for a, phase in self.edges(k)]

    def edge_events(self, k: int) -> list[dict]:
        """``fault_start`` / ``fault_end`` events of step k."""
        return fault_events(self, k)

    def process_edges(self) -> set[int]:
        """Steps at which the supervisor must act on a process (the plant pauses before them)."""
        steps = set()
        for a in self.of(*self.process_kinds):
            steps.add(a.k0)
            if a.k1 is not None:
                steps.add(a.k1)
        return steps

    # ---- ECUs ----------------------------------------------------------------------------

    def ecu_state(self, i: int, k: int) -> str:
        """'up', 'off' (crashed, restarting, bus-off: receives nothing, runs nothing) or 'hung'
        (stopped: its frames queue up and are read when it continues; it sends nothing)."""
        state = "up"
        name = f"ecu{i}"
        for a in self.on(k):
            f = a.fault
            if f.kind in ("ecu_crash", "ecu_restart") and f.vehicle == i:
                return "off"
            if f.kind == "node_bus_off" and f.node == name and self.medium == "ideal":
                return "off"
            if f.kind == "ecu_hang" and f.vehicle == i:
                state = "hung"
        return state

    def ecu_silent(self, i: int, k: int) -> bool:
        return self.ecu_state(i, k) != "up"

    def ecu_restarts(self, i: int, k: int) -> bool:
        """A new ECU process for follower i starts with step k."""
        return any(isinstance(a.fault, EcuRestart) and a.fault.vehicle == i and a.k1 == k for a in self.faults)

    def channel_off(self, k: int) -> bool:
        return self.medium == "ideal" and any(
            isinstance(a.fault, NodeBusOff) and a.fault.node == "channel" for a in self.on(k))

    # ---- frames --------------------------------------------------------------------------

    def dropped(self, message: str, k: int) -> bool:
        return any(isinstance(a.fault, FrameDrop) and a.fault.message == message for a in self.on(k))

    def corruption(self, message: str, k: int) -> Active | None:
        for a in self.on(k):
            if isinstance(a.fault, FrameCorrupt) and a.fault.message == message:
                return a
        return None

    def corrupt(self, a: Active, k: int, data: bytes) -> bytes:
        """``data`` with ``bits`` distinct bits flipped (positions seeded by fault and step);
        ``a`` is a frame_corrupt fault (:meth:`corruption`)."""
        f = a.fault
        if not isinstance(f, FrameCorrupt):
            raise TypeError(f"corrupt: fault {a.index} is {f.kind}, not frame_corrupt")
        rng = np.random.default_rng([self.sc.seed, a.index, k, 0xC0])
        nbits = len(data) * 8
        flip = rng.choice(nbits, size=min(f.bits, nbits), replace=False)
        b = bytearray(data)
        for pos in flip.tolist():
            b[pos // 8] ^= 1 << (pos % 8)
        return bytes(b)

    def tx(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame as the sender puts it on the bus at step k: None (dropped), corrupted or
        unchanged (:meth:`send`, then :meth:`wire`)."""
        sent = self.send(message, k, frame)
        return None if sent is None else self.wire(message, k, sent)

    def send(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """What the sender hands to its SecOC at step k (which signs it): None (dropped), a falsified
        BSM (an insider's frame, re-encoded with its counter and a valid CRC: its own key signs the
        lie) or unchanged. A dropped message is not sent at all, its cryptographic PDU neither."""
        if not self.faults:
            return frame
        for on in self.on(k):
            if isinstance(on.fault, Falsify) and on.fault.message == message:
                frame = self.falsify(on.fault, k, frame)
        if self.dropped(message, k):
            return None
        return frame

    def wire(self, message: str, k: int, frame: can.Message) -> can.Message:
        """The frame on the wire at step k, after the sender's SecOC signed it: corrupted or unchanged
        (a corrupted authentic PDU then fails its MAC, as a frame hit on the wire would)."""
        if not self.faults:
            return frame
        a = self.corruption(message, k)
        if a is None:
            return frame
        return can.Message(arbitration_id=frame.arbitration_id, data=self.corrupt(a, k, bytes(frame.data)),
                           is_extended_id=frame.is_extended_id, timestamp=frame.timestamp)

    def falsify(self, f: Falsify, k: int, frame: can.Message) -> can.Message:
        """ECU j's own BSM of step k with the false values (issue 14: authentication cannot stop it)."""
        codec = self._codec
        if codec is None:
            codec = self._codec = Codec.load(self.sc.dbc)
        signals = {s: float(v) for s, v in codec.decode(frame).signals.items() if s not in ("CRC", "Counter")}
        signals.update(f.values)
        for s, off in f.offset.items():
            signals[s] += off
        out = codec.encode(f.message, signals, counter=k)
        out.timestamp = frame.timestamp
        return out

    # ---- attacks -------------------------------------------------------------------------

    def attack_specs(self) -> tuple[AttackSpec, ...]:
        """The attacks of the plan as the attacker core (bus.attack) takes them."""
        out = []
        for a in self.faults:
            f = a.fault
            if isinstance(f, (Spoof, Falsify)):
                out.append(AttackSpec(a.index, f.kind, f.message, a.k0, a.k1, tuple(f.values.items()),
                                      tuple(f.offset.items()), sec_frame=getattr(f, "sec_frame", True)))
            elif isinstance(f, Replay):
                out.append(AttackSpec(a.index, f.kind, f.message, a.k0, a.k1, steps_back=f.steps_back))
            elif isinstance(f, BusOffAttack):
                out.append(AttackSpec(a.index, f.kind, f.message, a.k0, a.k1))
            elif isinstance(f, DosFlood):
                out.append(AttackSpec(a.index, f.kind, None, a.k0, a.k1))
        return tuple(out)

    def watching(self, k: int) -> bool:
        """An attack needs the frames of step k before its window: a replay the steps_back steps
        it re-sends, a spoof the step before (its last real value). The twin runs them on the frame
        engine, so that its attacker sees what the hub's sees."""
        for a in self.faults:
            f = a.fault
            lead = f.steps_back if isinstance(f, Replay) else 1 if isinstance(f, Spoof) else 0
            if lead and a.k0 - lead <= k < a.k0:
                return True
        return False

    # ---- channel -------------------------------------------------------------------------

    def bsm_expected(self, j: int, k: int) -> bool:
        """Whether V2V_BSM_j of step k reaches the bus (the channel waits for the expected ones)."""
        if j >= 1 and self.ecu_silent(j, k):
            return False
        return not self.dropped(f"V2V_BSM_{j}", k)

    def link_mask(self, k: int) -> np.ndarray | None:
        """Links the faults take down at step k (True = lost), or None; advances the burst episodes,
        so call it once per step the channel decides."""
        mask = None
        for a in self.on(k):
            f = a.fault
            m = None
            if f.kind == "link_down":
                m = np.array([s == f.src and d == f.dst for s, d in self.links], dtype=bool)
            elif f.kind == "v2v_blackout":
                m = np.ones(len(self.links), dtype=bool)
            elif f.kind == "burst_loss":
                ge, rng, sel = self._bursts[a.index]
                m = ~ge.deliver(k, rng, self.links, [0.0] * (self.followers + 1)) & sel
            if m is not None:
                mask = m if mask is None else mask | m
        return mask

    def v2v_delay(self, k: int) -> float:
        return max((a.fault.delay for a in self.on(k) if isinstance(a.fault, V2VDelay)), default=0.0)

    # ---- the CAN medium ------------------------------------------------------------------

    def babbler(self, k: int) -> BabblingNode | DosFlood | None:
        """The babbling node acting at step k (on the CAN medium it is a node of the medium); a
        dos_flood is one at ID 0x000."""
        for a in self.on(k):
            if isinstance(a.fault, (BabblingNode, DosFlood)):
                return a.fault
        return None

    def errors(self, period_bits: int) -> MediumErrors:
        """The medium's error source for this plan (``period_bits``: bit times per step)."""
        return MediumErrors(self, period_bits)

    def medium_actions(self, k: int, babbling: int | None) -> tuple[int | None, list[str]]:
        """What the medium's faults do at step k, given the babbler's frame ID at step k-1
        (None: silent): (the babbler's frame ID from step k, None: silent) and the nodes that ask
        to recover then. The engine asks at every step; the hub gets the whole run from
        :meth:`medium_timeline` (one rule for both)."""
        b = self.babbler(k)
        return (None if b is None else b.frame_id), self.recovery_requests(k)

    def medium_timeline(self, period: int, recovery: str) -> tuple[list[tuple[int, int | None]], list[tuple[int, str]]]:
        """The whole run's medium actions in bit times (``period`` bits a step): the babbler's
        changes (time, frame ID or None) and the recovery requests (time, node), in the order the
        engine makes them (:meth:`medium_actions` at every step with an edge)."""
        steps = sorted({a.k0 for a in self.faults} | {a.k1 for a in self.faults if a.k1 is not None})
        babble: list[tuple[int, int | None]] = []
        recover: list[tuple[int, str]] = []
        babbling: int | None = None
        for k in steps:
            fid, nodes = self.medium_actions(k, babbling)
            if fid != babbling:
                babble.append((k * period, fid))
                babbling = fid
            if recovery == "request":
                recover += [(k * period, node) for node in nodes]
        return babble, recover

    def recovery_requests(self, k: int) -> list[str]:
        """Medium nodes whose bus-off fault ends at step k (``recovery: request``: they ask then);
        "*" for a bit_errors fault by frame ID (any node it drove off)."""
        out = []
        for a in self.faults:
            f = a.fault
            if a.k1 == k and isinstance(f, (NodeBusOff, BitErrors)):
                out.append("*" if f.node is None else medium_node(f.node))
            elif a.k1 == k and isinstance(f, BusOffAttack):
                out.append(message_sender(f.message))
        return out

    # ---- plant sensors -------------------------------------------------------------------

    def radar(self, i: int, k: int, gap: float, rate: float) -> tuple[float, float, int]:
        """Follower i's radar at step k after the sensor faults: (range, range rate, valid)."""
        valid = 1
        for a in self.on(k):
            f = a.fault
            if getattr(f, "vehicle", None) != i:
                continue
            if f.kind == "radar_dropout":
                return 0.0, 0.0, 0
            if f.kind == "radar_noise":
                z = np.random.default_rng([self.sc.seed, a.index, k, 0xA0]).standard_normal(2)
                gap = max(0.0, gap + f.sigma_range * float(z[0]))
                rate = rate + f.sigma_rate * float(z[1])
        return gap, rate, valid


#: fault kinds the CAN medium carries out (not the supervisor) in lockstep on ``bus.medium: can``
MEDIUM_KINDS = ("babbling_node", "node_bus_off", "dos_flood")
#: the bit an injected error hits: the first data bit (CRC for DLC 0), after arbitration and
#: the control field (SOF 1 + ID 11 + RTR/IDE/r0 3 + DLC 4 = 19; extended 39)
ERROR_BIT = {False: 19, True: 39}


def message_sender(message: str) -> str:
    """The node that sends ``message``, by the DBC's names (ECU_AccelCmd_3 -> ECU_3)."""
    if message.startswith("PLANT_") or message == "V2V_BSM_0":
        return "PLANT"
    if message.startswith("V2V_Rx_"):
        return "CHANNEL"
    return f"ECU_{message.rsplit('_', 1)[1]}"


def medium_node(name: str) -> str:
    """A scenario's node name (plant, channel, ecu3) as the DBC and the medium name it (ECU_3)."""
    if name.startswith("ecu"):
        return f"ECU_{name[3:]}"
    return name.upper()


class MediumErrors:
    """The plan's bit errors as the CAN medium asks for them (bus.medium.ErrorSource): a
    ``bit_errors`` fault by node or frame ID (a rate, seeded per fault; or a count), and a
    ``node_bus_off`` fault, which destroys every frame of its node until it is bus-off."""

    def __init__(self, plan: FaultPlan, period_bits: int) -> None:
        self.plan, self.period = plan, period_bits
        self.used: dict[int, int] = {}  # count faults: attempts destroyed so far
        self.rngs: dict[int, np.random.Generator] = {}

    def error_bit(self, node: str, frame: can.Message, attempt: int, start: int) -> int | None:
        plan = self.plan
        if not plan:
            return None
        for a in plan.on(start // self.period):
            f = a.fault
            if isinstance(f, NodeBusOff):
                if medium_node(f.node) == node:
                    return ERROR_BIT[frame.is_extended_id]
            elif isinstance(f, BitErrors):
                if f.node is not None and medium_node(f.node) != node:
                    continue
                if f.frame_id is not None and (frame.is_extended_id or frame.arbitration_id != f.frame_id):
                    continue
                if f.count is not None:
                    n = self.used.get(a.index, 0)
                    if n < f.count:
                        self.used[a.index] = n + 1
                        return ERROR_BIT[frame.is_extended_id]
                else:
                    rng = self.rngs.get(a.index)
                    if rng is None:
                        rng = self.rngs[a.index] = np.random.default_rng([plan.sc.seed, a.index, 0xE0])
                    if rng.random() < (f.rate or 0.0):
                        return ERROR_BIT[frame.is_extended_id]
        return None


def describe(plan: FaultPlan) -> list[dict]:
    return [a.describe() for a in plan.faults]


#: what summary.json counts per attack: frames injected, BSMs falsified, error frames caused
ATTACK_COUNT = {"spoof": "injected", "replay": "injected", "dos_flood": "injected", "falsify": "falsified",
                "bus_off_attack": "error_frames"}


def attack_summary(plan: FaultPlan, counts: dict) -> list[dict]:
    """summary.json's ``attack`` section: per attack its description and its count (``counts``:
    fault index -> the attacker's count, bus.attack.Attacker.counts; keys may be strings after JSON)."""
    return [{**a.describe(), ATTACK_COUNT[a.kind]: int(counts.get(a.index, counts.get(str(a.index), 0)))}
            for a in plan.faults if a.kind in ATTACK_COUNT]


def fault_events(plan: FaultPlan, k: int) -> list[dict]:
    """``fault_start`` / ``fault_end`` events of step k (the plant and the twin record them)."""
    t = round(k * plan.dt, 6)
    return [{"t": t, "step": k, "event": f"fault_{phase}", **a.describe()} for a, phase in plan.edges(k)]


def sim_fault_values(a: Active, phase: str, k: int) -> dict:
    """Signal values of the SIM_Fault frame that announces an edge of fault ``a``."""
    f = a.fault
    target: int | None = getattr(f, "vehicle", None)
    message: str | None = getattr(f, "message", None)
    if target is None and message:
        target = TARGET_MESSAGE_FLAG | _message_vehicle(message)  # message's vehicle, flagged
    node: str | None = getattr(f, "node", None)
    if target is None and node:
        target = 0 if node == "channel" else TARGET_PLANT if node == "plant" else int(node[3:])
    if target is None:
        target = getattr(f, "dst", None)
    return {"Index": a.index & 0xFF, "Kind": FAULT_KIND_CODES[f.kind],
            "Phase": PHASE_START if phase == "start" else PHASE_END,
            "Target": TARGET_ALL if target is None else target, "Step": k & STEP_LOW_MASK}


def _message_vehicle(message: str) -> int:
    """The vehicle a frame fault's message names: its number suffix (ECU_AccelCmd_3 -> 3)."""
    m = re.search(r"\d+$", message)
    if m is None:  # check_fault admits only messages that end in their vehicle
        raise ValueError(f"message {message!r} names no vehicle")
    return int(m.group())


__all__ = ["ATTACK_COUNT", "ERROR_BIT", "MEDIUM_KINDS", "Active", "FaultPlan", "MediumErrors", "attack_summary",
           "describe", "fault_events",
           "medium_node", "message_sender", "sim_fault_values"]

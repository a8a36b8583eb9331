"""The CAN medium of one hub channel (``bus.medium: can``; docs/can-timing.md).

With a medium, a client's ``< send >`` does not reach the others at once: the frame is queued
at the client's controller in :class:`bus.medium.CanMedium` (the pure model) and the hub writes
it to every other client when the model says it ends, stamped with that time. Error frames go
to every client as socketcand ``< error >`` lines, a node's controller state to its own client
only. The test bench's frames (the DBC's ``BenchFrame``) are out of band: no bus time.

Two clocks drive the model:

* **real time** (``lockstep=False``): a frame is released when it arrives (the frames of one
  read together, so one write of several frames arbitrates by ID); a timer wakes the
  hub when the model's next event is due on the wall clock; stamps are the hub's epoch plus
  the model's time; a bench frame goes out at once;
* **lockstep**: simulated bit times, the conservative schedule of :class:`bus.simclock.SimClock`
  (the one the in-process frame engine runs). The run's nodes take part with the lines of the
  hub's protocol extension (bus.hub_protocol): ``< participate NAME DELAY ID... >`` (its
  medium name, compute delay in bit times, trigger IDs), ``< wake T >``, ``< unwake >``,
  ``< at T >`` (what follows is released at T, a later phase), ``< done >`` and ``< leave >``;
  the hub writes ``< mark T >`` to a participant when it may answer. Stamps are simulated seconds.
"""

from __future__ import annotations

import asyncio
import binascii
import logging
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import can

from bus.attack import NAME as ATTACKER_NAME
from bus.attack import Attacker, ErrorChain
from bus.can_error import CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_PROT, CAN_ERR_RESTARTED
from bus.hub_protocol import FRAME_LINE, MARK_LINE, STAMP_FORMAT, error_line
from bus.medium import CanMedium, Delivered, ErrorFrame, ErrorSource, MediumParams, StateChange
from bus.simclock import BABBLER, SimClock, babbling, recovery

log = logging.getLogger(__name__)

#: one line in the channel's order: (sender or None, line, normalised ID for the clients'
#: filters, the one client it is for or None = everyone but the sender, clients that must not get it)
Emit = Callable[[Hashable | None, bytes, bytes, Hashable | None, frozenset[Hashable]], None]

#: the attacker's key among the participants (it is no client: bus.attack)
ATTACKER = "attacker"
#: lockstep: a wake at most this far (simulated s) ahead of the clock
MAX_WAKE_AHEAD_S = 10.0
#: lockstep: wall-clock s the simulated time may stand still before the hub names who holds it
STALL_WARNING_S = 5.0
MAX_LATENESS_SAMPLES = 1_000_000
MAX_TEXTS = 100_000  # frames waiting for their line, at most (a full medium holds far fewer)
#: real time: a frame reaches the model this long (s) after the hub reads it (its controller's
#: latency), so the hub can run the model this far ahead of the wall clock with every contender
#: of each arbitration known, and write each frame when its end is at most this close: the event
#: loop's timers wake in whole milliseconds (epoll), and this centres the error on the stamp
LOOKAHEAD_S = 0.0005


@dataclass(frozen=True)
class MediumConfig:
    """What a hub channel's medium needs (built by ecusim.params from a scenario)."""

    params: MediumParams
    lockstep: bool = False
    #: out of band: the test bench's frames (no bus time, delivered at their release)
    bench_ids: frozenset[int] = frozenset()
    errors: ErrorSource | None = None
    #: lockstep: (bit time, frame ID or None = silent) of each change of the babbling node (full
    #: rate), in order (ecusim.faults.FaultPlan.medium_timeline, the engine's rule)
    babble: tuple[tuple[int, int | None], ...] = ()
    #: lockstep: (bit time, node or "*") at which bus-off nodes ask to recover (recovery: request),
    #: in the engine's order
    recover: tuple[tuple[int, str], ...] = ()
    #: lockstep: bit times per step (a state change's step in its ``can_state`` event)
    period: int | None = None


class ChannelMedium:
    """The medium of one channel. The hub calls :meth:`frame` for each client send and the
    participation methods for the extension lines; the callbacks write."""

    def __init__(self, cfg: MediumConfig, loop: asyncio.AbstractEventLoop, emit: Emit, epoch_wall: float, *,
                 attacker: Attacker | None = None) -> None:
        """``attacker``: the attacker node of an attack run (bus.attack), a node of this medium."""
        self.cfg, self.loop, self.p = cfg, loop, cfg.params
        self.attacker = attacker
        self.med = CanMedium(cfg.params, cfg.errors if attacker is None else ErrorChain(cfg.errors, attacker))
        self.pending: list[can.Message] = []  # lockstep: the attacker's frames until its mark
        self.emit = emit
        self.epoch_mono = loop.time()
        self.epoch_wall = 0.0 if cfg.lockstep else epoch_wall
        self.clients: dict[Hashable, str] = {}  # client -> its medium node name
        self.by_name: dict[str, Hashable] = {}
        self.owner: dict[int, Hashable] = {}  # real time: id(frame) -> its sender
        self.handle: asyncio.TimerHandle | None = None
        self.due: float | None = None
        self.refused = 0  # frames the medium refused (a full transmit queue, a bus-off node)
        self.foreign = 0  # lockstep: frames from clients that do not take part
        self._stall: tuple[float, float] | None = None  # lockstep: (horizon, since) it has not moved
        self._watchdog: asyncio.TimerHandle | None = None
        self._pending_run = False  # lockstep: a read brought something the clock may deliver at once
        self.error_frames = 0
        self.offline: set[str] = set()  # bus-off nodes, by the state changes in event order
        self.later: dict[Hashable, int] = {}  # lockstep: a participant's ``< at T >`` until its done
        self.text: dict[int, tuple[bytes, bytes]] = {}  # id(frame) -> its ID and hex as sent (for its line)
        #: lockstep: every controller state change, as the run's ``can_state`` events
        self.events: list[dict] = []
        #: real time: s from a frame's end on the model to the hub writing it (< 0: early; the first ones)
        self.lateness: list[float] = []
        #: real time: the bit time of the client read being handled (:meth:`read`), None between reads
        self.read_at: int | None = None
        self.clock: SimClock | None = None
        if cfg.lockstep:
            self.clock = SimClock(self.med, cfg.bench_ids, self)
            for at, fid in cfg.babble:
                self.clock.timer(at, babbling(self.med, BABBLER, fid))
            for at, node in cfg.recover:
                self.clock.timer(at, recovery(self.med, node))
            if attacker is not None:  # a participant with delay 0 (bus.attack)
                self.clock.join(ATTACKER, ATTACKER_NAME, 0, attacker.triggers)
                self.clock.done(ATTACKER)

    # ---- clients ---------------------------------------------------------------------------

    def name(self, client: Hashable, default: str) -> str:
        name = self.clients.get(client)
        if name is None:
            name = self.clients[client] = default
            self.by_name[name] = client
        return name

    def participate(self, client: Hashable, name: str, delay: int, triggers: frozenset[int]) -> None:
        if self.clock is None:
            return  # real time: nothing to take part in
        old = self.clients.pop(client, None)
        if old is not None and self.by_name.get(old) is client:
            del self.by_name[old]
        other = self.by_name.get(name)
        if other is not None and other is not client:  # a node restarted: the newer takes the name
            log.warning("%s: a second client takes part as %s: the first stops taking part", client, name)
            self.clock.leave(other)
            self.clients.pop(other, None)
        self.clients[client], self.by_name[name] = name, client
        self.clock.join(client, name, delay, triggers)
        self._watch()

    def participant(self, client: Hashable) -> bool:
        """Takes part in the simulated time (it acts only at its marks)."""
        return self.clock is not None and client in self.clock.parts

    def unwake(self, client: Hashable) -> None:
        if self.clock is not None:
            self.clock.unwake(client)

    def at(self, client: Hashable, t: int) -> None:
        if self.clock is not None:
            self.later[client] = t

    def done(self, client: Hashable) -> None:
        self.later.pop(client, None)
        if self.clock is not None:
            self.clock.done(client)
            self._pending_run = True  # the clock runs once the read is handled (pump)

    def wake(self, client: Hashable, at: int) -> None:
        if self.clock is not None:
            # a phase of a step is less than a second away; far more would only let one client
            # make the hub simulate hours of a babbling bus at once
            self.clock.wake(client, min(at, self.clock.t + self.p.bits(MAX_WAKE_AHEAD_S)))
            self._pending_run = True

    def leave(self, client: Hashable) -> None:
        """It stops taking part (it keeps its name and connection)."""
        self.later.pop(client, None)
        if self.clock is not None:
            self.clock.leave(client)
            self._pending_run = True

    def left(self, client: Hashable) -> None:
        self.later.pop(client, None)
        name = self.clients.pop(client, None)
        if name is not None and self.by_name.get(name) is client:
            del self.by_name[name]
        if self.clock is not None:
            self.clock.leave(client)
            self.clock.run()

    # ---- frames ----------------------------------------------------------------------------

    def read(self) -> None:
        """Real time: a client's read begins; every frame in it is released at this instant (a
        write of several frames reaches the controller at once: they arbitrate by ID, whatever
        the time the hub takes to parse them), until the :meth:`pump` that ends the read."""
        if self.clock is None:
            self.read_at = self.release_bits()

    def frame(self, client: Hashable, default_name: str, frame: can.Message,
              text: tuple[bytes, bytes] | None = None) -> None:
        """A client sent ``frame`` (``text``: its normalised ID and upper hex data, as the client
        wrote them): queue it at its controller (a bench frame: deliver it)."""
        name = self.name(client, default_name)
        if text is not None:
            if len(self.text) > MAX_TEXTS:  # (frames the medium discarded at a bus-off leave theirs)
                self.text.clear()
            self.text[id(frame)] = text
        bench = frame.arbitration_id in self.cfg.bench_ids and not frame.is_extended_id
        if self.clock is not None:
            foreign = client not in self.clock.parts
            if foreign or bench:
                self._pending_run = True
            if foreign:  # released at the clock's time: whenever it comes
                self.foreign += 1
                if self.foreign == 1:
                    log.warning("%s: sends frames without taking part in the simulated time: they are "
                                "released when they arrive, not deterministically", client)
            if not self.clock.submit(client, frame, name, self.later.get(client)):
                self.refused += 1
                self.text.pop(id(frame), None)
            return
        now = self.release_bits() if self.read_at is None else self.read_at
        if bench:
            self.deliver(client, frame, now, False)
            return
        if self.med.submit(name, frame, now):
            self.owner[id(frame)] = client
        else:
            self.refused += 1
            self.text.pop(id(frame), None)

    def stamp(self, t: int) -> float:
        return self.epoch_wall + self.p.seconds(t)

    def now_bits(self) -> int:
        return self.p.bits(self.loop.time() - self.epoch_mono)

    def release_bits(self) -> int:
        """Real time: a frame read now is on the model LOOKAHEAD_S later (its controller's
        latency): by then every frame that could contend with it has come."""
        return self.p.bits(self.loop.time() + LOOKAHEAD_S - self.epoch_mono)

    # ---- real time: the wall clock ---------------------------------------------------------

    def pump(self) -> None:
        """Real time: deliver what is due by now and arm the timer for the next event. Lockstep:
        run the schedule (a bench frame, e.g. the end of the run, goes out at its release)."""
        if self.clock is not None:
            if self._pending_run:  # a done, wake or leave, a bench or foreign frame: the clock may move
                self._pending_run = False  # (when it runs changes how often it looks, not what it decides)
                self.clock.run()
            return
        self.read_at = None
        now = self.loop.time()
        med = self.med
        # every frame read so far is released by now + LOOKAHEAD_S and every later one after it:
        # the model may decide and deliver up to then (a frame is written at most that early)
        events = med.advance(max(self.release_bits(), med.now))
        for ev in events:
            if isinstance(ev, Delivered):
                self.deliver(self.owner.pop(id(ev.frame), None), ev.frame, ev.end, True)
                if len(self.lateness) < MAX_LATENESS_SAMPLES:  # how far from the model the hub writes it
                    self.lateness.append(now - self.epoch_mono - self.p.seconds(ev.end))
            else:
                self.error(ev)
        for f in med.take_discarded():
            self.owner.pop(id(f), None)
            self.text.pop(id(f), None)
        nxt = med.next_time()
        if nxt is None:
            return
        due = self.epoch_mono + self.p.seconds(nxt) - LOOKAHEAD_S
        if self.handle is not None and self.due is not None and self.due <= due:
            return
        if self.handle is not None:
            self.handle.cancel()
        self.due, self.handle = due, self.loop.call_at(due, self._fire)

    def _fire(self) -> None:
        self.handle = self.due = None
        self.pump()

    # ---- the clock's Output (bus.simclock) and real time's deliveries ----------------------

    def deliver(self, sender: Hashable | None, frame: can.Message, t: int, in_band: bool) -> None:
        attacker = self.attacker
        if attacker is not None and sender is not ATTACKER:
            if sender is None:  # the babbler's (dos_flood)
                attacker.flooded(t)
            injected = attacker.see(frame)
            if injected and self.clock is not None:
                self.pending += injected  # released at its mark (delay 0)
            for f in injected if self.clock is None else ():  # real time: queued at once
                if self.med.submit(ATTACKER_NAME, f, max(t, self.med.now)):
                    self.owner[id(f)] = ATTACKER
                else:
                    self.refused += 1
        skip: frozenset[Hashable] = frozenset()
        if in_band and self.offline:  # a bus-off node's client gets no vehicle frame
            skip = frozenset(self.by_name[n] for n in self.offline if n in self.by_name)
        text = self.text.pop(id(frame), None) if sender is not None else None
        if text is None:  # the medium's babbler's
            text = (b"%08X" if frame.is_extended_id else b"%03X") % frame.arbitration_id, \
                binascii.hexlify(frame.data).upper()
        self.emit(sender, FRAME_LINE % (text[0], STAMP_FORMAT % self.stamp(t), text[1]), text[0], None, skip)

    def error(self, ev: ErrorFrame | StateChange) -> None:
        if isinstance(ev, ErrorFrame):  # every node sees the error flag (a bus error, linux/can/error.h)
            self.error_frames += 1
            cls = CAN_ERR_PROT | CAN_ERR_BUSERROR
            self.emit(None, error_line(cls, self.stamp(ev.end)), b"%08X" % cls, None, frozenset())
            return
        if ev.state == "bus_off":
            self.offline.add(ev.node)
        else:
            self.offline.discard(ev.node)
        if self.cfg.period is not None:
            self.events.append(can_state_event(ev, self.p, self.cfg.period))
        client = self.by_name.get(ev.node)
        if client is not None:  # its own controller's state, to its own client
            cls = STATE_CLASS[ev.state]
            self.emit(None, error_line(cls, self.stamp(ev.t)), b"%08X" % cls, client, frozenset())

    def mark(self, key: Hashable, t: int) -> None:
        if key is ATTACKER:
            assert self.clock is not None  # marks are lockstep's
            frames, self.pending = self.pending, []
            for f in frames:
                if not self.clock.submit(ATTACKER, f):
                    self.refused += 1
            self.clock.done(ATTACKER)
            return
        self.emit(None, MARK_LINE % t, b"", key, frozenset())

    def _watch(self) -> None:
        """Lockstep: every STALL_WARNING_S of wall clock, if the simulated time has not moved and
        someone holds it, name the participants that owe an answer (one that never says done
        stops the run; the plant then fails with a step timeout)."""
        if self._watchdog is None and self.clock is not None:
            self._stall = (self.clock.horizon(), self.loop.time())
            self._watchdog = self.loop.call_later(STALL_WARNING_S, self._stalled)

    def _stalled(self) -> None:
        self._watchdog = None
        clock = self.clock
        if clock is None or not clock.parts or self._stall is None:
            return
        h, since = self._stall
        if clock.horizon() == h and h != float("inf"):
            owing = [p.name for p in clock.parts.values() if p.marks and p.marks[0] + p.delay == h]
            log.info("the simulated time has stood at bit %s for %.0f s: waiting for %s to say done",
                     h, self.loop.time() - since, ", ".join(owing) or "a wake")
        self._watch()


#: the error class a node's client is shown for a new state of its controller (linux/can/error.h:
#: a controller problem for passive, bus-off, restarted after a recovery)
STATE_CLASS = {"passive": CAN_ERR_CRTL, "bus_off": CAN_ERR_BUSOFF, "active": CAN_ERR_RESTARTED}


def can_state_event(ev: StateChange, params: MediumParams, period: int) -> dict:
    """The run's event for a node's new fault-confinement state (the twin records the same)."""
    return {"t": round(params.seconds(ev.t), 6), "step": ev.t // period, "event": "can_state", "node": ev.node,
            "state": ev.state, "tec": ev.tec, "rec": ev.rec}

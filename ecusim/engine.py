"""The in-process frame engine: the run's real frame cores on real encoded frames, in one process.

The plant (:class:`plant.node.PlantStepper`), the channel emulator
(:class:`bus.channel.ChannelCore`) and one :class:`ecu.node.EcuCore` per follower exchange
the DBC's frames, encoded and decoded by the codec, in one total order as the hub gives them:
each frame reaches every other node whose filters take its ID, and the frames a node sends
in answer join the end of the queue.  Lockstep only (there is no wall clock here).

The process faults that the supervisor carries out on real processes (``ecu_crash``,
``ecu_hang``, ``ecu_restart``, ``node_bus_off``) are carried out here on the cores, at the same
step edges: a node that is off receives and sends nothing (a new ECU core after a restart; a
cut connection loses what the core had received), a hung ECU's frames queue up and are read
when it continues, with nothing answered for the steps it slept through.  ``babbling_node``
and ``v2v_delay`` need a bus or a wall clock and act only over the real bus.

An attack run has the attacker node (bus.attack): it sees every frame in the engine's order and
its frames go right after their trigger, before anything already queued (on the CAN medium: a
participant of the schedule with delay 0), as the hub runs it in ``ecu-sim up``.

This engine is the reference of the twin (:mod:`ecusim.twin`): the twin runs its fault-free
steps on a fast path and every other step here, on the same core objects, and the tests
assert that the twin equals this engine for every fault kind.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import can

from bus import attack
from bus.attack import Attacker, ErrorChain
from bus.channel import ChannelCore
from bus.codec import Codec
from bus.errors import RunError
from bus.hub_medium import can_state_event
from bus.medium import CanMedium, Delivered, ErrorFrame, MediumParams, StateChange
from bus.protocol import ATTACK_KINDS
from bus.simclock import BABBLER, Deadline, SimClock, babbling, recovery
from ecu.node import EcuCore
from ecusim import params
from ecusim.faults import FaultPlan, medium_node
from ecusim.result import RunResult
from ecusim.scenario import FaultConfig, Scenario
from plant.node import PlantStepper

Node = ChannelCore | EcuCore
PLANT = -1  # the plant's key in the medium's schedule (the channel is 0, ECU i is i)
ATTACKER = -2  # the attacker's (issue 14: bus.attack)
Progress = Callable[[int, int], None]


class FrameEngine:
    """Scenario ``sc`` over the real frame cores; :meth:`step` runs one step."""

    def __init__(self, sc: Scenario, codec: Codec | None = None, plan: FaultPlan | None = None, *,
                 record_deliveries: bool = False) -> None:
        self.sc = sc
        self.codec = codec = codec if codec is not None else params.load_codec(sc)
        self.plan = plan if plan is not None else FaultPlan(sc)
        self.n = n = sc.platoon.followers
        self.timing = params.timing(sc)
        self.ctrl, self.failsafe = params.controller(sc), params.ecu_failsafe(sc)
        self.secoc = params.security(sc)
        self.detector = params.detector(sc)
        self.stepper = PlantStepper(codec, params.plant_params(sc), self.plan, self.timing, self.secoc)
        self.channel = ChannelCore(codec, params.channel(sc), n, self.plan, self.timing, steps=self.stepper.steps,
                                   secoc=self.secoc)
        self.mac_retired: dict[int, int] = {}  # V2V MAC rejections of ECU cores replaced by a restart
        self.ecus: dict[int, EcuCore] = {i: self.new_ecu(i) for i in range(1, n + 1)}
        #: every node but the plant, as the bus addresses them: 0 = the channel, i = ECU i
        self.nodes: list[Node] = [self.channel, *self.ecus.values()]
        self.state = ["up"] * (n + 1)  # per node: up, off or hung (index 0: the channel)
        self.held: list[list[can.Message]] = [[] for _ in range(n + 1)]  # frames queued for a hung ECU
        self._route()
        self.frames = 0  # frames that went over the (in-process) bus
        #: the attacker node (bus.attack), None: no attack in the plan
        self.attacker: Attacker | None = None
        self._attack_changed()
        #: the CAN medium (bus.medium: can) in simulated time, else None (the ideal medium)
        self.medium: CanMedium | None = None
        #: with ``record_deliveries`` on the CAN medium: every frame the medium delivered, in time
        #: order (its release, start and end in bit times: bus.rta.measured gives response times)
        self.deliveries: list[Delivered] = []
        mp = params.medium(sc, codec)
        if mp is not None:
            self._start_medium(mp)
            if self.attacker is not None:
                self._join_attacker()
            if record_deliveries:
                self.clock.on_delivered = self.deliveries.append

    def new_ecu(self, i: int) -> EcuCore:
        return EcuCore(self.codec, self.ctrl, i, self.timing, self.failsafe, self.plan, steps=self.stepper.steps,
                       secoc=self.secoc, detector=self.detector)

    def _route(self) -> None:
        """Which nodes read each ID (the filters each node sets on its bus)."""
        self.readers: dict[int, list[int]] = {}
        for j, node in enumerate(self.nodes):
            for fid in node.listen:
                self.readers.setdefault(fid, []).append(j)
        self.plant_reads = set(self.stepper.listen)

    @property
    def k(self) -> int:
        return self.stepper.k

    @property
    def steps(self) -> int:
        return self.stepper.steps

    @property
    def done(self) -> bool:
        return self.stepper.done

    def inject(self, fault: FaultConfig | dict) -> dict:
        """Add a fault; without a start it begins with the next step. Returns its description."""
        a = self.plan.add(fault, now=self.k)
        self.stepper.step_changed()
        if a.kind in ATTACK_KINDS:
            self._attack_changed()
            if self.medium is not None:
                self._join_attacker()
        return a.describe()

    def _attack_changed(self) -> None:
        """The attacker for the plan's attacks (its state so far is kept: it has seen the bus)."""
        cfg = params.hub_attack(self.sc, self.codec, self.plan, simulated=True)
        if cfg is None:
            return
        old = self.attacker
        self.attacker = Attacker(cfg)
        if old is not None:
            self.attacker.adopt(old)

    def _join_attacker(self) -> None:
        """The attacker takes part in the medium's schedule (again, with the triggers of its attacks)."""
        assert self.attacker is not None
        self.clock.leave(ATTACKER)
        self.clock.join(ATTACKER, attack.NAME, 0, self.attacker.triggers)
        self.clock.done(ATTACKER)
        self.errors.second = self.attacker

    def process_faults(self, k: int) -> None:
        """Carry out the process faults of step k's edges on the cores (the supervisor's job over
        the real bus): restarts, cut connections, resumed hangs."""
        plan = self.plan
        if not plan:
            return
        chan_state = "off" if plan.channel_off(k) else "up"
        if chan_state == "off" and self.state[0] != "off":
            self.channel.bus_off()
        self.state[0] = chan_state
        for i in range(1, self.n + 1):
            state, before = plan.ecu_state(i, k), self.state[i]
            if plan.ecu_restarts(i, k):
                old = self.ecus[i].mac_rejected
                if old:
                    self.mac_retired[i] = self.mac_retired.get(i, 0) + old
                self.ecus[i] = self.nodes[i] = self.new_ecu(i)  # a new process: nothing of the old one survives
            elif state == "off" and before != "off":
                self.ecus[i].bus_off()  # killed or cut off: what it had received is gone
            self.state[i] = state
            if before == "hung" and state != "hung":  # continued: it reads its backlog first
                core = self.ecus[i]
                core.resume(k)
                backlog, self.held[i] = self.held[i], []
                for frame in backlog:
                    core.handle(frame)  # (nothing is answered before answer_from)
            if self.medium is not None:  # who takes part in the medium's schedule (bus.simclock)
                restarted = plan.ecu_restarts(i, k)
                if before == "up" and (state != "up" or restarted):
                    self.clock.leave(i)
                    self.pending.pop(i, None)
                if state == "up" and (before != "up" or restarted):
                    self._join(i)

    def step(self) -> None:
        """Step k: the plant's frames, every answer in bus order, then the plant integrates."""
        if self.medium is not None:
            self._step_medium()
            return
        k, stepper, nodes, state, readers = self.k, self.stepper, self.nodes, self.state, self.readers
        self.process_faults(k)
        plant_reads, attacker = self.plant_reads, self.attacker
        queue: deque[tuple[int, can.Message]] = deque((PLANT, f) for f in stepper.begin())
        while queue:
            sender, frame = queue.popleft()
            self.frames += 1
            fid = frame.arbitration_id
            if sender != PLANT and fid in plant_reads:
                stepper.handle(frame)
            if attacker is not None and sender != ATTACKER:  # its frames go right after the trigger
                injected = attacker.see(frame)
                if injected:
                    queue.extendleft((ATTACKER, f) for f in reversed(injected))
            for j in readers.get(fid, ()):
                if j == sender:
                    continue
                s = state[j]
                if s == "up":
                    queue.extend((j, f) for f in nodes[j].handle(frame))
                elif s == "hung":
                    self.held[j].append(frame)
        if not stepper.complete:
            raise RunError(f"step {k}: no {stepper.missing()} (in-process lockstep)")
        stepper.finish()

    # ---- the CAN medium (bus.medium: can; docs/can-timing.md) ---------------------------------

    def _start_medium(self, mp: MediumParams) -> None:
        """The medium and its simulated-time schedule (bus.simclock): the plant (key -1), the
        channel (0) and every ECU (i) take part with their compute delay and trigger IDs."""
        self.mp, self.phases = mp, params.phases(self.sc, mp)
        #: the plan's bit errors, then the attacker's (bus_off_attack)
        self.errors = ErrorChain(self.plan.errors(self.phases.period), None)
        self.medium = CanMedium(mp, self.errors)
        self.bench = self.codec.bench_ids
        self.clock = SimClock(self.medium, self.bench, self)
        self.pending: dict[int, list[can.Message]] = {}  # answers a node gave before its mark
        self.babbling: int | None = None  # the babbler's frame ID while it babbles
        self.error_frames = 0
        self.can_events: list[dict] = []  # every controller state change (bus.hub_medium.can_state_event)
        self.deadline = Deadline(self.phases.channel - self.phases.sync)  # the channel's
        #: each node's name on the medium (the DBC's), by its index
        self.medium_names = [medium_node("channel"), *(medium_node(f"ecu{i}") for i in range(1, self.n + 1))]
        self.clock.join(PLANT, medium_node("plant"), 0, ())  # its outstanding mark at 0: step 0 starts
        for j in range(self.n + 1):
            self._join(j)

    def _join(self, j: int) -> None:
        name = self.medium_names[j]
        self.clock.join(j, name, self.phases.delay(name), self.nodes[j].triggers)
        self.clock.done(j)  # nothing to send when joining

    def _step_medium(self) -> None:
        """Step k on the CAN medium (the phases: ecusim.params.Phases): at the plant's mark of
        t_k its frames are queued; at t_k + sync it sends SIM_Sync(k), out of band; at t_k +
        period (its next mark, left open) it integrates with what the medium delivered."""
        k, st, clock, ph = self.k, self.stepper, self.clock, self.phases
        self.process_faults(k)
        tau = k * ph.period
        self._medium_faults(k, tau)
        frames = st.begin()
        sync = frames.pop()  # SIM_Sync(k): released at t_k + sync
        for f in frames:
            clock.submit(PLANT, f)
        clock.submit(PLANT, sync, at=tau + ph.sync)
        clock.wake(PLANT, tau + ph.period)
        clock.done(PLANT)
        clock.run()
        if clock.t < tau + ph.period:  # cannot happen: the plant's wake is always due
            raise RunError(f"step {k}: the medium's schedule stopped at bit time {clock.t}")
        st.finish()

    def _medium_faults(self, k: int, tau: int) -> None:
        """The medium's faults at step k: the babbling node, recovery on request."""
        med, plan = self.medium, self.plan
        assert med is not None
        if not plan:
            return
        fid, nodes = plan.medium_actions(k, self.babbling)
        if fid != self.babbling:
            self.clock.timer(tau, babbling(med, BABBLER, fid))
            self.babbling = fid
        if self.mp.recovery == "request":
            for node in nodes:
                self.clock.timer(tau, recovery(med, node))

    # the clock's Output (bus.simclock): deliveries, error events, marks

    def deliver(self, sender: object, frame: can.Message, t: int, in_band: bool) -> None:
        """``frame`` reaches every reader but its sender at bit time t (a bus-off node receives
        no vehicle frame); what a node answers waits for its mark."""
        frame.timestamp = self.mp.seconds(t)
        self.frames += 1
        fid = frame.arbitration_id
        if sender != PLANT and fid in self.plant_reads:
            self.stepper.handle(frame)
        attacker = self.attacker
        if attacker is not None and sender != ATTACKER:
            if sender is None:  # the babbler's (dos_flood)
                attacker.flooded(t)
            injected = attacker.see(frame)
            if injected:  # released at its mark (delay 0)
                self.pending.setdefault(ATTACKER, []).extend(injected)
        state, nodes, clock, names = self.state, self.nodes, self.clock, self.medium_names
        for j in self.readers.get(fid, ()):
            if j == sender or (in_band and clock.offline(names[j])):
                continue
            s = state[j]
            if s == "up":
                out = nodes[j].handle(frame)
                if out:
                    self.pending.setdefault(j, []).extend(out)
                if j == 0 and fid == self.channel.id_sync and self.channel.open:
                    self.deadline.opened()
            elif s == "hung":
                self.held[j].append(frame)

    def error(self, ev: ErrorFrame | StateChange) -> None:
        if isinstance(ev, ErrorFrame):
            self.error_frames += 1
        else:  # after the plant's events, as `up` has them from the hub (events.jsonl)
            self.can_events.append(can_state_event(ev, self.mp, self.phases.period))

    def mark(self, key: object, t: int) -> None:
        clock = self.clock
        if key == PLANT:
            return  # step k ends: its mark stays open until the next step starts
        assert isinstance(key, int)
        if key == 0:
            wake, close, unwake = self.deadline.at_mark(t, self.state[0] == "up" and self.channel.open)
            if wake is not None:
                clock.wake(0, wake)
            if close:
                self.pending.setdefault(0, []).extend(self.channel.close())
            if unwake:
                clock.unwake(0)
        for f in self.pending.pop(key, ()):
            clock.submit(key, f)
        clock.done(key)

    def step_to(self, k_end: int, progress: Progress | None = None) -> None:
        while self.k < min(k_end, self.steps):
            self.step()
            if progress is not None and (self.k % 100 == 0 or self.k == self.steps):
                progress(self.k, self.steps)

    def result(self, wall_time_s: float = 0.0) -> RunResult:
        rec = self.stepper.recording(wall_time_s)
        if self.secoc is not None:  # the ECUs' V2V frames no authenticator verified, per ECU
            rec.counters["mac_rejected_v2v"] = {
                f"ecu{i}": n for i in self.ecus
                if (n := self.ecus[i].mac_rejected + self.mac_retired.get(i, 0))}
        if self.medium is not None and self.can_events:
            rec.events = [*rec.events, *self.can_events]
        if self.attacker is not None:
            rec.counters["attack"] = dict(self.attacker.counts)
        return RunResult.of(self.sc, rec)


def run_frames(sc: Scenario, codec: Codec | None = None) -> RunResult:
    """Run scenario ``sc`` (with its faults) on the frame engine alone."""
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    return engine.result()

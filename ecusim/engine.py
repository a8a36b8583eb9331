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

This engine is the reference of the twin (:mod:`ecusim.twin`): the twin runs its fault-free
steps on a fast path and every other step here, on the same core objects, and the tests
assert that the twin equals this engine for every fault kind.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import can

from bus.channel import ChannelCore
from bus.codec import Codec
from bus.errors import RunError
from bus.timing import Lockstep
from ecu.node import EcuCore
from ecusim import params
from ecusim.faults import FaultPlan
from ecusim.result import RunResult
from ecusim.scenario import FaultConfig, Scenario
from plant.node import PlantStepper

Node = ChannelCore | EcuCore
Progress = Callable[[int, int], None]


class FrameEngine:
    """Scenario ``sc`` over the real frame cores; :meth:`step` runs one step."""

    def __init__(self, sc: Scenario, codec: Codec | None = None, plan: FaultPlan | None = None) -> None:
        self.sc = sc
        self.codec = codec = codec if codec is not None else params.load_codec(sc)
        self.plan = plan if plan is not None else FaultPlan(sc)
        self.n = n = sc.platoon.followers
        self.timing = Lockstep()
        self.ctrl, self.failsafe = params.controller_params(sc), params.ecu_failsafe(sc)
        self.stepper = PlantStepper(codec, params.plant_params(sc), self.plan, self.timing)
        self.channel = ChannelCore(codec, params.channel(sc), n, self.plan, self.timing, steps=self.stepper.steps)
        self.ecus: dict[int, EcuCore] = {i: self.new_ecu(i) for i in range(1, n + 1)}
        #: every node but the plant, as the bus addresses them: 0 = the channel, i = ECU i
        self.nodes: list[Node] = [self.channel, *self.ecus.values()]
        self.state = ["up"] * (n + 1)  # per node: up, off or hung (index 0: the channel)
        self.held: list[list[can.Message]] = [[] for _ in range(n + 1)]  # frames queued for a hung ECU
        self._route()
        self.frames = 0  # frames that went over the (in-process) bus

    def new_ecu(self, i: int) -> EcuCore:
        return EcuCore(self.codec, self.ctrl, i, self.timing, self.failsafe, self.plan, steps=self.stepper.steps)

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
        return a.describe()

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

    def step(self) -> None:
        """Step k: the plant's frames, every answer in bus order, then the plant integrates."""
        k, stepper, nodes, state, readers = self.k, self.stepper, self.nodes, self.state, self.readers
        self.process_faults(k)
        plant_reads = self.plant_reads
        queue: deque[tuple[int, can.Message]] = deque((-1, f) for f in stepper.begin())
        while queue:
            sender, frame = queue.popleft()
            self.frames += 1
            fid = frame.arbitration_id
            if sender >= 0 and fid in plant_reads:
                stepper.handle(frame)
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

    def step_to(self, k_end: int, progress: Progress | None = None) -> None:
        while self.k < min(k_end, self.steps):
            self.step()
            if progress is not None and (self.k % 100 == 0 or self.k == self.steps):
                progress(self.k, self.steps)

    def result(self, wall_time_s: float = 0.0) -> RunResult:
        return RunResult.of(self.sc, self.stepper.recording(wall_time_s))


def run_frames(sc: Scenario, codec: Codec | None = None) -> RunResult:
    """Run scenario ``sc`` (with its faults) on the frame engine alone."""
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    return engine.result()

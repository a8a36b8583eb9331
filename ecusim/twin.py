"""The twin: the whole platoon in one process, fast (DESIGN section 7).

The twin is the in-process frame engine (:class:`ecusim.engine.FrameEngine`: the real
plant, channel and ECU cores on real frames), which runs every step a fault acts on (or
acted on the step before).  The other steps, the fault-free ones, run on a fast path over
the same core objects without building frames: the plant's state and recording
(:class:`plant.node.PlantStepper`), each ECU's application (:class:`ecu.logic.EcuLogic`), the
channel's loss model and positions (:class:`bus.channel.ChannelCore`) and the plant's command
monitor.  Every value that would cross the bus goes through the DBC quantisation of its
signal (``Codec.quantizer``: cantools' own scaling), once, as encoding does.  A plug-in
controller (:mod:`ecu.plugin`) also gets each delivered BSM's position and age (T, the frame
of step k-1, as an ECU in lockstep).  The fast path holds no rule of its own: without a
fault every frame is sent, valid and fresh, every link the loss model delivers is forwarded
and accepted, every command is applied, and the tests assert that the twin equals the frame
engine for every fault kind.

With authentication (``security.enabled``) the fast path is unchanged: without a fault every
authentic PDU is followed by its cryptographic PDU, signed with the sender's key and the step as
freshness value, so every one verifies; the receivers' state it skips (the last accepted
freshness value) cannot change a later step in lockstep, where the window admits exactly the
expected step, which is newer than any accepted before; at a switch to the frame engine it is set
where the fast path knows it (every command and each link delivered in the step before).  On the
CAN medium the cryptographic PDUs are counted in the phases the fast path must fit
(:meth:`Twin._fits`).

Step k (DESIGN section 3), state k held by the plant:
  1. plant: radar/ego of state k, leader BSM with u0(k);
  2. ECU i: alpha/beta from the BSMs of step k-1 that the channel delivered,
     u_i(k), its BSM (position of state k, acceleration u_i(k));
  3. channel: decides every link for the BSMs of step k;
  4. plant: integrates state k -> k+1 with the commands of step k.
"""

from __future__ import annotations

import time

from bus.codec import Codec
from bus.protocol import counter_of
from bus.stats import frame_bits
from ecu.plugin import V2V
from ecusim.engine import FrameEngine, Progress
from ecusim.faults import FaultPlan
from ecusim.result import RunResult
from ecusim.scenario import Scenario


class Twin(FrameEngine):
    """Scenario ``sc`` stepped in one process; :meth:`step_to` and :meth:`inject` let a test drive it."""

    def __init__(self, sc: Scenario, codec: Codec | None = None, plan: FaultPlan | None = None) -> None:
        super().__init__(sc, codec, plan)
        # The bus quantisation of every signal that crosses it (scales are per signal
        # name and identical for every vehicle, so vehicle 1's messages stand for all).
        q = self.codec.quantizer
        self.q_range, self.q_rate = q("PLANT_Radar_1", "Range"), q("PLANT_Radar_1", "RangeRate")
        self.q_pos, self.q_speed = q("PLANT_Ego_1", "Position"), q("PLANT_Ego_1", "Speed")
        self.q_bsm_pos, self.q_bsm_acc = q("V2V_BSM_0", "Position"), q("V2V_BSM_0", "Accel")
        n = self.n
        self.links = self.channel.channel.links
        # (dst, hop) of every link, hop 1 = from i-1, 2 = from i-2
        self.link_rx = [(dst, dst - src) for src, dst in self.links]
        #: the fast path's V2V receive buffers, rx[dst][hop] (None: not delivered last step);
        #: after a step of the frame engine they are in the ECU cores instead
        self.rx: list[list[float | None]] = [[None, None, None] for _ in range(n + 1)]
        #: a plug-in reads the whole frames: the position of each delivered BSM, rxp[dst][hop]
        self.frames = any(core.frames for core in self.ecus.values())
        self.rxp: list[list[float]] = [[0.0, 0.0, 0.0] for _ in range(n + 1)]
        self.bsm_acc = [0.0] * (n + 1)  # what each BSM of the last fast step said
        self.fast_last = True  # the last step ran on the fast path (step 0: nothing received yet)
        self.wall = 0.0
        #: on the CAN medium, the fast path runs only the steps the medium cannot change
        self.fits = self.medium is None or self._fits()

    def _fault_free(self, k: int) -> bool:
        if self.detector is not None:  # the misbehaviour detector reads the frames: the frame engine
            return False
        plan = self.plan
        if plan and (plan.on(k) or (k > 0 and plan.on(k - 1)) or plan.watching(k)):
            return False
        return self.medium is None or (self.fits and self._medium_quiet())

    def _fits(self) -> bool:
        """Whether a fault-free step provably delivers every frame in time on the CAN medium, at
        the worst-case frame lengths (bus.stats "max" stuffing, Davis et al. 2007 eq. 1) and
        with one lowest-priority frame blocking each phase: the plant's frames before SIM_Sync,
        the commands and BSMs before the channel's
        deadline, the forwards and statuses before the step ends. Then the medium changes
        nothing the nodes use, and the fast path equals the frame engine. Every node's frames of
        a step must also fit its transmit queue (the plant's 2N+1, the channel's 2N-1 forwards)."""
        ph, n, msg = self.phases, self.n, self.codec.message

        def c(name: str) -> int:
            return frame_bits(msg(name).length, False, "max")

        block = c("PLANT_CmdMonitor")  # the longest frame (8 bytes) on the bus
        sec = self.secoc
        bsm_sec = sec is not None and sec.protects("V2V_BSM")  # SEC_BSM_j and SEC_Rx after each BSM, forward
        cmd_sec = sec is not None and sec.protects("ECU_AccelCmd")
        plant = n * (c("PLANT_Radar_1") + c("PLANT_Ego_1")) + c("V2V_BSM_0") + (c("SEC_BSM_0") if bsm_sec else 0)
        answers = n * (c("ECU_AccelCmd_1") + c("V2V_BSM_1") + (c("SEC_AccelCmd_1") if cmd_sec else 0)
                       + (c("SEC_BSM_1") if bsm_sec else 0))
        rest = (2 * n - 1) * (c("V2V_Rx_0_1") + (c("SEC_Rx_0_1") if bsm_sec else 0)) + n * c("ECU_Status_1")
        start = ph.sync + ph.compute
        per_fwd = 2 if bsm_sec else 1
        queues = (2 * n + 1 + bsm_sec <= self.mp.tx_queue and per_fwd * (2 * n - 1) <= self.mp.tx_queue
                  and 3 + bsm_sec + cmd_sec <= self.mp.tx_queue)
        return (queues and plant + block <= ph.sync and start + block + answers <= ph.channel
                and ph.channel + ph.latency + block + answers + rest <= ph.period)

    def _medium_quiet(self) -> bool:
        """Nothing waits on the medium, the plant sends no monitor frame, and every node is error
        active with both counters at 0 (a fault-free step then changes no medium state the fast
        path would have to keep)."""
        med = self.medium
        assert med is not None
        return not self.stepper.monitor_frames and med.next_time() is None and all(
            (c := med.node_state(name)).state == "active" and c.tec == 0 and c.rec == 0 for name in med.nodes)

    def _to_cores(self, k: int) -> None:
        """Hand the V2V frames of fast step k-1 to the ECU cores, as the channel would have sent them
        (authenticated: their verifiers accepted step k-1, as the plant's did every command of k-1)."""
        counter = counter_of(k - 1)
        self.channel.last_sync = k - 1  # the fast path ran the step clock up to k-1
        for ver in self.stepper.verifiers.values():
            ver.last = k - 1
        for i, core in self.ecus.items():
            core.last_step = k - 1
            for hop in (1, 2):
                acc = self.rx[i][hop]
                if acc is not None:
                    core.deliver(hop, acc, counter, True, position=self.rxp[i][hop])
                    self.rx[i][hop] = None
                    if core.verifiers:
                        core.verifiers[hop].last = k - 1

    def _from_cores(self) -> None:
        """Take over the V2V frames the ECU cores received in the frame engine's last step."""
        for i, core in self.ecus.items():
            got = core.taken()
            for hop in (1, 2):
                frame = got.get(hop)
                self.rx[i][hop] = None if frame is None else frame[0]
                if frame is not None:
                    self.rxp[i][hop] = frame[1]

    def step_to(self, k_end: int, progress: Progress | None = None) -> None:
        """Run steps self.k .. k_end-1."""
        k_end = min(k_end, self.steps)
        t0 = time.perf_counter()
        while self.k < k_end:
            k = self.k
            if self._fault_free(k):
                if not self.fast_last:
                    self._from_cores()
                    self.fast_last = True
                self._fast_step(k)
            else:
                if self.fast_last and k > 0:
                    self._to_cores(k)
                    if self.medium is not None:
                        self.clock.skip_to(k * self.phases.period)
                self.fast_last = False
                self.step()
            if progress is not None and (self.k % 100 == 0 or self.k == self.steps):
                progress(self.k, self.steps)
        self.wall += time.perf_counter() - t0

    def _fast_step(self, k: int) -> None:
        """Step k without a fault at k or k-1: the data flow of the frame engine on values."""
        st, chan = self.stepper, self.channel
        plant, rec = st.core, st.record
        q_range, q_rate, q_pos, q_speed = self.q_range, self.q_rate, self.q_pos, self.q_speed
        q_bsm_pos, q_bsm_acc = self.q_bsm_pos, self.q_bsm_acc
        rx, bsm_acc, pos = self.rx, self.bsm_acc, chan.pos
        x, v = plant.x, plant.v
        u0 = plant.leader_command()
        bsm_acc[0] = q_bsm_acc(u0)
        pos[0] = q_bsm_pos(x[0])
        # the acceleration applied over step k-1 (PLANT_Ego.Accel): the command sent, every one was applied
        a_prev = rec.A[k - 1].tolist() if k else [0.0] * (self.n + 1)
        u = st.u
        ecus, frames = self.ecus, self.frames
        M, AL, BE, F = rec.M[k], rec.AL[k], rec.BE[k], rec.F[k]
        for i, (gap, rate) in enumerate(plant.radars(), start=1):
            r = rx[i]
            out = ecus[i].logic.step(k, (q_range(gap), q_rate(rate), 1), (q_pos(x[i]), q_speed(v[i]), a_prev[i]),
                                     r[1], r[2], self._frames(i) if frames else None)
            u[i - 1] = out.u
            pos[i] = q_bsm_pos(out.position)
            bsm_acc[i] = q_bsm_acc(out.u)
            M[i], AL[i], BE[i], F[i] = out.mode, out.alpha, out.beta, out.flags
        st.status_seen = self.n
        st.monitor_frames.clear()  # (nobody reads PLANT_CmdMonitor in process; the twin sends no frames)
        delivered = chan.channel.step(k, pos, None)
        rec.D[k] = delivered
        for (dst, hop), (src, _), ok in zip(self.link_rx, self.links, delivered.tolist(), strict=True):
            rx[dst][hop] = bsm_acc[src] if ok else None
        if frames:
            rxp = self.rxp
            for (dst, hop), (src, _) in zip(self.link_rx, self.links, strict=True):
                rxp[dst][hop] = pos[src]
        st.finish()

    def _frames(self, i: int) -> dict[int, V2V]:
        """The BSMs delivered to follower i for this step, whole (a plug-in's input)."""
        r, p, T = self.rx[i], self.rxp[i], self.sc.dt
        return {hop: V2V(acc, p[hop], T) for hop in (1, 2) if (acc := r[hop]) is not None}

    def result(self, wall_time_s: float | None = None) -> RunResult:
        return super().result(self.wall if wall_time_s is None else wall_time_s)


def run_twin(sc: Scenario, codec: Codec | None = None, progress: Progress | None = None) -> RunResult:
    """Run scenario ``sc`` (with its faults) in one process and return the recorded result."""
    twin = Twin(sc, codec)
    twin.step_to(twin.steps, progress)
    return twin.result()

"""The V2V channel emulator as a frame-in/frames-out object (DESIGN sections 3 and 6).

It reads every ``V2V_BSM_j`` of step k (the leader's from the plant, the
followers' from their ECUs), asks the seeded :class:`bus.loss.Channel` which
links j -> j+1, j -> j+2 deliver, forwards each delivered BSM's payload bytes
unchanged as ``V2V_Rx_j_d`` (so the E2E CRC is checked end to end by the
receiving ECU), then sends ``CHAN_Done(k)``.

With faults (the run's :class:`ecusim.faults.FaultPlan`) it waits only for the
BSMs that can come (not those of a silent ECU or a dropped frame), takes links
down on top of the loss model (link_down, v2v_blackout, burst_loss), and tells
its process shell how long to hold the forwards back (``v2v_delay``).  A valid
BSM with the counter of an earlier step is late and dropped; a BSM that fails
its E2E check is forwarded as it is, for the receiver to reject.

With authentication of the V2V frames (a :class:`bus.secoc.Profile` protecting ``V2V_BSM``) it
also waits for each BSM's cryptographic PDU ``SEC_BSM_j`` (the step is told by its freshness
value; it has no key and checks nothing else) and forwards it unchanged as ``SEC_Rx_j_d`` right
after ``V2V_Rx_j_d``, for the delivered links only.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import can
import numpy as np

from bus import loss
from bus.codec import Codec
from bus.core import REFUSED_LENGTH, FrameCore
from bus.errors import CodecError
from bus.protocol import END_OF_RUN, SECOC_PDU_LENGTH, STEP_LOW_MASK, counter_of
from bus.secoc import Profile
from bus.timing import Lockstep, Timing

LOCKSTEP = Lockstep()


class ChannelFaults(Protocol):
    """What the channel emulator asks the run's fault plan."""

    def __bool__(self) -> bool: ...

    def bsm_expected(self, j: int, k: int) -> bool:
        """Whether V2V_BSM_j of step k reaches the bus (the open step waits for the expected ones)."""
        ...

    def link_mask(self, k: int) -> np.ndarray | None:
        """Links the faults take down at step k (True = lost), or None; called once per decided step."""
        ...

    def v2v_delay(self, k: int) -> float:
        """How long (s of wall clock) the forwards of step k are held back."""
        ...


class ChannelCore(FrameCore):
    def __init__(self, codec: Codec, channel: loss.Channel, followers: int,
                 plan: ChannelFaults | None = None, timing: Timing = LOCKSTEP, steps: int | None = None,
                 outside: Iterable[int] = (), secoc: Profile | None = None) -> None:
        """``timing`` says which SIM_Sync is the next; ``steps``: the run's length (an end-of-run
        SIM_Sync counts only after step steps-1; None: whenever it comes). ``outside`` (lockstep with
        devices under test): the followers whose ECU is outside; at the deadline (:meth:`close`) the
        open step stops waiting for their BSMs only, and is decided once the others' are in;
        ``secoc``: the run's authentication (None: off)."""
        super().__init__()
        self.outside = frozenset(outside)
        self.waived: set[int] = set()  # outside senders the open step no longer waits for
        self.timing, self.steps = timing, steps
        self.last_sync: int | None = None  # the last SIM_Sync taken (None: the next one is taken)
        self.sync_stamp = 0.0  # its bus stamp
        self.codec = codec
        self.channel = channel
        self.plan = plan
        self.delay_s = 0.0  # how long the shell holds back the forwards of the last decided step
        self.expected = followers + 1  # BSMs the open step waits for
        self.n = followers
        msg = codec.message
        self.id_sync = msg("SIM_Sync").frame_id
        self.id_bsm = {msg(f"V2V_BSM_{j}").frame_id: j for j in range(followers + 1)}
        self.listen = [self.id_sync, *self.id_bsm]  # the frames this node reads (bus filters)
        self.triggers = self.listen  # it answers the BSM that completes a step (and SIM_Sync)
        self.rx_ids = [msg(f"V2V_Rx_{s}_{d}").frame_id for s, d in channel.links]
        #: authenticated V2V: SEC_BSM_j IDs -> j, and the SEC_Rx ID of each link (else empty)
        self.id_sec: dict[int, int] = {}
        self.sec_rx_ids: list[int] = []
        if secoc is not None and secoc.protects("V2V_BSM"):
            self.id_sec = {msg(f"SEC_BSM_{j}").frame_id: j for j in range(followers + 1)}
            self.sec_rx_ids = [msg(f"SEC_Rx_{s}_{d}").frame_id for s, d in channel.links]
            self.listen = [*self.listen, *self.id_sec]
            self.triggers = self.listen
        self.sec: dict[int, bytes] = {}  # the open step's cryptographic PDUs, by sender
        self.leader_sec_next: bytes | None = None
        self.bsm: dict[int, tuple[bytes, float | None]] = {}  # the open step's BSMs: sender -> (payload, position)
        self.leader_next: tuple[bytes, float | None] | None = None
        self.pos: list[float] = [0.0] * (followers + 1)
        self.k: int | None = None  # the step announced by SIM_Sync and not yet done
        self.ended = False

    @property
    def open(self) -> bool:
        """A step is announced and not yet decided."""
        return self.k is not None

    def close(self) -> list[can.Message]:
        """The open step's deadline has passed: decide it with the BSMs that arrived (real time), or,
        with outside senders, stop waiting for theirs and decide once every other BSM is in (a
        built-in ECU's BSM is waited for as without outside nodes)."""
        if self.k is None:
            return []
        if not self.outside:
            return self._decide()
        missing = {j for j in self.outside if j not in self.bsm} - self.waived
        self.waived |= missing
        self.expected -= len(missing)
        return self._decide() if self._complete(at_least=True) else []

    def bus_off(self) -> None:
        """The connection was cut: the open step's BSMs are gone; the next SIM_Sync opens a new step."""
        self.bsm = {}
        self.sec = {}
        self.leader_next = self.leader_sec_next = None
        self.k = None
        self.last_sync = None  # steps went by while it was off: the next SIM_Sync is taken

    def handle(self, frame: can.Message) -> list[can.Message]:
        fid = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame:
            return []
        if self.id_sec and fid in self.id_sec:
            return self._sec(self.id_sec[fid], bytes(frame.data))
        j = self.id_bsm.get(fid)
        if j is not None:
            # Position feeds the distance-dependent loss model, from valid BSMs only
            # (a corrupted one still occupies the medium and is forwarded).
            try:
                d = self.codec.decode(frame)
            except CodecError:  # not the DBC's length: nothing to forward
                self.refuse(REFUSED_LENGTH)
                return []
            entry = (bytes(frame.data), float(d.signals["Position"]) if d.e2e_ok else None)
            if j == 0:
                if self.k is not None and 0 not in self.bsm and d.e2e_ok and d.counter == counter_of(self.k):
                    self.bsm[0] = entry  # the open step's, after its SIM_Sync (a loaded CAN medium)
                    if self._complete():
                        return self._decide()
                else:
                    self.leader_next = entry  # the plant sends it just before SIM_Sync(k)
            elif self.k is not None:
                if d.e2e_ok and d.counter != counter_of(self.k) or j in self.waived:
                    return []  # a valid BSM of an earlier step, or after its sender's deadline: late
                self.bsm[j] = entry
                if self._complete():
                    return self._decide()
            return []  # (an ECU's BSM after its step was decided is late: dropped)
        if fid != self.id_sync:
            return []
        try:
            k = int(self.codec.decode(frame).signals["Step"])
        except CodecError:
            self.refuse(REFUSED_LENGTH)
            return []
        why = self.refused_sync(k, self.last_sync, frame.timestamp)
        if why is not None:
            self.refuse(why)
            return []
        if k != END_OF_RUN:
            self.sync_stamp = frame.timestamp
        # a new step while the last is open: some BSM never came (a late or dead ECU);
        # decide with what arrived, links from silent senders are not delivered
        out = self._decide() if self.k is not None else []
        if k == END_OF_RUN:
            self.ended = True
            return out
        self.k = self.last_sync = k
        self.bsm = {0: self.leader_next} if self.leader_next is not None else {}
        self.sec = {0: self.leader_sec_next} if self.leader_sec_next is not None else {}
        self.leader_next = self.leader_sec_next = None
        self.waived = set()
        plan = self.plan
        self.expected = self.n + 1 if not plan else sum(plan.bsm_expected(j, k) for j in range(self.n + 1))
        if self._complete(at_least=True):  # nothing more can come (e.g. every ECU silent)
            out += self._decide()
        return out

    def _complete(self, at_least: bool = False) -> bool:
        """Every BSM the open step waits for came; authenticated: as many senders' BSM and SEC_BSM."""
        if self.id_sec:
            sec = self.sec
            return sum(1 for j in self.bsm if j in sec) >= self.expected
        return len(self.bsm) >= self.expected if at_least else len(self.bsm) == self.expected

    def _sec(self, j: int, data: bytes) -> list[can.Message]:
        """SEC_BSM_j: kept for the step its freshness value names (the leader's comes before SIM_Sync)."""
        if len(data) != SECOC_PDU_LENGTH:
            self.refuse(REFUSED_LENGTH)
            return []
        fv, k = data[1] | data[2] << 8, self.k
        if k is None or fv != k & STEP_LOW_MASK:
            if j == 0:
                self.leader_sec_next = data  # the plant sends it just before SIM_Sync(k)
            return []  # (an ECU's of an earlier step: late, dropped)
        self.sec[j] = data
        return self._decide() if self._complete() else []

    def _decide(self) -> list[can.Message]:
        k, bsm, pos = self.k, self.bsm, self.pos
        assert k is not None, "no open step"
        for j, (_, p) in bsm.items():
            if p is not None:
                pos[j] = p  # a silent sender keeps its last known position
        plan = self.plan
        delivered = self.channel.step(k, pos, plan.link_mask(k) if plan else None)
        self.delay_s = plan.v2v_delay(k) if plan else 0.0
        if self.id_sec:  # each forward followed by its cryptographic PDU (if that came)
            sec = self.sec
            out, n_ok = [], 0
            for rx_id, sec_id, (src, _), ok in zip(self.rx_ids, self.sec_rx_ids, self.channel.links, delivered,
                                                   strict=True):
                if ok and src in bsm:
                    n_ok += 1
                    out.append(can.Message(arbitration_id=rx_id, data=bsm[src][0], is_extended_id=False))
                    if src in sec:
                        out.append(can.Message(arbitration_id=sec_id, data=sec[src], is_extended_id=False))
            self.sec = {}
        else:
            out = [
                can.Message(arbitration_id=rx_id, data=bsm[src][0], is_extended_id=False)
                for rx_id, (src, _), ok in zip(self.rx_ids, self.channel.links, delivered, strict=True)
                if ok and src in bsm
            ]
            n_ok = len(out)
        out.append(self.codec.encode("CHAN_Done", {"Step": k, "Delivered": min(n_ok, 255),
                                                   "Dropped": min(len(delivered) - n_ok, 255)}))
        self.bsm = {}
        self.k = None
        return out

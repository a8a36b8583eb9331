"""What every node's frame core offers the process shell that moves its frames (ecusim.shell)
and the in-process frame engine (ecusim.engine): frames in, frames out, no I/O."""

from __future__ import annotations

import can

from bus.protocol import END_OF_RUN
from bus.timing import Timing

#: why a frame was refused (summary.json ``refused_frames``)
REFUSED_LENGTH = "length"  # its data length is not the DBC's for its ID
REFUSED_VALUE = "value"  # a signal holds a value its code table does not have
REFUSED_STEP = "step"  # a SIM_Sync that is not the step clock's next tick
REFUSED_END = "end"  # an end-of-run SIM_Sync before the run's last step
REFUSED_DUPLICATE = "duplicate"  # a second sensor frame in one step: the earlier one is dropped
REFUSED_MAC = "mac"  # a protected frame no authenticator verified (bus.secoc: forged, replayed or corrupted)


class FrameCore:
    """A node's pure core: ``handle`` takes one received frame and returns the frames to send.

    A frame it cannot use is refused and counted by reason (``refused``), never an exception:
    one foreign frame must not end a run."""

    #: the standard IDs this node reads (its bus filters)
    listen: list[int]
    #: the IDs whose delivery it may answer (lockstep over the CAN medium: the hub waits for it
    #: to say done after them; bus.hub_medium)
    triggers: list[int]
    #: the ID of SIM_Sync (the shell takes control messages before each one)
    id_sync: int
    #: the end-of-run SIM_Sync was seen
    ended: bool = False
    #: s of wall clock the shell holds back all but the last of the frames just returned
    delay_s: float = 0.0
    #: the step clock's timing, and the run's length (None: unknown)
    timing: Timing
    steps: int | None = None
    #: the bus stamp of the last SIM_Sync taken
    sync_stamp: float = 0.0

    def __init__(self) -> None:
        self.refused: dict[str, int] = {}

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def handle(self, frame: can.Message) -> list[can.Message]:
        raise NotImplementedError

    def refused_sync(self, k: int, last: int | None, stamp: float) -> str | None:
        """Why SIM_Sync(k), stamped ``stamp``, after SIM_Sync(last) (None: none taken since the
        start or a cut connection) is not the step clock's: REFUSED_END, REFUSED_STEP, or None
        to take it. An end of run counts only after the run's last step; a step must be the
        timing's next tick, within the run."""
        if k == END_OF_RUN:
            return None if self.steps is None or last == self.steps - 1 else REFUSED_END
        if self.steps is not None and k >= self.steps:
            return REFUSED_STEP
        if last is not None and not self.timing.next_step(k, last, stamp - self.sync_stamp):
            return REFUSED_STEP  # a repeat, an old step or a jump ahead
        return None

    def bus_off(self) -> None:
        """The connection was cut: what was received and not yet used is gone with it."""

    def resume(self, step: int) -> None:
        """Continued after a hang before ``step``: nothing is answered for the steps slept through."""

    @property
    def open(self) -> bool:
        """A step is announced and not yet answered (real time: the shell may close it)."""
        return False

    def close(self) -> list[can.Message]:
        """Answer the open step now with what arrived (its deadline passed)."""
        return []

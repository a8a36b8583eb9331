"""What every node's frame core offers the process shell that moves its frames (ecusim.shell)
and the in-process frame engine (ecusim.engine): frames in, frames out, no I/O."""

from __future__ import annotations

import can

#: why a frame was refused (summary.json ``refused_frames``)
REFUSED_LENGTH = "length"  # its data length is not the DBC's for its ID
REFUSED_VALUE = "value"  # a signal holds a value its code table does not have
REFUSED_STEP = "step"  # a SIM_Sync that is not the step clock's next tick
REFUSED_END = "end"  # an end-of-run SIM_Sync before the run's last step
REFUSED_DUPLICATE = "duplicate"  # a second sensor frame in one step: the earlier one is dropped


class FrameCore:
    """A node's pure core: ``handle`` takes one received frame and returns the frames to send.

    A frame it cannot use is refused and counted by reason (``refused``), never an exception:
    one foreign frame must not end a run."""

    #: the standard IDs this node reads (its bus filters)
    listen: list[int]
    #: the ID of SIM_Sync (the shell takes control messages before each one)
    id_sync: int
    #: the end-of-run SIM_Sync was seen
    ended: bool = False
    #: s of wall clock the shell holds back all but the last of the frames just returned
    delay_s: float = 0.0

    def __init__(self) -> None:
        self.refused: dict[str, int] = {}

    def refuse(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def handle(self, frame: can.Message) -> list[can.Message]:
        raise NotImplementedError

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
